"""Calibrating a rig, as a lab would: the camera from a ChArUco board, then (see the functions
below) the rig geometry, the lights and the radiometry, every result with its uncertainty, into a
versioned calibration folder (:mod:`btfrig.formats.calib`).

On the simulated rig every capture goes through the drivers and the device emulators like a scan:
the simulated camera renders the calibration target in the sample's place with every effect of the
job's scene (lens, vignetting, noise, the rig's own geometry errors); nothing here reads the
scene's true camera, poses or lights.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from btfrig.calibrate_geometry import GEOMETRY_FILE, load_geometry, oracle_geometry, scan_geometry  # noqa: F401
from btfrig.calibration.capture import capture_plan, plan_poses, view_rings
from btfrig.calibration.intrinsics import DEFAULT_LENSMODEL, CalibrationError, solve_intrinsics
from btfrig.calibration.targets import CornerDetection, detect_corners
from btfrig.core.errors import InputError
from btfrig.core.io import write_json_atomic
from btfrig.core.targets import CharucoTarget

CAMERA_FILE = "camera.cameramodel"


def _progress(total: int, what: str, enabled: bool):
    from btfrig.runtime import progress_bar

    return progress_bar(total, what, enabled)


def target_scene(job, target):
    """The job's simulated scene with ``target`` in the sample's place (None for a real camera)."""
    return job.scene.for_target(target) if job.scene is not None else None


def capture_camera_images(job, out: Path, target: CharucoTarget, views=None, progress: bool = True):
    """Photograph the ChArUco board at the poses the rig can take (a :class:`CalibrationPlan` of
    ``views``, default :func:`view_rings`); returns (plan, captured images)."""
    from btfrig.runtime import device_rig
    from btfrig.rig.kinematics import Kinematics

    if job.rig.kinematics.topology == "dome":
        raise CalibrationError(f"{job.path}: a dome has no moving parts to pose the ChArUco board with; calibrate "
                               "each dome camera from a folder of board images (btfrig calibrate camera --images)")
    kin = Kinematics(job.rig)
    views = views or view_rings(max_elevation_deg=job.rig.kinematics.max_view_theta_deg)
    plan = plan_poses(kin, views)
    if len(plan.poses) < 3:
        raise CalibrationError(f"{job.path}: the rig reaches only {len(plan.poses)} of {len(views)} calibration "
                               f"views; first refusal: {plan.skipped[0]['reasons'][:1] if plan.skipped else '-'}")
    scene = target_scene(job, target)
    with device_rig(job.rig, scene, job.executor.time_scale, str(job.path),
                    timing=job.timing.model_dump(mode="json")) as rig:
        try:
            rig.connect()
            rig.home()
            with _progress(len(plan.poses), "calibration images", progress) as advance:
                shots = capture_plan(rig, plan, Path(out) / "raw" / "camera", on_image=advance)
        finally:
            rig.make_safe()
            rig.close()
    return plan, shots


def read_images(folder: Path) -> list[tuple[str, np.ndarray]]:
    """(name, linear image) of every DNG / raw, PNG or TIFF in ``folder`` (sorted by name)."""
    from btfrig.rig.camera import decode_raw, demosaic_linear

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder of calibration images")
    out = []
    for p in sorted(folder.iterdir()):
        suf = p.suffix.lower()
        if suf in (".dng", ".cr2", ".nef", ".arw", ".raf", ".orf"):
            out.append((p.name, demosaic_linear(decode_raw(p))))
        elif suf in (".png", ".tif", ".tiff", ".jpg", ".jpeg"):
            import cv2

            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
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
    """Detect the board in every image, solve the intrinsics with mrcal and write
    ``out/camera.cameramodel`` (with mrcal's optimisation inputs), ``out/camera.json`` (the
    summary), ``out/camera-corners.json`` and ``out/camera-residuals.png``. Returns the summary."""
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
    write_json_atomic(out / "camera-corners.json", {"target": target.model_dump(mode="json"), "images": corners})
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
    write_json_atomic(out / "camera.json", json.loads(json.dumps(summary, default=float)))
    return summary


def calibrate_camera(job, out: Path, *, target: CharucoTarget | None = None, lensmodel: str = DEFAULT_LENSMODEL,
                     focal_px: float | None = None, views=None, progress: bool = True) -> dict:
    """Capture the board on the job's rig and solve the camera (see :func:`solve_camera`)."""
    target = target or CharucoTarget()
    out = Path(out)
    plan, shots = capture_camera_images(job, out, target, views, progress)
    doc = plan.as_dict()
    # the joint positions the rig measured at each image (the servos land on their encoder ticks)
    doc["measured_joints"] = {f"{s.pose.index}": s.joints_measured for s in shots if s.joints_measured}
    doc["exposures_s"] = [float(s.exposure_s) for s in shots]       # the metered exposure of each pose
    write_json_atomic(out / "camera-plan.json", doc)
    images = [(s.path.name, s.image) for s in shots]
    sample = job.sample_size_mm or (tuple(job.scene.sample.size_mm) if job.scene is not None else None)
    summary = solve_camera(images, target, out, lensmodel=lensmodel, focal_px=focal_px, sample_size_mm=sample)
    summary["plan"] = {"poses": len(plan.poses), "skipped": plan.skipped}
    write_json_atomic(out / "camera.json", json.loads(json.dumps(summary, default=float)))
    return summary


