"""Camera intrinsics from images of a calibration board, solved with mrcal.

The problem (mrcal's formulation, https://mrcal.secretsauce.net/formulation.html): one camera,
``N`` board observations ("frames"), each with its own board pose ``rt_ref_frame[i]`` (the camera
is the reference); the unknowns are the lens model's intrinsics, every frame pose and, with
``board_warp``, the board's deviation from flat (``calobject_warp``: a parabolic bow along each
axis, [mrcal]). The cost is the sum of squared pixel residuals of every observed corner,
weighted by its detection weight, plus mrcal's light regularisation of the distortion.

Solve sequence (mrcal-calibrate-cameras' own):

1. seed: ``mrcal.seed_stereographic`` from a focal length guess (the lens's focal length over the
   pixel pitch is plenty) -- board poses from each frame's homography;
2. poses alone, then poses and the stereographic core (fx, fy, cx, cy);
3. the requested lens model (``LENSMODEL_OPENCV8`` by default; any mrcal model, e.g.
   ``LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=40``), its distortion seeded at
   zero, with mrcal's outlier rejection (corners beyond a few sigma of the fit are marked and
   dropped, iteratively);
4. the same with ``calobject_warp``.

What it reports, and why each is there:

- ``rms_px``: mrcal's RMS over both axes of the non-outlier residuals (per axis); ``rms_point_px``
  the per-point RMS (sqrt 2 larger, what ``cv2.calibrateCamera`` reports) and ``worst_px`` the
  largest residual norm;
- the projection uncertainty (``mrcal.projection_uncertainty``, 1-sigma, worst direction, pixels)
  of points of the sample region: the sample's square (``sample_size_mm``) on the optical axis at
  the working distance (the median camera-to-board distance of the frames) -- the part of the
  image the sample occupies when the scan looks at it. Few frames, or frames that do not
  constrain the model, give a large number here: it is reported, never hidden (with one board
  view it is about 100 times that of 26 views);
- a refusal (:class:`CalibrationError`) when the frames cannot determine the intrinsics at all:
  too few corners, or every board view within ``min_tilt_deg`` of fronto-parallel (then the focal
  length and the board distance trade off exactly: a board twice as far with twice the focal
  length projects identically).

[mrcal] D. Kogan, mrcal: https://mrcal.secretsauce.net/ (formulation, uncertainty, board warp).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from btfrig.calibration import DEFAULT_LENSMODEL  # noqa: F401 - defined with the package (the CLI's parsers read it)
from btfrig.calibration.camera import CameraModel
from btfrig.calibration.targets import CornerDetection
from btfrig.core.errors import InputError
from btfrig.core.targets import CharucoTarget


class CalibrationError(InputError):
    """Observations that cannot determine what was asked (names the cause)."""


@dataclass
class IntrinsicsSolution:
    """A solved camera model and how well the observations determine it."""

    camera: CameraModel
    rms_px: float                 # per axis, non-outlier residuals (mrcal's RMS)
    rms_point_px: float           # per point (OpenCV's convention)
    worst_px: float               # largest non-outlier residual norm
    n_frames: int
    n_points: int                 # corner observations used (non-outliers)
    n_outliers: int
    calobject_warp: list[float] | None
    uncertainty_px: dict          # over the sample region: mean, p95, max (1 sigma, worst direction)
    working_distance_mm: float    # median camera-to-board distance of the frames
    frame_tilt_deg: list[float]   # angle between each board's normal and the camera ray to its centre
    frame_names: list[str]
    frame_rms_px: list[float]     # per frame, per point
    notes: list[str] = field(default_factory=list)
    rt_ref_frame: np.ndarray | None = None   # (N, 6) board poses (board -> camera)
    observations: np.ndarray | None = None   # (N, rows, cols, 3) final observations (weight < 0: outlier / unseen)
    residuals: np.ndarray | None = None      # (N, rows, cols, 2) projected - observed (px)

    def summary(self) -> dict:
        d = {k: v for k, v in self.__dict__.items()
             if k not in ("camera", "rt_ref_frame", "observations", "residuals")}
        d["lensmodel"] = self.camera.lensmodel
        d["intrinsics"] = self.camera.intrinsics.tolist()
        d["resolution"] = list(self.camera.resolution)
        return d


def observations_array(detections: list[CornerDetection], target: CharucoTarget) -> np.ndarray:
    """(N, rows, cols, 3) board observations in mrcal's layout (weight -1 where unseen)."""
    return np.stack([d.grid(target) for d in detections])


