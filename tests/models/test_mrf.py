"""GMRF, 2D CAR, 3D CAR ([FH09] sec. 5.3), photometric stereo, quilting and the tiling method."""

import numpy as np
import pytest
from btfrig.models import mrf, registry, tiling
from btfrig.models.base import ModelError
from btfrig.models.synthetic import height_field, hemisphere_dirs, make_btf

from btfrig.core.directions import dirs_to_vectors


@pytest.fixture(scope="module")
def tex():
    return make_btf(5, 9, 16, 16, seed=4)


def test_gmrf_estimate_recovers_parameters():
    rng = np.random.default_rng(0)
    gamma = np.array([0.2, 0.15, 0.05, -0.03])
    y = mrf.gmrf_synthesize(gamma, 1.0, 0.5, (128, 128), rng)
    est, sigma, mu, scale = mrf.gmrf_estimate(y)
    assert scale == 1.0
    np.testing.assert_allclose(est, gamma, atol=0.03)
    assert mu == pytest.approx(0.5, abs=0.1)


def test_gmrf_invalid_spectral_density_is_projected():
    bad = np.array([0.4, 0.4, 0.0, 0.0])          # 1 - 2 * 0.8 < 0 at w = 0
    assert mrf._gmrf_denominator(bad, (32, 32)).min() < 0
    fixed, scale = mrf.gmrf_project(bad)
    assert 0 < scale < 1
    assert mrf._gmrf_denominator(fixed, (97, 131)).min() > 0
    y = mrf.gmrf_synthesize(fixed, 1.0, 0.0, (40, 30), np.random.default_rng(1))
    assert np.all(np.isfinite(y))
    with pytest.raises(ModelError):
        mrf.gmrf_synthesize(bad, 1.0, 0.0, (16, 16), np.random.default_rng(1))


def test_car2d_estimate_recovers_parameters():
    rng = np.random.default_rng(2)
    theta = np.array([0.45, 0.0, -0.1, 0.4, 0.05])[:, None]
    chol = np.array([[1.0]])
    y = mrf.car_synthesize(theta, chol, np.array([2.0]), (150, 150), rng)
    est, ch, mu, scale = mrf.car_estimate(y)
    assert scale == 1.0
    np.testing.assert_allclose(est[:, 0], theta[:, 0], atol=0.04)
    assert ch[0, 0] == pytest.approx(1.0, rel=0.05)


def test_car_unstable_parameters_projected_and_never_explode():
    theta = np.array([1.3, 0.0, 0.0, 0.6, 0.0])[:, None]
    assert mrf.car_stability(theta, 1) >= 1
    with pytest.raises(ModelError, match="diverged"):
        mrf.car_synthesize(theta, np.array([[1.0]]), np.array([0.0]), (200, 200), np.random.default_rng(0))
    fixed, scale = mrf.car_project(theta, 1)
    assert scale < 1 and mrf.car_stability(fixed, 1) < 1
    y = mrf.car_synthesize(fixed, np.array([[1.0]]), np.array([0.0]), (200, 200), np.random.default_rng(0))
    assert np.all(np.isfinite(y)) and np.abs(y).max() < 1e4
    # vector (3D CAR) case
    d = 3
    th = np.zeros((5 * d, d))
    th[:d] = 1.1 * np.eye(d)
    fixed, scale = mrf.car_project(th, d)
    assert mrf.car_stability(fixed, d) < 1 and scale < 1


def test_photometric_stereo_recovers_normals():
    z = 2.0 * height_field(24, 24, seed=3, smooth=3.0)
    nrm = mrf.normals_from_height(z)
    ld = hemisphere_dirs(17, max_theta=60.0)
    imgs = np.clip(np.einsum("hwc,lc->lhw", nrm, dirs_to_vectors(ld)), 0, None)
    est, height, ok = mrf.photometric_stereo(imgs, ld)
    assert ok
    lit = np.all(imgs > 0, axis=0)
    cos = np.sum(est * nrm, axis=-1)[lit]
    assert cos.min() > 0.999
    assert np.corrcoef(height.ravel(), z.ravel())[0, 1] > 0.95


def test_photometric_stereo_coplanar_lights_falls_back_flat():
    ld = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.0], [45.0, 180.0]])
    nrm, height, ok = mrf.photometric_stereo(np.ones((4, 5, 5)), ld)
    assert not ok and np.all(height == 0) and np.allclose(nrm[..., 2], 1)


