"""The camera's intrinsics from a ChArUco board the rig poses in the sample's place (or from a
folder of images), solved with mrcal into ``camera.cameramodel`` with its uncertainty
(:mod:`btfrig.calibration.intrinsics`); the simulator's true camera for oracle comparisons.

On the simulated rig every capture goes through the drivers and the device emulators like a scan:
the simulated camera renders the calibration target in the sample's place with every effect of the
job's scene (lens, vignetting, noise, the rig's own geometry errors); nothing here reads the
scene's true camera, poses or lights."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from btfrig.calibration.capture import plan_poses, top_up_poses, view_rings
from btfrig.calibration.intrinsics import (
    DEFAULT_LENSMODEL,
    CalibrationError,
    solve_intrinsics,
)
from btfrig.calibration.targets import CornerDetection, detect_corners
from btfrig.core.errors import InputError
from btfrig.formats.calib import CAMERA_MODEL, write_part
from btfrig.core.targets import CharucoTarget

CAMERA_FILE = CAMERA_MODEL
#: Bytes of one calibration image file read (``--images``).
MAX_IMAGE_FILE_BYTES = 1 << 30


def target_scene(job, target):
    """The job's simulated scene with ``target`` in the sample's place (None for a real camera)."""
    return job.scene.for_target(target) if job.scene is not None else None


def camera_steps(plan) -> list:
    """The capture plan of the board poses of a :class:`CalibrationPlan`: per pose the joints,
    the light, one frame metered on its bright level from the previous pose's exposure."""
    from btfrig.acquisition.shots import Frame, shots_step

    steps, prev = [], ()
    for pose in plan.poses:
        name = f"camera/cal-{pose.index:03d}.dng"
        steps.append(shots_step(f"camera/cal-{pose.index:03d}", pose.joints,
                                [Frame(name, "board", light=tuple(pose.light), after=prev, meter="level")]))
        prev = (name,)
    return steps


def capture_camera_images(job, out: Path, target: CharucoTarget, views=None, progress: bool = True):
    """Photograph the ChArUco board at the poses the rig can take (a :class:`CalibrationPlan` of
    ``views``, default :func:`view_rings`) into ``out/raw/camera/``, on the capture engine (a
    capture killed part-way resumes: :mod:`btfrig.calibrating.captures`); returns (plan,
    captured images)."""
    from btfrig.calibrating.captures import frame_of, open_capture, run_shots, target_prompt
    from btfrig.calibration.capture import CapturedImage
    from btfrig.calibration.targets import board_image
    from btfrig.rig.camera import normalized_mosaic
    from btfrig.rig.kinematics import Kinematics

    if job.rig.is_array:
        raise CalibrationError(f"{job.path}: a dome has no moving parts to pose the ChArUco board with; calibrate "
                               "each dome camera from a folder of board images (btfrig calibrate camera --images)")
    from btfrig.calibration.geometry import covers

    kin = Kinematics(job.rig)
    views = views or view_rings(max_elevation_deg=job.rig.chain.limits.max_view_theta_deg)
    # any other chain: poses that move every joint, for its geometry (calibration.chain_geometry),
    # topped up in joint space where the views reach fewer poses than asked for
    plan = plan_poses(kin, views, vary=not covers(job.rig))
    if not covers(job.rig):
        plan = top_up_poses(kin, plan, len(views))
    if len(plan.poses) < 3:
        raise CalibrationError(f"{job.path}: the rig reaches only {len(plan.poses)} of {len(views)} calibration "
                               f"views; first refusal: {plan.skipped[0]['reasons'][:1] if plan.skipped else '-'}")
    capture = open_capture(out, job)
    shots, recs = run_shots(job, capture, target_scene(job, target), camera_steps(plan), "calibration images",
                            progress, prompts=(target_prompt("charuco"),))
    images = []
    for pose in plan.poses:
        rec = recs[f"camera/cal-{pose.index:03d}"]
        frame, t = frame_of(shots, rec)
        v = normalized_mosaic(frame)
        images.append(CapturedImage(pose, capture.root / rec.files[0].path, t, board_image(frame),
                                    float(np.percentile(v, 99)), float(np.mean(v >= 0.999)),
                                    dict(rec.axes) if rec.axes is not None else None))
    return plan, images