# --------------------------------------------------------------------------- calibration folders

def oracle_camera(scene):
    """The simulated scene's true camera (for oracle comparisons only)."""
    from btfrig.calibration.camera import CameraModel

    dist = np.asarray(scene.camera.distortion, float) if scene.has("lens_distortion") else np.zeros(0)
    return CameraModel.from_opencv(scene.camera.K(), dist, scene.camera.image_size,
                                   source="the scene's true camera (oracle calibration)")


#: Bumped whenever what a calibration folder holds, or how it is solved, changes: an older folder is
#: then not reused for an unchanged rig.
CALIBRATION_RECIPE = 5

#: Effects that act on the sample's material or relief only: a calibration photographs its own
#: targets in the sample's place, so they do not change what it measures.
MATERIAL_EFFECTS = ("masking", "shadows", "interreflection", "specular")


def rig_fingerprint(job) -> str:
    """What identifies "the rig is unchanged" for reusing a calibration: the rig config and, on the
    simulated rig, everything of the scene that a calibration measures (camera, lens, sensor,
    lights, the board, the sample's size, the rig's and the camera's effects, the rig's own
    errors) -- not the sample's material or relief, their effects, the schedule or the seed."""
    from btfrig.formats.calib import fingerprint

    rig = job.rig.model_dump(mode="json")
    scene = None
    if job.scene is not None:
        sc = job.scene
        doc = sc.model_dump(mode="json")
        scene = {k: doc[k] for k in ("camera", "sensor", "lights", "board", "positioning", "vibration")}
        scene["effects"] = sorted(e for e in sc.effects if e not in MATERIAL_EFFECTS)
        scene["sample_size_mm"] = list(sc.sample.size_mm)
        if "rig_errors" in type(sc).model_fields:
            scene["rig_errors"] = doc["rig_errors"]
    return fingerprint({"rig": rig, "scene": scene, "recipe": CALIBRATION_RECIPE})