def _mrcal():
    import mrcal

    return mrcal


def _solve(inputs: dict) -> dict:
    return _mrcal().optimize(**inputs)


def board_tilts_deg(rt_ref_frame: np.ndarray, target: CharucoTarget) -> np.ndarray:
    """Angle (degrees) between each board's normal and the camera's ray to the board centre."""
    mrcal = _mrcal()
    rows, cols = target.corners_shape
    centre = np.array([(cols - 1) / 2 * target.square_mm, (rows - 1) / 2 * target.square_mm, 0.0])
    out = []
    for rt in np.atleast_2d(rt_ref_frame):
        R = mrcal.R_from_r(rt[:3])
        c = R @ centre + rt[3:]
        n = R[:, 2]
        cosang = abs(float(np.dot(n, c) / np.linalg.norm(c)))
        out.append(float(np.degrees(np.arccos(min(1.0, cosang)))))
    return np.array(out)


def working_distance_mm(rt_ref_frame: np.ndarray, target: CharucoTarget) -> float:
    """Median distance (mm) from the camera to the board centre over the frames."""
    mrcal = _mrcal()
    rows, cols = target.corners_shape
    centre = np.array([(cols - 1) / 2 * target.square_mm, (rows - 1) / 2 * target.square_mm, 0.0])
    return float(np.median([np.linalg.norm(mrcal.transform_point_rt(rt, centre)) for rt in np.atleast_2d(rt_ref_frame)]))


def sample_region_points(camera: CameraModel, sample_size_mm, distance_mm: float, n: int = 9) -> np.ndarray:
    """(n*n, 3) camera-frame points covering the sample as the scan sees it from above: its square
    at ``distance_mm`` on the optical axis, fronto-parallel (the view pole; oblique views see it
    foreshortened, inside this footprint)."""
    sx, sy = sample_size_mm
    X, Y = np.meshgrid(np.linspace(-sx / 2, sx / 2, n), np.linspace(-sy / 2, sy / 2, n))
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, float(distance_mm))], axis=-1)


def projection_error_px(camera: CameraModel, reference: CameraModel, sample_size_mm, distance_mm: float,
                        gridn_width: int = 40) -> dict:
    """How far ``camera`` projects from ``reference`` (the true lens, on the simulated rig) over the
    sample region (:func:`sample_region_points` at ``distance_mm``): ``mrcal.projection_diff``
    (the rotation between the two fitted, so what differs is the lens), mean and max in pixels
    over the part of the image the sample covers."""
    mrcal = _mrcal()
    q = camera.project(sample_region_points(camera, sample_size_mm, distance_mm))
    centre = q.mean(axis=0)
    radius = float(np.max(np.linalg.norm(q - centre, axis=1)))
    d, _, q0, _ = mrcal.projection_diff([camera.mrcal_model(), reference.mrcal_model()], distance=float(distance_mm),
                                        use_uncertainties=False, focus_center=centre, focus_radius=radius,
                                        gridn_width=gridn_width)
    inside = np.linalg.norm(q0 - centre, axis=-1) < radius
    return {"mean_px": float(np.mean(d[inside])), "max_px": float(np.max(d[inside]))}