def read_images(folder: Path) -> list[tuple[str, np.ndarray]]:
    """The calibration images of a folder (``btfrig calibrate camera --images DIR``).

    Parameters
    ----------
    folder : path
        Raw files (DNG, CR2, NEF, ARW, RAF, ORF), PNG or TIFF images.

    Returns
    -------
    list of (str, ndarray)
        (name, linear float32 image) of each, sorted by name: a raw file's balanced mosaic
        (grey, :func:`btfrig.calibration.targets.board_image`), an image file's RGB or grey.
    """
    from btfrig.core.checked import check_image_size, image_kind
    from btfrig.core.io import read_inside
    from btfrig.core.limits import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE_PX
    from btfrig.calibration.targets import board_image
    from btfrig.rig.camera import decode_raw

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder of calibration images")
    out = []
    for p in sorted(folder.iterdir()):
        suf = p.suffix.lower()
        if suf in (".dng", ".cr2", ".nef", ".arw", ".raf", ".orf"):
            # the mosaic, its colours balanced on the board (calibration.targets.board_image)
            out.append((p.name, board_image(decode_raw(p))))      # (not through a link; size bounded)
        elif suf in (".png", ".tif", ".tiff", ".jpg", ".jpeg"):
            import cv2

            # the checked open (a link or a special file refused), the header's size bounded
            # before OpenCV allocates for it
            data = read_inside(folder, p.name, MAX_IMAGE_FILE_BYTES, f"the calibration images {folder}")
            check_image_size(data, image_kind(p.name), p, MAX_IMAGE_SIDE_PX, MAX_IMAGE_PIXELS)
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(f"{p}: not a readable image")
            scale = 65535.0 if img.dtype == np.uint16 else 255.0
            out.append((p.name, img.astype(np.float32) / scale))
    if not out:
        raise InputError(f"{folder}: no calibration images (DNG, camera raw, PNG or TIFF)")
    return out


def solve_camera(images: list[tuple[str, np.ndarray]], target: CharucoTarget, out: Path, *,
                 lensmodel: str = DEFAULT_LENSMODEL, focal_px: float | None = None,
                 sample_size_mm: tuple[float, float] | None = None, source: str | None = None) -> dict:
    """Detect the board in every image and solve the intrinsics with mrcal.

    Writes the camera part of a calibration folder: ``out/camera.cameramodel`` (with mrcal's
    optimisation inputs), ``out/camera.json`` (the summary), ``out/camera-corners.json`` and
    ``out/camera-residuals.png``.

    Parameters
    ----------
    images : list of (str, ndarray)
        (name, linear image) of every board image (:func:`read_images`), all of one size.
    target : CharucoTarget
        The board photographed.
    out : path
        The folder written.
    lensmodel : str
        The mrcal lens model solved.
    focal_px : float, optional
        The focal length's starting guess (default 1.5 x the image width).
    sample_size_mm : (float, float), optional
        The sample region, where the projection uncertainty is reported.
    source : str, optional
        The camera model's ``source`` note (default the .cameramodel's path).

    Returns
    -------
    dict
        The solve's summary (residuals, outliers, board warp, uncertainty, the files).
    """
    from btfrig.calibration.figures import residual_uncertainty_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = {img.shape[:2] for _, img in images}
    if len(sizes) != 1:
        raise InputError(f"calibration images differ in size: {sorted(sizes)}")
    h, w = sizes.pop()
    dets: list[CornerDetection] = [detect_corners(img, target) for _, img in images]
    names = [n for n, _ in images]
    corners = {n: {"ids": d.ids.tolist(), "px": d.px.tolist(), "markers": d.n_markers} for n, d in zip(names, dets)}
    write_part(out, "camera-corners", {"target": target.model_dump(mode="json"), "images": corners})
    sol = solve_intrinsics(dets, target, (w, h), focal_estimate_px=focal_px or 1.5 * w, lensmodel=lensmodel,
                           sample_size_mm=sample_size_mm, names=names,
                           source=source or str((out / CAMERA_FILE).resolve()))
    sol.camera.save(out / CAMERA_FILE)
    summary = sol.summary()
    summary["target"] = target.model_dump(mode="json")
    summary["images"] = len(images)
    from btfrig.calibration.intrinsics import sample_region_points

    distance = sol.working_distance_mm
    pts = None if sample_size_mm is None else sol.camera.project(sample_region_points(sol.camera, sample_size_mm,
                                                                                     distance))
    residual_uncertainty_figure(out / "camera-residuals.png", sol, sol.observations, sol.residuals, pts, distance)
    summary["figure"] = str((out / "camera-residuals.png").resolve())
    summary["cameramodel"] = str((out / CAMERA_FILE).resolve())
    write_part(out, "camera", summary)
    return summary


