"""Calibration effort in a trade-off study: the camera solved from ``n`` board poses.

The camera a night is rectified with comes from photographs of the ChArUco board (``btfrig
calibrate``). More board poses take longer to capture and determine the lens better. The study
measures that trade-off on the path a calibration takes:

1. the board is photographed once at every pose the calibration plan offers
   (:func:`btfrig.calibration.capture.view_rings` through the rig's kinematics,
   :func:`btfrig.calibrating.camera.capture_camera_images`): on the device rig, drivers talking to the
   device emulators, the simulated camera rendering the board in the sample's place. The capture
   (raw frames, the plan, the board corners found in every image) is kept in
   ``OUT/cache/calibration/<rig fingerprint>/`` and reused by every later study of the unchanged
   rig (:func:`btfrig.calibrating.rig.rig_fingerprint`); a calibration folder of the same rig (the job's
   ``calibration``, or one given to the study) is read instead of capturing again;
2. for each pose count ``n``, mrcal solves the camera (:func:`btfrig.calibration.intrinsics.solve_intrinsics`,
   the solve ``btfrig calibrate`` runs) from ``n`` poses spread over the plan (farthest-point
   sampling of the view directions from the pole, :func:`btfrig.core.directions.spread_subset`;
   the plan's second pose at the pole comes last), cached per ``n``. A count the solve
   refuses (too few corners or poses, every board fronto-parallel) is recorded with mrcal's or
   the solver's reason, not raised;
3. the camera's own error: the projection difference between the solved camera and the
   simulator's true camera over the sample region at the calibration's working distance
   (``mrcal.projection_diff``, which fits the rotation between the two: what differs is the lens);
4. the time: the planner's estimate of capturing those ``n`` poses on the job's rig (a schedule of
   the poses' view and light, one frame each at the metered exposure) plus the solve's CPU
   seconds (single-threaded; its wall time on an otherwise idle machine).

The study then rectifies its images with each solved camera (:mod:`btfrig.study.measure`), so
the rows' MAE and registration error are those of the calibrated camera at that effort.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from btfrig.core.directions import spread_subset
from btfrig.core.errors import InputError
from btfrig.core.io import FileFormatError, read_json_object, write_json_atomic
from btfrig.core.limits import MAX_DOCUMENT_BYTES
from btfrig.formats.calib import CAMERA_MODEL, PARTS, CalibrationFolderError, read_part, write_part
from btfrig.study.measure import digest

#: Bumped when what the calibration cache holds, or how a pose subset is solved, changes.
RECIPE = 2

PLAN_FILE = PARTS["camera-plan"]
CORNERS_FILE = PARTS["camera-corners"]


@dataclass
class PoseCapture:
    """The board photographed at every pose of the calibration plan."""

    folder: Path                     # holds PLAN_FILE and CORNERS_FILE
    views: list[tuple[float, float]]
    lights: list[tuple[float, float]]
    names: list[str]                 # the image of each pose (keys of CORNERS_FILE)
    exposure_s: float                # the metered exposure (median over the poses)
    source: str                      # "captured here", "cached", or the calibration folder read
    capture_s: float | None = None   # wall seconds of the capture here (None if read)
    notes: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.views)


def simulated_devices(rig_cfg) -> bool:
    """Whether every device of the rig config is emulated (a ``"sim"`` port) and its camera the
    simulated one: only then can a study photograph the board without touching hardware."""
    ports = [d.port for d in (rig_cfg.gantry, rig_cfg.servos, rig_cfg.light_controller) if d is not None]
    return all(p == "sim" for p in ports) and rig_cfg.camera.backend == "sim"


def plan_pose_count(job) -> int:
    """How many poses the calibration plan of the job's rig offers (the rig's kinematics reach)."""
    from btfrig.calibration.capture import plan_poses, view_rings
    from btfrig.rig.kinematics import Kinematics

    if job.rig.is_array:
        return 0
    views = view_rings(max_elevation_deg=job.rig.chain.limits.max_view_theta_deg)
    return len(plan_poses(Kinematics(job.rig), views).poses)


def pose_counts(total: int, quick: bool, job_poses: int) -> list[int]:
    """The pose counts a study sweeps: a few up to the plan's ``total`` and the job's own. One pose
    (the pole: refused, fronto-parallel) and two (solved, poorly) show what too few cost."""
    base = (2,) if quick else (1, 2, 3, 6, 10, 16)
    return sorted({n for n in base if n < total} | {total, job_poses} - {0})


def job_pose_count(job) -> tuple[int, str]:
    """(poses, where from) of the calibration the job's scans use: its calibration folder's camera
    solve, else what `btfrig calibrate rig` takes (every pose of the plan)."""
    calib = getattr(job, "calibration_path", None)
    if calib is not None:
        try:
            return int(read_part(Path(calib), "camera")["n_frames"]), f"the job's calibration {calib}"
        except (CalibrationFolderError, KeyError, TypeError, ValueError):
            pass
    return plan_pose_count(job), "`btfrig calibrate rig` (every pose of the plan)"


def _from_folder(folder: Path, source: str) -> PoseCapture | None:
    try:
        plan, corners = read_part(folder, "camera-plan"), read_part(folder, "camera-corners")
    except CalibrationFolderError:
        return None
    if plan is None or corners is None:
        return None
    poses = plan.get("poses") or []
    names = [f"cal-{int(p['index']):03d}.dng" for p in poses]
    if not poses or any(n not in corners.get("images", {}) for n in names):
        return None
    exposures = plan.get("exposures_s") or []
    notes = [] if exposures else ["the calibration folder records no exposure times: the planned capture assumes "
                                  "0.04 s a pose (the capture's starting exposure)"]
    return PoseCapture(folder, [tuple(p["view"]) for p in poses], [tuple(p["light"]) for p in poses], names,
                       float(np.median(exposures)) if exposures else 0.04, source,
                       plan.get("capture_s"), notes)


def capture_poses(job, cache_root: Path, calibration: Path | None = None, progress: bool = False) -> PoseCapture:
    """The board at every pose of the plan (see the module docstring): from the cache, from a
    calibration folder of this rig, or photographed now on the device rig. Raises
    :class:`~btfrig.calibration.intrinsics.CalibrationError` when the rig cannot take the poses."""
    from btfrig.calibrating.camera import capture_camera_images
    from btfrig.calibrating.rig import rig_fingerprint
    from btfrig.calibration.targets import detect_corners
    from btfrig.core.targets import CharucoTarget

    fp = rig_fingerprint(job)
    folder = Path(cache_root) / f"{fp[:16]}-r{RECIPE}"
    got = _from_folder(folder, "cached")
    if got is not None:
        return got
    from btfrig.formats.calib import read_index

    if calibration is not None:          # asked for: it must be this rig's, with its board images
        doc = read_index(Path(calibration))
        if doc.get("rig_fingerprint") != fp:
            raise InputError(f"{calibration}: a calibration of another rig (or of this rig before it changed): its "
                             "fingerprint differs from the job's; leave --calib out to photograph the board")
        got = _from_folder(Path(calibration), f"the calibration {calibration}")
        if got is None:
            raise InputError(f"{calibration}: no {PLAN_FILE} and {CORNERS_FILE} of every pose (a camera solved from "
                             "an images folder?); leave --calib out to photograph the board")
        return got
    own = getattr(job, "calibration_path", None)
    if own is not None:
        try:
            same = read_index(Path(own)).get("rig_fingerprint") == fp
        except CalibrationFolderError:
            same = False
        got = _from_folder(Path(own), f"the job's calibration {own}") if same else None
        if got is not None:
            return got
    target = CharucoTarget()
    t0 = time.perf_counter()
    plan, shots = capture_camera_images(job, folder, target, progress=progress)
    capture_s = time.perf_counter() - t0
    corners = {}
    for s in shots:
        d = detect_corners(s.image, target)
        corners[s.path.name] = {"ids": d.ids.tolist(), "px": d.px.tolist(), "markers": d.n_markers}
    write_part(folder, "camera-corners", {"target": target.model_dump(mode="json"), "images": corners,
                                          "image_size": [int(shots[0].image.shape[1]), int(shots[0].image.shape[0])]})
    doc = plan.as_dict()
    doc["exposures_s"] = [float(s.exposure_s) for s in shots]
    doc["capture_s"] = capture_s
    write_part(folder, "camera-plan", doc)         # last: a folder without a plan is not a capture
    got = _from_folder(folder, "captured here")
    assert got is not None
    return got


def solve_subset(task: dict) -> dict:
    """Solve the camera from a subset of a capture's poses (a task: runs in a worker).

    ``task``: ``capture`` (folder), ``names`` (the images to use), ``out`` (folder for the
    result), ``sample_size_mm``, ``truth`` (the true camera, :meth:`CameraModel.as_dict`) and
    ``lensmodel``. Writes ``out/camera.cameramodel`` (when solved) and ``out/solve.json``; returns
    the latter's document: ``poses``, ``solved``, ``refused`` (the reason), ``solve_s``,
    ``rms_px``, ``uncertainty_px``, ``error_px`` (mean and max over the sample region),
    ``working_distance_mm``, ``camera`` (as_dict)."""
    from btfrig.calibration.camera import CameraModel
    from btfrig.calibration.intrinsics import CalibrationError, projection_error_px, solve_intrinsics
    from btfrig.calibration.targets import CornerDetection
    from btfrig.core.targets import CharucoTarget

    out = Path(task["out"])
    done = out / "solve.json"
    try:
        return read_json_object(done, MAX_DOCUMENT_BYTES)          # (the checked open: a solve done before)
    except (OSError, FileFormatError):
        pass
    corners = read_part(Path(task["capture"]), "camera-corners")
    target = CharucoTarget.model_validate(corners["target"])
    dets = [CornerDetection(np.asarray(corners["images"][n]["ids"], int),
                            np.asarray(corners["images"][n]["px"], float).reshape(-1, 2),
                            int(corners["images"][n]["markers"])) for n in task["names"]]
    truth = CameraModel.from_dict(task["truth"])
    w, h = truth.resolution
    doc = {"poses": len(task["names"]), "names": task["names"], "solved": False, "refused": None,
           "lensmodel": task["lensmodel"]}
    out.mkdir(parents=True, exist_ok=True)
    import mrcal  # noqa: F401 - imported before the clock starts: a worker's first solve is not slower

    t0 = time.process_time()          # CPU seconds: what the solve takes, whatever else the machine runs
    try:
        sol = solve_intrinsics(dets, target, (w, h), focal_estimate_px=1.5 * w, lensmodel=task["lensmodel"],
                               sample_size_mm=tuple(task["sample_size_mm"]), names=task["names"],
                               source=f"btfrig tradeoff: {len(task['names'])} board poses")
    except CalibrationError as exc:
        doc.update(refused=str(exc), solve_s=time.process_time() - t0)
    else:
        doc["solve_s"] = time.process_time() - t0
        err = projection_error_px(sol.camera, truth, task["sample_size_mm"], sol.working_distance_mm)
        finite_unc = all(np.isfinite(v) for v in sol.uncertainty_px.values())
        doc.update(solved=True, rms_px=sol.rms_px, uncertainty_px=sol.uncertainty_px, error_px=err,
                   working_distance_mm=sol.working_distance_mm, frames_used=sol.n_frames, notes=sol.notes,
                   camera=sol.camera.as_dict())
        if not finite_unc:
            doc["notes"] = list(sol.notes) + ["projection uncertainty not finite: the poses do not determine the lens"]
        sol.camera.save(out / CAMERA_MODEL)
    write_json_atomic(done, json.loads(json.dumps(doc, default=float)))
    return doc


def solve_tasks(capture: PoseCapture, counts: list[int], job, cache_root: Path, lensmodel: str) -> dict[int, dict]:
    """{n: solve task} for every pose count (its result cached under the capture's folder)."""
    from btfrig.calibrating.camera import oracle_camera

    truth = oracle_camera(job.scene).as_dict()
    sample = list(job.sample_size_mm or job.scene.sample.size_mm)
    out = {}
    for n in counts:
        idx = [int(i) for i in spread_subset(np.asarray(capture.views, float), n)]
        names = [capture.names[i] for i in idx]
        key = digest([RECIPE, names, lensmodel, sample, truth["intrinsics"], str(capture.folder)])
        out[n] = {"capture": str(capture.folder), "names": names, "out": str(Path(cache_root) / "solves" / f"n{n}-{key}"),
                  "sample_size_mm": sample, "truth": truth, "lensmodel": lensmodel, "index": idx}
    return out


def capture_schedule(capture: PoseCapture, index: list[int], base):
    """The schedule of photographing the poses ``index`` of a capture (each pose's view and light,
    one frame at the metered exposure), built on the job's schedule ``base`` for the planner."""
    from btfrig.acquisition.schedule import DirectionSet, ExposureSpec

    views, lights, pairs = [], [], []
    for i in index:
        v, l = tuple(map(float, capture.views[i])), tuple(map(float, capture.lights[i]))
        if v not in views:
            views.append(v)
        if l not in lights:
            lights.append(l)
        pairs.append((views.index(v), lights.index(l)))
    return base.model_copy(update={
        "name": f"{base.name}-calibration-{len(index)}"[:200],
        "views": DirectionSet(kind="list", directions=[(round(v[0], 9), round(v[1], 9) % 360.0) for v in views]),
        "lights": DirectionSet(kind="list", directions=[(round(l[0], 9), round(l[1], 9) % 360.0) for l in lights]),
        "pairs": sorted(set(pairs)), "specular": None, "adaptive": None,
        "exposure": ExposureSpec(mode="fixed", bracket_s=[float(f"{capture.exposure_s:.6g}")])})