def calibrate_rig(job, root: Path, *, progress: bool = True, lensmodel: str = DEFAULT_LENSMODEL,
                  focal_px: float | None = None) -> Path:
    """A full calibration of the job's rig into a new folder ``root/<date>/`` (see
    :mod:`btfrig.formats.calib`); returns the folder."""
    from btfrig.formats.calib import new_folder, write_index

    folder = new_folder(Path(root))
    parts = {}
    cam = calibrate_camera(job, folder, lensmodel=lensmodel, focal_px=focal_px, progress=progress)
    parts["camera"] = {"file": CAMERA_FILE, "rms_px": cam["rms_px"], "worst_px": cam["worst_px"],
                       "uncertainty_px": cam["uncertainty_px"], "lensmodel": cam["lensmodel"]}
    if job.rig.kinematics.topology == "gantry-turntable-arcs":
        parts["geometry"] = calibrate_geometry(job, folder)
    # the lights' directions and incidences through the calibrated geometry (the rig as built)
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(job.rig, load_geometry(folder))
    captures = capture_radiometry(job, folder, progress)
    parts.update(solve_radiometry(job, captures, load_camera(folder), folder, kinematics=kin))
    from btfrig.calibrate_lights import capture_highlights, load_light_directions, solve_highlights

    white_s = {(w["led"].arc, w["led"].index): w["exposure_s"] for w in captures["white"]}
    highlights = capture_highlights(job, folder, white_s, progress)
    camera = load_camera(folder)       # one model: its intrinsics covariance is computed once
    directions = solve_highlights(job, highlights, camera, load_radiometry(folder), folder, kinematics=kin)
    table = load_light_directions(folder)
    needed = [led for led in kin.leds() if table is None or (led.arc, led.index) not in table.offsets]
    if needed and table is not None:
        # the LEDs the tile cannot give (the zenith LED, LEDs near grazing), from a mirror ball
        from btfrig.calibrate_lights import capture_ball, solve_ball

        ball = capture_ball(job, folder, needed, set(table.offsets), white_s, progress)
        directions = solve_ball(job, ball, camera, load_radiometry(folder), folder, kinematics=kin)
        table = load_light_directions(folder)
    if table is not None:      # the LEDs' intensities again, at their calibrated incidence
        parts.update(solve_radiometry(job, captures, load_camera(folder), folder, light_dirs=table, kinematics=kin))
    parts["lights"].update(directions)
    write_index(folder, rig_fingerprint(job), parts, {"job": str(job.path), "rig": job.rig.name})
    return folder


def ensure_calibration(job, root: Path, progress: bool = True) -> tuple[Path, bool]:
    """The newest intact calibration of this rig under ``root`` if its fingerprint matches (the rig
    is unchanged), else a new one. Returns (folder, reused)."""
    from btfrig.formats.calib import latest

    found = latest(Path(root), rig_fingerprint(job))
    if found is not None:
        return found, True
    return calibrate_rig(job, root, progress=progress), False


def load_camera(folder: Path):
    """The camera model of a calibration folder (its .cameramodel, with the uncertainty inputs)."""
    from btfrig.calibration.camera import CameraModel

    return CameraModel.load(Path(folder) / CAMERA_FILE).with_source(str((Path(folder) / CAMERA_FILE).resolve()))


def scan_calibration(job, calib: Path | None = None, oracle: bool = False):
    """(manifest calibration entry, camera model) for a scan of ``job``: the calibration folder
    ``calib`` (or the job's ``calibration``), the job's ``camera_model`` file, or the scene's
    truth with ``oracle``. A simulated job with none of them is refused: its scans must not use
    the simulator's truth unasked."""
    from btfrig.formats.calib import reference

    calib = calib or getattr(job, "calibration_path", None)
    if calib is not None and oracle:
        raise InputError(f"{job.path}: choose a calibration folder or --oracle-calibration, not both")
    if calib is not None:
        return reference(calib), load_camera(calib)
    if oracle and job.camera_model_path is not None:
        raise InputError(f"{job.path}: the job names a camera_model; --oracle-calibration would ignore it")
    if job.camera_model_path is not None and not oracle:
        from btfrig.calibration.camera import CameraModel

        return {"camera_model": str(job.camera_model_path)}, CameraModel.load(job.camera_model_path)
    if oracle:
        if job.scene is None:
            raise InputError(f"{job.path}: --oracle-calibration needs a simulated scene (the truth)")
        return {"oracle": True, "source": "the scene's true camera, poses and lights"}, oracle_camera(job.scene)
    if job.scene is not None:
        raise InputError(f"{job.path}: a simulated scan needs a calibration of its rig: run `btfrig calibrate rig "
                         f"{job.path} --out CALIB` and pass --calib CALIB/<date> (or set calibration in the job), "
                         "or pass --oracle-calibration to compare against the simulator's truth")
    return None, None


