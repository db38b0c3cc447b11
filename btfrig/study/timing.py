"""The time axis of a trade-off study: the planner's estimate of the night on the job's rig.

Every configuration's night is planned by the planner the scan would use
(:func:`btfrig.scanning.plan.plan_schedule`: kinematics, motion model, step order, capture timing of
the job's ``[timing]``) on the job's rig config with every joint's settle time scaled by the
configuration's settle factor. A metered bracket is planned with the planner's assumption (three
frames about the meter exposure) and then corrected by the frames and exposure time the meter
actually took in the simulated scan. Plans are cached by what they depend on.
"""

from __future__ import annotations

from pathlib import Path

from btfrig.core.io import read_json_object, write_json_atomic
from btfrig.core.limits import MAX_DOCUMENT_BYTES
from btfrig.study.measure import digest


def scaled_settle(cfg, factor: float):
    """A copy of a rig config with every joint's settle time multiplied by ``factor`` (in its
    chain, so the device sections follow)."""
    from btfrig.rig.config import RigConfig

    joints = [j.model_copy(update={"settle_s": j.settle_s * factor}) for j in cfg.chain.joints]
    return RigConfig.from_chain(cfg.chain.model_copy(update={"joints": joints}))


class Planner:
    """Plans (cached in ``root``) of schedules on the job's rig at a settle factor."""

    def __init__(self, rig, timing, root: Path, budget_s: float = 0.5):
        self.rig = rig
        self.timing = timing
        self.root = Path(root)
        self.budget_s = budget_s
        self.planned = 0

    def plan(self, schedule, settle: float) -> dict:
        """``{"estimated_s", "breakdown", "steps": [[view, light, settle_s], ...] (plan order),
        "unreachable", "bracket"}`` of the schedule's steps (an adaptive one: its first pass)."""
        from btfrig.scanning.plan import plan_schedule

        path = self.path(schedule, settle)
        got = self.cached(schedule, settle)
        if got is not None:
            return got
        plan = plan_schedule(scaled_settle(self.rig, settle), schedule, self.timing, budget_s=self.budget_s)
        self.planned += 1
        doc = {"estimated_s": float(plan.estimated_s), "breakdown": {k: float(v) for k, v in plan.breakdown.items()},
               "steps": [[p.step.view_index, p.step.light_index, float(p.settle_s)] for p in plan.order],
               "unreachable": len(plan.unreachable), "bracket": schedule.exposure.planning_bracket(),
               "planning_s": float(plan.planning_s)}
        self.root.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, doc, indent=None)
        return doc

    def path(self, schedule, settle: float) -> Path:
        """The cache file of a plan: keyed by what the planner reads (the rig, the timing, the
        schedule's directions, pairs and exposure, the settle factor, the budget), not by the
        schedule's name or output (a configuration that differs in its rectified resolution alone
        has the same night)."""
        sch = schedule.model_dump(mode="json", exclude={"name", "output"})
        key = digest([self.rig.model_dump(mode="json"), self.timing.model_dump(mode="json"), sch,
                      round(float(settle), 6), self.budget_s])
        return self.root / f"{key}.json"

    def cached(self, schedule, settle: float) -> dict | None:
        """The plan of ``schedule`` at ``settle`` if it is in the cache, else None."""
        path = self.path(schedule, settle)
        if path.is_file():
            try:
                return read_json_object(path, MAX_DOCUMENT_BYTES)
            except (OSError, ValueError):
                pass
        return None

    def metered_correction_s(self, plan: dict, frames_mean: float, exposure_sum_mean: float) -> float:
        """Seconds to add to a metered plan: the frames and exposure the meter took on average
        against the planning bracket's."""
        planned = plan["bracket"]
        per_step = (exposure_sum_mean - sum(planned)) + (frames_mean - len(planned)) * (
            self.timing.readout_s + self.timing.io_s)
        return len(plan["steps"]) * per_step
