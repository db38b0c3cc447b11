"""The chain geometry calibration end to end on the simulated device rig: a Bonn03-like rig
(configs/bonn03-rig.toml) whose simulated truth has deliberate errors (its tilt and yaw zeros off,
the tilt axis and the spin axis tipped, the spin stage 1 mm taller) photographs the ChArUco board through the drivers and the
device emulators (`btfrig calibrate camera`); `btfrig calibrate geometry` solves the chain from
those images' board poses, recovers each error within three standard deviations, and the
calibrated chain aims within 0.05 deg of where the rig as built looks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT

ERRORS = {"tilt.zero": 0.5, "yaw.zero": -0.5, "tilt.tip_z_deg": 0.6, "spin.tip_x_deg": 0.4, "camera.zero": 8.0,
          "spin.z_mm": 1.0}          # the last a link's length: the spin stage's top 1 mm higher


def _job(tmp_path):
    """The demo's scene (its camera, lens, sensor and board) on the Bonn03-like rig, its rig
    errors those of :data:`ERRORS`."""
    text = (ROOT / "configs" / "scenes" / "flat.toml").read_text()
    text = text[:text.index("[rig_errors]")]
    text += "[rig_errors.chain]\n" + "".join(f'"{k}" = {v}\n' for k, v in ERRORS.items())
    (tmp_path / "scene.toml").write_text(text)
    job = tmp_path / "job.toml"
    job.write_text(f'rig = "{ROOT / "configs" / "bonn03-rig.toml"}"\n'
                   f'schedule = "{ROOT / "configs" / "schedules" / "demo-9x9.toml"}"\n'
                   'scene = "scene.toml"\n\n[executor]\nretries = 0\nmin_free_mb = 1\ntime_scale = 200.0\n')
    return job


@pytest.mark.slow
def test_a_bonn03_chain_is_calibrated_from_the_board_images_it_took(tmp_path, capsys):
    from btfrig import calibrating
    from btfrig.calibration.chain_geometry import aim_error_deg
    from btfrig.cli import main
    from btfrig.job import load_job
    from btfrig.rig.chain import Chain
    from btfrig.rig.chain_geometry import perturbed_chain
    from btfrig.rig.kinematics import Kinematics
    from btfrig.sim.camera import truth_kinematics

    job_path = _job(tmp_path)
    out = tmp_path / "cal"
    assert main(["calibrate", "camera", str(job_path), "--out", str(out), "--quiet", "--json"]) == 0
    capsys.readouterr()
    assert main(["calibrate", "geometry", str(job_path), "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["kind"] == "chain" and doc["n_views"] >= 20
    for name, value in ERRORS.items():
        assert name in doc["stdev"], (name, doc["not_fitted"].get(name))
        err = doc["values"][name] - value
        assert abs(err) <= 3.0 * doc["stdev"][name], (name, doc["values"][name], doc["stdev"][name])
    job = load_job(job_path)
    nominal = Chain(job.rig.chain)
    # the rig as the simulated camera built it: the errors, and its camera at the scene's 300 mm
    # (the chain's rail puts it at 1000 mm), where a link's error turns the view by what it does
    truth = truth_kinematics(job.scene, Kinematics(job.rig)).chain
    Q0 = np.array([[p["joints"][n] for n in nominal.names] for p in
                   json.loads((out / "camera-plan.json").read_text())["poses"]])
    assert aim_error_deg(truth, perturbed_chain(nominal, ERRORS), Q0).max() > 0.01   # the link seen from 300 mm
    g = calibrating.load_geometry(out)
    calibrated = Chain(g.apply(job.rig.chain))
    # the calibrated chain is written out in the rig file's form, and reads back as that chain
    from btfrig.rig.chain import ChainSpec

    written = Chain(ChainSpec.model_validate(doc["calibrated_chain"]))
    assert aim_error_deg(calibrated, written, Q0).max() < 1e-9
    # the captured poses and fresh joint rows across the joints' ranges the captures spanned
    plan = json.loads((out / "camera-plan.json").read_text())
    Q = np.array([[p["joints"][n] for n in nominal.names] for p in plan["poses"]])
    rng = np.random.default_rng(0)
    fresh = Q[rng.integers(0, len(Q), 200)] + rng.normal(0.0, [20.0, 5.0, 20.0, 5.0], (200, 4))
    for rows in (Q, fresh):
        assert aim_error_deg(truth, calibrated, rows).max() <= 0.05
        assert aim_error_deg(truth, nominal, rows).max() > 0.3
    per = doc["residual_per_joint"]
    assert all(per["after"][j] < per["before"][j] for j in per["before"])