def calibrate_camera(job, out: Path, *, target: CharucoTarget | None = None, lensmodel: str = DEFAULT_LENSMODEL,
                     focal_px: float | None = None, views=None, progress: bool = True) -> dict:
    """Photograph the ChArUco board on the job's rig at every pose it can take and solve the camera
    (:func:`solve_camera`); the poses and the joints the rig measured go into ``camera-plan.json``.

    Parameters
    ----------
    job : Job
    out : path
        The folder written (the camera part of a calibration folder, the raw images).
    target : CharucoTarget, optional
        The board (default the standard one).
    lensmodel : str
        The mrcal lens model solved.
    focal_px : float, optional
        The focal length's starting guess.
    views : list of Direction, optional
        The camera poses (default :func:`btfrig.calibration.capture.view_rings`).
    progress : bool
        A progress bar on stderr.

    Returns
    -------
    dict
        The solve's summary, with the plan's poses and the skipped ones.
    """
    target = target or CharucoTarget()
    out = Path(out)
    plan, shots = capture_camera_images(job, out, target, views, progress)
    doc = plan.as_dict()
    # the joint positions the rig measured at each image (the servos land on their encoder ticks)
    doc["measured_joints"] = {f"{s.pose.index}": s.joints_measured for s in shots if s.joints_measured}
    doc["exposures_s"] = [float(s.exposure_s) for s in shots]       # the metered exposure of each pose
    write_part(out, "camera-plan", doc)
    images = [(s.path.name, s.image) for s in shots]
    sample = job.sample_size_mm or (tuple(job.scene.sample.size_mm) if job.scene is not None else None)
    summary = solve_camera(images, target, out, lensmodel=lensmodel, focal_px=focal_px, sample_size_mm=sample)
    summary["plan"] = {"poses": len(plan.poses), "skipped": plan.skipped}
    write_part(out, "camera", summary)
    return summary


def oracle_camera(scene):
    """The simulated scene's true camera (for oracle comparisons only).

    Parameters
    ----------
    scene : Scene

    Returns
    -------
    CameraModel
        Its pinhole and (with ``lens_distortion``) OpenCV distortion.
    """
    from btfrig.calibration.camera import CameraModel

    dist = np.asarray(scene.camera.distortion, float) if scene.has("lens_distortion") else np.zeros(0)
    return CameraModel.from_opencv(scene.camera.K(), dist, scene.camera.image_size,
                                   source="the scene's true camera (oracle calibration)")


def load_camera(folder: Path):
    """The camera model of a calibration folder.

    Parameters
    ----------
    folder : path or CalibrationFolder
        A versioned folder is read through its index (:func:`btfrig.formats.calib.read_file`).

    Returns
    -------
    CameraModel
        Its ``camera.cameramodel``, with mrcal's optimisation inputs (the uncertainty).

    Raises
    ------
    CalibrationFolderError
        No camera model listed, or one that changed, is a link or a special file.
    """
    from btfrig.calibration.camera import CameraModel
    from btfrig.formats.calib import CalibrationFolder, CalibrationFolderError, opened, read_file

    path = Path(folder) / CAMERA_FILE
    cal = opened(folder)
    # (a versioned folder: through its index, listed and checksummed as read)
    data = cal.read(CAMERA_FILE) if isinstance(cal, CalibrationFolder) else read_file(cal, CAMERA_FILE)
    if data is None:
        raise CalibrationFolderError(f"{folder}: no {CAMERA_FILE}")
    return CameraModel.from_bytes(data, path).with_source(str(path.resolve()))


def charuco_sample_points(target: CharucoTarget) -> np.ndarray:
    """(rows * columns, 3) inner corners of ``target`` in the sample frame (mm): the board lies
    centred in the sample's place, its top edge (board y = 0) towards the sample's +y."""
    g = target.corner_grid().reshape(-1, 3)
    W, H = target.size_mm
    return np.column_stack([g[:, 0] - W / 2.0, H / 2.0 - g[:, 1], np.zeros(len(g))])
