"""The rig geometry of a calibration folder (``geometry.json``, solved by
:func:`btfrig.calibrating.geometry.calibrate_geometry` with :mod:`btfrig.calibration.geometry`) and the one a
scan is rectified with: what both the per-image view directions (:mod:`btfrig.calibrating`) and the
LEDs' calibrated directions (:mod:`btfrig.calibrating.lights`) go through."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from btfrig.calibrating.camera import CAMERA_FILE, charuco_sample_points, load_camera
from btfrig.calibration.intrinsics import (
    CalibrationError,
)
from btfrig.core.targets import CharucoTarget
from btfrig.formats.calib import PARTS, read_part, write_part

GEOMETRY_FILE = PARTS["geometry"]


def geometry_from_part(doc: dict | None, where: str = GEOMETRY_FILE):
    """The geometry of a ``geometry.json`` document (None without one): a chain's
    (:class:`~btfrig.rig.chain_geometry.ChainGeometry`, ``"kind": "chain"``) or a
    gantry-turntable-arcs rig's (:class:`~btfrig.rig.kinematics.RigGeometry`).

    Parameters
    ----------
    doc : dict or None
        The part (:meth:`btfrig.formats.calib.CalibrationFolder.part`).
    where : str
        Its file, named in errors.

    Returns
    -------
    ChainGeometry, RigGeometry or None

    Raises
    ------
    CalibrationFolderError
        A field missing, of the wrong type, or a parameter that is not finite.
    """
    import dataclasses
    import math

    from btfrig.formats.calib import part_error
    from btfrig.rig.chain_geometry import ChainGeometry
    from btfrig.rig.kinematics import RigGeometry

    if doc is None:
        return None
    try:
        if not isinstance(doc["geometry"], dict):
            raise TypeError("'geometry' must be an object")
        if doc["geometry"].get("kind") == "chain":
            return ChainGeometry.from_dict(doc["geometry"])
        g = RigGeometry.from_dict(doc["geometry"])
        values = []
        for v in dataclasses.astuple(g):
            values += list(v.values()) if isinstance(v, dict) else list(v) if isinstance(v, tuple) else [v]
        if not all(v is None or math.isfinite(v) for v in values):
            raise ValueError("a parameter that is not finite")
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise part_error(where, exc) from None
    return g


def load_geometry(folder: Path):
    """The rig geometry of a calibration folder.

    Parameters
    ----------
    folder : path

    Returns
    -------
    RigGeometry or None
        None without a ``geometry.json``.
    """
    return geometry_from_part(read_part(folder, "geometry"), str(Path(folder) / GEOMETRY_FILE))


def geometry_applies(rig_cfg) -> bool:
    """Whether the rig geometry solve covers this rig's chain (a camera rail in mm of arc, a
    turntable carrying the sample, the camera on the rail: :func:`btfrig.calibration.geometry.covers`)."""
    from btfrig.calibration.geometry import covers

    return covers(rig_cfg)


def chain_geometry_applies(rig_cfg) -> bool:
    """Whether the chain geometry solve (:mod:`btfrig.calibration.chain_geometry`) covers this rig:
    a single camera the board is photographed with (a dome's camera array has none)."""
    return not rig_cfg.is_array and bool(rig_cfg.chain.cameras)


def oracle_geometry(scene, rig_cfg):
    """The simulated rig's true geometry (its scene's ``rig_errors``; comparisons only)."""
    if scene.rig_errors.chain:
        return scene.rig_errors.geometry(rig_cfg)
    return scene.rig_errors.geometry(rig_cfg) if geometry_applies(rig_cfg) else None


def geometry_views(folder: Path, camera=None, min_corners: int = 12):
    """The ChArUco board's pose in the camera frame for every image of the camera calibration in
    ``folder`` (``camera-plan.json``: the joints, ``camera-corners.json``: the corners), through
    ``camera`` (default the folder's).

    Parameters
    ----------
    folder : path
        A camera calibration made on the rig.
    camera : CameraModel, optional
        The camera (default the folder's ``camera.cameramodel``).
    min_corners : int
        Images with fewer detected corners are left out.

    Returns
    -------
    (list of ViewPose, list of str)
        The board's pose (with its covariance) at the joints of each image, and the images left
        out with the reason.
    """
    from btfrig.calibration.geometry import ViewPose
    from btfrig.calibration.pose import PoseError, solve_pose

    # (read through the index, listed and checksummed, in a versioned folder)
    plan, corners = read_part(folder, "camera-plan"), read_part(folder, "camera-corners")
    for f, doc in ((PARTS["camera-plan"], plan), (PARTS["camera-corners"], corners)):
        if doc is None:
            raise CalibrationError(f"{folder}: no {f}; the rig geometry is solved from the board images of a camera "
                                   "calibration on the rig (btfrig calibrate camera JOB --out DIR)")
    if camera is None and not (Path(folder) / CAMERA_FILE).is_file():
        raise CalibrationError(f"{folder}: no {CAMERA_FILE}; the rig geometry is solved from the board images of a "
                               "camera calibration on the rig (btfrig calibrate camera JOB --out DIR)")
    camera = camera or load_camera(folder)
    target, pts, images = _board_images(Path(folder), plan, corners)
    views, left_out = [], []
    for name, det, joints in images:
        if det is None or len(det[0]) < min_corners:
            left_out.append(f"{name}: {0 if det is None else len(det[0])} corners")
            continue
        board, px = pts[det[0]], det[1]
        try:
            fit = solve_pose(camera, board, px)
        except PoseError as exc:
            left_out.append(f"{name}: {exc}")
            continue
        views.append(ViewPose(name, joints, fit.rt, fit.cov_rt, board, px))
    return views, left_out


def _board_images(folder: Path, plan: dict, corners: dict):
    """(target, its corner points, [(image name, (ids, px) or None, joints)]) of a camera
    calibration's ``camera-plan.json`` and ``camera-corners.json``, typed: a field missing, of
    the wrong type, a corner id off the board or a joint that is not finite is refused naming the
    two files (:func:`btfrig.formats.calib.part_error`), not a traceback."""
    import math

    from btfrig.formats.calib import part_error

    try:
        target = CharucoTarget.model_validate(corners["target"])
        pts = charuco_sample_points(target)
        measured = plan.get("measured_joints") or {}
        poses, found = plan["poses"], corners["images"]
        if not isinstance(poses, list) or not isinstance(measured, dict) or not isinstance(found, dict):
            raise TypeError("'poses' must be a list, 'measured_joints' and 'images' objects")
        out = []
        for pose in poses:
            name = f"cal-{int(pose['index']):03d}.dng"
            d = found.get(name)
            det = None
            if d is not None:
                ids = np.asarray(d["ids"], int).reshape(-1)
                px = np.asarray(d["px"], float).reshape(-1, 2)
                if len(ids) != len(px) or (len(ids) and (ids.min() < 0 or ids.max() >= len(pts))) \
                        or not np.all(np.isfinite(px)):
                    raise ValueError(f"{name}: corner ids and pixels that do not describe corners of the board")
                det = (ids, px)
            joints = {str(k): float(v) for k, v in (measured.get(str(pose["index"])) or pose["joints"]).items()}
            if not all(math.isfinite(v) for v in joints.values()):
                raise ValueError(f"{name}: a joint position that is not finite")
            out.append((name, det, joints))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as exc:
        raise part_error(f"{folder / PARTS['camera-plan']} and {PARTS['camera-corners']}", exc) from None
    return target, pts, out


def calibrate_geometry(job, folder: Path) -> dict:
    """The rig's geometry (camera rail, turntable axis, zero offsets) from the board poses of the
    camera calibration in ``folder`` (no images of its own); writes ``folder/geometry.json``.

    Parameters
    ----------
    job : Job
        Its rig config is the nominal model the solve starts from.
    folder : path
        A camera calibration made on the rig (:func:`~btfrig.calibrating.camera.calibrate_camera`).

    Returns
    -------
    dict
        The part's summary for the calibration index: views used, view errors before and after,
        standard deviations, what the views cannot determine.
    """
    from btfrig.calibration.geometry import solve_geometry
    from btfrig.rig.kinematics import Kinematics

    folder = Path(folder)
    views, left_out = geometry_views(folder)            # checks the folder's files first
    if not geometry_applies(job.rig):
        return _calibrate_chain_geometry(job, folder, views, left_out)
    camera = load_camera(folder)
    t0 = time.perf_counter()
    sol = solve_geometry(Kinematics(job.rig), views, camera=camera if camera.has_uncertainty else None)
    solve_s = time.perf_counter() - t0
    doc = sol.as_dict()
    doc.update(source="the ChArUco board's poses in the camera calibration's images (camera-plan.json, "
                      "camera-corners.json) through camera.cameramodel", left_out=left_out,
               views=[{"name": v.name, "joints": v.joints, "rt": [float(x) for x in v.rt]} for v in views])
    write_part(folder, "geometry", doc)
    return {"file": GEOMETRY_FILE, "views": len(views),
            "view_error_before_deg": round(sol.before["view_deg"]["rms"], 4),
            "view_error_after_deg": round(sol.after["view_deg"]["rms"], 4),
            "stdev": sol.stdev, "stdev_fit": sol.stdev_fit, "stdev_camera": sol.stdev_camera,
            "solve_s": round(solve_s, 3), "not_fitted": sorted(sol.fixed)}


def _calibrate_chain_geometry(job, folder: Path, views, left_out) -> dict:
    """:func:`calibrate_geometry` for any chain (:func:`btfrig.calibration.chain_geometry.solve_chain_geometry`):
    every joint's zero and axis, the links the poses see; ``geometry.json`` of kind ``chain``."""
    from btfrig.calibration.chain_geometry import solve_chain_geometry

    if not chain_geometry_applies(job.rig):
        raise CalibrationError(f"rig {job.rig.name!r}: a camera array has no single camera whose board poses give the "
                               "chain's geometry")
    camera = load_camera(folder)
    t0 = time.perf_counter()
    sol = solve_chain_geometry(job.rig, views, camera_model=camera if camera.has_uncertainty else None)
    solve_s = time.perf_counter() - t0
    doc = sol.as_dict()
    doc.update(source="the ChArUco board's poses in the camera calibration's images (camera-plan.json, "
                      "camera-corners.json) through camera.cameramodel", left_out=left_out,
               # the rig's chain with the corrections written in (the rig file's form; what aims)
               calibrated_chain=sol.geometry.apply(job.rig.chain).model_dump(mode="json"),
               views=[{"name": v.name, "joints": v.joints, "rt": [float(x) for x in v.rt]} for v in views])
    write_part(folder, "geometry", doc)
    return {"file": GEOMETRY_FILE, "kind": "chain", "views": len(views),
            "view_error_before_deg": round(sol.view_before["rms"], 4),
            "view_error_after_deg": round(sol.view_after["rms"], 4),
            "stdev": sol.stdev, "stdev_fit": sol.stdev_fit, "stdev_camera": sol.stdev_camera,
            "condition": sol.condition, "solve_s": round(solve_s, 3),
            "not_fitted": sorted(sol.held)}
