"""The planner: schedule directions -> axis targets (rig kinematics) -> an ordering of the steps
that minimises the scan time, with an estimate of that time and of what a naive order costs.

Motion model. The rig moves its joints concurrently; joint j moves |d_j| along a trapezoidal
velocity profile (speed limit v_j, acceleration a_j; ``rig.motion``) and then settles for s_j.
A transition costs the slowest joint: ``max_j (T_j(|d_j|) + s_j [d_j != 0])``. Capture time per
step (light switching, the exposures, readout and writing per frame) does not depend on the order.

Ordering. A travelling-salesman tour over the steps with that cost, built by nearest neighbour
from the home position and improved by 2-opt within a time budget (the cost is symmetric, so a
segment reversal is a valid move). Candidate costs use each step's joint targets solved from home,
with periodic joints (turntable, arcs) compared modulo 360; the final estimate replays the chosen
order through the kinematics exactly as the executor will (each move solved from the previous
position), so ``estimated_s`` is the executor's motion plus capture time.

Lower bound. Capture time of every step, plus for each joint the time to sweep the range of
targets it must visit once (the slowest joint bounds the motion, axes being concurrent), plus one
settle of the quickest-settling joint for every distinct configuration after the first.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from btfrig.acquisition.schedule import Step


@dataclass(frozen=True)
class CaptureTiming:
    """Per-step and per-frame times that motion does not change."""

    readout_s: float = 0.05     # sensor readout and transfer per frame
    io_s: float = 0.02          # decode, merge and write per frame
    light_s: float = 0.01       # switching the LED on and off, per step

    def step_s(self, bracket_s: list[float]) -> tuple[float, float]:
        """(exposure seconds, io seconds) of one step."""
        n = len(bracket_s)
        return float(sum(bracket_s)), n * (self.readout_s + self.io_s) + self.light_s


@dataclass
class PlannedStep:
    step: Step
    joints: dict[str, float]
    motion_s: float
    settle_s: float


@dataclass
class Plan:
    order: list[PlannedStep]
    unreachable: list[dict] = field(default_factory=list)
    estimated_s: float = 0.0
    breakdown: dict = field(default_factory=dict)
    naive_estimated_s: float = 0.0
    naive_breakdown: dict = field(default_factory=dict)
    lower_bound_s: float = 0.0
    planning_s: float = 0.0
    estimated_bytes: int | None = None

    @property
    def steps(self) -> list[Step]:
        return [p.step for p in self.order]

    def __str__(self) -> str:
        d = self.summary()

        def hms(x: float) -> str:
            return f"{int(x // 3600)}:{int(x % 3600 // 60):02d}:{x % 60:04.1f}"

        lines = [f"plan of {d['steps']} steps: {hms(d['estimated_s'])} estimated "
                 f"(motion {hms(d['breakdown']['motion_s'])}, settle {hms(d['breakdown']['settle_s'])}, "
                 f"exposure {hms(d['breakdown']['exposure_s'])}, io {hms(d['breakdown']['io_s'])})",
                 f"  view-major order {hms(d['naive_estimated_s'])}, lower bound {hms(d['lower_bound_s'])}"]
        if d["unreachable"]:
            lines.append(f"  {len(d['unreachable'])} unreachable steps, e.g. step {d['unreachable'][0]['step']}: "
                         f"{d['unreachable'][0]['reason']}")
        return "\n".join(lines)

    def summary(self) -> dict:
        return {
            "steps": len(self.order),
            "estimated_s": round(self.estimated_s, 3),
            "breakdown": {k: round(v, 3) for k, v in self.breakdown.items()},
            "naive_estimated_s": round(self.naive_estimated_s, 3),
            "naive_breakdown": {k: round(v, 3) for k, v in self.naive_breakdown.items()},
            "speedup_vs_naive": round(self.naive_estimated_s / self.estimated_s, 4) if self.estimated_s else None,
            "lower_bound_s": round(self.lower_bound_s, 3),
            "unreachable": self.unreachable,
            "planning_s": round(self.planning_s, 3),
            "estimated_bytes": self.estimated_bytes,
        }


class MotionModel:
    """Vectorised transition costs between joint configurations."""

    def __init__(self, kinematics):
        self.kin = kinematics
        self.names = list(kinematics.specs)
        specs = [kinematics.specs[n] for n in self.names]
        self.v = np.array([s.max_velocity for s in specs], float)
        self.a = np.array([s.acceleration for s in specs], float)
        self.settle = np.array([s.settle_s for s in specs], float)
        self.periodic = np.array([kinematics.is_periodic(n) for n in self.names])

    def vec(self, joints: dict[str, float]) -> np.ndarray:
        return np.array([joints[n] for n in self.names], float)

    def delta(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = b - a
        d = np.where(self.periodic, (d + 180.0) % 360.0 - 180.0, d)
        return np.abs(d)

    def joint_times(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(trapezoid time, settle time) per joint for distances ``d`` (..., J)."""
        v, a = self.v, self.a
        tri = d < v * v / a
        t = np.where(tri, 2.0 * np.sqrt(d / a), d / v + v / a)
        moving = d > 1e-9
        return np.where(moving, t, 0.0), np.where(moving, self.settle, 0.0)

    def cost(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        t, s = self.joint_times(self.delta(a, b))
        return (t + s).max(axis=-1)


def solve_steps(kin, steps: list[Step]) -> tuple[list[tuple[Step, dict]], list[dict]]:
    """Each step's joint targets solved from home; unreachable steps with their reasons."""
    from btfrig.rig.errors import UnreachableError

    ok, bad = [], []
    for s in steps:
        try:
            pose = kin.inverse(s.view, s.light)
        except UnreachableError as exc:
            bad.append({"step": s.index, "view_index": s.view_index, "light_index": s.light_index,
                        "view": [s.view.theta_deg, s.view.phi_deg], "light": [s.light.theta_deg, s.light.phi_deg],
                        "reason": exc.reason})
            continue
        ok.append((s, pose.joints))
    return ok, bad


def nearest_neighbour(P: np.ndarray, start: np.ndarray, model: MotionModel) -> list[int]:
    n = len(P)
    left = np.ones(n, bool)
    order = []
    cur = start
    for _ in range(n):
        c = model.cost(cur, P)
        c[~left] = np.inf
        i = int(np.argmin(c))
        order.append(i)
        left[i] = False
        cur = P[i]
    return order


def two_opt(P: np.ndarray, start: np.ndarray, order: list[int], model: MotionModel,
            budget_s: float = 3.0) -> list[int]:
    """2-opt on the open path home -> order[0] -> ... -> order[-1] (no return)."""
    t_end = time.perf_counter() + budget_s
    route = np.array(order)
    pts = np.vstack([start[None, :], P[route]])          # index 0 is home, fixed
    improved = True
    while improved and time.perf_counter() < t_end:
        improved = False
        n = len(pts)
        for i in range(0, n - 2):
            if time.perf_counter() > t_end:
                break
            a, b = pts[i], pts[i + 1]
            c_ab = model.cost(a, b)
            js = np.arange(i + 2, n)
            C, D = pts[js], pts[np.minimum(js + 1, n - 1)]
            last = js == n - 1
            c_cd = np.where(last, 0.0, model.cost(C, D))
            new = model.cost(a, C) + np.where(last, 0.0, model.cost(b, D))
            gain = c_ab + c_cd - new
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                j = int(js[k])
                pts[i + 1:j + 1] = pts[i + 1:j + 1][::-1].copy()
                route[i:j] = route[i:j][::-1].copy()
                improved = True
    return route.tolist()


def replay(kin, model: MotionModel, steps: list[Step], timing: CaptureTiming, bracket_s: list[float]
           ) -> tuple[list[PlannedStep], dict]:
    """Walk an order as the executor will: each move solved from the previous position."""
    cur = dict(kin.home_joints())
    out = []
    tot = {"motion_s": 0.0, "settle_s": 0.0, "exposure_s": 0.0, "io_s": 0.0}
    exp_s, io_s = timing.step_s(bracket_s)
    for s in steps:
        pose = kin.inverse(s.view, s.light, current=cur)
        tj, sj = model.joint_times(np.abs(model.vec(pose.joints) - model.vec(cur)))
        k = int(np.argmax(tj + sj)) if len(tj) else 0
        m, st = (float(tj[k]), float(sj[k])) if len(tj) else (0.0, 0.0)
        out.append(PlannedStep(s, pose.joints, m, st))
        tot["motion_s"] += m
        tot["settle_s"] += st
        tot["exposure_s"] += exp_s
        tot["io_s"] += io_s
        cur = pose.joints
    return out, tot


def lower_bound(model: MotionModel, P: np.ndarray, start: np.ndarray, n_steps: int, exp_s: float, io_s: float) -> float:
    if len(P) == 0:
        return 0.0
    allp = np.vstack([start[None, :], P])
    span = np.where(model.periodic, np.minimum(allp.max(0) - allp.min(0), 360.0), allp.max(0) - allp.min(0))
    t, _ = model.joint_times(span)
    distinct = len(np.unique(np.round(P, 6), axis=0))
    min_settle = float(model.settle.min()) if len(model.settle) else 0.0
    return n_steps * (exp_s + io_s) + float(t.max()) + max(distinct - 1, 0) * min_settle


def plan_scan(kin, steps: list[Step], bracket_s: list[float], timing: CaptureTiming = CaptureTiming(),
              budget_s: float = 3.0) -> Plan:
    """Order ``steps`` for the rig ``kin`` (a :class:`rig.kinematics.Kinematics`)."""
    t0 = time.perf_counter()
    model = MotionModel(kin)
    solved, bad = solve_steps(kin, steps)
    start = model.vec(kin.home_joints())
    P = np.array([model.vec(j) for _, j in solved]).reshape(len(solved), len(model.names))
    if len(P):
        order = nearest_neighbour(P, start, model)
        order = two_opt(P, start, order, model, budget_s)
    else:
        order = []
    ordered = [solved[i][0] for i in order]
    planned, tot = replay(kin, model, ordered, timing, bracket_s)
    naive_steps = [s for s, _ in solved]                       # the schedule's view-major order
    _, naive = replay(kin, model, naive_steps, timing, bracket_s)
    exp_s, io_s = timing.step_s(bracket_s)
    plan = Plan(order=planned, unreachable=bad, estimated_s=sum(tot.values()), breakdown=tot,
                naive_estimated_s=sum(naive.values()), naive_breakdown=naive,
                lower_bound_s=lower_bound(model, P, start, len(solved), exp_s, io_s))
    if plan.estimated_s > plan.naive_estimated_s:      # never plan worse than the plain order
        planned, tot = replay(kin, model, naive_steps, timing, bracket_s)
        plan.order, plan.breakdown, plan.estimated_s = planned, tot, sum(tot.values())
    plan.planning_s = time.perf_counter() - t0
    return plan