# --------------------------------------------------------------------------- rig geometry


def charuco_sample_points(target: CharucoTarget) -> np.ndarray:
    """(rows * columns, 3) inner corners of ``target`` in the sample frame (mm): the board lies
    centred in the sample's place, its top edge (board y = 0) towards the sample's +y."""
    g = target.corner_grid().reshape(-1, 3)
    W, H = target.size_mm
    return np.column_stack([g[:, 0] - W / 2.0, H / 2.0 - g[:, 1], np.zeros(len(g))])


def geometry_views(folder: Path, camera=None, min_corners: int = 12):
    """The ChArUco board's pose in the camera frame for every image of the camera calibration in
    ``folder`` (``camera-plan.json``: the joints, ``camera-corners.json``: the corners), through
    ``camera`` (default the folder's): [:class:`~btfrig.calibration.geometry.ViewPose`], and the
    images left out."""
    from btfrig.calibration.geometry import ViewPose
    from btfrig.calibration.pose import PoseError, solve_pose

    folder = Path(folder)
    for f in ("camera-plan.json", "camera-corners.json", CAMERA_FILE):
        if not (folder / f).is_file():
            raise CalibrationError(f"{folder}: no {f}; the rig geometry is solved from the board images of a camera "
                                   "calibration on the rig (btfrig calibrate camera JOB --out DIR)")
    camera = camera or load_camera(folder)
    plan = json.loads((folder / "camera-plan.json").read_text())
    corners = json.loads((folder / "camera-corners.json").read_text())
    target = CharucoTarget.model_validate(corners["target"])
    pts = charuco_sample_points(target)
    measured = plan.get("measured_joints") or {}
    views, left_out = [], []
    for pose in plan["poses"]:
        name = f"cal-{int(pose['index']):03d}.dng"
        det = corners["images"].get(name)
        if det is None or len(det["ids"]) < min_corners:
            left_out.append(f"{name}: {0 if det is None else len(det['ids'])} corners")
            continue
        board, px = pts[np.asarray(det["ids"], int)], np.asarray(det["px"], float)
        try:
            fit = solve_pose(camera, board, px)
        except PoseError as exc:
            left_out.append(f"{name}: {exc}")
            continue
        joints = measured.get(str(pose["index"])) or pose["joints"]
        views.append(ViewPose(name, {k: float(v) for k, v in joints.items()}, fit.rt, fit.cov_rt, board, px))
    return views, left_out


def calibrate_geometry(job, folder: Path) -> dict:
    """The rig's geometry (camera rail, turntable axis, zero offsets) from the board poses of the
    camera calibration in ``folder`` (no images of its own); writes ``folder/geometry.json`` and
    returns the part's summary for the calibration index."""
    from btfrig.calibration.geometry import solve_geometry
    from btfrig.rig.kinematics import Kinematics

    folder = Path(folder)
    views, left_out = geometry_views(folder)            # checks the folder's files first
    camera = load_camera(folder)
    t0 = time.perf_counter()
    sol = solve_geometry(Kinematics(job.rig), views, camera=camera if camera.has_uncertainty else None)
    solve_s = time.perf_counter() - t0
    doc = sol.as_dict()
    doc.update(source="the ChArUco board's poses in the camera calibration's images (camera-plan.json, "
                      "camera-corners.json) through camera.cameramodel", left_out=left_out,
               views=[{"name": v.name, "joints": v.joints, "rt": [float(x) for x in v.rt]} for v in views])
    write_json_atomic(folder / GEOMETRY_FILE, json.loads(json.dumps(doc, default=float)))
    return {"file": GEOMETRY_FILE, "views": len(views),
            "view_error_before_deg": round(sol.before["view_deg"]["rms"], 4),
            "view_error_after_deg": round(sol.after["view_deg"]["rms"], 4),
            "stdev": sol.stdev, "stdev_fit": sol.stdev_fit, "stdev_camera": sol.stdev_camera,
            "solve_s": round(solve_s, 3), "not_fitted": sorted(sol.fixed)}


