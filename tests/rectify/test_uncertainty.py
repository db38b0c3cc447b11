"""The per-texel uncertainty's propagation (btfrig.rectify.uncertainty): every analytic Jacobian
against central finite differences of the function it linearises, the HDR merge's variance
against the scatter of simulated brackets, and the tangent-axis standard deviations at the pole."""

import cv2
import numpy as np
import pytest
from btfrig.acquisition.hdr import Exposure, NoiseModel, merge_linear
from btfrig.rectify.uncertainty import (centre_jacobian, direction_sds, divisor_rel_var, footprint_area_px, hdr_variance,
                                        led_position_cov, light_direction_cov, pose_uncertainty,
                                        quantisation_var, registration_var, tangent_axes, tangent_sd_deg,
                                        texel_points, view_direction_cov)

from btfrig.core.directions import vectors_to_dirs

RT = np.array([0.31, -0.42, 0.12, 8.0, -5.0, 300.0])      # an oblique camera, 300 mm away


def _centre(rt):
    R = cv2.Rodrigues(rt[:3])[0]
    return -R.T @ rt[3:]


def _num_jac(f, x, h):
    x = np.asarray(x, float)
    cols = []
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def test_camera_centre_jacobian_matches_finite_differences():
    J = centre_jacobian(RT)
    Jn = _num_jac(_centre, RT, 1e-6)
    assert np.allclose(J, Jn, rtol=1e-6, atol=1e-5)


def test_view_direction_sd_matches_the_finite_difference_jacobian_of_theta_and_phi():
    X = np.array([[12.0, -7.0, 0.0], [-15.0, 18.0, 0.0]])
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    S = np.diag(np.sqrt(np.r_[[1e-8] * 3, [1e-3] * 3]))      # rad and mm scales, correlated
    cov = S @ A @ A.T @ S
    v, cv = view_direction_cov(RT, cov, X)
    sd = tangent_sd_deg(v, cv)
    for i in range(len(X)):
        def f(rt, i=i):
            c = _centre(rt) - X[i]
            return vectors_to_dirs(c / np.linalg.norm(c))
        J = _num_jac(f, RT, 1e-6)                            # (2, 6): d(theta, phi)/d rt, degrees
        th = np.radians(vectors_to_dirs(v[i])[0])
        J[1] *= np.sin(th)                                   # the azimuth as an arc
        ref = np.sqrt(np.diag(J @ cov @ J.T))
        assert np.allclose(sd[i], ref, rtol=1e-4)


def test_light_direction_cov_of_a_point_led_matches_finite_differences():
    X = np.array([[10.0, 5.0, 0.0]])
    L = 600.0 * np.array([np.sin(1.0) * np.cos(0.3), np.sin(1.0) * np.sin(0.3), np.cos(1.0)])
    covL = np.diag([4.0, 1.0, 9.0])
    l, cl = light_direction_cov(np.r_[L, 1.0], covL, X)

    def f(p):
        d = p - X[0]
        return d / np.linalg.norm(d)
    J = _num_jac(f, L, 1e-4)
    assert np.allclose(cl[0], J @ covL @ J.T, rtol=1e-5, atol=1e-14)
    assert np.allclose(l[0], f(L))


def test_led_position_cov_splits_direction_and_distance():
    u = np.array([0.0, 0.6, 0.8])
    c = led_position_cov(u, 500.0, 1e-3, 2.0)
    assert u @ c @ u == pytest.approx(4.0)                   # along the direction: the distance's
    e = np.array([1.0, 0.0, 0.0])
    assert e @ c @ e == pytest.approx((500.0 * 1e-3) ** 2)   # across: distance x angle
    cd = led_position_cov(u, float("inf"), 1e-3, 2.0)        # distant: the unit direction's own
    assert e @ cd @ e == pytest.approx(1e-6) and abs(u @ cd @ u) < 1e-18


