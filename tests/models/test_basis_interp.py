"""The angular basis with interpolated residual (models/basis_interp.py): between sparse measured
directions it places a highlight the nine-weight interpolation blends away, it reproduces the
measured images, it falls back to the nine-weight interpolation where its lobes do not help, its
NNLS is exact."""

import numpy as np
import pytest
from btfrig.models import basis_interp, metrics, registry
from btfrig.models.base import ModelError
from btfrig.models.interp import interpolate_sparse, sparse_weights
from btfrig.models.synthetic import hemisphere_dirs

from btfrig.core.directions import dirs_to_vectors

#: the demo schedule's 9 x 9 (views 0/30/60 deg, lights 7.5/30/60 deg): sparse for a highlight
VIEWS = np.array([[0, 0]] + [[30, p] for p in (0, 90, 180, 270)] + [[60, p] for p in (0, 90, 180, 270)], float)
LIGHTS = np.array([[7.5, 0]] + [[30, p] for p in (45, 135, 225, 315)] + [[60, p] for p in (45, 135, 225, 315)], float)


def _glossy(view_dirs, light_dirs, n=32.0, ks=0.15, h=6, w=6, seed=0):
    """Radiance cos(theta_i) (rho_d + ks (n + 2) / 2 cos(theta_h)^n) of a textured flat sample at
    every (view, light) pair of the tables (the simulator's normalised Blinn-Phong)."""
    rng = np.random.default_rng(seed)
    albedo = rng.uniform(0.1, 0.7, (h, w, 3))
    v, l = dirs_to_vectors(view_dirs), dirs_to_vectors(light_dirs)
    hv = v[:, None] + l[None]
    cos_h = hv[..., 2] / np.linalg.norm(hv, axis=-1)
    lobe = ks * (n + 2) / 2 * cos_h ** n                          # (nv, nl)
    cos_i = l[:, 2]
    return (cos_i[None, :, None, None, None] * (albedo + lobe[..., None, None, None])).astype(np.float32)


def _pairs(n_views=5, n_lights=12, seed=1):
    rng = np.random.default_rng(seed)
    qv = np.column_stack([rng.uniform(5, 55, n_views * n_lights), rng.uniform(0, 360, n_views * n_lights)])
    ql = np.column_stack([np.degrees(np.arccos(rng.uniform(0.5, 1.0, n_views * n_lights))),
                          rng.uniform(0, 360, n_views * n_lights)])
    return qv, ql


def test_a_highlight_between_sparse_directions_is_placed_where_the_nine_weights_blend_it_away():
    btf = _glossy(VIEWS, LIGHTS)
    m = registry.fit_method("basis-interp", btf, VIEWS, LIGHTS)
    assert 32.0 in m.exponents                        # the held-out views choose the material's lobe
    cv = m.meta["report"]["cross_validation"]
    assert cv["paired_diff"] < -cv["paired_se"] and cv["folds"] == "views"
    qv, ql = _pairs()
    truth = np.stack([_glossy(qv[i:i + 1], ql[i:i + 1])[0, 0] for i in range(len(qv))])
    white = metrics.default_white(btf)
    nine = metrics.mae_lab(truth, interpolate_sparse(btf, np.ones((9, 9), bool), VIEWS, LIGHTS, qv, ql), white)
    new = metrics.mae_lab(truth, m.evaluate_pairs(qv, ql), white)
    assert nine > 2.0 and new < 0.02 * nine
    # one pair through evaluate_dir is the same
    np.testing.assert_allclose(m.evaluate_dir(ql[3], qv[3]), m.evaluate_pairs(qv[3:4], ql[3:4])[0], rtol=1e-6)


