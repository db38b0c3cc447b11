"""The dome planner: shots ordered flash group by flash group per exposure, the time model by
hand, and the full 151 x 151 Bonn Dome 1 night."""

from __future__ import annotations

import pytest

from btfrig.acquisition.dome import plan_dome, sequence_time, shot_sequence
from btfrig.acquisition.planner import CaptureTiming
from btfrig.acquisition.schedule import DirectionSet, Schedule
from btfrig.core.resources import config_path
from btfrig.rig.config import load_rig_config
from btfrig.rig.dome import DomeKinematics


def test_sequence_time_by_hand():
    timing = CaptureTiming(readout_s=0.1, io_s=0.01, light_s=0.0)
    cams = {0: 2, 1: 1}
    # flash-major: 0 @ 0.1, 0 @ 0.2, 1 @ 0.1, 1 @ 0.2; recycle 1.0, exposure change 0.5
    shots = [(0, 0.1), (0, 0.2), (1, 0.1), (1, 0.2)]
    tot = sequence_time(shots, cams, timing, recycle_s=1.0, change_s=0.5)
    # t: change 0.5 -> fire 0 at 0.5, ends 0.5 + 0.1 + 0.12 = 0.72; change -> 1.22, flash 0 ready
    # at 1.5: wait 0.28, ends 1.5 + 0.2 + 0.12 = 1.82; change -> 2.32, fire 1, ends 2.32 + 0.1 + 0.11
    # = 2.53; change -> 3.03; flash 1 ready at 3.32: wait 0.29; ends 3.32 + 0.2 + 0.11 = 3.63
    assert tot["exposure_change_s"] == pytest.approx(2.0)
    assert tot["flash_wait_s"] == pytest.approx(0.28 + 0.29)
    assert tot["exposure_s"] == pytest.approx(0.6)
    assert tot["io_s"] == pytest.approx(0.12 + 0.12 + 0.11 + 0.11)
    assert sum(tot.values()) == pytest.approx(3.63)
    # grouped: both flashes per exposure round; the recycle is hidden by the other flash
    grouped = shot_sequence([[0, 1]], [0.1, 0.2])
    assert grouped == [(0, 0.1), (1, 0.1), (0, 0.2), (1, 0.2)]
    g = sequence_time(grouped, cams, timing, recycle_s=1.0, change_s=0.5)
    assert g["exposure_change_s"] == pytest.approx(1.0)
    # flash 0 fired at 0.5, again after the change at 0.5+0.22+0.21+0.5 = 1.43: wait 0.07
    assert g["flash_wait_s"] == pytest.approx(0.07)


def dome_schedule(views="bonn151", lights="bonn151", bracket=(0.004, 0.016, 0.064)) -> Schedule:
    def ds(x):
        return {"kind": x} if isinstance(x, str) else {"kind": "list", "directions": x}

    return Schedule.model_validate({"name": "d", "views": ds(views), "lights": ds(lights),
                                    "exposure": {"bracket_s": list(bracket)}})


@pytest.mark.slow
def test_full_dome_night_plan():
    kin = DomeKinematics(load_rig_config(config_path("dome-rig.toml")))
    sch = dome_schedule()
    steps = sch.steps()
    plan = plan_dome(kin, steps, list(sch.exposure.bracket_s), CaptureTiming(0.25, 0.02, 0.01))
    d = plan.summary()
    assert d["steps"] == 22801 and not d["unreachable"]
    assert sorted(p.step.index for p in plan.order) == list(range(22801))
    assert d["dome"]["shots"] == 151 * 3                      # one flash lights 151 images at once
    assert sorted(f for g in plan.groups for f in g) == list(range(151))
    # every step of a group completes before the next group's: order follows the groups
    flash_of = [int(p.joints["flash"]) for p in plan.order]
    first = {}
    for i, f in enumerate(flash_of):
        first.setdefault(f, i)
    assert [f for g in plan.groups for f in g] == sorted(first, key=first.get)
    assert plan.lower_bound_s <= plan.estimated_s < plan.naive_estimated_s
    # naive: one flash through its bracket sets the exposure before every shot; grouped, once per round
    assert plan.naive_breakdown["exposure_change_s"] == pytest.approx(453 * 0.5)
    assert plan.breakdown["exposure_change_s"] == pytest.approx(len(plan.groups) * 3 * 0.5)
    # 151 frames per shot keep the host busy longer than a flash recharges: nobody waits
    assert plan.breakdown["flash_wait_s"] == plan.naive_breakdown["flash_wait_s"] == 0.0
    # the smallest group within 1 % of the fastest: few flashes at risk, little time lost
    times = plan.group_times
    assert times[len(plan.groups[0])] <= min(times.values()) * 1.01
    assert all(times[g] > min(times.values()) * 1.01 for g in times if g < len(plan.groups[0]))
    assert plan.estimated_s < 2 * plan.lower_bound_s