def solve_intrinsics(detections: list[CornerDetection], target: CharucoTarget, image_size: tuple[int, int], *,
                     focal_estimate_px: float, lensmodel: str = DEFAULT_LENSMODEL,
                     sample_size_mm: tuple[float, float] | None = None, board_warp: bool = True,
                     outlier_rejection: bool = True, min_corners: int = 12, min_tilt_deg: float = 5.0,
                     names: list[str] | None = None, source: str = "mrcal calibration") -> IntrinsicsSolution:
    """Solve ``lensmodel`` from the board corners of ``detections`` (one per image) with mrcal.

    Parameters
    ----------
    detections : list of CornerDetection
        The board's corners in every image.
    target : CharucoTarget
        The board.
    image_size : (int, int)
        The images' width and height (px).
    focal_estimate_px : float
        The focal length's starting guess.
    lensmodel : str
        The mrcal lens model solved.
    sample_size_mm : (float, float), optional
        The sample region where the projection uncertainty is reported.
    board_warp : bool
        Solve the board's flatness (mrcal's ``calobject_warp``).
    outlier_rejection : bool
        mrcal's outlier rejection.
    min_corners : int
        Frames with fewer corners are left out (noted).
    min_tilt_deg : float
        The board's tilts must span at least this (else the focal length is not determined).
    names : list of str, optional
        The images' names (in the notes).
    source : str
        The camera model's ``source`` note.

    Returns
    -------
    IntrinsicsSolution
        The camera (with mrcal's optimisation inputs), residuals, outliers, board warp, the
        projection uncertainty over the sample region, the working distance.

    Raises
    ------
    CalibrationError
        When nothing determines the intrinsics (see the module docstring).
    """
    mrcal = _mrcal()
    names = list(names) if names is not None else [f"frame {i}" for i in range(len(detections))]
    notes: list[str] = []
    keep = [i for i, d in enumerate(detections) if len(d) >= min_corners]
    for i in sorted(set(range(len(detections))) - set(keep)):
        notes.append(f"{names[i]}: {len(detections[i])} corners (< {min_corners}), left out")
    if not keep:
        raise CalibrationError(f"camera calibration: no image shows at least {min_corners} corners of the "
                               f"{target.squares[0]} x {target.squares[1]} ChArUco board "
                               f"({len(detections)} images); is the board in view and lit?")
    try:
        n_params = mrcal.lensmodel_num_params(lensmodel)
    except Exception as exc:  # noqa: BLE001 - mrcal raises a bare Exception for an unknown name
        raise CalibrationError(f"camera calibration: unknown lens model {lensmodel!r} ({exc})") from None
    dets = [detections[i] for i in keep]
    names = [names[i] for i in keep]
    obs = observations_array(dets, target)
    seen = obs[..., 2] > 0               # mrcal marks outliers in place: keep what was seen
    n_obs_points = int(np.sum(obs[..., 2] > 0))
    if 2 * n_obs_points < n_params + 6 * len(dets) + 8:
        raise CalibrationError(f"camera calibration: {n_obs_points} corners in {len(dets)} images cannot determine "
                               f"{n_params} intrinsics and {len(dets)} board poses")
    nf = len(dets)
    imagersizes = np.array([image_size], dtype=np.int32)
    ifc = np.array([[i, 0] for i in range(nf)], dtype=np.int32)
    ifce = np.array([[i, 0, -1] for i in range(nf)], dtype=np.int32)
    spacing = float(target.square_mm)
    try:
        intr, _, rt_ref_frame = mrcal.seed_stereographic(imagersizes=imagersizes, focal_estimate=focal_estimate_px,
                                                         indices_frame_camera=ifc, observations=obs,
                                                         object_spacing=spacing)
    except Exception as exc:  # noqa: BLE001 - mrcal raises bare Exceptions from its seeding
        raise CalibrationError(f"camera calibration: could not seed the board poses ({exc})") from None
    base = dict(rt_cam_ref=np.zeros((0, 6)), observations_board=obs, points=None, observations_point=None,
                indices_point_camintrinsics_camextrinsics=None, calobject_warp=None,
                indices_frame_camintrinsics_camextrinsics=ifce, imagersizes=imagersizes,
                calibration_object_spacing=spacing, do_apply_regularization=False, verbose=False,
                do_optimize_calobject_warp=False, do_apply_outlier_rejection=False)
    inputs = dict(base, intrinsics=intr, rt_ref_frame=rt_ref_frame, lensmodel="LENSMODEL_STEREOGRAPHIC",
                  do_optimize_intrinsics_core=False, do_optimize_intrinsics_distortions=False)
    _solve(inputs)
    inputs["do_optimize_intrinsics_core"] = True
    _solve(inputs)
    tilts = board_tilts_deg(inputs["rt_ref_frame"], target)
    if float(np.max(tilts)) < min_tilt_deg:
        raise CalibrationError(
            f"camera calibration: every board view is within {float(np.max(tilts)):.1f} deg of fronto-parallel "
            f"(< {min_tilt_deg} deg): the focal length and the board distance are not separable; add views with the "
            "board tilted (camera rail positions away from the pole, or the sample stage's tilt)")
    # the requested model, distortion seeded at zero (the rational terms of OPENCV8 pushed further
    # down, as mrcal-calibrate-cameras does, so its denominator starts at 1)
    core = inputs["intrinsics"][0, :4]
    dist = np.zeros(n_params - 4)
    if lensmodel.startswith("LENSMODEL_SPLINED"):
        intr_full = np.r_[core, dist][None, :]
        core_free = False            # the spline's core is redundant with its knots (mrcal's practice)
    elif lensmodel == "LENSMODEL_PINHOLE":
        intr_full = core[None, :].copy()
        core_free = True
    else:
        intr_full = np.r_[core, dist][None, :]
        core_free = True
    inputs.update(intrinsics=intr_full, lensmodel=lensmodel, do_optimize_intrinsics_core=core_free,
                  do_optimize_intrinsics_distortions=lensmodel != "LENSMODEL_PINHOLE",
                  do_apply_regularization=True, do_apply_outlier_rejection=outlier_rejection)
    _solve(inputs)
    if board_warp:
        inputs.update(calobject_warp=np.zeros(2), do_optimize_calobject_warp=True)
    stats = _solve(inputs)
    intrinsics = inputs["intrinsics"][0]
    if not np.all(np.isfinite(intrinsics)):
        raise CalibrationError("camera calibration: the solve diverged (non-finite intrinsics)")
    model = mrcal.cameramodel(optimization_inputs=inputs, icam_intrinsics=0)
    cam = CameraModel.from_mrcal(model, source=source)
    # residuals of the non-outlier corners
    i0 = mrcal.measurement_index_boards(0, **inputs)
    nm = mrcal.num_measurements_boards(**inputs)
    res = np.asarray(stats["x"][i0:i0 + nm]).reshape(nf, -1, 2)     # weights are 1: pixels
    w = inputs["observations_board"][..., 2].reshape(nf, -1)
    used = w > 0
    n_used = int(used.sum())
    r2 = np.sum(res ** 2, axis=-1)
    rms_axis = float(np.sqrt(np.sum(r2[used]) / (2 * n_used)))
    frame_rms = [float(np.sqrt(np.mean(r2[i][used[i]]))) if used[i].any() else float("nan") for i in range(nf)]
    n_out = int(np.sum((w <= 0) & seen.reshape(nf, -1)))
    unc = {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    distance = working_distance_mm(inputs["rt_ref_frame"], target)
    if sample_size_mm is not None:
        pts = sample_region_points(cam, sample_size_mm, distance)
        try:
            u = np.asarray(mrcal.projection_uncertainty(pts, model, what="worstdirection-stdev"))
        except Exception as exc:  # noqa: BLE001 - a singular problem makes mrcal's solver raise
            raise CalibrationError(f"camera calibration: the projection uncertainty cannot be computed ({exc}); "
                                   "the observations do not determine the model") from None
        unc = {"mean": float(np.mean(u)), "p95": float(np.percentile(u, 95)), "max": float(np.max(u))}
        if not np.all(np.isfinite(u)):
            notes.append("projection uncertainty is not finite somewhere in the sample region: the observations "
                         "do not determine the model there")
    warp = None if not board_warp else [float(v) for v in inputs["calobject_warp"]]
    return IntrinsicsSolution(cam, rms_axis, rms_axis * np.sqrt(2.0), float(np.sqrt(r2[used].max())), nf, n_used,
                              n_out, warp, unc, distance, [float(t) for t in board_tilts_deg(inputs["rt_ref_frame"], target)],
                              names, frame_rms, notes, np.array(inputs["rt_ref_frame"]),
                              np.array(inputs["observations_board"]), res.reshape(obs.shape[:-1] + (2,)))
