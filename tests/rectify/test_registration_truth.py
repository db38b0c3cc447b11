"""Registration on the device rig (drivers + emulators) against the simulator's truth, image by
image, the view pole included (where the planner turns the turntable between lights)."""

import json

import numpy as np
import pytest
from btfrig.acquisition.schedule import Schedule
from btfrig.rig.config import load_rig_config
from btfrig.sim.scene import Scene

import btfrig.core.board as board
from btfrig import demo
from btfrig import processing
from btfrig import scanning
from btfrig.processing.accuracy import registration_errors
from btfrig.cli import main
from btfrig.core.directions import Direction
from btfrig.formats.btfzarr import open_btf
from conftest import oracle_scan

SCENE = {
    "name": "reg-truth", "seed": 5, "effects": ["sensor_noise", "saturation"],
    "sample": {"size_mm": [40.0, 40.0], "material": {
        "specular": 0.0, "roughness": 0.3,
        "diffuse": {"kind": "blobs", "base": [0.6, 0.45, 0.3], "alt": [0.2, 0.3, 0.5], "scale_mm": 5.0}}},
    "camera": {"resolution": [320, 320], "focal_px": 933.0, "distance_mm": 300.0},
}
SCENE_TOML = """name = "reg-truth"
seed = 5
effects = ["specular"]
[sample]
size_mm = [40.0, 40.0]
[camera]
resolution = [160, 160]
focal_px = 466.0
distance_mm = 300.0
"""
SCHEDULE = {
    "name": "reg-truth",
    "views": {"kind": "list", "directions": [[0.0, 0.0], [45.0, 90.0]]},
    "lights": {"kind": "list", "directions": [[30.0, 45.0], [30.0, 135.0], [60.0, 225.0], [45.0, 315.0]]},
    "exposure": {"bracket_s": [0.01, 0.04, 0.16]},
    "output": {"resolution_px": 16, "dtype": "float32"},
}


@pytest.fixture(scope="module")
def device_scan(tmp_path_factory):
    cfg = load_rig_config(demo.DEMO_RIG)
    folder = oracle_scan(tmp_path_factory.mktemp("reg") / "scan", Schedule.model_validate(SCHEDULE),
                         Scene.model_validate(SCENE), rig=cfg)
    scanning.scan(folder, progress=False)
    scanning.write_sim_truth(folder)
    return folder


@pytest.mark.slow
def test_every_image_registers_against_truth_on_the_device_rig(device_scan):
    folder = device_scan
    truth = json.loads((folder.root / "truth" / "truth.json").read_text())
    # the truth knows every image's pose: at the pole the turntable turned between the lights
    assert len(truth["image_poses"]) == 8
    pole = [np.asarray(p["pose"]["R"]) for p in truth["image_poses"] if p["view_index"] == 0]
    assert max(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))
               for a in pole for b in pole) > 80
    rect = processing.rectify(folder, progress=False)
    assert not rect.failed and not rect.flagged
    assert len([s for s in rect.states if s.view_index == 0]) == 4
    errs = registration_errors(folder)
    assert len(errs) == 8 and {e["view_index"] for e in errs} == {0, 1}
    for e in errs:
        assert e["rms_px"] < 0.05 and e["max_px"] < 0.1, e
    # per-texel directions from the stored pose and LED against the true camera centre and LED
    from btfrig.formats.btfzarr import texel_directions, texel_grid

    grid, _ = texel_grid((40.0, 40.0), 16, 1)
    X = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
    for p in truth["image_poses"]:
        v, l = p["view_index"], p["light_index"]
        view, light = texel_directions(folder.btf_path, v, l, angles=False)
        tv = np.asarray(p["pose"]["center_mm"]) - X
        tv /= np.linalg.norm(tv, axis=-1, keepdims=True)
        err = np.degrees(np.arccos(np.clip((view * tv).sum(-1), -1, 1)))
        assert err.max() < 0.05, (v, l, err.max())
        tl = Direction(*p["true_lights"][0][:2]).unit()
        assert np.degrees(np.arccos(np.clip(light @ tl, -1, 1))).max() < 0.01
        assert np.ptp(np.degrees(np.arccos(view[..., 2]))) > 3 if v == 0 else True   # +-3.8 deg over the sample
    data = open_btf(folder.btf_path)
    ref = open_btf(folder.root / "truth" / "btf.zarr")
    ratio = data.btf.mean(axis=(2, 3, 4)) / ref.btf.mean(axis=(2, 3, 4))
    assert np.all(np.abs(ratio - 1) < 0.03), ratio
    # texel by texel the pole's images agree with the truth, and far better than turned by a
    # multiple of 90 degrees (what one pose for the whole view gave)
    for li in range(4):
        m, t = data.btf[0, li], ref.btf[0, li]
        corr = [float(np.corrcoef(m.ravel(), np.rot90(t, k).ravel())[0, 1]) for k in range(4)]
        print(li, corr)
        assert corr[0] > 0.98 and corr[0] > max(corr[1:]) + 0.1, (li, corr)


