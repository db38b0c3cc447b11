"""Rigs other than the default one, scanned end to end on the simulated devices: each chain's
emulators started from its drivers, the simulated camera posed from the chain at the emulated
joint readings, the HDR images rectified and compared with the simulator's truth. KULETH05 (a tilt
arm, a turntable, fixed lamps: its lights from the rig), Bonn03-like (three sample rotations, a
fixed lamp) and Yale03-like (a fixed camera, a lamp on an arm); the survey's other systems shipped
in configs/seed (CUReT99's manual camera and sample robot, KTH-TIPS' and MIT06's hand-set camera
and light, the Rutgers skin rig's light arc and manual camera arm, a light stage's fixed lights
and cameras), each a small subset of its own sampling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
import pytest
from conftest import SMALL_SCENE, merged, schedule_doc, sim_job

from btfrig import processing, scanning
from btfrig.formats.btfzarr import open_btf
from btfrig.job import load_job
from btfrig.models.metrics import mae_lab
from btfrig.scanning.create import create_scan_from_job
from btfrig.scanning.run import scan

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def _scan_and_compare(tmp_path: Path, rig: Path, schedule: dict, steps: int, scene: dict = SMALL_SCENE):
    job = load_job(sim_job(tmp_path, rig=rig, schedule=schedule, scene=scene))
    folder = create_scan_from_job(tmp_path / "scan", job, oracle=True)
    summary = scan(folder, progress=False)
    assert summary.steps_captured == steps
    rect = processing.rectify(folder, progress=False, workers=1)
    assert rect.images_pending == 0
    scanning.write_sim_truth(folder)
    meas = open_btf(folder.btf_path, allow_sparse=True)     # a pairs schedule measures some of the cube
    truth = open_btf(folder.root / "truth" / "btf.zarr", allow_sparse=True)
    assert meas.btf.shape == truth.btf.shape
    inner = (slice(None), slice(None), slice(1, -1), slice(1, -1))
    m, t = meas.btf[inner], truth.btf[inner]
    measured = np.isfinite(m).all(axis=(2, 3, 4))
    assert int(measured.sum()) == steps
    assert meas.valid[inner][measured].all()
    present = measured & np.isfinite(t).all(axis=(2, 3, 4)) & (t.mean(axis=(2, 3, 4)) > 0)
    ratio = m[present].mean(axis=(1, 2, 3)) / t[present].mean(axis=(1, 2, 3))
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    assert mae_lab(t[present], m[present]) < 3.0
    return folder


def test_kuleth05_scans_a_subset_of_its_own_lamps(tmp_path):
    # two views at turntable 0, two of the lamps (arcs 6 and 11) where the sample sees them then
    sched = schedule_doc("kuleth-subset", {"kind": "list", "directions": [[20.0, 0.0], [41.5385, 0.0]]},
                         {"kind": "list", "directions": [[27.6923, 90.0], [55.3846, 165.0]]}, resolution_px=8)
    _scan_and_compare(tmp_path, ROOT / "configs" / "seed" / "kuleth05-rig.toml", sched, 4)


@pytest.mark.parametrize("rig", ["bonn03-rig.toml", "yale03-rig.toml"])
def test_the_shipped_chains_scan(tmp_path, rig):
    sched = schedule_doc("subset", {"kind": "list", "directions": [[0.0, 0.0], [40.0, 120.0]]},
                         {"kind": "list", "directions": [[30.0, 45.0], [50.0, 250.0]]}, resolution_px=8)
    _scan_and_compare(tmp_path, ROOT / "configs" / rig, sched, 4)



SEED = ROOT / "configs" / "seed"


def test_curet99_scans_two_of_its_pairs(tmp_path):
    # two pairs (camera 22.5 and 67.5 deg from the lamp: two manual camera positions, the robot's
    # three rotations for each)
    sched = schedule_doc("curet99-subset", {"kind": "list", "directions": [[15.009, 191.121], [30.0, 0.0]]},
                         {"kind": "list", "directions": [[15.009, 288.879], [37.5, 180.0]]}, resolution_px=8,
                         pairs=[[0, 0], [1, 1]])
    _scan_and_compare(tmp_path, SEED / "curet99-rig.toml", sched, 2)


@pytest.mark.parametrize("system,views,lights", [
    # (KTH-TIPS: test_kth_tips_scans_rectifies_and_compares_three_of_its_scales)
    # MIT06: two views, two flash positions
    ("mit06", [[0.0, 0.0], [30.0, 60.0]], [[20.0, 200.0], [50.0, 300.0]]),
    # the Rutgers skin rig: two arm positions, the illuminator at two points of its arc
    ("rutgers-skin", [[0.0, 0.0], [30.0, 90.0]], [[22.5, 0.0], [52.5, 180.0]]),
])
def test_the_seed_systems_scan_a_subset(tmp_path, system, views, lights):
    sched = schedule_doc(f"{system}-subset", {"kind": "list", "directions": views},
                         {"kind": "list", "directions": lights}, resolution_px=8)
    _scan_and_compare(tmp_path, SEED / f"{system}-rig.toml", sched, 4)


def test_the_light_stage_scans_a_subset(tmp_path):
    # two of its cameras, two of its fixed lights: a dome's shots (one light, every camera)
    sched = schedule_doc("light-stage-subset", {"kind": "list", "directions": [[0.0, 0.0], [30.0, 120.0]]},
                         {"kind": "list", "directions": [[22.5, 5.0], [45.0, 185.0]]}, resolution_px=8)
    _scan_and_compare(tmp_path, SEED / "light-stage-rig.toml", sched, 4)


def test_kuleth05_at_theta_90_is_scanned_and_its_registration_says_it_cannot(tmp_path):
    # KULETH05 reaches theta 90 (the tilt arm edge-on): the schedule takes it, the rig scans it,
    # and rectification says the view cannot be registered (the board's tags are edge-on) instead
    # of writing a guess; the other view is rectified and matches the truth
    sched = schedule_doc("kuleth-90", {"kind": "list", "directions": [[90.0, 0.0], [41.5385, 0.0]]},
                         {"kind": "list", "directions": [[27.6923, 90.0], [55.3846, 165.0]]}, resolution_px=8)
    job = load_job(sim_job(tmp_path, rig=ROOT / "configs" / "seed" / "kuleth05-rig.toml", schedule=sched,
                           scene=SMALL_SCENE))
    folder = create_scan_from_job(tmp_path / "scan", job, oracle=True)
    assert scan(folder, progress=False).steps_captured == 4
    recs = folder.read_journal().records.values()
    assert sorted({round(r.view_actual[0], 3) for r in recs}) == [41.538, 90.0]
    rect = processing.rectify(folder, progress=False, workers=1)
    failed = rect.failed
    assert [f.view_index for f in failed] == [0]
    assert "theta 90 deg (grazing" in failed[0].reason and "cannot be registered" in failed[0].reason
    scanning.write_sim_truth(folder)
    meas = open_btf(folder.btf_path, allow_sparse=True)
    truth = open_btf(folder.root / "truth" / "btf.zarr", allow_sparse=True)
    assert not np.isfinite(meas.btf[0]).any() and not meas.valid[0].any()       # nothing written for it
    inner = (slice(1, -1), slice(1, -1))
    m, t = meas.btf[1][(slice(None),) + inner], truth.btf[1][(slice(None),) + inner]
    assert meas.valid[1][(slice(None),) + inner].all()
    assert mae_lab(t, m) < 3.0


def test_newyork03_scans_a_subset_of_its_virtual_views(tmp_path):
    # two of the kaleidoscope's virtual viewpoints (direct, one bounce) under two of the projector's
    # triangles (one and three bounces): one image per triangle and exposure holds both views, each
    # cut out of it by its region and rectified through its virtual camera (no fiducial is seen
    # through the tube's floor); a 20 mm sample, inside the 58 mm floor triangle
    sched = schedule_doc("newyork03-subset", {"kind": "list", "directions": [[0.0, 0.0], [29.5808, 90.0]]},
                         {"kind": "list", "directions": [[29.5808, 210.0], [55.0758, 21.5054]]}, resolution_px=8)
    folder = _scan_and_compare(tmp_path, SEED / "newyork03-rig.toml", sched, 4,
                               merged(SMALL_SCENE, sample={"size_mm": [20.0, 20.0]}))
    raws = sorted(p.name for p in (folder.root / "raw").iterdir())
    assert len(raws) == 2 * 2, raws                      # 2 lights x 2 exposures: one image each, not one per view


def test_kth_tips_scans_rectifies_and_compares_three_of_its_scales(tmp_path, capsys):
    # KTH-TIPS' scale axis ([FH09] sec. 2: 9 scales, the camera at 9 distances): 2 views x 2
    # lights at 3 of its settings. The simulated camera is posed by the chain at the scale joint's
    # reading (the registered camera is at the setting's distance), each scale is rectified into
    # its own store on the sample's texel grid, and each matches the truth (the same cube: the
    # rectified grid is the sample's, not the camera's)
    from btfrig.formats.btfzarr import BTFFormatError, scales_of
    from btfrig.processing.verify import verify

    settings = [300.0, 356.8, 424.3]
    sched = schedule_doc("kth-tips-scales", {"kind": "list", "directions": [[0.0, 0.0], [22.5, 90.0]]},
                         {"kind": "list", "directions": [[7.5, 180.0], [45.0, 90.0]]}, resolution_px=8,
                         scale={"joint": "scale", "settings": settings})
    # a camera that sees the whole board from 300 mm (96 mm across; SMALL_SCENE's 51 mm) and its
    # 10 mm tags at 24 px from 424 mm (as SMALL_SCENE's from 600 mm)
    scene = merged(SMALL_SCENE, camera={"resolution": [320, 320], "focal_px": 1000.0})
    job = load_job(sim_job(tmp_path, rig=SEED / "kth-tips-rig.toml", schedule=sched, scene=scene,
                           executor={"retries": 0, "min_free_mb": 1, "time_scale": 200.0, "plan_budget_s": 0.2}))
    folder = create_scan_from_job(tmp_path / "scan", job, oracle=True)
    assert scan(folder, progress=False).steps_captured == 12
    recs = folder.read_journal().records.values()
    assert sorted((r.scale_index, r.axes["scale"]) for r in recs) == sorted(
        (k, v) for k, v in enumerate(settings) for _ in range(4))
    # the camera's distance set by hand: one manual prompt per change of it in capture order
    import json

    man = folder.manifest()
    order = [man.joints[k]["scale"] for k in man.step_order]
    changes = [v for i, v in enumerate(order) if v != (order[i - 1] if i else 300.0)]
    log = [json.loads(line) for line in folder.log_path.read_text().splitlines()]
    asked = [e["key"] for e in log if e.get("event") == "confirmed" and e.get("key", "").startswith("joint/scale=")]
    assert [float(k.split("=")[1]) for k in asked] == changes and len(changes) >= 2
    # a night cut short after 8 steps resumes with the 4 missing ones (their scales from the
    # manifest, the 8 journaled ones kept)
    lines = folder.journal_path.read_bytes().splitlines(keepends=True)
    folder.journal_path.write_bytes(b"".join(lines[:8]))
    assert scan(folder, progress=False).steps_captured == 4
    rect = processing.rectify(folder, progress=False, workers=1)
    assert rect.images_pending == 0 and rect.failed == [] and rect.shape[:3] == (3, 2, 2)
    scanning.write_sim_truth(folder)
    truth = open_btf(folder.root / "truth" / "btf.zarr")
    sc = scales_of(folder.btf_path)
    assert sc["joint"] == "scale" and sc["units"] == "mm" and sc["settings"] == settings
    with pytest.raises(BTFFormatError, match="a btf.zarr of 3 scales"):
        open_btf(folder.btf_path)
    inner = (slice(None), slice(None), slice(1, -1), slice(1, -1))
    for k, d in enumerate(settings):
        meas = open_btf(folder.btf_path, scale=k)
        assert meas.attrs["scale"] == {"joint": "scale", "index": k, "setting": d, "units": "mm"}
        assert meas.btf.shape == truth.btf.shape and meas.valid[inner].all()
        # the camera the registration found is at the scale's distance from the sample
        rt = np.asarray(zarr.open_group(str(folder.btf_path / f"s{k}"), mode="r")["camera_pose_rt"])
        dist = np.linalg.norm(rt[..., 3:], axis=-1)
        assert np.all(np.abs(dist / d - 1) < 0.01), (d, dist)
        m, t = meas.btf[inner], truth.btf[inner]
        ratio = m.mean(axis=(2, 3, 4)) / t.mean(axis=(2, 3, 4))
        assert np.all(np.abs(ratio - 1) < 0.05), (d, ratio)
        assert mae_lab(t, m) < 3.0
    rep = verify(folder)
    assert rep["ok"], rep["problems"]
    assert [s["sources_match"] for s in rep["btf"]["scales"]] == [True] * 3
    from btfrig.scanning.status import status

    reg = status(folder)["registration"]               # every scale's registration, summed
    assert reg["images_rectified"] == 12 and "problem" not in reg and reg["unregistered_states"] == []
    # a root that is not this scan's scales, a scale's store missing: verify says which
    import shutil

    meta = folder.btf_path / "zarr.json"
    good = meta.read_text()
    meta.write_text(good.replace("356.8", "356.9"))
    rep = verify(folder)
    assert not rep["ok"] and any("not the btf.zarr of this scan's 3 scales" in p for p in rep["problems"])
    meta.write_text(good)
    shutil.copytree(folder.btf_path / "s2", tmp_path / "s2")
    shutil.rmtree(folder.btf_path / "s2")
    rep = verify(folder)
    assert not rep["ok"] and any("scale 2 (scale 424.3 mm) is not rectified" in p for p in rep["problems"])
    shutil.copytree(tmp_path / "s2", folder.btf_path / "s2")
    assert verify(folder)["ok"]
    # a model of one scale: fitted from that scale's store, into the scan's models/, verified
    # against that store
    from btfrig.cli import main

    assert main(["fit", str(folder.btf_path / "s1"), "--method", "pca-rf", "--k", "2", "--json"]) == 0
    assert (folder.root / "models" / "pca-rf-s1").is_dir()
    rep = verify(folder)
    assert rep["ok"], rep["problems"]
    assert [m["source_matches"] for m in rep["models"]] == [True]
    # `btfrig rectify` again: every scale's states kept, reported scale by scale
    capsys.readouterr()
    assert main(["rectify", str(folder.root), "--quiet", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "(3, 2, 2, 8, 8, 3)" in out and f"0 joint states done, {len(rect.states)} unchanged" in out
    assert [line.split(" view")[0].strip() for line in out.splitlines()[1:]] == \
        [f"scale {sub.scale_index}" for sub in rect.scales for _ in sub.states]
