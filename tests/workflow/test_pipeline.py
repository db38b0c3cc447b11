"""The whole path on the simulated rig, for real: render -> DNG -> rawpy -> HDR EXR -> AprilTag
rectification -> btf.zarr, read back and compared with the simulator's ground truth; the journal's
checksums; resume after lost and corrupted files gives a bit-identical dataset."""

import json

import numpy as np
import pytest
from btfrig.acquisition.executor import completed_steps
from btfrig.models import pca_rf
from btfrig.models.metrics import mae_lab

from btfrig import demo
from btfrig import processing
from btfrig import scanning
from btfrig.cli import main
from btfrig.core.directions import Direction, angle_between
from btfrig.core.io import read_exr, sha256_file
from btfrig.formats.scan import ScanFolder
from btfrig.formats.btfzarr import open_btf
from conftest import oracle_scan


@pytest.fixture
def captured(tmp_path, small_scene, small_schedule):
    folder = oracle_scan(tmp_path / "scan", small_schedule, small_scene)
    summary = scanning.scan(folder, progress=False)
    return folder, summary


def test_scan_writes_complete_journaled_files(captured):
    folder, summary = captured
    assert summary.steps_captured == 9 and summary.frames == 27
    man = folder.manifest()
    assert man.format == "btfrig-scan" and man.version == 1
    assert man.software["numpy"] and man.scene["name"] == "test-small"
    recs = folder.read_journal().records
    assert sorted(recs) == list(range(9))
    for rec in recs.values():
        assert len(rec.files) == 4           # 3 DNG + 1 EXR
        for f in rec.files:
            assert sha256_file(folder.root / f.path) == f.sha256
        assert rec.t_end >= rec.t_start
    rgb, valid = read_exr(folder.hdr_path(1, 2))
    assert rgb.shape == (240, 240, 3) and rgb.dtype == np.float32
    assert valid.mean() > 0.99 and np.all(np.isfinite(rgb))
    assert not list(folder.root.rglob(".*tmp*"))    # no temp files left behind


def test_rectified_btf_matches_ground_truth(captured):
    folder, _ = captured
    rect = processing.rectify(folder, progress=False)
    scanning.write_sim_truth(folder)
    assert all(v.n_tag_ids == 8 for v in rect.states)
    assert max(v.rms_px for v in rect.states) < 0.5
    meas = open_btf(folder.btf_path)
    truth = open_btf(folder.root / "truth" / "btf.zarr")
    assert meas.btf.shape == truth.btf.shape == (3, 3, 16, 16, 3)
    assert np.allclose(meas.view_dirs, truth.view_dirs)
    assert meas.pixel_pitch_mm == pytest.approx(40.0 / 16)
    # every texel valid but the outer ring, whose camera pixels mix sample and board
    assert meas.valid[:, :, 1:-1, 1:-1].all() and not meas.valid[:, :, 0].any() and not meas.valid[:, :, :, -1].any()
    ratio = meas.btf.mean(axis=(2, 3, 4)) / truth.btf.mean(axis=(2, 3, 4))
    assert np.all(np.abs(ratio - 1) < 0.03), ratio
    assert mae_lab(truth.btf, meas.btf) < 2.0
    # The registration recovers the view direction from the tags alone.
    measured = open_btf(folder.btf_path, load=False)
    import zarr

    vdm = np.asarray(zarr.open_group(str(folder.btf_path), mode="r")["view_dirs_measured"][...])
    # PnP from 8 tags of ~23 px: about 0.3 deg at the pole, 0.1 deg at 40 deg (measured)
    assert np.all(np.abs(vdm[:, 0] - measured.view_dirs[:, 0]) < 0.5)


