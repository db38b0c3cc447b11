"""PTM RF, PLM RF, PCA BTF, LPCA BTF: computed values and hard cases."""

import numpy as np
import pytest
from btfrig.models import lpca_btf, metrics, pca_btf, plm_rf, ptm_rf, registry, sizes
from btfrig.models.base import ModelError
from btfrig.models.linalg import randomized_svd, truncated_svd
from btfrig.models.synthetic import hemisphere_dirs, make_btf

from btfrig.core.directions import dirs_to_vectors


@pytest.fixture(scope="module")
def small():
    return make_btf(9, 9, 8, 8, seed=2)


def quadratic_btf(light_dirs, nv=3, h=5, w=4, seed=0):
    rng = np.random.default_rng(seed)
    coef = rng.normal(size=(nv, 6, h, w, 3))
    b = ptm_rf.design(dirs_to_vectors(light_dirs))
    return np.einsum("ip,vphwc->vihwc", b, coef).astype(np.float32), coef


def test_ptm_fits_exact_quadratic_field():
    ld = hemisphere_dirs(12)
    btf, coef = quadratic_btf(ld)
    m = ptm_rf.fit(btf, ld)
    assert m.meta["report"]["design_rank"] == 6
    np.testing.assert_allclose(m.arrays["coefficients"], coef, atol=2e-4)
    assert np.max(np.abs(m.reconstruct() - btf)) < 1e-4
    # an unmeasured light direction is evaluated from the polynomial directly
    q = np.array([33.0, 71.0])
    expect = np.einsum("p,phwc->hwc", ptm_rf.design(dirs_to_vectors(q)), coef[1])
    vd = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 180.0]])
    m = ptm_rf.fit(btf, ld, view_dirs=vd)
    np.testing.assert_allclose(m.evaluate_dir(q, vd[1]), expect, atol=1e-3)
    nv, nl, h, w, _ = btf.shape
    assert m.stored_bytes == 4 * sizes.ptm_rf(3, h, w, nl, nv)


def test_ptm_lights_at_one_elevation_is_rank_deficient_but_finite():
    ld = np.array([[45.0, phi] for phi in range(0, 360, 40)])
    btf, _ = quadratic_btf(ld)
    m = ptm_rf.fit(btf, ld)
    assert m.meta["report"]["design_rank"] == 5 and m.meta["report"]["underdetermined"]
    rec = m.reconstruct()
    assert np.all(np.isfinite(rec)) and np.max(np.abs(rec - btf)) < 1e-3
    assert np.all(np.isfinite(m.evaluate_light_vector(0, dirs_to_vectors(np.array([80.0, 3.0])))))


def test_ptm_requires_light_dirs(small):
    with pytest.raises(ModelError, match="light"):
        ptm_rf.fit(small[0], None)


def test_plm_recovers_exact_lafortune_lobe():
    ld = hemisphere_dirs(25)
    u = dirs_to_vectors(ld)
    rng = np.random.default_rng(3)
    h, w = 4, 4
    rho = rng.uniform(0.2, 1.0, (h, w, 3))
    a = np.stack([rng.uniform(-0.2, 0.2, (h, w, 3)), rng.uniform(-0.2, 0.2, (h, w, 3)), np.ones((h, w, 3))])
    n = rng.uniform(1.0, 8.0, (h, w, 3))
    y = plm_rf.lafortune(np.concatenate([rho[None], a, n[None]]), u)
    btf = y[None].astype(np.float32)
    m = plm_rf.fit(btf, ld, iterations=30)
    err = np.max(np.abs(m.reconstruct() - btf))
    assert err < 0.02 * btf.max()
    assert metrics.mae_lab(btf, m.reconstruct()) < 1.0
    assert m.stored_bytes == 4 * sizes.plm_rf(3, h, w, 25, 1)


def test_plm_on_texture_beats_nothing_and_is_finite(small):
    btf, vd, ld = small
    m = plm_rf.fit(btf, ld, vd)
    rec = m.reconstruct()
    assert np.all(np.isfinite(rec))
    assert metrics.mae_lab(btf, rec) < metrics.mae_lab(btf, np.zeros_like(btf)) / 3
    out = m.evaluate_dir((50.0, 123.0), (20.0, 40.0))
    assert out.shape == (8, 8, 3) and np.all(np.isfinite(out))