def test_subset_and_unreachable_steps():
    kin = DomeKinematics(load_rig_config(config_path("dome-rig.toml")))
    sch = dome_schedule(views=[(0.0, 0.0), (11.0, 15.0), (5.0, 0.0)], lights=[(30.0, 15.0), (45.0, 0.0)],
                        bracket=(0.01, 0.04))
    plan = plan_dome(kin, sch.steps(), [0.01, 0.04])
    assert len(plan.order) == 4 and len(plan.unreachable) == 2
    assert all("nearest camera 0 is 5.00 deg off" in u["reason"] for u in plan.unreachable)
    assert plan.summary()["dome"]["shots"] == 4
    assert {int(p.joints["camera"]) for p in plan.order} == {0, 1}
    # two cameras per shot: short shots, so one flash through its bracket waits for it to recharge
    assert plan.naive_breakdown["flash_wait_s"] > 2 * 2.0
    assert plan.breakdown["flash_wait_s"] < plan.naive_breakdown["flash_wait_s"] / 2
    assert len(plan.groups) == 1 and plan.groups[0] == sorted(plan.groups[0])


def test_dome_plans_need_a_fixed_bracket():
    from btfrig.core.errors import InputError
    from btfrig.scanning.plan import plan_schedule

    rig = load_rig_config(config_path("dome-rig.toml"))
    sch = Schedule.model_validate({"name": "a", "views": {"kind": "bonn151"}, "lights": {"kind": "bonn151"},
                                   "exposure": {"mode": "auto"}})
    with pytest.raises(InputError, match="share one exposure time per shot"):
        plan_schedule(rig, sch)
    assert DirectionSet(kind="bonn151").resolve() == kin_dirs(rig)


def kin_dirs(rig):
    return DomeKinematics(rig).cameras


def test_a_kaleidoscopes_shot_takes_one_image_for_all_its_views():
    """NewYork03: its 22 views are one real camera's, so each shot takes one raw image (22 lights x 2
    exposures = 44), not one per view, and the planned host time per shot is one image's."""
    kin = DomeKinematics(load_rig_config(config_path("seed/newyork03-rig.toml")))
    assert set(kin.physical) == {0} and len(kin.physical) == 22
    assert DomeKinematics(load_rig_config(config_path("dome-rig.toml"))).physical == list(range(151))
    views = [[c.theta_deg, c.phi_deg] for c in kin.cameras]
    sch = dome_schedule(views, views, (0.02, 0.08))
    timing = CaptureTiming(readout_s=0.1, io_s=0.2, light_s=0.0)
    plan = plan_dome(kin, sch.steps(), [0.02, 0.08], timing)
    d = plan.summary()
    assert d["steps"] == 484 and d["dome"]["shots"] == 44 and d["dome"]["raw_images"] == 44
    per_shot = timing.trigger_s + timing.readout_s + timing.light_s + timing.transfer_s + timing.io_s
    assert plan.breakdown["io_s"] == pytest.approx(44 * per_shot)


def test_a_kaleidoscope_shot_writes_one_raw_file_named_after_its_first_pending_view(tmp_path):
    """The flash group's capture (DomeGroups.expose) on NewYork03: one raw file per shot and
    exposure, shared by the views of the one camera; on a resume with the first view journaled, the
    rest are shot into files of another name (a journaled record's file is never written again)."""
    from btfrig.acquisition.dome import DomeGroups
    from btfrig.acquisition.engine import StepContext
    from btfrig.formats.scan import ScanFolder

    kin = DomeKinematics(load_rig_config(config_path("seed/newyork03-rig.toml")))
    views = [[c.theta_deg, c.phi_deg] for c in kin.cameras[:3]]
    steps = dome_schedule(views, [[kin.flashes[4].theta_deg, kin.flashes[4].phi_deg]], (0.02, 0.08)).steps()
    pose = {s.index: kin.inverse(s.view, s.light) for s in steps}

    class Rig:
        shots: list = []

        def set_exposure(self, t):
            pass

        def fire(self, flash, paths):
            self.shots.append((flash, dict(paths)))
            return {}

        def directions(self, camera, flash):
            return kin.forward(camera, flash)

    folder = ScanFolder(tmp_path)
    cap = DomeGroups(folder, {s.index: s for s in steps}, pose, [0.02, 0.08], physical=kin.physical)
    rig = Rig()
    front = cap.expose(rig, None, tuple(s.index for s in steps), StepContext({}))
    assert [list(p) for _, p in rig.shots] == [[0], [0]]           # one camera, one image per exposure
    assert {tuple(front["paths"][s.index]) for s in steps} == {(folder.raw_path(0, 0, 0), folder.raw_path(0, 0, 1))}
    rig.shots.clear()
    again = cap.expose(rig, None, (steps[1].index, steps[2].index), StepContext({}))
    assert again["paths"][steps[2].index] == [folder.raw_path(1, 0, 0), folder.raw_path(1, 0, 1)]
