"""The rig geometry of a calibration folder (``geometry.json``, solved by
:func:`btfrig.calibrate.calibrate_geometry` with :mod:`btfrig.calibration.geometry`) and the one a
scan is rectified with: what both the per-image view directions (:mod:`btfrig.calibrate`) and the
LEDs' calibrated directions (:mod:`btfrig.calibrate_lights`) go through."""

from __future__ import annotations

import json
from pathlib import Path

GEOMETRY_FILE = "geometry.json"


def load_geometry(folder: Path):
    """The :class:`~btfrig.rig.kinematics.RigGeometry` of a calibration folder (None without one)."""
    from btfrig.rig.kinematics import RigGeometry

    p = Path(folder) / GEOMETRY_FILE
    if not p.is_file():
        return None
    return RigGeometry.from_dict(json.loads(p.read_text())["geometry"])


def oracle_geometry(scene, rig_cfg):
    """The simulated rig's true geometry (its scene's ``rig_errors``; comparisons only)."""
    return scene.rig_errors.geometry(rig_cfg) if rig_cfg.kinematics.topology == "gantry-turntable-arcs" else None


def scan_geometry(folder, calib: dict | None, rig_cfg):
    """The :class:`~btfrig.rig.kinematics.RigGeometry` to rectify scan ``folder`` with: its
    calibration folder's, with the oracle the scene's true one; None without one (or on a topology
    the geometry does not cover)."""
    if not calib or rig_cfg.kinematics.topology != "gantry-turntable-arcs":
        return None
    if calib.get("path"):
        return load_geometry(calib["path"])
    man = folder.manifest()
    if calib.get("oracle") and man.get("scene"):
        from btfrig.core.config import validate_config
        from btfrig.sim.scene import Scene

        return oracle_geometry(validate_config(man["scene"], Scene, folder.manifest_path), rig_cfg)
    return None


def aim_geometry(rig_cfg, calibration: dict | None, scene=None):
    """(geometry, record) a scan's joint targets are planned through, for its calibration entry
    (:func:`btfrig.calibrate.scan_calibration`): the calibration folder's ``geometry.json``
    (record: the folder and its ``calibration.json`` sha256), with the oracle the scene's true
    geometry, otherwise the nominal model (geometry None; the record says why)."""
    topo = rig_cfg.kinematics.topology
    if topo != "gantry-turntable-arcs":
        return None, {"model": "nominal", "reason": f"no calibrated geometry for the {topo} topology"}
    if not calibration or not (calibration.get("path") or calibration.get("oracle")):
        return None, {"model": "nominal", "reason": "no rig calibration"}
    if calibration.get("oracle"):
        if scene is None:
            return None, {"model": "nominal", "reason": "an oracle calibration without a simulated scene"}
        return oracle_geometry(scene, rig_cfg), {"source": "oracle: the scene's true rig geometry"}
    g = load_geometry(calibration["path"])
    if g is None:
        return None, {"model": "nominal", "reason": f"the calibration {calibration['path']} has no {GEOMETRY_FILE}"}
    return g, {"calibration": calibration["path"], "calibration_sha256": calibration.get("sha256")}