def test_tangent_sd_is_defined_at_the_pole():
    v = np.array([0.0, 0.0, 1.0])
    e_t, e_p = tangent_axes(v)
    assert np.allclose(e_t, [1, 0, 0]) and np.allclose(e_p, [0, 1, 0])
    cov = np.diag([1e-6, 4e-6, 0.0])
    assert np.allclose(tangent_sd_deg(v, cov), np.degrees([1e-3, 2e-3]))


def test_direction_sds_equal_the_full_propagation_at_every_texel_and_at_the_pole():
    """direction_sds (the tangent axes' quadratic form of the centre's or the LED's 3 x 3
    covariance over |d|^2) against tangent_sd_deg of the per-texel covariances; the camera straight
    above one texel (its view direction at the pole) and a distant light included."""
    X = texel_points((40.0, 40.0), 9)
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    S = np.diag(np.sqrt(np.r_[[1e-8] * 3, [1e-3] * 3]))
    cov = S @ A @ A.T @ S
    above = np.r_[cv2.Rodrigues(np.diag([1.0, -1.0, -1.0]))[0].ravel(), 0.0, 0.0, 300.0]
    assert np.allclose(_centre(above), [0.0, 0.0, 300.0])  # over the centre texel (4, 4)
    B = rng.normal(size=(3, 3))
    covL = B @ B.T
    for rt in (RT, above):
        for lp, cl in ((np.r_[200.0, -80.0, 500.0, 1.0], 4.0 * covL), (np.r_[0.3, 0.2, 0.9, 0.0], 1e-6 * covL)):
            sv, sl = direction_sds(rt, cov, lp, cl, X)
            v, cv_ = view_direction_cov(rt, cov, X)
            l, cl_ = light_direction_cov(lp, cl, X)
            assert sv.shape == sl.shape == (9, 9, 2)
            assert np.allclose(sv, tangent_sd_deg(v, cv_), rtol=1e-10, atol=0)
            assert np.allclose(sl, tangent_sd_deg(l, cl_), rtol=1e-10, atol=0)
            assert np.all(sv > 0) and np.all(sl > 0)
    sv, _ = direction_sds(above, cov, np.r_[0.3, 0.2, 0.9, 0.0], covL, X)
    covC = centre_jacobian(above) @ cov @ centre_jacobian(above).T
    # at the pole the axes are x (theta) and y (the azimuth at phi = 0), over the distance 300 mm
    assert np.allclose(sv[4, 4], np.degrees(np.sqrt([covC[0, 0], covC[1, 1]]) / 300.0), rtol=1e-10)


def test_texel_displacement_covariance_matches_a_refit_by_finite_differences():
    """A pose error drt moves the pixel a texel centre is read from; the sample point truly seen
    there is dX away: dX from solving q(rt + drt, X) = q(rt, X + dX) numerically."""
    from btfrig.calibration.camera import CameraModel

    cam = CameraModel.from_opencv(np.array([[1800.0, 0, 306], [0, 1800.0, 256], [0, 0, 1]]),
                                  np.array([-0.3, 0.2, 0.0, 0.0, 0.0]), (612, 512), "test")
    pts = texel_points((40.0, 40.0), 4)
    rng = np.random.default_rng(1)
    e = rng.normal(size=6) * np.r_[[1e-4] * 3, [0.02] * 3]   # one pose error direction
    cov = np.outer(e, e)
    pu = pose_uncertainty(cam.lensmodel, np.asarray(cam.intrinsics), RT, cov, None, None, pts)

    def q(rt, X):
        R = cv2.Rodrigues(rt[:3])[0]
        return cam.project(X @ R.T + rt[3:])
    X = pts.reshape(-1, 3)
    moved = q(RT + e, X)
    # dX with q(RT, X + dX) = q(RT + e, X), by Newton on the 2 x 2 finite-difference Jacobian
    dX = np.zeros((len(X), 3))
    for _ in range(3):
        r = q(RT, X + dX) - moved
        A = np.stack([(q(RT, X + dX + [h, 0, 0]) - q(RT, X + dX - [h, 0, 0])) / (2 * h) for h in [1e-4]] +
                     [(q(RT, X + dX + [0, h, 0]) - q(RT, X + dX - [0, h, 0])) / (2 * h) for h in [1e-4]], axis=-1)
        dX[:, :2] -= np.linalg.solve(A, r[..., None])[..., 0]
    ref = np.einsum("ni,nj->nij", dX[:, :2], dX[:, :2])
    got = pu.cov_x_mm.reshape(-1, 2, 2)
    assert np.allclose(got, ref, rtol=2e-3, atol=1e-12)


