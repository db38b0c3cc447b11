"""The planner on a rig with a joint a person sets (``driver = "manual"``): every change costs the
joint's ``manual_s`` (the motion model), and the plan visits each manual setting once when that is
faster than the ordering's own path (a Bonn night with the light arc turned by hand: the tour
alone interleaves the settings). The person's time comes before the motors' move, not beside it."""

import numpy as np
import pytest
from conftest import ROOT, chain_doc, joint_of

from btfrig.acquisition.planner import CaptureTiming, plan_scan
from btfrig.acquisition.schedule import load_schedule
from btfrig.rig.config import load_rig_config, rig_config_from_dict
from btfrig.rig.kinematics import Kinematics


def manual_arc(manual_s: float) -> Kinematics:
    d = chain_doc(load_rig_config(ROOT / "configs" / "sim-rig.toml"))
    arc = joint_of(d, "arc")
    arc.update(driver="manual", manual_s=manual_s)
    arc.pop("channel")
    return Kinematics(rig_config_from_dict(d, "manual-arc-rig.toml"))


def changes(plan) -> tuple[int, int]:
    """(changes of the arc along the plan, from its home; distinct arc settings)."""
    arcs = np.array([p.joints["arc"] for p in plan.order])
    return int((np.abs(np.diff(np.r_[0.0, arcs])) > 0.3).sum()), len(np.unique(np.round(arcs, 6)))


@pytest.mark.slow
def test_a_bonn_night_with_the_arc_set_by_hand_visits_each_setting_once():
    sch = load_schedule(ROOT / "configs" / "schedules" / "bonn81.toml")
    plan = plan_scan(manual_arc(30.0), sch.steps(), sch.exposure.bracket(), CaptureTiming(), budget_s=3.0)
    n, distinct = changes(plan)
    assert plan.solver["manual_grouped"] is True
    assert n == distinct and 250 <= distinct <= 280     # (the ordering alone: 2263 changes of 264, 21.0 h)
    # each setting 30 s of the person's, before the motors move: 2.2 h of the night
    assert plan.breakdown["motion_s"] >= distinct * 30.0
    assert plan.estimated_s < 9 * 3600 and plan.estimated_s < plan.naive_estimated_s / 4
    for k, b in plan.bounds.items():
        assert b <= plan.estimated_s


def test_a_cheap_manual_joint_keeps_the_ordering():
    """A setting that costs little (0.5 s): grouping is slower than the tour, which is kept."""
    sch = load_schedule(ROOT / "configs" / "schedules" / "demo-9x9.toml")
    plan = plan_scan(manual_arc(0.5), sch.steps(), sch.exposure.bracket(), CaptureTiming(), budget_s=0.5)
    assert plan.solver["manual_grouped"] is False
    n, distinct = changes(plan)
    assert n > distinct


def test_a_setting_by_hand_comes_before_the_motors_move():
    """The capture engine asks for a manual setting with every motor holding: a transition that
    changes the arc by hand and turns the turntable costs both, one after the other."""
    m = manual_arc(20.0).motion
    a = m.home.copy()
    b = a.copy()
    b[m.names.index("arc")] += 45.0
    turn = a.copy()
    turn[m.names.index("turntable")] += 90.0
    both = b.copy()
    both[m.names.index("turntable")] += 90.0
    t_hand, t_turn, t_both = (float(m.cost(a, x)) for x in (b, turn, both))
    assert t_hand == pytest.approx(20.0 + 0.3)          # manual_s, and the arc's settle
    assert t_turn > 1.0
    assert t_both == pytest.approx(t_hand + t_turn)
    mot, st = m.split(a[None, :], both[None, :])
    assert float(mot[0] + st[0]) == pytest.approx(t_both)