def scan_directions(folder, calib: dict | None):
    """The ``record -> record`` function (:func:`calibrated_directions`) for rectifying scan
    ``folder`` with the calibration its manifest records: the calibration folder's geometry, or
    with the oracle the scene's true geometry; None when neither has one."""
    if not calib:
        return None
    man = folder.manifest()
    rig = man.get("rig", {})
    if rig.get("backend") != "devices":
        return None
    from btfrig.rig.config import rig_config_from_dict

    return calibrated_directions(man, scan_geometry(folder, calib, rig_config_from_dict(
        rig["config"], str(folder.manifest_path))))


def calibrated_directions(man: dict, geometry):
    """A function ``record -> record`` giving a journal record the view and light directions of
    the calibrated kinematics at its measured joints (``axes``) and its LED; None when there is no
    geometry to apply (the record keeps what the rig reported)."""
    if geometry is None or man.get("rig", {}).get("backend") != "devices":
        return None
    from btfrig.rig.config import rig_config_from_dict
    from btfrig.rig.kinematics import Kinematics, Led

    kin = Kinematics(rig_config_from_dict(man["rig"]["config"], "manifest.json"), geometry)

    def apply(rec):
        if rec.get("led") is None or not rec.get("axes"):
            return rec
        v, l_ = kin.forward(dict(rec["axes"]), Led(*[int(x) for x in rec["led"]]))
        new = {"view_actual": (v.theta_deg, v.phi_deg), "light_actual": (l_.theta_deg, l_.phi_deg)}
        return rec.model_copy(update=new) if hasattr(rec, "model_copy") else {**rec, **new}

    return apply


# --------------------------------------------------------------------------- radiometry and lights

WHITE_ALBEDO = 0.95          # the white reference tile's albedo (a Spectralon-like tile's certificate)
FALLOFF_TEXELS = 32          # texels per side the white reference is rectified to for the falloff fit


def _led_poses(kin, leds=None):
    """A pose per LED for the white reference: camera at (or near) the view pole, the LED lit.
    Returns [(led, joints, light Direction)] and the LEDs the rig cannot light from near the pole."""
    from btfrig.core.directions import Direction
    from btfrig.calibration.capture import pose_lighting

    out, skipped = [], []
    for led in leds or kin.leds():
        arc = kin.arcs[led.arc]
        elev = arc.elevations_deg[led.index] if kin.topology == "gantry-turntable-arcs" else kin.k.light_theta_deg
        az = arc.azimuth_deg if kin.topology == "gantry-turntable-arcs" else kin.k.light_phi_deg
        light = Direction(min(elev, 89.9), az)
        pose, _ = pose_lighting(kin, led, [(view, light) for view in (
            Direction(0.0, 0.0), Direction(10.0, (az + 180.0) % 360.0), Direction(10.0, (az + 90.0) % 360.0))])
        if pose is not None:
            out.append((led, pose.joints, pose.light))
        else:
            skipped.append(led)
    return out, skipped


def _capture(rig, path, exposure_s, meter=True):
    from btfrig.calibration.capture import metered_capture
    from btfrig.rig.camera import demosaic_linear, saturated_mask

    if meter:
        frame, t, level, sat = metered_capture(rig, path, exposure_s)
    else:
        frame = rig.capture(exposure_s, path)
        t = exposure_s
    return frame, t, demosaic_linear(frame), ~saturated_mask(frame)


