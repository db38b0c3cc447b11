"""``btfrig scan JOB --dry-run``: the night's motion without exposing anything.

The job is planned as for a scan (the same order and joint targets), the rig opened through the
one rig session (connected and homed), and the plan's steps, or the part ``--steps A:B`` of
them, run on the capture engine as a plan of dry-run steps: each moves to its planned joint
targets, lights its step's LED for as long as its exposures would take, and switches it off. No
camera is opened (``--with-camera``: it is connected and answers, and takes no exposure), and
nothing is written: the engine journals into memory (:class:`btfrig.acquisition.engine.MemoryJournal`),
so Ctrl-C, SIGTERM, a pause (SIGUSR1) and a device fault behave as in a scan, and no folder is made.
A joint a person sets (``driver = "manual"``) is asked for as in a scan, on the terminal only (no
folder, so no ``prompt.json`` and no ``btfrig confirm``): Enter confirms each setting, and a dry
run without a terminal stops at the first one with exit 7
(:class:`btfrig.acquisition.control.OperatorPrompter` with no folder).

Each move is timed on the rig's clock (``rig.move_timer``: the wall clock on a real rig; on the
emulated rig the devices' own records of their moves, a virtual clock that the host's load does
not change) and set against what the planner's motion model (:class:`btfrig.rig.motion.RigMotion`)
says the same move takes: motion plus settle, from where the rig stood. With ``speed`` below 1 the
moves run at that fraction of every joint's speed limit (the accelerations unchanged) and the
model is taken at the same speeds.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from btfrig.acquisition.engine import CapturePlan, MemoryJournal, PlanStep, StepContext, describe, run_capture


@dataclass
class DryRunReport:
    """What a dry run measured: per step the planned and the measured move, and the totals."""

    steps: list[dict] = field(default_factory=list)
    speed: float = 1.0
    clock: str = "wall"
    seconds: float = 0.0
    selected: tuple[int, int] = (0, 0)
    total_steps: int = 0
    events: list[dict] = field(default_factory=list)

    def summary(self) -> dict:
        planned = float(sum(s["planned_s"] for s in self.steps))
        measured = float(sum(s["measured_s"] for s in self.steps))
        ratios = [s["measured_s"] / s["planned_s"] for s in self.steps if s["planned_s"] > 0.05]
        worst = max(self.steps, key=lambda s: abs(s["measured_s"] - s["planned_s"]), default=None)
        return {"steps": len(self.steps), "of": self.total_steps, "range": list(self.selected), "speed": self.speed,
                "clock": self.clock, "planned_s": round(planned, 3), "measured_s": round(measured, 3),
                "ratio": round(measured / planned, 4) if planned > 0 else None,
                "ratio_median": round(float(np.median(ratios)), 4) if ratios else None,
                "worst_step": None if worst is None else worst["step"],
                "worst_difference_s": None if worst is None else round(worst["measured_s"] - worst["planned_s"], 3),
                "wall_s": round(self.seconds, 3)}

    def as_dict(self) -> dict:
        return {"summary": self.summary(), "steps": self.steps}


@dataclass
class DryRunSteps:
    """The :class:`~btfrig.acquisition.engine.StepCapture` of a dry run: a step's ``what`` is its
    planned step and the planned (motion, settle) of the move to it."""

    dwell_s: float = 0.0
    overlap: bool = False

    def expose(self, rig, step: PlanStep, pending: tuple, ctx: StepContext) -> dict:
        planned, (motion, settle) = step.what
        timer = rig.move_timer
        t_start = time.time()
        mark = timer.mark()
        rig.move_joints(planned.joints)
        measured = timer.elapsed(mark)
        led = rig.light_on(planned.step.light)
        try:
            if self.dwell_s > 0:
                rig.settle_wait(self.dwell_s)      # as long as its exposures would keep it on (rig clock)
        finally:
            rig.lights_off()
        s = planned.step
        return {"step": s.index, "view_index": s.view_index, "light_index": s.light_index,
                "view": [s.view.theta_deg, s.view.phi_deg], "light": [s.light.theta_deg, s.light.phi_deg],
                "led": None if led is None else [int(led.arc), int(led.index)],
                "planned_motion_s": round(motion, 4), "planned_settle_s": round(settle, 4),
                "planned_s": round(motion + settle, 4), "measured_s": round(float(measured), 4),
                "t_start": round(t_start, 3), "t_end": round(time.time(), 3)}

    def finish(self, front: dict, camera_free: threading.Event | None) -> list[dict]:
        if camera_free is not None:
            camera_free.set()
        return [front]


def parse_steps(text: str | None, n: int) -> tuple[int, int]:
    """``A:B`` (Python slice bounds over the plan's order, either may be empty, negative counts
    from the end) -> (start, stop) within [0, n]. :class:`~btfrig.core.errors.InputError` else."""
    from btfrig.core.errors import InputError

    if text is None:
        return 0, n
    parts = text.split(":")
    if len(parts) != 2:
        raise InputError(f"--steps {text!r}: expected A:B (e.g. 0:50, 100:, :-10)")
    try:
        a = int(parts[0]) if parts[0].strip() else None
        b = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise InputError(f"--steps {text!r}: A and B must be whole numbers") from None
    start, stop, _ = slice(a, b).indices(n)
    if stop <= start:
        raise InputError(f"--steps {text!r}: no step of the plan's {n} in that range")
    return start, stop


def scaled_rig(cfg, speed: float):
    """The rig config with every joint's max_velocity times ``speed`` (the motion model at it)."""
    upd = {}
    if cfg.gantry is not None:
        upd["gantry"] = cfg.gantry.model_copy(update={"axes": [a.model_copy(update={"max_velocity": a.max_velocity * speed})
                                                               for a in cfg.gantry.axes]})
    if cfg.servos is not None:
        upd["servos"] = cfg.servos.model_copy(update={"servos": [s.model_copy(update={"max_velocity": s.max_velocity * speed})
                                                                 for s in cfg.servos.servos]})
    return cfg.model_copy(update=upd)


