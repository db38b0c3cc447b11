"""`btfrig scan JOB --dry-run` on the emulated device rig: the plan's moves and LEDs without a
camera, each move timed on the emulated devices' own records (a virtual clock) against the
planner's motion model; a part of the night with --steps; reduced speed; Ctrl-C leaves the rig
safe; no folder is ever written."""

from __future__ import annotations

import json

import pytest
from conftest import sim_job

from btfrig.cli import main
from btfrig.job import load_job
from btfrig.scanning.dryrun import dry_run


@pytest.fixture
def job(tmp_path):
    return load_job(sim_job(tmp_path, views=3, lights=2))


def _files(d):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


def test_the_dry_run_moves_and_lights_each_step_and_times_the_moves_against_the_plan(tmp_path, job, emulators):
    before = _files(tmp_path)
    rep = dry_run(job, progress=False)
    assert _files(tmp_path) == before                                 # nothing written
    sm = rep.summary()
    assert sm["steps"] == sm["of"] == 6 and rep.clock == "emulated devices' records"
    moving = [s for s in rep.steps if s["planned_s"] > 0]
    assert len(moving) == 3
    for s in rep.steps:                                               # the virtual clock: within 2 % + 20 ms
        assert abs(s["measured_s"] - s["planned_s"]) <= 0.02 * s["planned_s"] + 0.02, s
    assert 0.98 < sm["ratio"] < 1.02
    # every step's LED was lit alone, in the plan's order, and everything is off at the end
    emu = emulators[-1]
    lit = [tuple(levels) for _, levels in emu.lights.history if levels]
    assert [list(k[0]) for k in lit] == [s["led"] for s in rep.steps]
    assert all(len(k) == 1 for k in lit) and emu.lit() == {}
    assert [e["event"] for e in rep.events][:3] == ["connecting", "homing", "scan_start"]


@pytest.mark.slow
def test_a_part_of_the_night_and_reduced_speed(job, emulators):
    full = dry_run(job, progress=False)
    part = dry_run(job, "2:4", progress=False)
    assert [s["step"] for s in part.steps] == [s["step"] for s in full.steps[2:4]]
    assert part.summary()["range"] == [2, 4]
    # the first move of the part starts from home, not from the step before it
    assert part.steps[0]["planned_s"] != full.steps[2]["planned_s"] or full.steps[1]["planned_s"] == 0
    half = dry_run(job, speed=0.5, progress=False)
    for f, h in zip(full.steps, half.steps):
        if f["planned_s"] > 0:
            assert h["planned_motion_s"] > f["planned_motion_s"] and h["measured_s"] > f["measured_s"]
            assert abs(h["measured_s"] - h["planned_s"]) <= 0.05 * h["planned_s"] + 0.02, h
    assert half.summary()["speed"] == 0.5


@pytest.mark.slow
def test_ctrl_c_in_a_dry_run_leaves_the_rig_safe(job, emulators, monkeypatch):
    from btfrig.acquisition.engine import ScanInterrupted
    from btfrig.scanning.dryrun import DryRunSteps

    calls = []

    def expose(self, rig, step, pending, ctx):
        calls.append(step)
        if len(calls) == 3:
            rig.move_joints(step.what[0].joints)
            rig.light_on(step.what[0].step.light)
            assert emulators[-1].lit()                              # an LED on ...
            raise KeyboardInterrupt                                  # ... when Ctrl-C comes
        return real(self, rig, step, pending, ctx)

    real = DryRunSteps.expose
    monkeypatch.setattr(DryRunSteps, "expose", expose)
    with pytest.raises(ScanInterrupted) as exc:
        dry_run(job, progress=False)
    assert "nothing was written" in str(exc.value)
    assert emulators[-1].lit() == {}                                 # ... off once the run has ended