def capture_radiometry(job, out: Path, progress: bool = True) -> dict:
    """On the job's rig: a dark frame and an exposure series of a flat-field panel filling the view
    (black level, linearity, vignetting), then the white reference in the sample's place under every
    LED the rig can light near the view pole. Returns the frames in memory (and keeps the raw files
    under ``out/raw/``)."""
    from btfrig.core.targets import FlatFieldTarget, WhiteTarget
    from btfrig.rig.camera import normalized_mosaic
    from btfrig.rig.kinematics import Kinematics
    from btfrig.runtime import device_rig

    out = Path(out)
    kin = Kinematics(job.rig)
    timing = job.timing.model_dump(mode="json")
    res: dict = {"panel": [], "white": [], "skipped_leds": []}
    raw = out / "raw" / "radiometry"
    raw.mkdir(parents=True, exist_ok=True)
    # the flat-field panel (and its dark frame: the panel off, the lens capped)
    for kind, target in (("dark", FlatFieldTarget(radiance=0.0)), ("panel", FlatFieldTarget())):
        with device_rig(job.rig, target_scene(job, target), job.executor.time_scale, str(job.path), timing) as rig:
            try:
                rig.connect()
                rig.home()
                if kind == "dark":
                    frame = rig.capture(0.04, raw / "dark.dng")
                    res["dark"] = frame
                    continue
                frame, t0, img, ok = _capture(rig, raw / "panel-meter.dng", 0.04)
                for i, f in enumerate((0.125, 0.25, 0.5, 0.8, 0.9, 1.0, 1.1, 1.6)):
                    fr, t, img, ok = _capture(rig, raw / f"panel-{i:02d}.dng", t0 * f, meter=False)
                    res["panel"].append({"exposure_s": t, "image": img, "valid": ok,
                                         "level": float(np.mean(normalized_mosaic(fr)))})
            finally:
                rig.make_safe()
                rig.close()
    poses, skipped = _led_poses(kin)
    res["skipped_leds"] = [[led.arc, led.index] for led in skipped]
    with device_rig(job.rig, target_scene(job, WhiteTarget(albedo=WHITE_ALBEDO)), job.executor.time_scale,
                    str(job.path), timing) as rig:
        try:
            rig.connect()
            rig.home()
            t = 0.04           # each LED metered from the previous one's exposure (one frame, mostly)
            with _progress(len(poses), "white reference", progress) as advance:
                for led, joints, light in poses:
                    rig.move_joints(joints)
                    rig.light_on(light)
                    frame, t, img, ok = _capture(rig, raw / f"white-{led.arc}-{led.index:02d}.dng", t)
                    res["white"].append({"led": led, "joints": joints, "exposure_s": t, "image": img / t,
                                         "valid": ok})
                    advance()
        finally:
            rig.make_safe()
            rig.close()
    return res