def expected_moves(cfg, home: dict, joints: list[dict]) -> list[tuple[float, float]]:
    """(motion, settle) seconds of each move along ``joints`` from ``home``, by the motion model."""
    from btfrig.rig.motion import RigMotion

    m = RigMotion.from_config(cfg)
    prev = dict(home)
    out = []
    for j in joints:
        nxt = {**prev, **{k: float(v) for k, v in j.items() if v == v}}
        mot, st = m.split(m.vec(prev), m.vec(nxt))
        out.append((float(mot), float(st)))
        prev = nxt
    return out


def dry_run(job, steps: str | None = None, *, speed: float = 1.0, with_camera: bool = False, dwell: bool = True,
            progress: bool = True, calibration: dict | None = None, control=None, prompter=None) -> DryRunReport:
    """Run the job's motion as in ``btfrig scan JOB --dry-run`` (module docstring); returns what
    was measured. Raises :class:`~btfrig.acquisition.engine.ScanInterrupted` (exit 130) on Ctrl-C
    or SIGTERM, with the rig made safe and nothing written; ``prompter``: how a manual joint's
    setting reaches a person (default: the terminal, :class:`~btfrig.acquisition.control.OperatorPrompter`
    without a folder)."""
    from btfrig.acquisition.control import OperatorPrompter
    from btfrig.core.errors import InputError
    from btfrig.rig.session import rig_session
    from btfrig.runtime import device_rig, progress_bar
    from btfrig.scanning.plan import plan_job

    if not 0 < speed <= 1:
        raise InputError(f"--speed {speed}: a fraction of the joints' speed limits, in (0, 1]")
    if job.rig.is_array:
        raise InputError(f"{job.path}: a dome has no moving parts; a dry run has nothing to move")
    plan = plan_job(job, calibration=calibration)
    a, b = parse_steps(steps, len(plan.order))
    chosen = plan.order[a:b]
    home = {n: spec.home for n, spec in job.rig.joints().items()}
    model = scaled_rig(job.rig, speed) if speed != 1 else job.rig
    expected = expected_moves(model, home, [p.joints for p in chosen])
    # the LED stays on as long as the step's exposures would keep it on (the planner's bracket)
    dwell_s = float(sum(job.schedule.exposure.planning_bracket())) if dwell else 0.0
    plan_steps = [PlanStep((p.step.index,), 0, (p, e), describe(p.step)) for p, e in zip(chosen, expected)]
    dplan = CapturePlan(plan_steps, DryRunSteps(dwell_s=dwell_s),
                        interrupted="dry run interrupted; the rig was made safe (lights off, motion stopped); "
                                    "nothing was written")
    journal = MemoryJournal()
    report = DryRunReport(speed=speed, selected=(a, b), total_steps=len(plan.order))
    timing = job.timing
    if prompter is None:
        prompter = OperatorPrompter(None, resume=f"btfrig scan {job.path} --dry-run", name=f"the dry run of {job.path.name}")

    def session():
        # the scene goes to the simulated rig with or without its camera: whether a simulated
        # person sets its manual joints (``attended``) is the scene's
        return rig_session(lambda: device_rig(job.rig, job.scene, job.executor.time_scale,
                                              str(job.path), timing, camera=with_camera), on_phase=journal.log)

    def before(rig, log):
        report.clock = "emulated devices' records" if type(rig.move_timer).__name__ == "EmulatedMoveTimer" else "wall"
        if speed != 1:
            rig.set_speed(speed)

    t0 = time.monotonic()
    try:
        with progress_bar(len(plan_steps), "dry run", progress) as advance:
            run_capture(session, journal, dplan, before=before, on_record=lambda key, rec: advance(),
                        retries=job.executor.retries, backoff_s=job.executor.backoff_s, control=control,
                        prompter=prompter)
    finally:
        report.seconds = time.monotonic() - t0
        report.events = journal.log.events
        report.steps = [vars(journal.records[p.keys[0]]) for p in plan_steps if p.keys[0] in journal.records]
        for s in report.steps:
            s.pop("exposures_s", None)
    return report
