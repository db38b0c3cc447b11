"""The lights of the demo rig's calibration (the session's, through the drivers and device
emulators) against the simulator's truth: the LED directions found from the glossy tile's and the
mirror ball's highlights, and a white reference scanned on the rig and rectified with the calibration reading
back as its albedo, image by image at the true light directions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfrig.core.directions import Direction, angle_between


def tangent_error_deg(u: np.ndarray, true: np.ndarray) -> np.ndarray:
    """The error of unit ``u`` against ``true`` along ``u``'s elevation and azimuth (degrees)."""
    th, ph = np.arccos(np.clip(u[2], -1.0, 1.0)), np.arctan2(u[1], u[0])
    e_el = np.array([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)])
    e_az = np.array([-np.sin(ph), np.cos(ph), 0.0])
    return np.degrees([(u - true) @ e_el, (u - true) @ e_az])


@pytest.mark.slow
def test_every_led_direction_is_found_within_a_tenth_of_a_degree(demo_calibration):
    """All 12 LEDs of the demo arc against their true mounting: 10 from the glossy tile, the zenith
    LED (the camera cannot stand opposite it: its tile highlight falls off the tile) and the
    82.5 deg LED (grazing on the tile) from the mirror ball. Each within 0.1 deg, each reported
    uncertainty covering its error (error / sd <= 3), the kinematics alone > 0.25 deg off."""
    from btfrig.rig.kinematics import Kinematics, Led

    job, _, folder, _ = demo_calibration
    doc = json.loads((folder / "lights.json").read_text())["directions"]
    kin = Kinematics(job.rig, job.scene.rig_errors.geometry(job.rig))     # the rig as built
    refined = {tuple(e["led"]): e for e in doc["leds"]}
    assert set(refined) == {(0, i) for i in range(12)} and doc["refused"] == []
    normalised = {}
    for key, e in refined.items():
        j = e["joints"]
        true = kin.sample_rotation(j).T @ kin.light_rig(j, Led(*key), job.scene.lights.mounting_offset(*key))
        err = angle_between(np.array(e["direction"]), true)
        assert err < 0.1, key
        assert angle_between(np.array(e["nominal"]), true) > 0.25, key     # what the kinematics alone gets
        assert 0 < e["stdev_deg"] < 0.1 and err <= 3 * e["stdev_deg"], (key, err, e["stdev_deg"])
        assert e["elevation_offset_deg"] == pytest.approx(job.scene.lights.mounting_offset(*key)[0], abs=0.1)
        normalised[key] = tangent_error_deg(np.array(e["direction"]), true) / e["stdev_deg"]
    # the reported sd is per axis (the scan's light covariance is sd^2 (I - u u^T)): the error's
    # elevation and azimuth components over it, RMS about 1 (0.85-0.99 over four draws of the
    # scene's noise; 0.46 when the camera model's part entered as a pose error)
    tile = np.concatenate([c for k, c in normalised.items() if refined[k].get("target") != "mirror ball"])
    assert 0.55 < np.sqrt(np.mean(tile ** 2)) < 1.5, normalised
    ball = {k for k, e in refined.items() if e.get("target") == "mirror ball"}
    assert ball == {(0, 0), (0, 11)}
    # the tile's refusals stay, with their reasons, in the notes of the LEDs the ball measured
    notes = {k: " ".join(refined[k]["notes"]) for k in ball}
    assert "glossy tile: LED 0/0" in notes[(0, 0)] and "falls off the target" in notes[(0, 0)]
    assert "glossy tile: LED 0/11" in notes[(0, 11)] and "near grazing" in notes[(0, 11)]
    # where the ball came to rest, found from the tile's LEDs
    (placed,) = doc["mirror_ball"]["poses"]
    assert np.hypot(*(np.array(placed["centre_mm"]) - job.scene.placement.mirror_ball_mm)) < 0.01
    from btfrig.calibrating.lights import load_light_directions

    assert set(load_light_directions(folder).offsets) == set(refined)