def test_resume_recaptures_only_missing_or_corrupt_and_is_identical(captured):
    folder, _ = captured
    before = {r.step: r for r in folder.read_journal().records.values()}
    # Lose one file, corrupt another, and cut the journal's last record in half (power loss).
    (folder.root / before[2].files[0].path).unlink()
    p = folder.root / before[5].files[3].path
    p.write_bytes(p.read_bytes()[:-7] + b"garbage")
    data = folder.journal_path.read_bytes()
    last = data.rstrip(b"\n").rfind(b"\n")
    folder.journal_path.write_bytes(data[: last + 1] + data[last + 1: last + 40])
    done, problems = completed_steps(folder)
    assert done == set(range(9)) - {2, 5, 8}
    assert any("step 2" in p and "missing" in p for p in problems)
    assert any("step 5" in p and "checksum" in p for p in problems)
    assert any("incomplete" in p for p in problems)
    summary = scanning.scan(folder, progress=False)
    assert summary.steps_done_before == 6
    assert summary.steps_captured + summary.steps_recaptured == 3
    after = folder.read_journal().records
    assert sorted(after) == list(range(9))
    for i in range(9):
        assert [f.sha256 for f in after[i].files] == [f.sha256 for f in before[i].files], i


def test_status_and_resume_cli(captured, capsys):
    folder, _ = captured
    assert main(["status", str(folder.root), "--json", "--verify"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["steps_done"] == 9 and st["complete"] and st["problems"] == []
    rec = folder.read_journal().records[4]
    (folder.root / rec.files[1].path).unlink()
    assert main(["status", str(folder.root), "--verify"]) == 3
    assert "missing" in capsys.readouterr().out
    assert main(["scan", "--resume", str(folder.root), "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps_recaptured"] == 1


def test_new_scan_refuses_existing_folder(captured, small_scene, small_schedule):
    folder, _ = captured
    from btfrig.formats.scan import ScanFolderError

    with pytest.raises(ScanFolderError, match="already exists"):
        oracle_scan(folder.root, small_schedule, small_scene)


def test_fit_and_report_on_a_scan(captured):
    folder, _ = captured
    processing.rectify(folder, progress=False)
    scanning.write_sim_truth(folder)
    model, info = processing.fit_pca_rf(folder, 2)
    res = processing.report(folder, model, info)
    assert (folder.root / "report" / "figure.png").stat().st_size > 10_000
    assert (folder.root / "report" / "mae_per_view.png").exists()
    assert 0 < res["mae_lab_model_vs_measured"] < 5
    reloaded = pca_rf.load(folder.root / "models" / "pca-rf")
    assert np.allclose(reloaded.reconstruct(), model.reconstruct(), atol=1e-5)
    data = open_btf(folder.btf_path)
    # rectified with the (oracle) radiometry: reflectance, so the Lab white is the perfect white
    assert data.reflectance and res["white"] == 1.0
    assert res["mae_lab_model_vs_measured"] == pytest.approx(
        mae_lab(data.btf, model.reconstruct(), 1.0, valid=data.valid), rel=1e-6)


@pytest.mark.slow
def test_scan_through_drivers_and_emulators(tmp_path, small_scene, small_schedule):
    """The same scan through the GRBL, DYNAMIXEL and light-controller drivers talking to their
    emulators on ptys; the simulated camera renders from the emulated axis positions."""
    from btfrig.acquisition.executor import run_steps
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.kinematics import Kinematics

    cfg = load_rig_config(demo.DEMO_RIG)
    folder = oracle_scan(tmp_path / "dev", small_schedule, small_scene, rig=cfg)
    steps, sch = scanning.steps_of(folder)
    with scanning.open_rig(folder) as rig:
        rig.connect()
        rig.home()
        summary = run_steps(rig, folder, steps, list(sch.exposure.bracket_s))
        emulated = rig.camera.emulated
        assert emulated.lit() == {}                   # every light off after the scan
        joints = emulated.joint_positions()
        rig.close()
    assert summary.steps_captured == 9
    kin = Kinematics(cfg)
    for rec in folder.read_journal().records.values():
        led = kin.inverse(Direction(*rec.view), Direction(*rec.light)).led
        view, light = kin.forward(rec.axes, led)
        assert abs(view.theta_deg - rec.view[0]) < 0.1 and abs(light.theta_deg - rec.light[0]) < 0.1
    assert set(joints) >= {"camera", "turntable", "arc"}
    for rec in folder.read_journal().records.values():
        # the LED's direction at the measured pose: within the rig's LED tolerance of the nominal
        ang = np.degrees(np.arccos(np.clip(Direction(*rec.light_actual).unit() @ Direction(*rec.light).unit(), -1, 1)))
        assert ang <= cfg.chain.limits.light_tolerance_deg + 1e-6
        assert abs(rec.view_actual[0] - rec.view[0]) < 0.1
    rect = processing.rectify(folder, progress=False)
    scanning.write_sim_truth(folder)
    meas = open_btf(folder.btf_path).btf
    truth = open_btf(folder.root / "truth" / "btf.zarr").btf
    assert all(v.n_tag_ids == 8 for v in rect.states)
    ratio = meas.mean(axis=(2, 3, 4)) / truth.mean(axis=(2, 3, 4))
    assert np.all(np.abs(ratio - 1) < 0.03), ratio
    import zarr

    act = np.asarray(zarr.open_group(str(folder.btf_path), mode="r")["light_dirs_actual"][...])
    assert np.all(np.isfinite(act)) and np.allclose(act[..., 0], open_btf(folder.btf_path).light_dirs[None, :, 0], atol=4.0)


@pytest.mark.slow
def test_process_cpu_counts_a_live_child():
    """A stage's CPU counts the child processes still running (the demo's GL worker and device
    emulators run from their stage to the end of the demo), not only the waited-for ones."""
    import subprocess
    import sys

    burn = ("import sys, time\nt = time.process_time()\nwhile time.process_time() - t < 0.3:\n    pass\n"
            "sys.stdout.write('x')\nsys.stdout.flush()\ntime.sleep(60)\n")
    c0 = demo.process_cpu_s()
    child = subprocess.Popen([sys.executable, "-c", burn], stdout=subprocess.PIPE)
    try:
        assert child.stdout.read(1) == b"x"          # its 0.3 s of CPU spent, still running
        # (the kernel counts a process's CPU in clock ticks, 10 ms: each of the two reads may be a tick low)
        assert demo.process_cpu_s() - c0 >= 0.3 - 0.02
    finally:
        child.kill()
        child.wait()
        child.stdout.close()


@pytest.mark.slow
def test_demo_end_to_end(demo_run, demo_calibration):
    out, res = demo_run                  # `btfrig demo --json`: its JSON document alone on stdout
    _, root, folder, _ = demo_calibration
    # the demo rectifies with the calibration of its (unchanged) rig, not with the scene's truth
    assert res["calibration"] == {"path": str(folder.resolve()), "reused": True}
    man_folder = ScanFolder(out)
    man = man_folder.manifest()
    assert man.calibration.path == str(folder.resolve()) and man.calibration.oracle is None
    assert open_btf(out / "btf.zarr").attrs["camera_model"]["source"].endswith("camera.cameramodel")
    data = open_btf(out / "btf.zarr")
    assert data.btf.shape == (9, 9, 64, 64, 3)
    # flat field and lights from the same calibration: the BTF is a reflectance, like the truth
    assert data.reflectance and data.attrs["radiometry"] == str(folder.resolve())
    assert res["white_is"].startswith("perfect diffuse white")
    assert res["steps"] == 81 and res["frames"] == 243
    assert res["rig"] == "devices"
    # every stage's CPU time (this process and its children) beside its wall time
    # (a stage that does next to nothing, the reused calibration's, can take less than a clock tick)
    assert set(res["cpu_s"]) == set(res["timings_s"]) and all(v >= 0 for v in res["cpu_s"].values())
    assert res["cpu_s"]["scan_s"] > res["cpu_s"]["fit_s"] and res["cpu_s"]["rectify_s"] > 0.5
    # the 85 mm short side of the frame cuts the corner tags when the turntable turns the board by
    # 45 degrees at the pole (the 7.5-degree light at azimuth 45): 6 of the 8 remain
    assert res["registration_tags_min"] >= 6
    assert res["mae_lab_measured_vs_truth"] < 2.5
    # like with like (the truth at each texel's own directions, on the same reflectance scale) is
    # closer than the nominal-direction truth
    assert res["mae_lab_measured_vs_truth_texel_dirs"] < min(1.0, res["mae_lab_measured_vs_truth"])
    assert res["mae_lab_model_vs_measured"] < 1.0
    # the rig as built is not its config (the scene's rig_errors): each image's view and light
    # directions in the BTF are the calibrated kinematics' at its measured joints, within 0.1 deg
    # of the simulator's truth; what the rig reported from its config is a quarter of a degree off
    truth = {r["file"]: r for r in map(json.loads, (out / "truth" / "captures.jsonl").read_text().splitlines())}
    import zarr

    store = zarr.open_group(str(out / "btf.zarr"), mode="r")
    va, la = np.asarray(store["view_dirs_actual"][...]), np.asarray(store["light_dirs_actual"][...])
    err = {"view": [], "light": [], "view reported": [], "light reported": []}
    for rec in man_folder.read_journal().records.values():
        t = truth[next(f.path for f in rec.files if f.path.startswith("raw/")).split("/")[-1]]
        tv, tl = Direction(*t["true_view"]).unit(), Direction(*t["true_lights"][0][:2]).unit()
        err["view"].append(angle_between(Direction(*va[rec.view_index, rec.light_index]).unit(), tv))
        err["light"].append(angle_between(Direction(*la[rec.view_index, rec.light_index]).unit(), tl))
        err["view reported"].append(angle_between(Direction(*rec.view_actual).unit(), tv))
        err["light reported"].append(angle_between(Direction(*rec.light_actual).unit(), tl))
    assert max(err["view"]) < 0.1 and max(err["light"]) < 0.1, {k: max(v) for k, v in err.items()}
    assert np.mean(err["view reported"]) > 0.15 and np.mean(err["light reported"]) > 0.15
    for f in res["figures"]:
        assert (out / "report" / f.split("/")[-1]).exists()
    # Running it again into the same folder is refused without --force.
    assert main(["demo", "--out", str(out), "--quiet"]) == 2


def test_auto_exposure_scan(tmp_path, small_scene, small_schedule):
    sch = small_schedule.model_copy(update={"exposure": small_schedule.exposure.model_validate(
        {"mode": "auto", "meter_s": 0.04, "ratio": 4.0, "max_frames": 5})})
    glossy = small_scene.model_copy(update={"sample": small_scene.sample.model_validate(
        {"size_mm": [40.0, 40.0], "material": {"specular": 0.9, "roughness": 0.1}})})
    folder = oracle_scan(tmp_path / "auto", sch, glossy)
    summary = scanning.scan(folder, progress=False)
    recs = folder.read_journal().records
    assert summary.steps_captured == 9
    brackets = {tuple(r.exposures_s) for r in recs.values()}
    assert len(brackets) > 1                       # metered per step, not one fixed bracket
    assert min(min(b) for b in brackets) < 0.04    # a highlight made some step meter shorter
    for r in recs.values():
        assert 0.04 in r.exposures_s and len(r.files) == len(r.exposures_s) + 1
        assert r.valid_fraction > 0.999


def test_sparse_schedule_scan_and_rectify(tmp_path, small_scene, small_schedule):
    from btfrig.formats.btfzarr import BTFFormatError

    sch = small_schedule.model_copy(update={"pairs": [(0, 0), (1, 2), (2, 1), (2, 2)]})
    folder = oracle_scan(tmp_path / "sparse", sch, small_scene)
    assert scanning.scan(folder, progress=False).steps_captured == 4
    processing.rectify(folder, progress=False)
    with pytest.raises(BTFFormatError, match="sparse BTF .4 of 9 images measured"):
        open_btf(folder.btf_path)
    data = open_btf(folder.btf_path, allow_sparse=True)
    assert data.measured.sum() == 4 and data.measured[1, 2] and not data.measured[1, 1]
    assert np.all(np.isfinite(data.btf[data.measured])) and np.all(np.isnan(data.btf[~data.measured]))
