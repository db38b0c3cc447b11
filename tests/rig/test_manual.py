"""Joints a person sets (driver = "manual"): the prompt of a setting, a move that needs a prompt
only for what changed (before anything moves), a confirmation checked against the joint's
reading, and the simulated operator setting the emulated joint the simulated camera sees."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from conftest import chain_doc, joint_of

from btfrig.core.directions import Direction
from btfrig.rig.chain import Chain
from btfrig.rig.config import load_rig_config, rig_config_from_dict
from btfrig.core.errors import EXIT_OPERATOR
from btfrig.rig.errors import LimitError, ManualSettingNeeded
from btfrig.rig.manual import ManualJoints, joint_prompt
from btfrig.rig.operator import Confirmation

ROOT = Path(__file__).resolve().parents[2]


def manual_arc_rig():
    """The default rig with its light arc turned by hand (a detent every 15 deg)."""
    d = chain_doc(load_rig_config(ROOT / "configs" / "sim-rig.toml"))
    arc = joint_of(d, "arc")
    arc.update(driver="manual", prompt="turn the light arc to the {value:g} {units} mark", manual_s=20.0)
    arc.pop("channel")
    return rig_config_from_dict(d, "manual-arc-rig.toml")


def test_the_prompt_of_a_setting():
    cfg = manual_arc_rig()
    assert cfg.servos is not None and [s.joint for s in cfg.servos.servos] == ["turntable"]   # the arc left the bus
    arc = next(j for j in Chain(cfg.chain).joints if j.name == "arc")
    assert arc.manual and arc.manual_s == 20.0
    p = joint_prompt(cfg.name, arc, 45.0, 30.0)
    assert (p.key, p.kind, p.slot, p.joint, p.value) == ("joint/arc=45", "manual_joint", "joint:arc", "arc", 45.0)
    assert p.action == "turn the light arc to the 45 deg mark"
    assert p.detail == f"rig {cfg.name!r}, manual joint arc: 45 deg (within 0.3 deg); now 30 deg"
    plain = joint_prompt(cfg.name, replace(arc, prompt=None), -12.5)
    assert plain.action == "Set joint arc to -12.5 deg" and plain.key == "joint/arc=-12.5"


def test_a_move_needs_a_prompt_for_what_changed_and_checks_limits_first():
    cfg = manual_arc_rig()
    mj = ManualJoints(cfg.name, [j for j in Chain(cfg.chain).joints if j.manual])
    assert mj.positions() == {"arc": 0.0}
    with pytest.raises(ManualSettingNeeded) as exc:
        mj.move({"arc": 45.0})
    assert exc.value.exit_code == EXIT_OPERATOR == 7
    assert [p.key for p in exc.value.prompts] == ["joint/arc=45"]
    assert "turn the light arc to the 45 deg mark" in str(exc.value) and "nothing was guessed" in str(exc.value)
    # no reading: the person's confirmation is what is recorded
    assert mj.confirm(exc.value.prompts[0], Confirmation("joint/arc=45", "btfrig confirm")) is None
    assert mj.move({"arc": 45.0}) == {"arc": 45.0}
    assert mj.move({"arc": 45.1}) == {"arc": 45.0}       # within the joint's tolerance (0.3): nothing asked
    with pytest.raises(ManualSettingNeeded, match="to the -30 deg mark"):
        mj.move({"arc": -30.0})
    with pytest.raises(LimitError, match=r"manual joint arc target 250 outside \[-200, 200\]"):
        mj.move({"arc": 250.0})
    mj.forget()
    with pytest.raises(ManualSettingNeeded):             # nothing assumed after forget: asked again
        mj.move({"arc": 45.0})


def test_a_reading_is_checked_against_the_confirmation():
    from btfrig.sim.emulators.manual import SimulatedOperator

    cfg = manual_arc_rig()
    joints = [j for j in Chain(cfg.chain).joints if j.manual]
    hand = SimulatedOperator(joints, attended=False, misses={"arc": [2.0]})
    mj = ManualJoints(cfg.name, joints, hand)
    assert mj.move({"arc": 0.1}) == {"arc": 0.0}          # the reading shows it set: nothing to ask
    with pytest.raises(ManualSettingNeeded) as exc:
        mj.move({"arc": 45.0})
    p = exc.value.prompts[0]
    assert mj.perform(p) is None                           # nobody attends: a person must
    # the person confirms, but the arc landed 2 deg past the mark: refused with what was read
    assert mj.confirm(p, Confirmation(p.key, "btfrig confirm")) == "arc reads 47 deg, +2 deg from 45 (tolerance 0.3 deg)"
    with pytest.raises(ManualSettingNeeded):
        mj.move({"arc": 45.0})
    assert mj.confirm(p, Confirmation(p.key, "terminal")) is None
    assert mj.move({"arc": 45.0}) == {"arc": 45.0}
    attended = SimulatedOperator(joints)
    conf = ManualJoints(cfg.name, joints, attended).perform(p)
    assert (conf.how, conf.by) == ("rig", "simulator") and attended.reading() == {"arc": 45.0}


def test_the_simulated_rig_sets_a_manual_joint_through_its_operator():
    from btfrig.rig.hardware import DeviceRig
    from btfrig.sim.emulators import start_emulators

    cfg = manual_arc_rig()
    with start_emulators(cfg, time_scale=50.0) as emu:
        assert emu.operator is not None
        with DeviceRig(emu.config, settle_wait=emu.waits, operator=emu.operator) as rig:
            rig.home()
            # a light at azimuth 100 seen from the sample at turntable 0: the arc to 100 by hand;
            # the move stops before anything moves, with the prompt (the capture engine asks it)
            before = emu.joint_positions()
            with pytest.raises(ManualSettingNeeded) as exc:
                rig.move_to(Direction(30.0, 0.0), Direction(30.0, 100.0))
            assert emu.joint_positions() == before
            (p,) = exc.value.prompts
            conf = rig.perform(p)                        # the attended simulated rig sets it itself
            assert (conf.key, conf.how) == (p.key, "rig") and rig.confirm_manual(p, conf) is None
            reached = rig.move_to(Direction(30.0, 0.0), Direction(30.0, 100.0))
            assert emu.joint_positions()["arc"] == pytest.approx(reached["arc"]) == pytest.approx(p.value)
            assert [r.action for r in emu.operator.requests] == [f"turn the light arc to the {p.value:g} deg mark"]
            v, l_ = rig.directions()
            assert v.theta_deg == pytest.approx(30.0, abs=0.06)
            rig.move_to(Direction(45.0, 0.0), Direction(30.0, 100.0))     # the arc stays: nothing asked
            assert len(emu.operator.requests) == 1