@pytest.mark.parametrize("kind", ["gmrf", "car2d", "car3d"])
def test_mrf_fit_synthesize_save_load(kind, tex, tmp_path):
    btf, vd, ld = tex
    m = mrf.fit(btf, vd, ld, kind=kind, n_subspace=4, seed=1)
    assert m.method == kind and not m.pixelwise and m.enlarges
    rec = m.reconstruct()
    assert rec.shape == btf.shape and np.all(np.isfinite(rec))
    # statistics, not texels: the mean level of the BTF is kept
    assert rec.mean() == pytest.approx(btf.mean(), rel=0.25)
    s1 = m.synthesizer((40, 24), seed=7)
    s2 = m.synthesizer((40, 24), seed=7)
    s3 = m.synthesizer((40, 24), seed=8)
    a = s1.image(2, 3)
    assert a.shape == (40, 24, 3) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, s2.image(2, 3))
    assert not np.array_equal(a, s3.image(2, 3))
    assert m.compression_ratio > 10
    m.save(tmp_path / kind)
    m2 = registry.load(tmp_path / kind)
    np.testing.assert_array_equal(m2.synthesizer((20, 20), seed=2).image(1, 1), m.synthesizer((20, 20), seed=2).image(1, 1))
    d = m.synthesizer((16, 16), seed=0, mapping="displacement").image(4, 8)
    assert np.all(np.isfinite(d))


def test_mrf_constant_btf_and_errors():
    vd, ld = hemisphere_dirs(3), hemisphere_dirs(5)
    btf = np.full((3, 5, 8, 8, 3), 0.4, np.float32)
    for kind in mrf.METHODS:
        m = mrf.fit(btf, vd, ld, kind=kind, n_subspace=2)
        rec = m.reconstruct()
        assert np.all(np.isfinite(rec)) and np.allclose(rec, 0.4, atol=1e-3)
    with pytest.raises(ModelError):
        mrf.fit(btf, vd, None)
    with pytest.raises(ModelError):
        mrf.fit(btf[:, :, :3, :3], vd, ld)


def test_mrf_single_view_and_light():
    btf, vd, ld = make_btf(1, 1, 8, 8)
    m = mrf.fit(btf, vd, ld, kind="car2d")
    assert m.meta["n_subspace"] == 1
    assert np.all(np.isfinite(m.synthesizer((12, 12)).image(0, 0)))


def test_quilting_index_map_is_valid_deterministic_and_seamless():
    g = height_field(32, 32, seed=1, smooth=2.0)
    ys, xs = tiling.quilt_index_map(g, (70, 50), seed=3)
    assert ys.shape == (70, 50) and ys.min() >= 0 and ys.max() < 32 and xs.max() < 32
    ys2, xs2 = tiling.quilt_index_map(g, (70, 50), seed=3)
    np.testing.assert_array_equal(ys, ys2)
    out = g[ys, xs]
    # seams: mean squared neighbour difference stays near the source's (random placement would double it)
    src = np.mean(np.diff(g, axis=1) ** 2)
    assert np.mean(np.diff(out, axis=1) ** 2) < 1.5 * src
    rnd = np.random.default_rng(0)
    shuffled = g[rnd.integers(0, 32, (70, 50)), rnd.integers(0, 32, (70, 50))]
    assert np.mean(np.diff(shuffled, axis=1) ** 2) > 3 * src


def test_pixelwise_enlargement_and_tiling_model(tex, tmp_path):
    btf, vd, ld = tex
    m = registry.fit_method("pca-rf", btf, vd, ld, k=3)
    big = tiling.PixelwiseEnlarger(m, (30, 40), seed=1)
    img = big.image(1, 2)
    assert img.shape == (30, 40, 3)
    np.testing.assert_array_equal(img, m.evaluate(1, 2)[big.ys, big.xs])
    t = tiling.fit(btf, (8, 8), vd, ld)
    assert t.stored_bytes == btf[:, :, :8, :8].nbytes and t.compression_ratio == pytest.approx(4.0)
    assert t.synthesizer((20, 20), seed=0).image(0, 0).shape == (20, 20, 3)
    t.save(tmp_path / "t")
    assert registry.load(tmp_path / "t").shape == (5, 9, 8, 8)
    with pytest.raises(ModelError):
        tiling.fit(btf, (32, 8))


def test_toroidal_tile_repeats_more_seamlessly_than_a_plain_crop():
    g = height_field(48, 48, seed=5, smooth=2.5)
    (y0, x0), rows, cols, err = tiling.toroidal_tile(g, (20, 20), overlap=6)
    tile = g[rows, cols]
    plain = g[y0:y0 + 20, x0:x0 + 20]

    def seam(t):  # squared jump across the periodic boundary, columns and rows
        return np.mean((t[:, 0] - t[:, -1]) ** 2) + np.mean((t[0] - t[-1]) ** 2)

    interior = np.mean(np.diff(g, axis=1) ** 2) + np.mean(np.diff(g, axis=0) ** 2)
    assert seam(tile) < seam(plain)
    assert seam(tile) < 2.0 * interior
    assert rows.max() < 48 and cols.max() < 48