@pytest.mark.slow
def test_two_processes_give_the_same_cube_as_one(device_scan, tmp_path):
    from btfrig.rectify.scan import rectify_scan

    one = processing.rectify(device_scan, progress=False, workers=1)
    a = open_btf(device_scan.btf_path).btf
    from btfrig.calibrating import CalibrationSource
    from btfrig.rig.kinematics import Kinematics

    man = scanning.scan_manifest(device_scan)
    source = CalibrationSource.of_manifest(man, str(device_scan.manifest_path))
    images = source.for_images(man, list(device_scan.read_journal().records.values()), 16)
    two = rectify_scan(device_scan, source.camera, man.board, (40.0, 40.0), 16, "float32", out=tmp_path / "two.zarr",
                       workers=2, radiometry=images.radiometry, led_distance_mm=images.led_distance_mm,
                       kinematics=Kinematics(man.rig.config), directions=images.directions)
    assert one.workers == 1 and two.workers == 2
    assert np.array_equal(a, open_btf(tmp_path / "two.zarr").btf)
    assert [s.rt for s in one.states] == [s.rt for s in two.states]
    import zarr

    z1, z2 = (zarr.open_group(str(p), mode="r") for p in (device_scan.btf_path, tmp_path / "two.zarr"))
    for name in ("btf_sd", "view_dir_sd_deg", "light_dir_sd_deg", "camera_pose_cov", "light_position_cov"):
        x = np.asarray(z1[name][...])
        assert np.isfinite(x).any() and np.array_equal(x, np.asarray(z2[name][...]), equal_nan=True), name


@pytest.mark.slow
def test_rectify_on_a_local_cluster_of_two_workers_gives_the_same_cube(device_scan, tmp_path, capsys):
    import shutil

    from distributed import LocalCluster

    from btfrig.formats.btfzarr import content_digest
    from btfrig.formats.scan import ScanFolder

    one = processing.rectify(device_scan, progress=False, workers=1)
    a = open_btf(device_scan.btf_path)
    # the same scan in a folder of its own, never rectified (nothing to reuse)
    copy = tmp_path / "scan"
    shutil.copytree(device_scan.root, copy, ignore=shutil.ignore_patterns("btf.zarr", "truth", "models"))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        assert main(["rectify", str(copy), "--scheduler", cluster.scheduler_address, "--json", "--quiet"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["dask"]["scheduler"] == "distributed" and res["dask"]["workers"] == 2
    assert res["states_processed"] == len(one.states) and res["states_reused"] == 0
    b = open_btf(ScanFolder(copy).btf_path)
    assert np.array_equal(a.btf, b.btf, equal_nan=True) and np.array_equal(a.valid, b.valid)
    assert [s.rt for s in one.states] == [s["rt"] for s in res["states"]]
    # sealed, as a single-process rectify seals it
    assert b.attrs["content_sha256"] == content_digest(ScanFolder(copy).btf_path)
    assert main(["rectify", str(copy), "--scheduler", "tcp://127.0.0.1:9", "--workers", "2"]) == 2


@pytest.mark.slow
def test_scan_command_writes_truth_for_a_simulated_job(tmp_path, capsys):
    job = tmp_path / "job.toml"
    (tmp_path / "scene.toml").write_text(SCENE_TOML)
    (tmp_path / "sched.toml").write_text(
        'name = "pole"\n[views]\nkind = "list"\ndirections = [[0.0, 0.0]]\n'
        '[lights]\nkind = "list"\ndirections = [[30.0, 45.0], [30.0, 225.0]]\n'
        '[exposure]\nbracket_s = [0.01, 0.04]\n[output]\nresolution_px = 8\n')
    job.write_text(f'rig = "{demo.DEMO_RIG}"\nschedule = "sched.toml"\nscene = "scene.toml"\n'
                   "[executor]\ntime_scale = 50.0\n")
    assert main(["scan", str(job), "--out", str(tmp_path / "s"), "--quiet", "--json",
                 "--oracle-calibration"]) == 0
    doc = json.loads(capsys.readouterr().out)
    truth = json.loads((tmp_path / "s" / "truth" / "truth.json").read_text())
    assert doc["truth"] == str(tmp_path / "s" / "truth")
    assert [(p["view_index"], p["light_index"]) for p in truth["image_poses"]] == [(0, 0), (0, 1)]
    # two lights 180 degrees apart at the view pole: the planner turns the turntable between them
    # (by whatever angle is fastest, the arc taking the rest); the true poses turn with it
    from btfrig.formats.scan import ScanFolder

    recs = ScanFolder(tmp_path / "s").read_journal().records
    turn = abs(recs[1].axes["turntable"] - recs[0].axes["turntable"]) % 360.0
    turn = min(turn, 360.0 - turn)
    assert turn > 10.0
    R0, R1 = (np.asarray(p["pose"]["R"]) for p in truth["image_poses"])
    rel = R0.T @ R1
    angle = np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)))
    assert angle == pytest.approx(turn, abs=0.5)
    assert (tmp_path / "s" / "truth" / "btf.zarr").exists()