def solve_radiometry(job, captures: dict, camera, out: Path, kinematics=None, light_dirs=None) -> dict:
    """Black levels, linearity, the flat field and every LED's intensity and falloff from
    :func:`capture_radiometry`'s frames; writes ``flatfield.npz``, ``radiometry.json`` and
    ``lights.json`` into ``out``. Returns the parts' summaries. ``light_dirs`` (a
    :class:`~btfrig.calibration.lightdirs.LightDirections`): the LEDs' calibrated directions in
    place of the kinematics' (the incidence cosine of the fit; ``lights.json`` keeps them)."""
    from btfrig.calibration.radiometry import RadiometryError, black_levels, fit_led_falloff, flat_field, linearity
    from btfrig.formats.btfzarr import texel_grid
    from btfrig.calibration.pose import PoseError
    from btfrig.rectify.fiducials import detect_board
    from btfrig.rectify.pose import fit_pose
    from btfrig.rectify.warp import rectify_image
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = kinematics or Kinematics(job.rig)
    dark = captures["dark"]
    blacks = black_levels(dark.mosaic, dark.colors, dark.black_level)
    lin = linearity([p["exposure_s"] for p in captures["panel"]], [p["level"] for p in captures["panel"]])
    K = camera.K
    panel = [p for p in captures["panel"] if 0.1 < p["level"] < 0.85]
    ff = flat_field([p["image"] for p in panel], (float(K[0, 2]), float(K[1, 2])),
                    valid=[p["valid"] for p in panel])
    board = job.scene.board if job.scene is not None else job.board
    sample = tuple(job.scene.sample.size_mm) if job.scene is not None else tuple(job.sample_size_mm)
    grid, _ = texel_grid(sample, FALLOFF_TEXELS, 1)
    pts = np.concatenate([grid.reshape(-1, 2), np.zeros((grid.shape[0] * grid.shape[1], 1))], axis=1)
    leds, notes = [], []
    for w in captures["white"]:
        led = w["led"]
        img = w["image"] / ff.map[..., None]
        det = detect_board(img, board, camera, w["valid"])
        try:
            pose = fit_pose(camera, {(0, 0): det}, pts[:, :2])
        except PoseError as exc:
            notes.append(f"LED {led.arc}/{led.index}: no pose of the fiducial board in its white-reference image ({exc})")
            continue
        rect, ok = rectify_image(img, w["valid"], pose.fit.rt, camera, sample, FALLOFF_TEXELS)
        light = kin.forward(w["joints"], led)[1].unit() if light_dirs is None else \
            light_dirs.direction(kin, w["joints"], led)
        try:
            fit = fit_led_falloff(rect.reshape(-1, 3), ok.ravel(), pts, light, WHITE_ALBEDO,
                                  (led.arc, led.index))
        except RadiometryError as exc:
            notes.append(str(exc))
            continue
        leds.append(fit)
    if not leds:
        raise CalibrationError(f"{job.path}: no LED could be calibrated on the white reference ({'; '.join(notes)})")
    np.savez_compressed(out / "flatfield.npz", vignetting=ff.map, centre=np.array(ff.centre))
    radiometry = {"black_levels": blacks, "white_level": int(dark.white_level), "linearity": lin,
                  "flat_field": ff.summary(), "white_albedo": WHITE_ALBEDO, "notes": notes}
    write_json_atomic(out / "radiometry.json", radiometry)
    lights = {"leds": [fit.as_dict() for fit in leds],
              "skipped": captures.get("skipped_leds", []),
              "model": "HDR = V(p) K g(x) cos(theta_i) f; g = (D / r)^2 cos(alpha)^m (calibration/radiometry.py)",
              "fitted_with": "the kinematics' LED directions" if light_dirs is None else
              "the calibrated LED directions (directions below)"}
    if light_dirs is not None and (out / "lights.json").is_file():
        lights["directions"] = json.loads((out / "lights.json").read_text()).get("directions")
    write_json_atomic(out / "lights.json", json.loads(json.dumps(lights, default=float)))
    return {"radiometry": {"file": "radiometry.json", "flat_field_residual_rms": ff.residual_rms,
                           "linearity_max_deviation": lin["max_deviation"],
                           "black_level_difference_dn": max(abs(v) for v in blacks["difference_dn"])},
            "lights": {"file": "lights.json", "leds": len(leds), "skipped": len(captures.get("skipped_leds", []))}}


def load_radiometry(folder: Path):
    """The :class:`~btfrig.calibration.radiometry.Radiometry` of a calibration folder (None when it
    has no radiometric part)."""
    from btfrig.calibration.radiometry import FlatField, LedRadiometry, Radiometry

    folder = Path(folder)
    if not (folder / "radiometry.json").is_file():
        return None
    meta = json.loads((folder / "radiometry.json").read_text())
    with np.load(folder / "flatfield.npz", allow_pickle=False) as z:
        v = np.asarray(z["vignetting"], np.float32)
        centre = tuple(float(c) for c in z["centre"])
    ffm = meta["flat_field"]
    flat = FlatField(v, centre, int(ffm["degree"]), [], float(ffm["residual_rms"]), float(ffm["condition"]),
                     int(ffm["n_images"]))
    lights = json.loads((folder / "lights.json").read_text())
    leds = {tuple(d["led"]): LedRadiometry.from_dict(d) for d in lights["leds"]}
    return Radiometry(flat, leds, float(meta.get("white_albedo", 1.0)), str(folder))


