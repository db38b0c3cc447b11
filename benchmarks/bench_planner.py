"""Planner benchmark: scan-time estimate, naive order, lower bounds and gap, the serial vs the
overlapped night, planning time; a reference order from an independent solver (LKH-3 through
elkai) on the same graph in the same run; and the executor's host overhead per step on the
emulated rig.

    uv run python benchmarks/bench_planner.py            # demo + Bonn 81 x 81, three rigs
    uv run python benchmarks/bench_planner.py --quick    # demo only, no emulated run
    uv run python benchmarks/bench_planner.py --budget 3 --lkh-runs 1
    uv run python benchmarks/bench_planner.py --bonn-only --lkh-trials 100   # Bonn rows, LKH capped

The reference on graphs up to --lkh-max-nodes: LKH-3 solves the node graph with each edge at its
best pair of candidates (the planner's node metric: the transition time, periodic joints the
short way), as a path from home (a dummy node pinned next to home). Above that (the Bonn night)
only with --lkh-trials: every node at the configuration the planner realised, exact transition
times, LKH-3 capped at that many trials (its default, one trial per node, takes far too long on
6000 nodes). Either way the candidates along LKH's order are then chosen by the planner's exact
assignment. Ratios are ours / reference and ours / best lower bound. Targets: <= 1.02 x
reference, <= 1.10 x bound. CPU seconds are this process's (the machine may be shared).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RIGS = ["sim-rig", "bonn03-rig", "yale03-rig"]


def _lkh(D: np.ndarray, home: int, runs: int, max_trials: int | None) -> tuple[list[int], float]:
    """LKH-3 (elkai's build) on the symmetric matrix ``D`` (seconds) as a path from ``home``: a
    dummy node next to home for free and far from every other node closes the path into a tour.
    Returns (the order of the other nodes, LKH's seconds)."""
    from elkai import _elkai

    n = len(D) - 1
    E = np.zeros((n + 2, n + 2))
    E[:n + 1, :n + 1] = D
    big = 2.0 * D.max() + 10.0
    E[n + 1, :] = E[:, n + 1] = big
    E[home, n + 1] = E[n + 1, home] = 0.0
    np.fill_diagonal(E, 0.0)
    W = np.round(E * 1000).astype(np.int64)
    params = f"RUNS = {runs}\nPROBLEM_FILE = :stdin:\n" + (f"MAX_TRIALS = {max_trials}\n" if max_trials else "")
    problem = (f"TYPE : TSP\nDIMENSION : {n + 2}\nEDGE_WEIGHT_TYPE : EXPLICIT\nEDGE_WEIGHT_FORMAT : FULL_MATRIX\n"
               "EDGE_WEIGHT_SECTION\n" + "\n".join(" ".join(map(str, row)) for row in W) + "\n")
    t0 = time.perf_counter()
    tr = [i - 1 for i in _elkai.solve_problem(params, problem)]
    sec = time.perf_counter() - t0
    k = tr.index(home)
    tr = tr[k:] + tr[:k]
    if tr[1] == n + 1:
        tr = [tr[0]] + tr[1:][::-1]
    return [u for u in tr[1:] if u not in (home, n + 1)], sec


def reference_lkh(g, runs: int, configs=None, max_trials: int | None = None) -> tuple[float, float]:
    """(exact cost of LKH-3's order, LKH's seconds) on graph ``g`` (acquisition.tour.Graph).

    Small graphs: every edge at its best pair of candidates (the planner's node metric, turn
    counts folded). Large graphs (``configs`` given, (n, J) per node): every node at the
    configuration the planner realised, exact transition times (the metric the planner's large
    search works in), LKH-3 capped at ``max_trials`` trials. Either way LKH's order then gets the
    planner's exact choice of candidates (the same dynamic programming)."""
    from btfrig.acquisition import tour

    n = g.n
    if configs is None:
        metric = tour.NodeMetric(g)
    else:
        metric = tour.ConfigMetric(g, configs)
    D = np.zeros((n + 1, n + 1))
    idx = np.arange(n + 1)
    for u in range(0, n + 1, 256):
        rows = np.arange(u, min(u + 256, n + 1))
        D[rows] = metric(np.repeat(rows, n + 1), np.tile(idx, len(rows))).reshape(len(rows), n + 1)
    D = np.maximum(D, D.T)                   # symmetric up to rounding
    order, sec = _lkh(D, n, runs, max_trials)
    _, cfg = tour.assign(g, order)
    return tour.path_cost(g, cfg), sec


def graph_of(kin, steps, timing, bracket):
    from btfrig.acquisition import tour
    from btfrig.acquisition.planner import group_nodes, solve_steps

    C, _, _ = solve_steps(kin, steps)
    nodes, cands, coefs = group_nodes(C, C.solved())
    C_, X, P, _ = timing.parts(bracket)             # the planner's floor: the bracket's transfer
    g = tour.Graph(kin.motion, kin.motion.home.copy(), cands, coefs, X if timing.overlap else 0.0)
    return g, {steps[i].index: u for u, members in enumerate(nodes) for i in members}


def plan_row(job_path: Path, rig: str, budget: float, lkh_runs: int, lkh_max_nodes: int,
             lkh_trials: int | None = None):
    from btfrig.acquisition import tour
    from btfrig.acquisition.planner import plan_scan
    from btfrig.job import load_job
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.kinematics import Kinematics

    job = load_job(job_path)
    cfg = load_rig_config(ROOT / "configs" / f"{rig}.toml")
    kin = Kinematics(cfg)
    steps = job.schedule.steps()
    bracket = job.schedule.exposure.planning_bracket()
    timing = job.timing.capture_timing()
    t0 = time.process_time()
    plan = plan_scan(kin, steps, bracket, timing, budget)
    cpu = time.process_time() - t0
    s = plan.summary()
    row = {"job": job_path.stem, "rig": rig, "steps": s["steps"], "nodes": s["solver"]["nodes"],
           "estimated_s": s["estimated_s"], "naive_s": s["naive_estimated_s"], "bound_s": s["lower_bound_s"],
           "gap_%": s["gap_percent"], "serial_s": s["serial_estimated_s"],
           "overlap_saves_%": 100 * (1 - s["estimated_s"] / s["serial_estimated_s"]) if s["serial_estimated_s"] else 0,
           "plan_wall_s": s["planning_s"], "plan_cpu_s": cpu,
           "solve_independent_s": sum(v for k, v in s["planning_phases_s"].items() if k not in ("solve", "total_cpu"))
           + s["solver"].get("setup_cpu_s", 0.0),
           "stopped_by": s["solver"]["stopped_by"]}
    # the same graph, solved by LKH-3; our path cost on it, for the ratio
    g, step_node = graph_of(kin, steps, timing, bracket)
    row["ours_path_s"] = s["solver"]["path_cost_s"]
    if g.n >= 3 and (g.n <= lkh_max_nodes or lkh_trials):
        configs = None
        if g.n > tour.DENSE_MAX:                 # the planner's realisation, node by node
            configs = np.zeros((g.n, len(g.home)))
            for ps in plan.order:
                configs[step_node[ps.step.index]] = kin.motion.vec(ps.joints)
        ref, sec = reference_lkh(g, lkh_runs, configs, lkh_trials if g.n > lkh_max_nodes else None)
        fixed = s["estimated_s"] - row["ours_path_s"]
        row["ref_s"] = ref + fixed
        row["ref_solver_s"] = sec
        row["vs_ref"] = s["estimated_s"] / row["ref_s"]
    row["vs_bound"] = s["estimated_s"] / s["lower_bound_s"] if s["lower_bound_s"] else None
    return row


def host_overhead(budget: float, steps_max: int = 12, scale: float = 1.0) -> dict:
    """Executor on the emulated rig (sim-rig, demo scene): wall time per step minus the modelled
    device time (the plan's per-step estimate at this time scale), as a fraction of the real step."""
    import tempfile

    from btfrig import pipeline
    from btfrig.job import load_job

    tmp = Path(tempfile.mkdtemp(prefix="bench-planner-"))
    job_text = (ROOT / "configs" / "demo-scan.toml").read_text()
    sched = tmp / "sched.toml"
    sched.write_text((ROOT / "configs" / "schedules" / "demo-9x9.toml").read_text()
                     .replace('theta_deg = [0.0, 30.0, 60.0]\nn_phi = [1, 4, 4]', 'theta_deg = [30.0]\nn_phi = [3]', 1))
    job_path = tmp / "job.toml"
    job_path.write_text(job_text.replace('"sim-rig.toml"', f'"{ROOT}/configs/sim-rig.toml"')
                        .replace('"schedules/demo-9x9.toml"', f'"{sched}"')
                        .replace('"scenes/flat.toml"', f'"{ROOT}/configs/scenes/flat.toml"')
                        .replace("time_scale = 50.0", f"time_scale = {scale}"))
    job = load_job(job_path)
    folder = pipeline.create_scan_from_job(tmp / "scan", job, budget_s=budget, oracle=True)   # timing only: no rectification
    plan = folder.manifest()["plan"]
    t0 = time.perf_counter()
    pipeline.scan(folder, progress=False)
    wall = time.perf_counter() - t0
    recs = folder.read_journal().records.values()
    span = max(r["t_end"] for r in recs) - min(r["t_start"] for r in recs)
    n = plan["steps"]
    device_wall = plan["estimated_s"] / scale
    over = (span - device_wall) / n
    return {"steps": n, "estimated_s": plan["estimated_s"], "measured_device_s": span * scale,
            "model_vs_executor_%": 100 * (span * scale / plan["estimated_s"] - 1),
            "host_overhead_per_step_s": over, "real_step_s": plan["estimated_s"] / n,
            "overhead_fraction_%": 100 * over / (plan["estimated_s"] / n), "scan_wall_s": wall}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=3.0)
    ap.add_argument("--quick", action="store_true", help="demo job only, no emulated run")
    ap.add_argument("--lkh-runs", type=int, default=1)
    ap.add_argument("--lkh-max-nodes", type=int, default=1500,
                    help="above this size the reference runs only with --lkh-trials")
    ap.add_argument("--lkh-trials", type=int, default=None,
                    help="LKH-3's MAX_TRIALS on graphs above --lkh-max-nodes (default: no reference there)")
    ap.add_argument("--rigs", default=",".join(RIGS))
    ap.add_argument("--bonn-only", action="store_true", help="the Bonn 81 x 81 night only")
    args = ap.parse_args()
    jobs = ([] if args.bonn_only else [ROOT / "configs" / "demo-scan.toml"]) + \
        ([] if args.quick else [ROOT / "configs" / "real-scan.toml"])
    rows = []
    for job in jobs:
        for rig in args.rigs.split(","):
            r = plan_row(job, rig, args.budget, args.lkh_runs, args.lkh_max_nodes, args.lkh_trials)
            rows.append(r)
            ref = f"{r['ref_s']:10.1f} {r['vs_ref']:6.3f}x ({r['ref_solver_s']:.1f} s)" if "ref_s" in r else \
                "   (reference skipped)"
            print(f"{r['job']:12s} {r['rig']:11s} {r['steps']:5d} steps {r['nodes']:5d} nodes | est "
                  f"{r['estimated_s']:9.1f} naive {r['naive_s']:9.1f} bound {r['bound_s']:9.1f} gap {r['gap_%']:5.1f} % "
                  f"({r['vs_bound']:.3f}x) | serial {r['serial_s']:9.1f} overlap saves {r['overlap_saves_%']:5.1f} % | "
                  f"plan {r['plan_wall_s']:5.1f} s wall, {r['plan_cpu_s']:5.1f} s cpu, solve-independent "
                  f"{r['solve_independent_s']:4.2f} s ({r['stopped_by']}) | LKH-3 {ref}", flush=True)
    if not args.quick and not args.bonn_only:
        h = host_overhead(args.budget)
        print(f"emulated rig, {h['steps']} steps: estimated {h['estimated_s']:.1f} s, executor {h['measured_device_s']:.1f} s "
              f"({h['model_vs_executor_%']:+.1f} %); host overhead {1000 * h['host_overhead_per_step_s']:.0f} ms per "
              f"step = {h['overhead_fraction_%']:.1f} % of a {h['real_step_s']:.2f} s step", flush=True)


if __name__ == "__main__":
    main()


RUN_JOBS = {"tiny": (["demo-scan"], ["sim-rig"], 0.5), "default": (["demo-scan"], RIGS, 3.0),
            "full": (["demo-scan", "real-scan"], RIGS, 3.0)}


def run(size: str, repeats: int) -> list:
    """Figures for the benchmark runner: planning wall time per job and rig, against LKH-3 (the
    independent solver a user would pick) on the same graph; the plan's quality in ``extra``."""
    from benchmarks import Figure

    jobs, rigs, budget = RUN_JOBS[size]
    figs = []
    for job in jobs:
        for rig in rigs:
            rows = [plan_row(ROOT / "configs" / f"{job}.toml", rig, budget, 1, 1500) for _ in range(max(1, repeats))]
            r = rows[-1]
            peer = [x["ref_solver_s"] for x in rows if "ref_solver_s" in x]
            figs.append(Figure(f"planner.{job}.{rig}", f"{r['steps']} steps, {r['nodes']} nodes, budget {budget} s",
                               [x["plan_wall_s"] for x in rows], "LKH-3 (elkai) on the same graph" if peer else None,
                               peer or None,
                               {k: r.get(k) for k in ("estimated_s", "naive_s", "bound_s", "gap_%", "vs_ref",
                                                       "vs_bound", "serial_s", "stopped_by")}))
    return figs