def test_camera_model_part_raises_the_pose_covariance_and_needs_the_corners():
    from btfrig.calibration.camera import CameraModel

    cam = CameraModel.from_opencv(np.array([[1800.0, 0, 306], [0, 1800.0, 256], [0, 0, 1]]),
                                  np.zeros(5), (612, 512), "test")
    pts = texel_points((40.0, 40.0), 4)
    corners = np.array([[x, y, 0.0] for x in (-35, -25, 25, 35) for y in (-35, -25, 25, 35)])
    n = len(cam.intrinsics)
    icov = np.diag([1.0, 1.0, 0.25, 0.25] + [1e-6] * (n - 4))
    cov = np.eye(6) * 1e-10
    exact = pose_uncertainty(cam.lensmodel, np.asarray(cam.intrinsics), RT, cov, corners, None, pts)
    with_cam = pose_uncertainty(cam.lensmodel, np.asarray(cam.intrinsics), RT, cov, corners, icov, pts)
    assert np.trace(with_cam.cov_rt) > 10 * np.trace(exact.cov_rt)
    # the pose refit absorbs most of the model error at the sample (the tags surround it)
    ev_cam = np.linalg.eigvalsh(with_cam.cov_rt[3:, 3:]).max()
    assert np.all(np.linalg.eigvalsh(with_cam.cov_x_mm.reshape(-1, 2, 2)) < ev_cam)


def test_hdr_variance_matches_the_scatter_of_merged_brackets():
    F, s = 20000.0, 3.0
    ts = [0.01, 0.04, 0.16]
    rng = np.random.default_rng(0)
    for x in (0.5, 3.0, 20.0):                               # all, two and one exposure unsaturated
        n = 20000
        frames = []
        for t in ts:
            e = rng.poisson(x * t * F, size=(n, 1, 3)).astype(float) + rng.normal(0, s, size=(n, 1, 3))
            v = e / F
            frames.append(Exposure(np.clip(v, 0, 1).astype(np.float32), (x * t >= 1.0) * np.ones((n, 1), bool), t))
        merged, _ = merge_linear(frames, NoiseModel(F, s))
        emp = merged.reshape(-1, 3).var(axis=0).mean()
        pred = hdr_variance(np.full((1, 1, 3), x), ts, F, s)[0, 0, 0]
        assert emp == pytest.approx(pred, rel=0.06)


def test_divisor_relative_variance_of_a_distant_light_is_tan_theta_squared():
    from btfrig.calibration.radiometry import LedRadiometry

    led = LedRadiometry((0, 8), [1.0, 1.0, 1.0], float("inf"), 0.0, 0.0)
    th = np.radians(60.0)
    u = np.array([np.sin(th), 0.0, np.cos(th)])
    sd = np.radians(0.1)
    cov_u = sd ** 2 * (np.eye(3) - np.outer(u, u))
    pts = texel_points((40.0, 40.0), 4)
    rel = divisor_rel_var(led, pts, u, cov_u, float("nan"))
    assert np.allclose(rel, (np.tan(th) * sd) ** 2, rtol=1e-3)


def test_registration_variance_of_a_ramp():
    pitch = 0.5
    n = 8
    i, j = np.mgrid[0:n, 0:n]
    x = -2.0 + (j + 0.5) * pitch
    y = 2.0 - (i + 0.5) * pitch                              # row 0 at +y
    f = (0.3 * x - 0.2 * y)[..., None] * np.ones(3)
    cov = np.broadcast_to(np.array([[0.01, 0.002], [0.002, 0.04]]), (n, n, 2, 2))
    var = registration_var(f, cov, pitch)
    g = np.array([0.3, -0.2])
    assert np.allclose(var, g @ cov[0, 0] @ g)