def test_measured_images_are_reproduced_and_the_model_round_trips(tmp_path):
    btf = _glossy(VIEWS, LIGHTS, seed=2)
    m = registry.fit_method("basis-interp", btf, VIEWS, LIGHTS)
    np.testing.assert_allclose(m.reconstruct(), btf, rtol=1e-5, atol=1e-6)
    for v, i in ((0, 0), (4, 7), (8, 8)):
        np.testing.assert_allclose(m.evaluate_dir(LIGHTS[i], VIEWS[v]), btf[v, i], rtol=1e-5, atol=1e-6)
    m.save(tmp_path / "m")
    back = registry.load(tmp_path / "m")
    qv, ql = _pairs(2, 4)
    np.testing.assert_array_equal(back.evaluate_pairs(qv, ql), m.evaluate_pairs(qv, ql))
    assert back.exponents == m.exponents and m.stored_bytes > btf.nbytes       # a reconstruction, not a compression


def test_the_empty_basis_is_the_nine_weight_interpolation():
    """exponents=(): the model is the study's nine-weight interpolation of the measured images."""
    rng = np.random.default_rng(4)
    vd, ld = hemisphere_dirs(7, 60.0), hemisphere_dirs(11, 70.0)
    cos = np.cos(np.radians(ld[:, 0]))
    btf = (cos[None, :, None, None, None] * rng.uniform(0.2, 0.8, (7, 11, 5, 5, 3))).astype(np.float32)
    m = registry.fit_method("basis-interp", btf, vd, ld, exponents=())
    qv, ql = _pairs(3, 5, seed=5)
    np.testing.assert_allclose(m.evaluate_pairs(qv, ql), interpolate_sparse(btf, np.ones((7, 11), bool), vd, ld, qv, ql),
                               rtol=2e-5, atol=1e-6)


def test_lobes_are_taken_only_beyond_one_standard_error_of_the_nine_weights():
    base = np.array([2.0, 3.0, 4.0, 5.0])
    def scores(lobe):
        return [{"exponents": [], "mae_lab": base.mean(), "per_image": base},
                {"exponents": [32.0], "mae_lab": lobe.mean(), "per_image": lobe}]
    # differences -1, -1, -1, -1.2: mean -1.05, SE 0.05: taken
    exps, info = basis_interp.choose(scores(base - np.array([1.0, 1.0, 1.0, 1.2])))
    assert exps == (32.0,) and info["paired_diff"] == pytest.approx(-1.05) and info["paired_se"] == pytest.approx(0.05)
    # differences -3, +2, -1, +1: mean -0.25, SE 1.11: within noise, not taken
    exps, info = basis_interp.choose(scores(base + np.array([-3.0, 2.0, -1.0, 1.0])))
    assert exps == () and "not taken" in info["decision"]
    # a lobe set that scores worse is never taken
    assert basis_interp.choose(scores(base + 1.0))[0] == ()


def test_weights_of_a_larger_view_table_mapped_to_the_fitted_views():
    """The study fits the views its pairs need and passes the weights of its whole table."""
    btf = _glossy(VIEWS, LIGHTS, seed=3)
    keep = np.array([0, 1, 2, 5, 6])
    m = registry.fit_method("basis-interp", btf[keep], VIEWS[keep], LIGHTS, exponents=(32.0,))
    qv = np.array([[20.0, 40.0], [45.0, 30.0]])
    ql = np.array([[25.0, 200.0], [40.0, 10.0]])
    full = np.zeros((9, 9), bool)
    full[keep] = True
    gv, gl, gw = sparse_weights(full, VIEWS, LIGHTS, qv, ql)
    local = np.full(9, -1)
    local[keep] = np.arange(len(keep))
    assert np.all(local[gv][gw > 0] >= 0)
    np.testing.assert_allclose(m.evaluate_pairs(qv, ql, (local[gv], gl, gw)), m.evaluate_pairs(qv, ql), rtol=1e-6)