def test_plm_black_saturated_grazing_and_overflowing_exponent():
    ld = np.array([[85.0, 0.0], [88.0, 90.0], [89.0, 180.0], [80.0, 270.0], [0.0, 0.0]])
    btf = np.zeros((2, 5, 3, 3, 3), np.float32)
    btf[0, :, 0, 0] = 1e4          # saturated texel
    btf[0, 4, 1, 1] = 50.0         # a single spike: the fit wants an enormous exponent
    btf[1] = 0.3
    m = plm_rf.fit(btf, ld, iterations=20, n_max=1e6)
    rec = m.reconstruct()
    assert np.all(np.isfinite(rec))
    assert np.all(np.isfinite(m.arrays["lafortune"]))
    np.testing.assert_allclose(rec[1], 0.3, atol=1e-3)      # constant view: exact
    assert np.all(np.abs(rec[0, :, 2, 2]) < 1e-6)          # black texel stays black


def test_pca_btf_exact_at_rank_and_solvers_agree(small):
    btf, vd, ld = small
    nv, nl, h, w, _ = btf.shape
    full = pca_btf.fit(btf, nv * nl, solver="exact")
    assert np.max(np.abs(full.reconstruct() - btf)) < 1e-5
    ex = pca_btf.fit(btf, 6, solver="exact")
    rn = pca_btf.fit(btf, 6, solver="randomized")
    e1, e2 = metrics.mae_lab(btf, ex.reconstruct()), metrics.mae_lab(btf, rn.reconstruct())
    assert e2 == pytest.approx(e1, rel=0.02)
    assert ex.stored_bytes == 4 * sizes.pca_btf(3, h, w, nl, nv, 6)
    errs = [metrics.mae_lab(btf, pca_btf.fit(btf, k).reconstruct()) for k in (1, 3, 9, 27)]
    assert all(a > b for a, b in zip(errs, errs[1:]))


def test_randomized_svd_matches_exact_singular_values():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(300, 20)) @ rng.normal(size=(20, 500))).astype(np.float32)
    x += 1e-3 * rng.normal(size=x.shape).astype(np.float32)
    _, s1, _ = truncated_svd(x, 10, "exact")
    _, s2, _ = randomized_svd(x, 10, seed=1)
    np.testing.assert_allclose(s2, s1, rtol=1e-4)
    with pytest.raises(ValueError):
        truncated_svd(x, 400)


def test_pca_btf_constant_and_k_beyond_rank():
    btf = np.full((2, 3, 4, 4, 3), 0.7, np.float32)
    m = pca_btf.fit(btf, 50)
    assert m.meta["n_components"] == 6
    assert np.max(np.abs(m.reconstruct() - 0.7)) < 1e-6


def test_lpca_exact_for_piecewise_low_rank_and_error_drops_with_clusters():
    rng = np.random.default_rng(5)
    nv, nl, h, w = 3, 4, 6, 6
    d = nv * nl * 3
    labels = (np.arange(h * w) % 2)
    basis = rng.normal(size=(2, 2, d))
    mean = rng.normal(size=(2, d)) * 3
    coef = rng.normal(size=(h * w, 2))
    x = mean[labels] + np.einsum("nk,nkd->nd", coef, basis[labels])
    btf = x.reshape(h, w, nv, nl, 3).transpose(2, 3, 0, 1, 4).astype(np.float32)
    m = lpca_btf.fit(btf, 2, 2, seed=0)
    assert np.max(np.abs(m.reconstruct() - btf)) < 1e-4
    one = lpca_btf.fit(btf, 2, 1)
    assert metrics.mae_lab(btf, one.reconstruct()) > metrics.mae_lab(btf, m.reconstruct()) + 0.1
    np.testing.assert_allclose(m.evaluate(2, 3), m.reconstruct()[2, 3], atol=1e-6)
    np.testing.assert_allclose(m.reconstruct_view(1), m.reconstruct()[1], atol=1e-6)
    # stored: uint16 index + float32 vectors and weights; Table 6 omits the weights
    t6 = sizes.lpca_btf(3, h, w, nl, nv, 2, 2)
    assert m.params["table6_values"] == t6
    assert m.stored_bytes == 2 * h * w + 4 * (t6 - h * w) + 4 * 2 * h * w


def test_lpca_errors_and_single_view_light():
    btf, _, _ = make_btf(1, 1, 4, 4)
    m = lpca_btf.fit(btf, 5, 2)
    assert np.all(np.isfinite(m.reconstruct()))
    with pytest.raises(ModelError):
        lpca_btf.fit(btf, 2, 17)


