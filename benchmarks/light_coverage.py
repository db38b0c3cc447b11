"""How well a simulated rig's calibrated LED directions are covered by their reported uncertainty.

For every LED of ``lights.json`` in a calibration folder of a simulated job, the direction at its
calibration pose against the scene's true LED (its mounting offset through the rig as built, the
scene's ``rig_errors``): the error's components along the direction's elevation and azimuth over
the reported per-axis standard deviation (``stdev_deg``; the scan takes ``sd^2 (I - u u^T)`` as
the direction's covariance), with the parts (the board pose's corners' noise, the camera model's).
Printed per LED, then the RMS of the normalised components and the share within one sd (a right
sd: about 1 and 0.68). docs/calibration.md quotes these for the demo rig.

    uv run python benchmarks/light_coverage.py CALIBRATION_FOLDER [JOB]     (JOB: configs/demo-scan.toml)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def tangent_error_deg(u: np.ndarray, true: np.ndarray) -> np.ndarray:
    """The error of unit ``u`` against ``true`` along ``u``'s elevation and azimuth (degrees)."""
    th, ph = np.arccos(np.clip(u[2], -1.0, 1.0)), np.arctan2(u[1], u[0])
    e_el = np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)])
    e_az = np.array([-np.sin(ph), np.cos(ph), 0.0])
    return np.degrees([(u - true) @ e_el, (u - true) @ e_az])


def coverage(folder: Path, job_path: Path) -> dict:
    from btfrig.formats.calib import read_part
    from btfrig.job import load_job
    from btfrig.rig.kinematics import Kinematics, Led

    job = load_job(job_path)
    if job.scene is None:
        raise SystemExit(f"{job_path}: not a simulated job (no scene, so no true LED directions)")
    doc = (read_part(folder, "lights") or {}).get("directions") or {}
    kin = Kinematics(job.rig, job.scene.rig_errors.geometry(job.rig))        # the rig as built
    rows = []
    for e in sorted(doc.get("leds", []), key=lambda e: e["led"]):
        key, j = tuple(e["led"]), e["joints"]
        true = kin.sample_rotation(j).T @ kin.light_rig(j, Led(*key), job.scene.lights.mounting_offset(*key))
        u = np.array(e["direction"], float)
        rows.append({"led": key, "target": e.get("target", "glossy tile"),
                     "error_deg": float(np.degrees(np.arccos(np.clip(u @ true, -1.0, 1.0)))),
                     "stdev_deg": e["stdev_deg"], "pose_stdev_deg": e["pose_stdev_deg"],
                     "camera_stdev_deg": e.get("camera_stdev_deg"),
                     "normalised": (tangent_error_deg(u, true) / e["stdev_deg"]).tolist()})
    z = np.array([c for r in rows for c in r["normalised"]])
    return {"leds": rows, "rms_normalised": float(np.sqrt(np.mean(z ** 2))) if z.size else None,
            "within_1sd": float(np.mean(np.abs(z) <= 1.0)) if z.size else None, "n": int(z.size)}


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    job = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parents[1] / "configs" / "demo-scan.toml"
    out = coverage(Path(argv[0]), job)
    for r in out["leds"]:
        cam = "-" if r["camera_stdev_deg"] is None else f"{r['camera_stdev_deg']:.4f}"
        print(f"LED {r['led'][0]}/{r['led'][1]:<3} {r['target']:<12} error {r['error_deg']:.4f} deg  sd {r['stdev_deg']:.4f} "
              f"(pose {r['pose_stdev_deg']:.4f}, camera {cam})  error / sd (elevation, azimuth) "
              f"{r['normalised'][0]:+.2f} {r['normalised'][1]:+.2f}")
    print(f"RMS of the normalised components {out['rms_normalised']:.3f}, within one sd {out['within_1sd']:.3f} "
          f"(n = {out['n']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
