import numpy as np
import pytest
from btfrig.models import metrics
from btfrig.models.interp import barycentric_weights, nine_weights
from btfrig.models.synthetic import hemisphere_dirs


def test_lab_of_white_black_and_grey():
    lab = metrics.linear_rgb_to_lab(np.array([[2.0, 2.0, 2.0], [0.0, 0.0, 0.0], [0.36, 0.36, 0.36]]), 2.0)
    np.testing.assert_allclose(lab[0], [100.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(lab[1], [0.0, 0.0, 0.0], atol=1e-9)
    # Y = 0.18 -> L* = 116 * 0.18^(1/3) - 16 = 49.50
    assert lab[2, 0] == pytest.approx(116 * 0.18 ** (1 / 3) - 16, abs=1e-3)
    assert abs(lab[2, 1]) < 1e-3 and abs(lab[2, 2]) < 1e-3


def test_lab_known_red():
    # sRGB red (linear 1,0,0) under D65: L*=53.24, a*=80.09, b*=67.20 (standard reference values)
    lab = metrics.linear_rgb_to_lab(np.array([1.0, 0.0, 0.0]), 1.0)
    np.testing.assert_allclose(lab, [53.24, 80.09, 67.20], atol=0.05)


def test_lab_finite_for_negative_and_huge():
    lab = metrics.linear_rgb_to_lab(np.array([[-1.0, 0.0, 5.0], [1e6, 1e6, 1e6]]), 1.0)
    assert np.all(np.isfinite(lab))


def test_mae_zero_and_positive_and_per_view_average():
    rng = np.random.default_rng(0)
    ref = rng.random((3, 2, 4, 4, 3)).astype(np.float32)
    assert metrics.mae_lab(ref, ref) == 0.0
    est = ref.copy()
    est[1] *= 1.2
    per = metrics.mae_lab_per_view(ref, est)
    assert per.shape == (3,) and per[0] == 0 and per[2] == 0 and per[1] > 0
    assert np.mean(per) == pytest.approx(metrics.mae_lab(ref, est))


def test_mae_explicit_white_and_errors():
    ref = np.ones((1, 1, 2, 2, 3)) * 0.5
    est = ref * 0
    # white 0.5: reference is L*=100, estimate black -> Delta E = 100
    assert metrics.mae_lab(ref, est, white=0.5) == pytest.approx(100.0, abs=1e-3)
    with pytest.raises(ValueError):
        metrics.mae_lab(ref, est[..., :2])
    with pytest.raises(ValueError):
        metrics.mae_lab(ref, est + np.nan)
    with pytest.raises(ValueError):
        metrics.linear_rgb_to_lab(ref, 0.0)


def test_barycentric_exact_at_measured_and_sums_to_one():
    d = hemisphere_dirs(25)
    idx, w = barycentric_weights(d, d[7])
    assert idx[0] == 7 and w[0] == pytest.approx(1.0)
    for q in [(10.0, 33.0), (50.0, 200.0), (89.0, 10.0), (0.0, 0.0)]:
        idx, w = barycentric_weights(d, q)
        assert np.all(w >= 0) and w.sum() == pytest.approx(1.0)
    # Interpolating the direction vectors themselves gives back (close to) the query inside the hull
    from btfrig.core.directions import dirs_to_vectors
    q = (40.0, 100.0)
    idx, w = barycentric_weights(d, q)
    p = (w[:, None] * dirs_to_vectors(d[idx])).sum(0)
    np.testing.assert_allclose(p[:2], dirs_to_vectors(np.array(q))[:2], atol=1e-9)


def test_nine_weights_and_degenerate_tables():
    d = hemisphere_dirs(9)
    nw = nine_weights(d, d, (20.0, 10.0), (60.0, 100.0))
    assert 1 <= len(nw) <= 9 and sum(x for _, _, x in nw) == pytest.approx(1.0)
    idx, w = barycentric_weights(np.array([[30.0, 0.0]]), (10.0, 5.0))
    assert idx[0] == 0 and w[0] == 1.0
    line = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.0]])
    idx, w = barycentric_weights(line, (45.0, 0.0))
    assert w.sum() == pytest.approx(1.0) and np.all(np.isfinite(w))