@pytest.mark.parametrize("name", ["ptm-rf", "plm-rf", "pca-rf", "pca-btf", "lpca-btf"])
def test_registry_roundtrip_every_pixelwise_method(name, small, tmp_path):
    btf, vd, ld = small
    m = registry.fit_method(name, btf, vd, ld, k=4, clusters=2)
    assert m.method == name and m.pixelwise
    m.save(tmp_path / name)
    m2 = registry.load(tmp_path / name)
    np.testing.assert_array_equal(m2.reconstruct(), m.reconstruct())
    assert m2.stored_bytes == m.stored_bytes
    img = m2.evaluate_dir((40.0, 10.0), (25.0, 300.0))
    assert img.shape == (8, 8, 3) and np.all(np.isfinite(img))
    # at a measured pair the interpolation is the measured reconstruction
    np.testing.assert_allclose(m2.evaluate_dir(ld[4], vd[2]), m.reconstruct()[2, 4], atol=1e-5)


def test_plm_lm_from_an_overflowing_start_stays_finite_and_never_increases_error():
    ld = hemisphere_dirs(25)
    u = dirs_to_vectors(ld)
    rng = np.random.default_rng(0)
    y = rng.uniform(0.0, 1.0, (25, 40))
    p = plm_rf._initial(y, u, 256.0)
    p[0, :20] = 1e30          # rho far beyond float32 range of the model
    p[4, :20] = 250.0         # and an exponent at the clamp
    f0 = plm_rf.lafortune(p.reshape(5, 40), u)
    cost0 = np.sum((np.nan_to_num(f0, posinf=1e300) - y) ** 2, axis=0)
    q, rms = plm_rf._lm(y, u, p, 10, 256.0)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(rms))
    assert np.all(rms ** 2 * 25 <= cost0 * (1 + 1e-4))          # float32 model arithmetic


def test_plm_lm_values_are_the_model_at_the_returned_parameters():
    # the LM keeps no per-sample state between iterations: the values it returns for eq. 4 are
    # evaluated at the returned parameters, and its rms is theirs, for series stopping at
    # different iterations (converged ones leave the arrays early)
    ld = hemisphere_dirs(25)
    u = dirs_to_vectors(ld)
    btf, _, _ = make_btf(2, 25, 6, 6, seed=4, relief=3.0)
    y = btf[1].reshape(25, -1)
    for iters in (0, 1, 6):
        p, rms, f = plm_rf.fit_lafortune(y, u, iters, values=True)
        ref = plm_rf.lafortune(p.astype(np.float64), u)
        np.testing.assert_allclose(f, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())
        np.testing.assert_allclose(rms, np.sqrt(np.mean((f.astype(np.float64) - y) ** 2, axis=0)), rtol=1e-4)
    p0 = plm_rf._initial(y, u, 256.0)
    cost0 = np.sum((plm_rf.lafortune(p0, u) - y) ** 2, axis=0)
    assert np.all(rms ** 2 * 25 <= cost0 * (1 + 1e-4)) and np.mean(rms ** 2 * 25) < 0.9 * np.mean(cost0)


def test_plm_correction_moments_and_blocks():
    # eq. 4's normal equations by the batched power products equal the monomial ones formed
    # directly, and the fit of a set of images does not depend on how its rows are blocked
    rng = np.random.default_rng(5)
    t = np.sort(rng.random((30, 40)), axis=1)
    rs = np.sort(rng.random((30, 40)), axis=1)
    ata, atb = plm_rf.correction_moments(t, rs)
    a = np.stack([np.vander(row, plm_rf.DEGREE + 1, increasing=True) for row in t])       # (m, P, d+1)
    np.testing.assert_allclose(ata, np.einsum("mpi,mpj->mij", a, a), rtol=1e-12)
    np.testing.assert_allclose(atb, np.einsum("mpi,mp->mi", a, rs), rtol=1e-12)
    y = rng.random((70, 50), dtype=np.float32)
    ref = (y ** 1.5 + 0.05 * rng.random((70, 50))).astype(np.float32)
    whole = plm_rf._histogram_polys(y, ref)
    old, plm_rf.HIST_CHUNK = plm_rf.HIST_CHUNK, 8 * 50
    try:
        blocked = plm_rf._histogram_polys(y, ref)
    finally:
        plm_rf.HIST_CHUNK = old
    np.testing.assert_array_equal(whole, blocked)
    # the correction fits the power law better than the identity on every image
    assert not np.any(np.all(whole == [0, 1, 0, 0, 0], axis=1))
