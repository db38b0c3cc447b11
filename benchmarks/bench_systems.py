"""Planning a Bonn 81 x 81 night on every shipped rig, and the inverse kinematics' solutions per
second: the must-have of the chain issue is that such a night plans within the budget it is given
plus at most ``PLAN_SLACK_S`` (2 s) CPU seconds, on any shipped rig.

    uv run python benchmarks/bench_systems.py                 # every rig, budget 5 s
    uv run python benchmarks/bench_systems.py --budget 3 --rigs yale03-rig,seed/curet99-rig
    uv run python -m benchmarks --only systems                # through the runner

A row per rig (``configs/*-rig.toml`` and ``configs/seed/*-rig.toml``): the steps, the unreachable
ones, the planned night, the plan's CPU seconds (this process's ``time.process_time``: the
machine may be shared, wall time is not the figure) against budget + slack, and the inverse
kinematics alone: ``rig.ik.solve_candidates`` on the 6561 requests, its CPU seconds, the
solutions it returned (every branch and turn count) and solutions per CPU second. A dome (a
camera array, nothing moves) has no inverse kinematics: its row has the dome planner's figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def shipped_rigs() -> list[str]:
    """Every shipped rig file, as a path under configs/ without the suffix."""
    out = [p.stem for p in sorted((ROOT / "configs").glob("*-rig.toml"))]
    out += [f"seed/{p.stem}" for p in sorted((ROOT / "configs" / "seed").glob("*-rig.toml"))]
    return out


def bonn_schedule():
    from btfrig.acquisition.schedule import Schedule
    from btfrig.core.config import validate_config

    return validate_config({"name": "bonn81x81", "views": {"kind": "bonn81"}, "lights": {"kind": "bonn81"},
                            "exposure": {"bracket_s": [0.01, 0.04]}}, Schedule)


def row(rig: str, budget: float) -> dict:
    from btfrig.acquisition.planner import PLAN_SLACK_S
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.kinematics import Kinematics
    from btfrig.scanning.plan import plan_schedule

    cfg = load_rig_config(ROOT / "configs" / f"{rig}.toml")
    sched = bonn_schedule()
    steps = sched.steps()
    out = {"rig": rig, "steps": len(steps), "budget_s": budget, "limit_cpu_s": budget + PLAN_SLACK_S}
    if not cfg.is_array:
        import numpy as np

        from btfrig.rig.ik import solve_candidates

        kin = Kinematics(cfg)
        V = np.array([[s.view.theta_deg, s.view.phi_deg] for s in steps], float)
        L = np.array([[s.light.theta_deg, s.light.phi_deg] for s in steps], float)
        c0 = time.process_time()
        C = solve_candidates(kin, V, L, kin.motion)
        ik = time.process_time() - c0
        out.update({"ik_cpu_s": ik, "ik_solutions": int(len(C.step)), "ik_reachable": int(C.solved().sum()),
                    "ik_solutions_per_s": len(C.step) / ik if ik > 0 else None,
                    "ik_requests_per_s": len(steps) / ik if ik > 0 else None})
    c0 = time.process_time()
    plan = plan_schedule(cfg, sched, budget_s=budget)
    cpu = time.process_time() - c0
    out.update({"unreachable": len(plan.unreachable), "estimated_h": plan.estimated_s / 3600.0, "plan_cpu_s": cpu,
                "within_limit": cpu <= budget + PLAN_SLACK_S,
                "stopped_by": (plan.solver or {}).get("stopped_by") if isinstance(plan.solver, dict) else None})
    return out


def run(size: str, repeats: int):
    """The runner's entry: the Bonn night on every shipped rig at a 5 s budget ("tiny": the default
    rig only, at 0.5 s)."""
    from benchmarks import Figure

    rigs, budget = (["sim-rig"], 0.5) if size == "tiny" else (shipped_rigs(), 5.0)
    figs = []
    for rig in rigs:
        rows = [row(rig, budget) for _ in range(max(1, repeats))]
        last = rows[-1]
        figs.append(Figure(f"systems.plan_bonn81.{rig.replace('/', '.')}",
                           f"{rig}: Bonn 81 x 81 ({last['steps']} steps), budget {budget:g} s, CPU s",
                           [r["plan_cpu_s"] for r in rows], extra={k: v for k, v in last.items() if k != "plan_cpu_s"}))
    return figs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=5.0)
    ap.add_argument("--rigs", default=None, help="comma-separated, e.g. yale03-rig,seed/curet99-rig (default: all)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rigs = args.rigs.split(",") if args.rigs else shipped_rigs()
    rows = []
    for rig in rigs:
        r = row(rig, args.budget)
        rows.append(r)
        if not args.json:
            ik = (f"IK {r['ik_cpu_s']:5.2f} s cpu, {r['ik_solutions']:6d} solutions, "
                  f"{r['ik_solutions_per_s']:9.0f} /s" if "ik_cpu_s" in r else "IK n/a (dome)")
            print(f"{rig:22s} {r['steps']:5d} steps {r['unreachable']:5d} unreachable | est {r['estimated_h']:6.2f} h | "
                  f"plan {r['plan_cpu_s']:5.2f} s cpu (limit {r['limit_cpu_s']:g}: "
                  f"{'ok' if r['within_limit'] else 'OVER'}) | {ik}", flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0 if all(r["within_limit"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
