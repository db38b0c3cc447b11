"""mrcal camera calibration from ChArUco corners: accuracy against a known lens, the hard cases
(few poses, fronto-parallel views, outliers, a warped board), errors that name the cause."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.calibration.camera import CameraModel
from btfrig.calibration.intrinsics import CalibrationError, solve_intrinsics
from btfrig.calibration.targets import CornerDetection
from btfrig.core.directions import Direction
from btfrig.core.targets import CharucoTarget

TARGET = CharucoTarget()
K = np.array([[1811.6, 0, 307.45], [0, 1811.6, 253.825], [0, 0, 1]])
DIST = np.array([-0.36, 0.42, 4e-4, -2.5e-4, -0.9])
TRUE = CameraModel.from_opencv(K, DIST, (612, 512))


def pose(view: Direction, distance=300.0):
    """World (sample frame) -> camera, aimed at the origin (the simulator's convention)."""
    v = view.unit()
    z = -v
    phi = np.radians(view.phi_deg)
    x = np.array([-np.sin(phi), np.cos(phi), 0.0])
    return np.stack([x, np.cross(z, x), z]), distance * v


def observe(views, noise=0.05, seed=0, warp_mm=0.0, cam=TRUE):
    W, H = TARGET.size_mm
    g = TARGET.corner_grid().reshape(-1, 3)
    # mrcal's parabolic board warp over the corner grid, both axes, towards the board's +z (which
    # points into the turntable: the sample frame's -z)
    u = (g[:, 0] - g[:, 0].min()) / np.ptp(g[:, 0]) * 2 - 1
    w = (g[:, 1] - g[:, 1].min()) / np.ptp(g[:, 1]) * 2 - 1
    bow = warp_mm * ((1 - u ** 2) + (1 - w ** 2))
    ps = np.c_[g[:, 0] - W / 2, H / 2 - g[:, 1], -bow]
    rng = np.random.default_rng(seed)
    dets = []
    for v in views:
        R, C = pose(v)
        q = cam.project((R @ (ps - C).T).T)
        ok = (q[:, 0] > 3) & (q[:, 1] > 3) & (q[:, 0] < 608) & (q[:, 1] < 508)
        ids = np.nonzero(ok)[0]
        dets.append(CornerDetection(ids, q[ids] + rng.normal(0, noise, (len(ids), 2)), 0))
    return dets


RINGS = [Direction(0, 0), Direction(0, 45)] + [Direction(t, p) for t in (20, 40, 55) for p in range(0, 360, 45)]


def sample_diff(cam: CameraModel) -> float:
    """Mean projection difference (px) between ``cam`` and the truth over the sample region."""
    import mrcal

    c = np.array(TRUE.resolution) / 2.0
    d, _, q0, _ = mrcal.projection_diff([cam.mrcal_model(), TRUE.mrcal_model()], distance=300.0,
                                        use_uncertainties=False, focus_center=c, focus_radius=130, gridn_width=30)
    return float(np.mean(d[np.linalg.norm(q0 - c, axis=-1) < 130]))


@pytest.mark.slow
@pytest.mark.parametrize("lensmodel, tol", [("LENSMODEL_OPENCV8", 0.02),
                                            ("LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=12_Ny=10_fov_x_deg=25", 0.05)])
def test_recovers_the_true_lens_over_the_sample_region(lensmodel, tol):
    sol = solve_intrinsics(observe(RINGS), TARGET, (612, 512), focal_estimate_px=1500.0, lensmodel=lensmodel,
                           sample_size_mm=(40, 40))
    assert sol.camera.lensmodel == lensmodel and sol.camera.has_uncertainty
    assert 0.03 < sol.rms_px < 0.07                  # the 0.05 px noise, per axis
    assert sol.rms_point_px == pytest.approx(sol.rms_px * np.sqrt(2))
    assert sample_diff(sol.camera) < tol
    assert 0 < sol.uncertainty_px["mean"] < 0.05 and sol.n_outliers == 0


def test_few_board_poses_report_a_large_uncertainty():
    many = solve_intrinsics(observe(RINGS), TARGET, (612, 512), focal_estimate_px=1500.0,
                            lensmodel="LENSMODEL_OPENCV4", sample_size_mm=(40, 40), board_warp=False)
    few = solve_intrinsics(observe([Direction(30, 0), Direction(30, 120)]), TARGET, (612, 512),
                           focal_estimate_px=1500.0, lensmodel="LENSMODEL_OPENCV4", sample_size_mm=(40, 40),
                           board_warp=False)
    assert few.n_frames == 2
    assert few.uncertainty_px["mean"] > 20 * many.uncertainty_px["mean"]
    assert few.uncertainty_px["mean"] > 0.1        # and large in pixels: the scan would be mis-registered


def test_fronto_parallel_views_are_refused_naming_the_cause():
    flat = [Direction(0, p) for p in range(0, 360, 30)]
    with pytest.raises(CalibrationError, match="fronto-parallel.*not separable"):
        solve_intrinsics(observe(flat), TARGET, (612, 512), focal_estimate_px=1500.0)


def test_too_few_corners_is_an_error():
    dets = observe(RINGS[:3])
    short = [CornerDetection(d.ids[:5], d.px[:5], 0) for d in dets]
    with pytest.raises(CalibrationError, match="no image shows at least 12 corners"):
        solve_intrinsics(short, TARGET, (612, 512), focal_estimate_px=1500.0)


@pytest.mark.slow
def test_outliers_are_rejected_and_a_warped_board_is_measured():
    dets = observe(RINGS, warp_mm=0.4, seed=2)
    rng = np.random.default_rng(5)
    for d in dets[2:8]:                               # a few corners mislocated by several pixels
        k = rng.integers(0, len(d))
        d.px[k] += (4.0, -3.0)
    sol = solve_intrinsics(dets, TARGET, (612, 512), focal_estimate_px=1500.0, sample_size_mm=(40, 40))
    assert sol.n_outliers >= 6
    assert sol.calobject_warp is not None and all(abs(w - 0.4) < 0.05 for w in sol.calobject_warp)
    assert sample_diff(sol.camera) < 0.03


@pytest.mark.slow
def test_the_intrinsics_covariance_predicts_the_scatter_of_repeated_calibrations():
    """Calibrations of the same lens from independently noisy corners: the intrinsics scatter as
    the covariance of one of them says, and so do the poses of one noise-free board view fitted
    through each (the camera's own error tilting a nearly fronto-parallel pose), as
    ``camera_pose_covariance`` predicts."""
    from btfrig.calibration.pose import camera_pose_covariance, solve_pose

    views = [Direction(0, 0), Direction(0, 45)] + [Direction(t, p) for t in (25, 45) for p in range(0, 360, 60)]
    sols = [solve_intrinsics(observe(views, seed=s), TARGET, (612, 512), focal_estimate_px=1500.0,
                             lensmodel="LENSMODEL_OPENCV4", sample_size_mm=(40, 40), board_warp=False)
            for s in range(12)]
    icov = sols[0].camera.intrinsics_covariance()
    assert icov.shape == (8, 8) and np.all(np.linalg.eigvalsh(icov) > 0)
    spread = np.std([s.camera.intrinsics for s in sols], axis=0, ddof=1)
    ratio = spread / np.sqrt(np.diag(icov))
    assert np.all((ratio > 0.5) & (ratio < 1.6)), ratio          # 12 samples: +-30 % on a standard deviation
    # a board 80 mm wide seen from 10 degrees off its normal, exactly observed through the true lens
    g = np.stack(np.meshgrid(np.linspace(-40, 40, 9), np.linspace(-40, 40, 9)), -1).reshape(-1, 2)
    pts = np.c_[g, np.zeros(len(g))]
    R, C = pose(Direction(10, 30))
    px = TRUE.project((R @ (pts - C).T).T)
    rts = np.array([solve_pose(s.camera, pts, px).rt for s in sols])
    pcov = camera_pose_covariance(sols[0].camera, rts[0], pts)
    ratio = np.std(rts, axis=0, ddof=1) / np.sqrt(np.diag(pcov))
    assert np.all((ratio > 0.5) & (ratio < 1.6)), ratio
    tilt_deg = np.degrees(np.sqrt(np.diag(pcov)[:2]))
    assert np.all(tilt_deg > 0.002), tilt_deg       # not negligible next to the corners' own noise