@pytest.fixture(scope="module")
def white_scan(demo_calibration, tmp_path_factory):
    """A white reference (albedo 0.95) scanned on the demo rig, a view at 40 degrees x 3 lights
    (the LEDs at 7.5, 30 and 60 degrees), rectified with the session's calibration."""
    from btfrig import processing
    from btfrig import scanning
    from btfrig.acquisition.schedule import Schedule
    from btfrig.core.targets import WhiteTarget

    job, _, folder, _ = demo_calibration
    scene = job.scene.for_target(WhiteTarget(albedo=0.95)).model_copy(update={"name": "white-reference"})
    schedule = Schedule.model_validate({
        "name": "white-1x3", "views": {"kind": "rings", "theta_deg": [40.0], "n_phi": [1]},
        "lights": {"kind": "rings", "theta_deg": [7.5, 30.0, 60.0], "n_phi": [1, 1, 1], "phi0_deg": 135.0},
        "exposure": {"bracket_s": [0.16]}, "output": {"resolution_px": 16, "dtype": "float32"}})
    wjob = type(job)(**{**job.__dict__, "scene": scene, "schedule": schedule})
    scan = scanning.create_scan_from_job(tmp_path_factory.mktemp("white") / "scan", wjob, calib=folder)
    scanning.scan(scan, progress=False)
    processing.rectify(scan, progress=False)
    return scan


@pytest.mark.slow
def test_a_white_reference_scanned_on_the_rig_reads_its_albedo(white_scan):
    from btfrig.formats.btfzarr import open_btf

    data = open_btf(white_scan.btf_path)
    assert data.attrs["units"] == "reflectance" and data.attrs["light_directions"] == "calibrated"
    means = np.array([[float(np.mean(data.btf[v, l][data.valid[v, l]])) for l in range(data.btf.shape[1])]
                      for v in range(data.btf.shape[0])])
    assert np.all(np.abs(means / 0.95 - 1.0) < 0.01), means


@pytest.mark.slow
def test_every_image_records_its_true_light_direction(white_scan):
    import zarr

    from btfrig.sim.truth import image_poses

    root = zarr.open_group(str(white_scan.btf_path), mode="r")
    act = np.asarray(root["light_dirs_actual"][...], float)
    caps = [json.loads(s) for s in (white_scan.root / "truth" / "captures.jsonl").read_text().splitlines() if s]
    recs = {(int(r.view_index), int(r.light_index)): r for r in white_scan.read_journal().records.values()}
    reported = []
    for p in image_poses(caps):
        v, l = p["view_index"], p["light_index"]
        true = Direction(*p["true_lights"][0][:2]).unit()
        calibrated = angle_between(Direction(*act[v, l]).unit(), true)
        assert calibrated < 0.1, (v, l)
        # the rig's own report (its kinematics) is off by the LED's mounting error and the rig's
        # geometry, which partly cancel at some poses (which depends on the planned joints)
        reported.append(angle_between(Direction(*recs[(v, l)].light_actual).unit(), true))
        assert reported[-1] > calibrated + 0.05, (v, l)
    assert max(reported) > 0.25


def test_the_fingerprint_is_the_rigs_not_the_samples():
    """The fabric scene is the flat scene's rig with another sample: it reuses its calibration; an
    LED mounted elsewhere is another rig. Taking the fingerprint warns of nothing."""
    import warnings

    from btfrig.calibrating.rig import rig_fingerprint
    from btfrig.core.resources import config_path
    from btfrig.job import load_job
    from btfrig.sim.scene import LedMounting, load_scene

    job = load_job(config_path("demo-scan.toml"))
    fabric = type(job)(**{**job.__dict__, "scene": load_scene(config_path("scenes/fabric.toml"))})
    lights = job.scene.lights.model_copy(update={"mounting": [LedMounting(arc=0, elevation_deg=(0.1,))]})
    moved = type(job)(**{**job.__dict__, "scene": job.scene.model_copy(update={"lights": lights})})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert rig_fingerprint(fabric) == rig_fingerprint(job)
        assert rig_fingerprint(moved) != rig_fingerprint(job)
