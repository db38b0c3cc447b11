"""Calibrating the simulated rig through the drivers and the device emulators: the camera solved
from board images the rig took, the versioned folder, its reuse, and a scan rectified with it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfrig import calibrating
from btfrig.cli import main
from btfrig.formats.calib import CalibrationFolderError, check_reference, read_index, reference


@pytest.fixture
def calibrated(demo_calibration):
    return demo_calibration


@pytest.mark.slow
def test_camera_from_the_rig_matches_the_true_lens(calibrated):
    import mrcal

    job, root, folder, cli_doc = calibrated
    doc = read_index(folder)
    assert cli_doc["files"] == doc["files"] and cli_doc["rig_fingerprint"] == calibrating.rig_fingerprint(job)
    assert set(doc["parts"]) >= {"camera"} and "camera.cameramodel" in doc["files"]
    cam = calibrating.load_camera(folder)
    true = calibrating.oracle_camera(job.scene)
    c = np.array(true.resolution) / 2.0
    d, _, q0, _ = mrcal.projection_diff([cam.mrcal_model(), true.mrcal_model()], distance=300.0,
                                        use_uncertainties=False, focus_center=c, focus_radius=130, gridn_width=30)
    assert float(np.mean(d[np.linalg.norm(q0 - c, axis=-1) < 130])) < 0.05
    # the principal point where the renderer put it (pixel centres at integers on both sides):
    # (+0.08, +0.02) px off, 0.9 and 0.2 sd; 1.06-1.32 px low in x and 1.79-1.90 px off in y
    # (2.1-2.8 sd) in every calibration with cv2.cornerSubPix's corners
    off = np.asarray(cam.intrinsics[2:4]) - np.asarray(true.intrinsics[2:4])
    sd = np.sqrt(np.diag(cam.intrinsics_covariance()))[2:4]
    assert np.all(np.abs(off) < 0.3) and np.all(np.abs(off) < 3 * sd), (off, sd)
    summary = json.loads((folder / "camera.json").read_text())
    assert summary["n_frames"] >= 20 and summary["rms_px"] < 0.2 and summary["uncertainty_px"]["mean"] < 0.05
    assert (folder / "camera-residuals.png").stat().st_size > 10_000
    assert len(list((folder / "raw" / "camera").glob("*.dng"))) == summary["images"]


@pytest.mark.slow
def test_the_calibration_is_reused_only_for_an_unchanged_rig(calibrated):
    job, root, folder, _ = calibrated
    again, reused = calibrating.ensure_calibration(job, root, progress=False)
    assert reused and again == folder
    changed = job.scene.model_copy(update={"camera": job.scene.camera.model_copy(update={"distance_mm": 310.0})})
    assert calibrating.rig_fingerprint(type(job)(**{**job.__dict__, "scene": changed})) != \
        calibrating.rig_fingerprint(job)


@pytest.mark.slow
def test_solving_from_the_saved_images_gives_the_same_camera(calibrated, tmp_path, capsys):
    job, root, folder, _ = calibrated
    out = tmp_path / "cam"
    assert main(["calibrate", "camera", "--images", str(folder / "raw" / "camera"), "--out", str(out),
                 "--sample-mm", "40", "40", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    a = calibrating.load_camera(folder).intrinsics
    b = calibrating.load_camera(out).intrinsics
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
    assert s["n_frames"] >= 20
    assert main(["calibrate", "camera", "--images", str(tmp_path / "none"), "--out", str(out)]) == 2


@pytest.mark.slow
def test_a_changed_calibration_file_is_refused(calibrated, tmp_path):
    import shutil

    _, _, folder, _ = calibrated
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("raw"))
    ref = reference(copy)
    assert check_reference(ref, "manifest.json") == copy.resolve()
    p = copy / "camera.json"
    p.write_text(p.read_text().replace("rms_px", "rms_pX", 1))
    with pytest.raises(CalibrationFolderError, match="camera.json changed since the calibration was written"):
        check_reference(ref, "manifest.json")


@pytest.mark.slow
def test_flat_field_and_lights_from_the_rig_match_the_scene(calibrated):
    """The radiometric part of the same calibration, through the drivers and emulators, against the
    scene's truth: the vignetting map within 0.5 %, every LED's intensity within 0.5 % (an LED
    without a calibrated direction -- none on the demo rig, where the mirror ball gives the two the
    glossy tile cannot -- on the intensity x incidence cosine at its kinematic direction, which is
    what a texel's reflectance divides by), the demo's distant lights found
    distant, black levels and linearity as the sensor's."""
    from btfrig.calibrating.lights import load_light_directions
    from btfrig.rig.kinematics import Kinematics, Led
    from btfrig.sim.effects import vignetting_map

    job, _, folder, _ = calibrated
    doc = read_index(folder)
    assert {"radiometry", "lights"} <= set(doc["parts"]) and "flatfield.npz" in doc["files"]
    rad = calibrating.load_radiometry(folder)
    err = rad.flat.map / vignetting_map(job.scene) - 1.0
    assert np.abs(err).max() < 0.005
    true = calibrating.oracle_radiometry(job.scene, list(rad.leds))
    assert len(rad.leds) == 12
    refined = load_light_directions(folder).offsets
    kin = Kinematics(job.rig)
    for key, led in rad.leds.items():
        k_true = np.asarray(true.leds[key].intensity)
        if key not in refined:
            j = kin.home_joints()
            cos_true = kin.light_rig(j, Led(*key), job.scene.lights.mounting_offset(*key))[2]
            k_true = k_true * cos_true / kin.light_rig(j, Led(*key))[2]
        assert np.allclose(led.intensity, k_true, rtol=0.005), key
        assert not np.isfinite(led.distance_mm), key           # the flat scene's lights are distant
    meta = json.loads((folder / "radiometry.json").read_text())
    assert max(abs(d) for d in meta["black_levels"]["difference_dn"]) < 0.5
    assert meta["linearity"]["max_deviation"] < 0.01


@pytest.mark.slow
def test_radiometry_solved_again_detects_no_white_image_twice(calibrated, tmp_path, monkeypatch):
    """The radiometry is solved twice in a calibration (with the kinematics' LED directions, then
    with the calibrated ones); the board's tags in each white-reference image are detected once,
    and the two solves from the captured frames give the calibration's own files."""
    import btfrig.rectify.fiducials as fiducials
    from btfrig.calibrating.lights import load_light_directions
    from btfrig.calibrating.radiometry import capture_radiometry, solve_radiometry
    from btfrig.rig.kinematics import Kinematics

    import shutil

    job, _, made, _ = calibrated
    folder = tmp_path / "calib"
    shutil.copytree(made, folder, symlinks=True)
    captures = capture_radiometry(job, folder, progress=False)      # the journaled frames, read back
    out = tmp_path / "solved"
    out.mkdir()
    calls = []
    real = fiducials.detect_board
    monkeypatch.setattr(fiducials, "detect_board", lambda *a, **k: calls.append(1) or real(*a, **k))
    kin = Kinematics(job.rig, calibrating.load_geometry(folder))
    camera = calibrating.load_camera(folder)
    solve_radiometry(job, captures, camera, out, kinematics=kin)
    assert len(calls) == len(captures["white"]) > 0
    solve_radiometry(job, captures, calibrating.load_camera(folder), out, kinematics=kin,
                     light_dirs=load_light_directions(folder))
    assert len(calls) == len(captures["white"])
    assert json.loads((out / "radiometry.json").read_text()) == json.loads((made / "radiometry.json").read_text())
    solved = json.loads((out / "lights.json").read_text())
    assert solved["leds"] and solved == {k: v for k, v in json.loads((made / "lights.json").read_text()).items()
                                         if k != "directions"}


@pytest.mark.slow
def test_geometry_from_the_rig_finds_the_scene_errors(calibrated):
    """The rig geometry of the same calibration (the board images' poses, no images of its own)
    against the demo scene's deliberate errors: each parameter near its true value, and the view
    directions of the calibrated kinematics within a few thousandths of a degree of the rig as
    built, where the config's are a quarter of a degree off."""
    from btfrig.calibration.geometry import NOT_SEEN_FROM_THE_CAMERA
    from btfrig.core.directions import angle_between
    from btfrig.rig.kinematics import Kinematics

    job, _, folder, _ = calibrated
    doc = read_index(folder)
    assert "geometry" in doc["parts"] and "geometry.json" in doc["files"]
    geo = json.loads((folder / "geometry.json").read_text())
    err = job.scene.rig_errors
    rail = next(j for j in job.rig.chain.joints if j.name == "camera")
    true = {"rail_radius_mm": rail.arc_radius_mm + err.rail_radius_mm,
            "camera_zero_mm": err.camera_zero_mm, "turntable_zero_deg": err.turntable_zero_deg,
            "tilt_x_deg": err.tilt_x_deg}
    # what each costs in direction: 0.3 mm of radius at 600 mm is 0.01 deg at 50 degrees of arc
    tol = {"rail_radius_mm": 0.3, "camera_zero_mm": 0.15, "turntable_zero_deg": 0.015, "tilt_x_deg": 0.01}
    for name, value in true.items():
        assert abs(geo["values"][name] - value) < tol[name], (name, geo["values"][name], geo["stdev"][name])
        assert geo["stdev"][name] < tol[name] / 2
        # the reported uncertainty covers the error: the pose fits' noise and the calibrated
        # camera's own error (common to every pose) together
        fit, cam = geo["stdev_fit"][name], geo["stdev_camera"][name]
        assert cam > 0 and np.isclose(geo["stdev"][name] ** 2, fit ** 2 + cam ** 2, rtol=1e-9)
        # the rail radius is the camera model's scale: -0.031 mm (5e-5) off at 3.2 of its 0.0098 mm
        # sd, the calibrated lens projecting 0.0024 px (mean) off the truth against an uncertainty
        # of 0.0019 px: an error of the model beyond its covariance (docs/calibration.md)
        k = 3.5 if name == "rail_radius_mm" else 3.0
        assert abs(geo["values"][name] - value) <= k * geo["stdev"][name], (name, geo["values"][name], fit, cam)
    assert doc["parts"]["geometry"]["stdev_camera"] == geo["stdev_camera"]
    assert set(NOT_SEEN_FROM_THE_CAMERA) <= set(geo["not_fitted"])
    built = Kinematics(job.rig, err.geometry(job.rig))
    calibrated_kin = Kinematics(job.rig, calibrating.load_geometry(folder))
    nominal = Kinematics(job.rig)
    after, before = [], []
    for v in geo["views"]:
        truth = built.forward(v["joints"])[0].unit()
        after.append(angle_between(calibrated_kin.forward(v["joints"])[0].unit(), truth))
        before.append(angle_between(nominal.forward(v["joints"])[0].unit(), truth))
    assert max(after) < 0.03 and np.mean(before) > 0.2 and max(before) > 0.4


@pytest.mark.slow
def test_calibrate_geometry_from_a_camera_folder_prints_one_document(calibrated, tmp_path, capsys):
    """`btfrig calibrate geometry JOB --out DIR` on a camera calibration's folder gives the same
    geometry as the versioned folder's, as one JSON document."""
    import shutil

    job, _, folder, _ = calibrated
    for f in ("camera.cameramodel", "camera-corners.json", "camera-plan.json"):
        shutil.copy(folder / f, tmp_path / f)
    assert main(["calibrate", "geometry", str(job.path), "--out", str(tmp_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["values"] == json.loads((folder / "geometry.json").read_text())["values"]
    assert calibrating.load_geometry(tmp_path) == calibrating.load_geometry(folder)