@pytest.mark.slow
def test_the_command_line(tmp_path, job, capsys):
    path = str(job.path)
    assert main(["scan", path, "--dry-run", "--steps", "0:2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["summary"]["steps"] == 2 and len(doc["steps"]) == 2
    assert main(["scan", path, "--dry-run", "--steps", "4:2"]) == 2
    assert "no step of the plan's 6" in capsys.readouterr().err
    assert main(["scan", path, "--steps", "0:2", "--out", str(tmp_path / "x")]) == 2
    assert "go with --dry-run" in capsys.readouterr().err
    assert main(["scan", path, "--dry-run", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
    assert main(["scan", path, "--dry-run", "--speed", "1.5"]) == 2


def _manual_job(d):
    """The emulated rig with its light arc set by hand, in a scene nobody attends (the simulated
    rig sets nothing itself): two arc settings over the plan's four steps."""
    from test_manual_prompts import manual_job

    return load_job(manual_job(d))


def test_a_dry_run_asks_a_manual_joint_on_its_terminal_and_enter_confirms_it(tmp_path, emulators):
    """The prompts of a manual joint in a dry run, through the engine's one prompt path: shown,
    confirmed by Enter on the terminal (a pipe stands for it), nothing written (no prompt.json)."""
    import io
    import os

    from btfrig.acquisition.control import OperatorPrompter

    job = _manual_job(tmp_path)
    before = _files(tmp_path)
    r, w = os.pipe()
    os.write(w, b"\n")           # typed before any prompt is shown: discarded, confirms nothing

    class Screen(io.StringIO):
        """The operator: presses Enter once each prompt is on the screen."""

        def write(self, text):
            n = super().write(text)
            if "press Enter here" in text:
                os.write(w, b"\n")
            return n

    shown = Screen()
    with os.fdopen(r) as stdin:
        prompter = OperatorPrompter(None, resume="btfrig scan JOB --dry-run", interactive=True, stdin=stdin,
                                    stream=shown, poll_s=0.05)
        rep = dry_run(job, progress=False, prompter=prompter)
    os.close(w)
    assert _files(tmp_path) == before
    assert rep.summary()["steps"] == 4
    asked = [e["key"] for e in rep.events if e["event"] == "prompt"]
    confirmed = [(e["key"], e["how"]) for e in rep.events if e["event"] == "confirmed"]
    assert len(asked) == 2 and confirmed == [(k, "terminal") for k in asked]
    assert all(k.startswith("joint/arc=") for k in asked)
    assert shown.getvalue().count("press Enter here") == 2 and "btfrig confirm" not in shown.getvalue()


def test_a_dry_run_without_a_terminal_stops_at_the_first_manual_setting_with_exit_7(tmp_path, emulators, capsys):
    job = _manual_job(tmp_path)
    before = _files(tmp_path)
    assert main(["scan", str(job.path), "--dry-run", "--quiet"]) == 7
    err = capsys.readouterr().err
    assert "turn the light arc to the" in err and "no terminal" in err and "--dry-run` from a terminal" in err
    assert _files(tmp_path) == before


def test_a_terminal_that_closes_while_a_dry_run_waits_stops_it_with_exit_7(tmp_path):
    """End of input on the terminal (a dropped session) is not an answer, and is not read again
    and again: the run stops, saying so."""
    import io
    import os

    from btfrig.acquisition.control import OperatorPrompter
    from btfrig.core.errors import OperatorNeeded
    from btfrig.rig.operator import Prompt

    r, w = os.pipe()
    events = []

    class Screen(io.StringIO):
        def write(self, text):          # the session drops once the prompt is on the screen
            if "press Enter here" in text:
                os.close(w)
            return super().write(text)

    with os.fdopen(r) as stdin:
        p = OperatorPrompter(None, resume="btfrig scan JOB --dry-run", interactive=True, stdin=stdin,
                             stream=Screen(), poll_s=0.05)
        with pytest.raises(OperatorNeeded, match="terminal closed"):
            p(Prompt(key="joint/arc=30", action="turn the arc to 30", kind="manual_joint", slot="joint/arc"),
              lambda ev, **kw: events.append(ev))
    assert events == ["prompt", "prompt_unanswered"] and p.interactive is False