def test_nnls_by_supports_is_scipys_nnls():
    from scipy.optimize import nnls

    rng = np.random.default_rng(6)
    x = basis_interp.lobe_design(hemisphere_dirs(20, 60.0)[rng.integers(0, 20, 40)],
                                 hemisphere_dirs(30, 70.0)[rng.integers(0, 30, 40)], (8.0, 32.0, 128.0))
    y = rng.normal(0.0, 1.0, (40, 25)) + x @ rng.uniform(-0.5, 1.0, (4, 25))
    c = basis_interp.nnls_coefficients(x.T @ x, x.T @ y, np.sum(y * y, axis=0), ridge=0.0)
    for j in range(y.shape[1]):
        ref, _ = nnls(x, y[:, j])
        np.testing.assert_allclose(c[:, j], ref, atol=1e-8)
    assert np.all(c >= 0)


def test_bad_options_are_refused_by_name():
    btf = _glossy(VIEWS, LIGHTS)
    with pytest.raises(ModelError, match="at most 3"):
        registry.fit_method("basis-interp", btf, VIEWS, LIGHTS, exponents=(4.0, 8.0, 16.0, 32.0))
    with pytest.raises(ModelError, match="ridge"):
        registry.fit_method("basis-interp", btf, VIEWS, LIGHTS, ridge=-1.0)
    with pytest.raises(ModelError, match="directions are required"):
        registry.fit_method("basis-interp", btf)
    m = registry.fit_method("basis-interp", btf, VIEWS, LIGHTS, exponents=(32.0,), parallax=0.0)
    w = sparse_weights(np.ones((9, 9), bool), VIEWS, LIGHTS, [[10.0, 0.0]], [[20.0, 0.0]])
    with pytest.raises(ModelError, match=r"light query \[nan, 0.0\] is not a direction"):
        m.evaluate_pairs([[10.0, 0.0]], [[np.nan, 0.0]], w)      # weights given: the query is still checked
    with pytest.raises(ModelError, match="view query"):
        m.evaluate_pairs([[95.0, 0.0]], [[20.0, 0.0]], w)


def test_move_is_a_translation_that_keeps_an_integer_shift_exact():
    rng = np.random.default_rng(9)
    img = rng.random((12, 14, 3)).astype(np.float32)
    out = basis_interp.move(img, 1.0, (0.0, 0.0), (2.0, 0.0))           # out(x) = img(x + 2): columns
    np.testing.assert_allclose(out[:, 3:-5], img[:, 5:-3], atol=1e-6)
    out = basis_interp.move(img, 0.5, (0.0, 2.0), (0.0, -4.0))          # img(x - 3 y^): y runs against the rows
    np.testing.assert_allclose(out[:-6], img[3:-3], atol=1e-6)
    assert basis_interp.move(img, 0.0, (0.0, 0.0), (5.0, 5.0)) is img
    m = basis_interp.shift_matrix(9, 0.37)
    np.testing.assert_allclose(m.sum(axis=1), 1.0)                       # weights normalised: a constant stays


def _relief(s, view_dirs, light_dirs, n=32):
    """A surface s texel pitches above the registration plane: view v sees at x the ground
    texture at x + s t_v (t = tan theta (cos phi, sin phi)), under Lambertian lights."""
    t = basis_interp.view_shift(view_dirs)
    rows, cols = np.mgrid[0:n, 0:n].astype(float)

    def ground(x, y):
        return (0.45 + 0.2 * np.sin(2 * np.pi * x / 7.3) * np.cos(2 * np.pi * y / 5.1)
                + 0.1 * np.cos(2 * np.pi * (x + y) / 11.0))

    tex = np.stack([ground(cols + s * tv[0], -rows + s * tv[1]) for tv in t])       # (nv, n, n)
    cos = np.cos(np.radians(np.asarray(light_dirs)[:, 0]))
    rgb = np.array([1.0, 0.8, 0.6])
    return (tex[:, None, :, :, None] * cos[None, :, None, None, None] * rgb).astype(np.float32)


