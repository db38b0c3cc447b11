import numpy as np
import pytest
from btfrig.acquisition.schedule import Schedule
from btfrig.sim.scene import Scene

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


@pytest.fixture
def small_scene() -> Scene:
    """A quick scene: 240 x 240 px camera, the standard board seen from 600 mm."""
    return Scene.model_validate({
        "name": "test-small", "seed": 3,
        "effects": ["specular", "sensor_noise", "saturation"],
        "sample": {"size_mm": [40.0, 40.0], "material": {
            "specular": 0.15, "roughness": 0.3,
            "diffuse": {"kind": "blobs", "base": [0.6, 0.45, 0.3], "alt": [0.2, 0.3, 0.5], "scale_mm": 6.0}}},
        "camera": {"resolution": [240, 240], "focal_px": 1400.0, "distance_mm": 600.0},
    })


@pytest.fixture
def small_schedule() -> Schedule:
    return Schedule.model_validate({
        "name": "test-3x3",
        "views": {"kind": "rings", "theta_deg": [0.0, 40.0], "n_phi": [1, 2]},
        "lights": {"kind": "rings", "theta_deg": [7.5, 45.0], "n_phi": [1, 2], "phi0_deg": 30.0},
        "exposure": {"bracket_s": [0.01, 0.04, 0.16]},
        "output": {"resolution_px": 16, "dtype": "float32"},
    })


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def demo_calibration(tmp_path_factory):
    """One calibration of the demo job's simulated rig for the whole session, made by
    ``btfrig calibrate rig JOB --out ROOT --json`` (the demo reuses it: the rig is unchanged):
    (job, calibration root, folder, the command's JSON document)."""
    import contextlib
    import io
    import json
    from pathlib import Path

    from btfrig.cli import main
    from btfrig.job import load_job

    job_path = ROOT / "configs" / "demo-scan.toml"
    root = tmp_path_factory.mktemp("calib")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["calibrate", "rig", str(job_path), "--out", str(root), "--json"]) == 0
    doc = json.loads(out.getvalue())          # the whole of stdout is one document
    return load_job(job_path), root, Path(doc["folder"]), doc
