"""A schedule's scale dimension ([scale]: a joint the schedule sets, KTH-TIPS' camera distance,
[FH09] sec. 2 and Table 1): the steps at every setting, checked against the rig, planned with
the joint at the step's setting, recorded per image in the scan folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from btfrig.acquisition.rig_schedule import RigScheduleError, resolve_scale
from btfrig.acquisition.schedule import Schedule
from btfrig.core.config import ConfigError
from btfrig.rig.config import load_rig_config

ROOT = Path(__file__).resolve().parents[2]
KTH = ROOT / "configs" / "seed" / "kth-tips-rig.toml"
VIEWS = {"kind": "list", "directions": [[0.0, 0.0], [22.5, 90.0]]}
LIGHTS = {"kind": "list", "directions": [[7.5, 180.0], [45.0, 90.0]]}


def _schedule(scale: dict | None, **extra) -> Schedule:
    doc = {"name": "kth", "views": VIEWS, "lights": LIGHTS, "exposure": {"bracket_s": [0.01]}, **extra}
    if scale is not None:
        doc["scale"] = scale
    return Schedule.model_validate(doc)


@pytest.fixture(scope="module")
def kth():
    return load_rig_config(KTH)


def test_every_view_light_step_is_taken_at_every_scale_in_order():
    sch = _schedule({"joint": "scale", "settings": [150.0, 300.0, 600.0]})
    steps = sch.steps()
    assert [s.index for s in steps] == list(range(12))
    assert [s.scale_index for s in steps] == [0] * 4 + [1] * 4 + [2] * 4
    assert [(s.view_index, s.light_index) for s in steps[4:8]] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert steps[5].axes == {"scale": 300.0} and steps[11].scale_value == 600.0
    # without a [scale]: the steps as before (no scale, nothing set)
    plain = _schedule(None).steps()
    assert len(plain) == 4 and all(s.scale_index is None and s.axes == {} for s in plain)


def test_the_scale_is_resolved_and_checked_against_the_rig(kth):
    # no settings: the joint's own 9; named by its schedule axis or by the joint's name
    sch = resolve_scale(_schedule({"joint": "scale"}), kth)
    assert sch.scale.settings == [150.0, 178.4, 212.1, 252.3, 300.0, 356.8, 424.3, 504.5, 600.0]
    assert len(sch.steps()) == 4 * 9
    with pytest.raises(RigScheduleError, match=r"'distance'.*no such joint.*camera_azimuth.*schedule axes: scale"):
        resolve_scale(_schedule({"joint": "distance"}), kth)
    with pytest.raises(RigScheduleError, match=r"\[700.0\] mm: outside joint 'scale''s range \[140, 610\] mm"):
        resolve_scale(_schedule({"joint": "scale", "settings": [300.0, 700.0]}), kth)
    with pytest.raises(RigScheduleError, match=r"\[320.0\] mm: not settings of joint 'scale'"):
        resolve_scale(_schedule({"joint": "scale", "settings": [320.0]}), kth)
    with pytest.raises(RigScheduleError, match=r"'camera_azimuth'.*is not a schedule axis"):
        resolve_scale(_schedule({"joint": "camera_azimuth", "settings": [0.0]}), kth)
    with pytest.raises(ValueError, match="twice"):
        _schedule({"joint": "scale", "settings": [150.0, 150.0]})
    with pytest.raises(ValueError, match=r"\[scale\] with \[adaptive\]"):
        _schedule({"joint": "scale"}, adaptive={"images": 4})


def test_a_job_with_a_bad_scale_names_the_schedule_file_and_the_rig(tmp_path):
    from conftest import SMALL_SCENE, schedule_doc, sim_job

    from btfrig.job import load_job

    sched = schedule_doc("kth", VIEWS, LIGHTS, scale={"joint": "scale", "settings": [100.0]})
    job = sim_job(tmp_path, rig=KTH, schedule=sched, scene=SMALL_SCENE)
    with pytest.raises(ConfigError) as err:
        load_job(job)
    assert "schedule.toml" in str(err.value) and "kth-tips-rig.toml" in str(err.value)
    assert "[100.0] mm: outside joint 'scale''s range" in str(err.value)


def test_the_planner_sets_the_scale_joint_and_pays_for_its_moves(kth):
    from btfrig.scanning.plan import plan_schedule

    sch = resolve_scale(_schedule({"joint": "scale", "settings": [150.0, 300.0, 600.0]}), kth)
    plan = plan_schedule(kth, sch, budget_s=0.05)
    assert plan.unreachable == [] and len(plan.order) == 12
    for p in plan.order:
        assert p.joints["scale"] == p.step.scale_value == [150.0, 300.0, 600.0][p.step.scale_index]
    # the camera's distance is set by hand: every change of it costs the joint's 30 s (manual_s),
    # so no move that changes the scale is shorter than that
    prev = 300.0                                    # the joint's home
    for p in plan.order:
        if p.joints["scale"] != prev:
            assert p.motion_s >= 30.0
        prev = p.joints["scale"]
    # the same steps at one scale plan as before: the joint at its home
    one = plan_schedule(kth, _schedule(None), budget_s=0.05)
    assert {p.joints["scale"] for p in one.order} == {300.0}


def test_the_scan_folder_records_each_steps_scale(tmp_path, kth):
    from conftest import SMALL_SCENE, schedule_doc, sim_job

    from btfrig.formats.scan import ScanFolderError
    from btfrig.job import load_job
    from btfrig.scanning.create import create_scan_from_job

    sched = schedule_doc("kth", VIEWS, LIGHTS, scale={"joint": "scale", "settings": [178.4, 424.3]})
    job = load_job(sim_job(tmp_path, rig=KTH, schedule=sched, scene=SMALL_SCENE,
                           executor={"retries": 0, "min_free_mb": 1, "plan_budget_s": 0.1}))
    folder = create_scan_from_job(tmp_path / "scan", job, oracle=True)
    man = folder.manifest()
    assert man.scales.joint == "scale" and man.scales.units == "mm" and man.scales.settings == [178.4, 424.3]
    assert man.step_scales == [0, 0, 0, 0, 1, 1, 1, 1]
    assert man.pairs[1] == man.pairs[5] == (0, 1)
    assert {man.joints[k]["scale"] for k in range(4)} == {178.4}
    assert {man.joints[k]["scale"] for k in range(4, 8)} == {424.3}
    assert folder.hdr_name(0, 1, 1) == "hdr/v000_l001_s001.exr"
    assert folder.raw_name(0, 1, 2, 1) == "raw/v000_l001_s001_e2.dng"
    assert folder.hdr_name(0, 1) == "hdr/v000_l001.exr"          # a scan without scales: as before
    # a record of step 5 must be at scale 1 and name that scale's files
    from btfrig.formats.scan import JournalRecord

    rec = {"step": 5, "view_index": 0, "light_index": 1, "scale_index": 1, "view": [0.0, 0.0],
           "light": [45.0, 90.0], "axes": {"scale": 424.3}, "exposures_s": [0.02, 0.08], "valid_fraction": 1.0,
           "files": [{"path": folder.raw_name(0, 1, k, 1), "sha256": "0" * 64} for k in range(2)]
           + [{"path": folder.hdr_name(0, 1, 1), "sha256": "0" * 64}], "t_start": 1.0, "t_end": 2.0}
    assert folder.check_record(JournalRecord.model_validate(rec), man) is None
    wrong = {**rec, "scale_index": 0}
    assert "at scale 1 in the manifest, not scale 0" in folder.check_record(JournalRecord.model_validate(wrong), man)
    unnamed = {k: v for k, v in rec.items() if k != "scale_index"}
    assert "not scale None" in folder.check_record(JournalRecord.model_validate(unnamed), man)
    with pytest.raises(ScanFolderError, match="2 scales; its records are read one scale at a time"):
        folder.verified_records()
    assert folder.verified_records(scale_index=1) == {}
    assert np.isfinite(man.scales.settings).all()


def test_skipping_unreachable_steps_keeps_every_scale_of_the_pairs_left(tmp_path):
    # the 30 deg view is beyond KTH-TIPS' 22.5 deg at every scale: skipped, the other view's two
    # pairs kept at both scales, renumbered scale-major, each with its scale's joint target
    from conftest import SMALL_SCENE, schedule_doc, sim_job

    from btfrig.job import load_job
    from btfrig.scanning.create import create_scan_from_job

    views = {"kind": "list", "directions": [[0.0, 0.0], [30.0, 90.0]]}
    sched = schedule_doc("kth", views, LIGHTS, scale={"joint": "scale", "settings": [178.4, 424.3]})
    job = load_job(sim_job(tmp_path, rig=KTH, schedule=sched, scene=SMALL_SCENE,
                           executor={"retries": 0, "min_free_mb": 1, "plan_budget_s": 0.05}))
    folder = create_scan_from_job(tmp_path / "scan", job, skip_unreachable=True, oracle=True)
    man = folder.manifest()
    assert man.n_steps == 4 and man.pairs == [(0, 0), (0, 1)] * 2 and man.step_scales == [0, 0, 1, 1]
    assert [man.joints[k]["scale"] for k in range(4)] == [178.4, 178.4, 424.3, 424.3]
    assert len(man.plan.unreachable) == 4 and {u.scale_index for u in man.plan.unreachable} == {0, 1}