def test_the_parallax_of_a_surface_above_the_registration_plane_is_found_and_undone():
    s = 1.5
    btf = _relief(s, VIEWS, LIGHTS)
    m = registry.fit_method("basis-interp", btf, VIEWS, LIGHTS, height=False)     # the one height
    assert m.parallax == pytest.approx(s, abs=0.1)
    assert m.meta["report"]["parallax"]["decision"].startswith("parallax")
    np.testing.assert_allclose(m.reconstruct(), btf, rtol=1e-5, atol=1e-6)     # measured images kept
    qv = np.array([[20.0, 40.0], [45.0, 200.0], [15.0, 300.0], [50.0, 120.0]])
    ql = np.array([[25.0, 220.0], [40.0, 10.0], [10.0, 100.0], [35.0, 30.0]])
    truth = np.stack([_relief(s, qv[i:i + 1], ql[i:i + 1])[0, 0] for i in range(len(qv))])
    inner = (slice(None), slice(6, -6), slice(6, -6))                              # away from the mirrored borders
    nine = interpolate_sparse(btf, np.ones((9, 9), bool), VIEWS, LIGHTS, qv, ql)
    white = metrics.default_white(btf)
    e_nine = metrics.mae_lab(truth[inner], nine[inner], white)
    e_new = metrics.mae_lab(truth[inner], m.evaluate_pairs(qv, ql)[inner], white)
    assert e_nine > 3.0 and e_new < 0.25 * e_nine
    # a flat sample (no parallax) keeps none
    flat = registry.fit_method("basis-interp", _relief(0.0, VIEWS, LIGHTS), VIEWS, LIGHTS)
    assert flat.parallax == 0.0


def test_a_given_parallax_is_checked():
    btf = _glossy(VIEWS, LIGHTS)
    with pytest.raises(ModelError, match="parallax"):
        registry.fit_method("basis-interp", btf, VIEWS, LIGHTS, parallax=float("nan"))