def _delta_e_by_definition(ref, est, white):
    """CIE 1976 Delta E*_ab as the module docstring defines it, written out once (float64)."""
    def lab(rgb):
        xyz = (np.asarray(rgb, np.float64) / white) @ metrics.RGB_TO_XYZ.T
        t = xyz / metrics.D65_XYZ
        d3 = (6 / 29) ** 3
        f = np.where(t > d3, np.cbrt(np.maximum(t, d3)), t / (3 * (6 / 29) ** 2) + 4 / 29)
        return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)
    d = lab(ref) - lab(est)
    return np.sqrt(np.sum(d * d, axis=-1))


def test_mae_and_white_are_their_definitions_on_a_masked_cube_with_hard_values():
    rng = np.random.default_rng(5)
    ref = (0.05 + 0.2 * rng.random((3, 4, 6, 5, 3))).astype(np.float32)
    ref[0, 0, 0] = [-0.02, 0.0, 1e-5]                      # negative and below delta^3: the linear segment
    ref[1, 2, 3, 0] = [4.0, 4.0, 4.0]                      # far above the white
    est = (ref + 0.01 * rng.standard_normal(ref.shape)).astype(np.float32)
    valid = rng.random(ref.shape[:4]) > 0.2
    valid[1, 2, 3, 0] = False                              # the brightest texel is not valid
    y = ref.reshape(-1, 3)[valid.reshape(-1)] @ metrics.RGB_TO_XYZ[1].astype(np.float32)
    white = metrics.default_white(ref, valid)
    assert white == float(y.max()) < 1.0
    de = _delta_e_by_definition(ref, est, white)
    assert metrics.mae_lab(ref, est, white, valid) == pytest.approx(float(np.mean(de[valid])), rel=1e-13)
    np.testing.assert_array_equal(metrics.mae_lab_per_view(ref, est, white, valid),
                                  [np.mean(de[v][valid[v]]) for v in range(3)])
    np.testing.assert_array_equal(metrics.linear_rgb_to_lab(ref[0, 0, 0], white),
                                  metrics.linear_rgb_to_lab(ref[0, 0], white)[0])
    assert metrics.max_luminance(ref, np.zeros(ref.shape[:4], bool)) == float("-inf")


def test_the_default_white_of_a_masked_cube_makes_no_copy_of_it():
    import tracemalloc

    rng = np.random.default_rng(6)
    ref = rng.random((32, 32, 32, 32, 3), np.float32)      # 12.6 MB, 2^20 texels
    valid = rng.random(ref.shape[:4]) > 0.05
    want = float(np.max(ref[valid] @ metrics.RGB_TO_XYZ[1].astype(np.float32)))
    tracemalloc.start()
    try:
        got = metrics.max_luminance(ref, valid)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert got == want and peak < 0.7 * ref.nbytes


def test_mae_of_a_cube_is_the_same_on_threads_as_in_one(monkeypatch):
    rng = np.random.default_rng(7)
    ref = (0.05 + 0.2 * rng.random((5, 3, 8, 8, 3))).astype(np.float32)
    est = (ref + 0.01 * rng.standard_normal(ref.shape)).astype(np.float32)
    valid = rng.random(ref.shape[:4]) > 0.2
    monkeypatch.setattr(metrics, "_THREADED_VALUES", 1)
    threaded = metrics.mae_lab(ref, est, 0.3, valid)
    est_bad = est.copy()
    est_bad[3, 1, 2, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):          # a view's error reaches the caller
        metrics.mae_lab(ref, est_bad, 0.3, valid)
    monkeypatch.setattr("os.cpu_count", lambda: 1)                # one core: the indices one by one
    assert threaded == metrics.mae_lab(ref, est, 0.3, valid)
    de = _delta_e_by_definition(ref, est, 0.3)
    assert threaded == pytest.approx(float(np.mean(de[valid])), rel=1e-13)