def test_footprint_and_quantisation():
    s = 3
    ny, nx = 4, 5
    sub = (np.arange(nx * s) + 0.5) / s                      # 1 texel = 1 px along x ...
    mx, my = np.meshgrid(sub * 2.0, (np.arange(ny * s) + 0.5) / s * 3.0)   # ... scaled 2 x 3
    assert np.allclose(footprint_area_px(mx.astype(np.float32), my.astype(np.float32), s, s), 6.0)
    q = quantisation_var(np.ones((2, 2, 3)), "float16")
    assert np.allclose(q, (2.0 ** -10) ** 2 / 12)
    assert not quantisation_var(np.ones(3), "float64").any()


def test_flat_field_part_is_the_fitted_surface_standard_error_not_the_panel_noise():
    from btfrig.calibration.radiometry import FlatField
    from btfrig.rectify.uncertainty import flat_rel_var

    ff = FlatField(np.ones((100, 200), np.float32), (100.0, 50.0), 6, [0.0] * 28, 0.01, 50.0, 6)
    assert flat_rel_var(ff) == pytest.approx(1e-4 * 28 / 20000)
    # the least-squares surface's error over the pixels, by simulation: p / N of the noise variance
    rng = np.random.default_rng(2)
    x = np.linspace(-1, 1, 400)
    A = np.stack([x ** k for k in range(6)], axis=1)
    err = [A @ np.linalg.lstsq(A, rng.normal(0, 0.01, x.size), rcond=None)[0] for _ in range(400)]
    assert np.mean(np.square(err)) == pytest.approx(1e-4 * 6 / 400, rel=0.15)


def test_the_noise_is_averaged_from_the_crop_the_map_reads_as_from_the_whole_frame():
    """_value_sd evaluates the HDR variance on the window of the frame the texel map reads (its
    sub-sample positions and their bilinear neighbours); the texels' mean variance from that crop
    equals the one from the whole frame, with a shift, at the image's edges and off them."""
    from btfrig.rectify.scan import _map_window
    from btfrig.rectify.warp import TexelMap, apply_map

    rng = np.random.default_rng(7)
    img = rng.random((300, 400, 3)).astype(np.float32)
    for ox, oy, span in ((120.3, 80.7, 90.0), (-3.2, 250.5, 160.0), (350.0, -5.0, 60.0)):
        gx, gy = np.meshgrid(np.linspace(0, span, 32), np.linspace(0, span * 0.7, 32))
        mx = (ox + gx + 0.1 * gy).astype(np.float32)
        my = (oy + gy - 0.05 * gx).astype(np.float32)
        tmap = TexelMap(mx, my, 4, 4, 8, 8, np.zeros((8, 8), bool), (1.0, 1.0))
        shift = (0.37, -1.4)
        (y0, y1), (x0, x1) = _map_window(tmap, shift, img.shape[:2])
        assert (y1 - y0) * (x1 - x0) < img.shape[0] * img.shape[1]
        whole, _ = apply_map(tmap, img, None, shift)
        crop, _ = apply_map(tmap, img[y0:y1, x0:x1], None, (shift[0] - x0, shift[1] - y0))
        np.testing.assert_allclose(crop, whole, rtol=0, atol=1e-5)


def _demosaiced(rgb: np.ndarray, tmp_path, name: str) -> np.ndarray:
    """``rgb`` (h, w, 3) in [0, 1] through an RGGB mosaic, a DNG and LibRaw's bilinear demosaic
    (the scan's path: btfrig.rig.camera.demosaic_linear)."""
    from btfrig.rig.camera import decode_raw, demosaic_linear
    from btfrig.rig.dng import dng_bytes
    from btfrig.sim.sensor import cfa_index

    h, w = rgb.shape[:2]
    mos = np.take_along_axis(rgb, cfa_index("RGGB", h, w)[..., None], 2)[..., 0]
    p = tmp_path / f"{name}.dng"
    p.write_bytes(dng_bytes((256 + mos * (16383 - 256)).round().astype(np.uint16), "RGGB", 256, 16383, 0.01))
    return demosaic_linear(decode_raw(p, 0.01))