def oracle_radiometry(scene, leds=None):
    """The simulated scene's true radiometry (comparisons only): its vignetting map, and every LED
    of ``leds`` ((arc, index) pairs; None: the in-process rig's one light) with the scene's
    intensity, distance and cone (the simulator gives every LED the same)."""
    from btfrig.calibration.radiometry import FlatField, LedRadiometry, Radiometry
    from btfrig.sim.effects import led_cone_exponent, vignetting_map
    from btfrig.sim.truth import hdr_unit_scale

    flat = None
    if scene.has("vignetting"):
        K = scene.camera.K()
        flat = FlatField(vignetting_map(scene), (float(K[0, 2]), float(K[1, 2])), 0, [], 0.0, 1.0, 0)
    k = float(scene.lights.intensity * hdr_unit_scale(scene))
    falloff = scene.has("light_falloff")
    dist = float(scene.lights.distance_mm) if falloff else float("inf")
    m = float(led_cone_exponent(scene.lights.cone_half_angle_deg)) if falloff else 0.0
    keys = [None] if leds is None else [tuple(int(v) for v in key) for key in leds]
    table = {key: LedRadiometry(key, [k, k, k], dist, m, 0.0) for key in keys}
    return Radiometry(flat, table, 1.0, "the scene's true vignetting and lights (oracle calibration)")


def image_radiometry(folder, calib: dict, resolution_px: int):
    """(camera, :class:`~btfrig.calibration.radiometry.ImageRadiometry` or None, LED distance or
    None) for rectifying scan ``folder`` with the calibration its manifest records (``calib``):
    a calibration folder (verified against its sha256) or the oracle (the scene's truth)."""
    from btfrig.calibration.radiometry import ImageRadiometry
    from btfrig.core.directions import Direction
    from btfrig.formats.btfzarr import texel_grid
    from btfrig.formats.calib import check_reference

    man = folder.manifest()
    if calib.get("path"):
        cfolder = check_reference(calib, str(folder.manifest_path))
        camera, radiometry = load_camera(cfolder), load_radiometry(cfolder)
        source = str(cfolder)
    else:
        scene = None
        if man.get("scene"):
            from btfrig.core.config import validate_config
            from btfrig.sim.scene import Scene

            scene = validate_config(man["scene"], Scene, folder.manifest_path)
        if scene is None:
            raise InputError(f"{folder.manifest_path}: an oracle calibration needs the simulated scene")
        leds = {tuple(rec["led"]) for rec in folder.read_journal().records.values() if rec.get("led") is not None}
        camera, radiometry = oracle_camera(scene), oracle_radiometry(scene, sorted(leds) or None)
        source = "oracle"
    if radiometry is None:
        return camera, None, None
    from btfrig.calibrate_lights import scan_light_directions

    light_dirs = man["light_dirs"]
    calibrated = scan_light_directions(folder, calib)        # the LEDs' calibrated directions, if any
    lights = {}
    fix = scan_directions(folder, calib) or (lambda r: r)
    for rec in map(fix, folder.read_journal().records.values()):
        v, l = int(rec["view_index"]), int(rec["light_index"])
        d = calibrated.get((v, l)) or rec.get("light_actual") or light_dirs[l]
        led = tuple(rec["led"]) if rec.get("led") is not None else None
        lights[(v, l)] = (led, tuple(float(x) for x in Direction(*d).unit()))
    grid, _ = texel_grid(tuple(man["sample_size_mm"]), resolution_px, 1)
    points = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
    finite = [r.distance_mm for r in radiometry.leds.values() if np.isfinite(r.distance_mm)]
    led_mm = float(np.median(finite)) if finite else None
    return camera, ImageRadiometry(radiometry, lights, points, source), led_mm