def test_a_sparse_cube_is_fitted_from_its_measured_images_alone(tmp_path):
    """An adaptive scan's domain: a different five of the nine lights at each view. fit_sparse
    reproduces every measured image, never reads an unmeasured one (NaN there changes nothing),
    and between them the lobe (the surface's own n = 32) predicts far better than the nine-weight
    interpolation of the same images; the model's whole-cube reconstruction is its pair
    evaluation, and it survives a save and load."""
    btf = _glossy(VIEWS, LIGHTS, h=4, w=4, seed=3)
    rng = np.random.default_rng(5)
    mask = np.zeros(btf.shape[:2], bool)
    for v in range(len(VIEWS)):
        mask[v, rng.choice(len(LIGHTS), 5, replace=False)] = True
    holes = np.where(mask[:, :, None, None, None], btf, np.nan).astype(np.float32)
    m = basis_interp.fit_sparse(holes, mask, VIEWS, LIGHTS, exponents=(32.0,))
    vi, li = np.nonzero(mask)
    np.testing.assert_allclose(m.evaluate_pairs(VIEWS[vi], LIGHTS[li]), btf[vi, li], rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(basis_interp.fit_sparse(np.where(np.isnan(holes), 7.0, holes), mask, VIEWS, LIGHTS,
                                                          exponents=(32.0,)).reconstruct(), m.reconstruct())
    uv, ul = np.nonzero(~mask)
    err = metrics.mae_lab(btf[uv, ul], m.evaluate_pairs(VIEWS[uv], LIGHTS[ul]), 1.0)
    nine = metrics.mae_lab(btf[uv, ul], interpolate_sparse(holes, mask, VIEWS, LIGHTS, VIEWS[uv], LIGHTS[ul]), 1.0)
    assert err < 0.05 * nine and nine > 1.0
    np.testing.assert_allclose(m.reconstruct()[uv, ul], m.evaluate_pairs(VIEWS[uv], LIGHTS[ul]), rtol=1e-5, atol=1e-7)
    # the nine-weight interpolation itself with no lobe
    flat = basis_interp.fit_sparse(holes, mask, VIEWS, LIGHTS, exponents=())
    np.testing.assert_allclose(flat.evaluate_pairs(VIEWS[uv], LIGHTS[ul]),
                               interpolate_sparse(holes, mask, VIEWS, LIGHTS, VIEWS[uv], LIGHTS[ul]), rtol=1e-4,
                               atol=1e-6)
    m.save(tmp_path / "m")
    back = registry.load(tmp_path / "m")
    assert back.sparse and not registry.fit_method("basis-interp", btf, VIEWS, LIGHTS, exponents=()).sparse
    np.testing.assert_array_equal(back.evaluate_pairs(VIEWS[uv], LIGHTS[ul]), m.evaluate_pairs(VIEWS[uv], LIGHTS[ul]))
    with pytest.raises(ModelError, match="no measured image"):
        basis_interp.fit_sparse(holes, np.zeros_like(mask), VIEWS, LIGHTS, exponents=())


def _terraces(view_dirs, light_dirs, n=32):
    """Two terraces, 0.5 and 2.5 texel pitches above the registration plane (left and right
    halves): view v sees at x the ground texture at x + s(x) t_v, under Lambertian lights."""
    t = basis_interp.view_shift(view_dirs)
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    s = np.where(cols < n / 2, 0.5, 2.5)

    def ground(x, y):
        return (0.45 + 0.2 * np.sin(2 * np.pi * x / 7.3) * np.cos(2 * np.pi * y / 5.1)
                + 0.1 * np.cos(2 * np.pi * (x + y) / 11.0))

    tex = np.stack([ground(cols + s * tv[0], -rows + s * tv[1]) for tv in t])
    cos = np.cos(np.radians(np.asarray(light_dirs)[:, 0]))
    return (tex[:, None, :, :, None] * cos[None, :, None, None, None] * np.array([1.0, 0.8, 0.6])).astype(np.float32), s


def test_warp_moves_each_texel_by_its_own_height():
    ramp = np.tile(np.arange(16, dtype=np.float64)[None, :, None], (12, 1, 2))      # value = column
    s = np.where(np.arange(16)[None, :] < 8, 1.0, 2.0) * np.ones((12, 1))
    out = basis_interp.warp(ramp, s, (1.5, 0.0), (0.0, 0.0))              # to the ground: img(x - 1.5 s(x))
    np.testing.assert_allclose(out[:, 5:8, 0], ramp[:, 5:8, 0] - 1.5, atol=2e-3)      # cubic spline, mirrored ends
    np.testing.assert_allclose(out[:, 10:14, 1], ramp[:, 10:14, 1] - 3.0, atol=2e-3)
    # a constant field is the one-height translation (Lanczos there, a cubic spline here)
    yy, xx = np.mgrid[0:40, 0:40].astype(float)
    tex = (0.5 + 0.3 * np.sin(2 * np.pi * xx / 9.0) * np.cos(2 * np.pi * yy / 7.0))[..., None]
    a = basis_interp.move(tex, np.full((40, 40), 0.7), (0.3, -0.2), (1.1, 0.9))
    b = basis_interp.move(tex, 0.7, (0.3, -0.2), (1.1, 0.9))
    np.testing.assert_allclose(a[6:-6, 6:-6], b[6:-6, 6:-6], atol=0.01)
    # through the ground to a view is the move to that view: the height read at the surface point
    field = 1.5 + 0.8 * np.sin(2 * np.pi * xx / 17.0) * np.cos(2 * np.pi * yy / 13.0)
    tv, tq = (0.9, -0.4), (-0.5, 0.7)
    seen_v = basis_interp.warp(tex, field, (0.0, 0.0), tv)
    direct = basis_interp.warp(tex, field, (0.0, 0.0), tq)
    np.testing.assert_allclose(basis_interp.warp(seen_v, field, tv, tq)[8:-8, 8:-8], direct[8:-8, 8:-8], atol=0.03)
    with pytest.raises(ModelError, match="height field"):
        basis_interp.warp(tex, np.zeros((5, 5)), (0.0, 0.0), (1.0, 0.0))


def test_a_height_field_is_found_per_texel():
    """Two terraces 2 texel pitches apart: the plane sweep finds each one's height."""
    lights = LIGHTS[[0, 1, 7]]
    btf, s = _terraces(VIEWS, lights)
    field, info = basis_interp.height_field(btf, VIEWS, lights, 1.5)
    assert np.median(field[6:-6, 4:12]) == pytest.approx(0.5, abs=0.1)
    assert np.median(field[6:-6, 20:28]) == pytest.approx(2.5, abs=0.1)
    assert field[6:-6, 20:28].mean() - field[6:-6, 4:12].mean() > 1.6           # the one height would be 0
    assert info["at_bound"] == 0 and info["flat"] == 0 and info["window"] == basis_interp.HEIGHT_WINDOW
    # no texture to match (black: the log clamped; saturated alike): the one height, counted
    black, info = basis_interp.height_field(np.zeros_like(btf), VIEWS, lights, 1.5)
    assert np.all(black == 1.5) and info["flat"] == black.size and info["at_bound"] == 0
    with pytest.raises(ModelError, match="two views"):
        basis_interp.height_field(btf[:1], VIEWS[:1], lights, 1.5)


@pytest.mark.slow
def test_the_fit_takes_a_height_field_that_beats_one_height_between_the_views(tmp_path):
    """The terraces: the fit takes the field over the one height (held-out views), and between
    the measured views its prediction is several times closer to the truth than with the one
    height; it survives a save and load and the sparse fit takes it as its parallax (about 5 s
    of CPU)."""
    lights = LIGHTS[[0, 1, 7]]
    btf, s = _terraces(VIEWS, lights)
    m = registry.fit_method("basis-interp", btf, VIEWS, lights, exponents=(), parallax=1.5)
    assert "height" in m.arrays and m.meta["report"]["height"]["decision"].startswith("height field")
    one = registry.fit_method("basis-interp", btf, VIEWS, lights, exponents=(), parallax=1.5, height=False)
    assert "height" not in one.arrays
    np.testing.assert_allclose(m.reconstruct(), btf, rtol=1e-4, atol=1e-5)       # measured images kept
    qv = np.array([[20.0, 40.0], [45.0, 200.0], [15.0, 300.0], [50.0, 120.0]])
    ql = np.array([[25.0, 220.0], [40.0, 10.0], [10.0, 100.0], [35.0, 30.0]])
    truth = np.stack([_terraces(qv[i:i + 1], ql[i:i + 1])[0][0, 0] for i in range(len(qv))])
    inner = (slice(None), slice(6, -6), np.r_[4:12, 20:28])                        # away from the step and borders
    white = metrics.default_white(btf)
    e_one = metrics.mae_lab(truth[inner], one.evaluate_pairs(qv, ql)[inner], white)
    e_field = metrics.mae_lab(truth[inner], m.evaluate_pairs(qv, ql)[inner], white)
    assert e_one > 1.0 and e_field < 0.3 * e_one
    m.save(tmp_path / "m")
    np.testing.assert_array_equal(registry.load(tmp_path / "m").evaluate_pairs(qv, ql), m.evaluate_pairs(qv, ql))
    # the sparse fit takes the field as its parallax
    sp = basis_interp.fit_sparse(btf, np.ones(btf.shape[:2], bool), VIEWS, lights, m.exponents, parallax=m.shift)
    np.testing.assert_allclose(sp.evaluate_pairs(qv, ql), m.evaluate_pairs(qv, ql), rtol=1e-4, atol=1e-5)
    with pytest.raises(ModelError, match="height"):
        registry.fit_method("basis-interp", btf, VIEWS, lights, exponents=(), parallax=1.5, height=np.zeros((3, 3)))