def _texels(texel_px: float, h: int, w: int):
    from btfrig.rectify.warp import TexelMap

    s = int(np.ceil(texel_px))                 # sub-samples at most a pixel apart, as texel_map
    nx, ny = int((w - 20) // texel_px), int((h - 20) // texel_px)
    xs = 10 + (np.arange(nx * s) + 0.5) * texel_px / s
    ys = 10 + (np.arange(ny * s) + 0.5) * texel_px / s
    mx, my = np.meshgrid(xs, ys)
    return TexelMap(mx.astype(np.float32), my.astype(np.float32), s, s, nx, ny, np.zeros((ny, nx), bool),
                    (texel_px, texel_px))


def _mosaic_sd_estimate(dem: np.ndarray, tmap, noise_var: float = 0.0):
    from btfrig.rectify.uncertainty import mosaic_rel_var, remosaic_images
    from btfrig.rectify.warp import apply_map

    ph = remosaic_images(dem[..., 1])
    p3, _ = apply_map(tmap, ph[..., :3])
    p1, _ = apply_map(tmap, np.dstack([ph[..., 3], dem[..., 1], dem[..., 1]]))
    n = footprint_area_px(tmap.mx, tmap.my, tmap.s_x, tmap.s_y)
    rel = mosaic_rel_var(np.concatenate([p3, p1[..., :1]], axis=-1), p1[..., 1], np.full(n.shape, noise_var), n)
    got, _ = apply_map(tmap, dem)
    return got, got.astype(np.float64) ** 2 * rel


@pytest.mark.parametrize("blur_px", [0.0, 0.5, 1.0])
def test_mosaic_sd_follows_the_demosaic_error_of_pixel_scale_detail(tmp_path, blur_px):
    """Detail from pixel to pixel (a relief's fibres and shadows) read through the Bayer mosaic and
    the bilinear demosaic: the texel means err against the full-colour image's by about the
    re-mosaic estimate (the actual error 1.0-1.9 times its sd over uncorrelated to 1-px detail and
    texels of 2.6-7.3 px; without the term the sd of a noise-free image is zero)."""
    from btfrig.rectify.warp import apply_map

    rng = np.random.default_rng(3)
    rgb = (0.3 + 0.2 * rng.random((160, 220, 3))).astype(np.float32)
    if blur_px:
        rgb = cv2.GaussianBlur(rgb, (0, 0), blur_px)
    dem = _demosaiced(rgb, tmp_path, f"detail{blur_px}")
    for texel_px in (2.6, 4.0, 7.3):
        tmap = _texels(texel_px, *rgb.shape[:2])
        true, _ = apply_map(tmap, rgb)
        got, var = _mosaic_sd_estimate(dem, tmap)
        ratio = np.sqrt(((got - true) ** 2).reshape(-1, 3).mean(0) / var.reshape(-1, 3).mean(0))
        assert np.all((ratio > 0.7) & (ratio < 2.0)), (blur_px, texel_px, ratio)


def test_mosaic_sd_of_a_smooth_image_is_nothing_beyond_its_noise(tmp_path):
    """A smooth image (a flat sample's: blobs many texels wide) with pixel noise: the re-mosaic
    estimate less the noise's share (REMOSAIC_NOISE s^2 / N) is a small fraction of the noise's own
    variance, and the constant is what white noise gives the estimator."""
    from btfrig.rectify.uncertainty import REMOSAIC_NOISE

    rng = np.random.default_rng(5)
    h, w = 160, 220
    yy, xx = np.mgrid[0:h, 0:w]
    smooth = 0.4 + 0.1 * np.sin(xx / 25.0)[..., None] * np.cos(yy / 31.0)[..., None] * np.ones(3)
    s = 0.01
    rgb = np.clip(smooth + rng.normal(0, s, (h, w, 3)), 0, 1).astype(np.float32)
    dem = _demosaiced(rgb, tmp_path, "smooth")
    tmap = _texels(4.0, h, w)
    n = footprint_area_px(tmap.mx, tmap.my, tmap.s_x, tmap.s_y)
    noise_mean = (s * s / (n[..., None] * np.array([0.25, 0.5, 0.25]))).mean(axis=(0, 1))
    _, raw_est = _mosaic_sd_estimate(dem, tmap, 0.0)            # noise not subtracted
    _, var = _mosaic_sd_estimate(dem, tmap, s * s)
    # white noise alone gives the estimator REMOSAIC_NOISE s^2 / N on average (within 10 %)
    red = raw_est[..., 0].mean()
    assert red == pytest.approx(REMOSAIC_NOISE * s * s / n.mean(), rel=0.10)
    assert np.all(var.reshape(-1, 3).mean(0) < 0.15 * noise_mean), (var.reshape(-1, 3).mean(0), noise_mean)


def test_mosaic_sd_of_an_edge_texel_does_not_spread_to_its_valid_neighbours():
    """A texel at the sample's edge (invalid: it mixes sample and board) with a large re-mosaic
    spread: its valid neighbours' estimate, averaged over their 3 x 3 neighbourhoods, leaves it out."""
    from btfrig.rectify.uncertainty import MOSAIC_CHANNEL, mosaic_rel_var

    h, w = 6, 7
    m = np.full((h, w), 2.0)
    ph = np.repeat(m[..., None], 4, axis=-1)
    ph[2, 3] += np.array([0.4, -0.4, 0.4, -0.4])           # spread 0.16 at one texel, (0.2)^2 relative
    n = np.full((h, w), 16.0)
    valid = np.ones((h, w), bool)
    spread = mosaic_rel_var(ph, m, 0.0, n)
    assert spread[2, 3, 0] == pytest.approx(0.04 / 9) and spread[1, 2, 0] == pytest.approx(0.04 / 9)
    np.testing.assert_allclose(spread[2, 3], 0.04 / 9 * MOSAIC_CHANNEL)
    valid[2, 3] = False
    masked = mosaic_rel_var(ph, m, 0.0, n, valid)
    assert np.all(masked[valid] == 0.0)


def test_value_sd_of_a_noiseless_detailed_image_covers_its_demosaic_error(tmp_path):
    """The rectifier's value sd (rectify.scan._value_sd) of texels read through the Bayer mosaic
    from an image with detail from pixel to pixel (0.5 px blur) and little noise: its size is the
    demosaic's actual error of the texel means (RMS ratio 0.7-2); without the mosaic's term (the
    noise's and the rounding's only) the error was 5.4-8.8 times the sd."""
    from types import SimpleNamespace

    from btfrig.rectify.scan import _value_sd
    from btfrig.rectify.uncertainty import PoseUncertainty
    from btfrig.rectify.warp import apply_map

    rng = np.random.default_rng(11)
    rgb = cv2.GaussianBlur((0.2 + 0.6 * rng.random((160, 220, 3))).astype(np.float32), (0, 0), 0.5)
    dem = _demosaiced(rgb, tmp_path, "value_sd")
    tmap = _texels(4.0, *rgb.shape[:2])
    true, _ = apply_map(tmap, rgb)
    rect, ok = apply_map(tmap, dem)
    task = SimpleNamespace(noise=(20000.0, 3.0), exposures={(0, 0): [0.5]}, radiometry=None, light_cov=None,
                           sample_size_mm=(40.0, 40.0 * tmap.n_y / tmap.n_x), n_x=tmap.n_x, dtype="float32")
    pu = PoseUncertainty(np.zeros((6, 6)), np.zeros(rect.shape[:2] + (2, 2)))
    sd = _value_sd(task, (0, 0), tmap, dem, (0.0, 0.0), rect, pu, ok)
    err = (rect - true)[ok]
    ratio = np.sqrt(np.mean(err ** 2, axis=0) / np.mean(sd[ok] ** 2, axis=0))
    assert np.all((ratio > 0.7) & (ratio < 2.0)), ratio
    assert 0.45 < np.mean(np.abs(err) <= sd[ok]) < 0.9
