"""btfrig tradeoff: what accuracy costs in time, for a job on its simulated rig."""

from __future__ import annotations

import argparse
from pathlib import Path

from btfrig.cli import print_json
from btfrig.cli.args import bounded_int, positive_float
from btfrig.core.errors import EXIT_OK


def _hours(text: str) -> float:
    from btfrig.study.study import parse_hours

    try:
        return parse_hours(text)
    except Exception as exc:  # noqa: BLE001 - argparse reports any parse failure as a usage error
        raise argparse.ArgumentTypeError(str(exc)) from None


def _knob_list(text: str) -> tuple[str, ...]:
    from btfrig.study.knobs import SKIPPABLE

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in SKIPPABLE]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown knob {', '.join(bad) or repr(text)}: choose from "
                                         f"{', '.join(SKIPPABLE)}")
    return names


def cmd_tradeoff(args) -> int:
    from btfrig.study.results import paired_text
    from btfrig.study.study import StudyOptions, run_study

    opts = StudyOptions(quick=args.quick, budget_h=args.budget, target_mae=args.target_mae, target_at=args.target_at,
                        workers=args.workers,
                        scheduler=args.scheduler, joint=args.joint, eval_views=args.eval_views,
                        eval_lights=args.eval_lights, settle_check_steps=args.settle_check_steps,
                        seed=args.seed, dry_run=args.dry_run,
                        calibration=Path(args.calib) if args.calib else None, plan_budget_s=args.plan_budget,
                        progress=not args.quiet, skip=tuple(args.skip),
                        decompose=not args.no_decompose)
    res = run_study(Path(args.job), Path(args.out), opts)
    if args.json:
        print_json(res)
        return EXIT_OK
    if args.dry_run:
        e = res["estimate"]
        print(f"{res['configurations']} configurations; about {e['total_s'] / 60:.1f} min on {e['workers']} worker(s)")
        return EXIT_OK
    rows = {r["key"]: r for r in res["rows"]}
    job = rows[res["job_row"]]
    print(f"\nbtfrig tradeoff: {len(rows)} configurations of {Path(res['job']).name} on {res['scene']!r} "
          f"in {res['seconds'] / 60:.1f} min")
    def at(r):
        return "" if r.get("mae_measured") is None else f", at the measured directions {r['mae_measured']:.2f}"

    print(f"  job's settings  {job['images']} images, night {job['night_h']:.2f} h, MAE {job['mae']:.2f} "
          f"(+- {job['mae_se']:.2f}) over the hemisphere{at(job)}")
    print("  Pareto front    " + "\n                  ".join(
        f"{rows[k]['hours']:7.2f} h  MAE {rows[k]['mae']:6.2f}  {rows[k]['label']}" for k in res["pareto_front"]))
    if res.get("pareto_front_measured"):
        print("  at measured     " + "\n                  ".join(
            f"{rows[k]['hours']:7.2f} h  MAE {rows[k]['mae_measured']:6.2f}  {rows[k]['label']}"
            for k in res["pareto_front_measured"]))
    for a in res["adaptive_vs_regular"]:
        print(f"  adaptive        {a['adaptive']}: MAE {a['mae_adaptive']:.2f} vs regular {a['mae_regular']:.2f} "
              f"({a['ratio']:.2f}x); {paired_text(a.get('paired'), 'adaptive', 'regular')}")
    rec = res["recommendation"]
    if rec is not None:
        if rec.get("path"):
            print(f"  recommended     {rec['label']}: night {rec['night_h']:.2f} h, MAE {rec['mae']:.2f}{at(rec)} "
                  f"({rec['why']})")
            print(f"                  {rec['path']}")
        else:
            print(f"  recommended     nothing fits: {rec['why']}")
    print(f"  report          {res['report']}")
    print(f"  table           {res['csv']}")
    for f in res["figures"]:
        print(f"  figure          {f}")
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tradeoff", help="what accuracy costs in time: sweep a job's knobs on the simulated rig "
                                        "against the truth (table, Pareto front, recommendation)")
    p.add_argument("job", help="scan job TOML with a simulated scene")
    p.add_argument("--out", required=True, help="output folder (its cache/ is reused by a later run)")
    p.add_argument("--quick", action="store_true", help="a few values per knob, a small joint grid and evaluation "
                                                        "(minutes on 2 cores for the demo job)")
    p.add_argument("--budget", type=_hours, default=None, metavar="DURATION",
                   help="recommend the lowest-error settings that fit (6h, 90m, 3600s); writes recommended-scan.toml "
                        "(default: no recommendation by time)")
    p.add_argument("--target-mae", type=positive_float(1000.0), default=None, metavar="MAE",
                   help="recommend the cheapest settings reaching this MAE (CIE Lab); writes recommended-scan.toml "
                        "(default: no recommendation by error)")
    p.add_argument("--target-at", choices=("hemisphere", "measured"), default="hemisphere",
                   help="which accuracy --budget and --target-mae are about: over the hemisphere (the BTF a user gets, "
                        "the reconstruction between the measured directions included; the default) or at the measured "
                        "directions (what the rig and processing get right)")
    p.add_argument("--joint", type=bounded_int(0, 1000), default=None, metavar="N",
                   help="configurations of the joint grid (default 5 with --quick, brackets held at the job's; else 24)")
    p.add_argument("--skip", type=_knob_list, default=(), metavar="KNOB,...",
                   help="hold these knobs at the job's setting (sampling, bracket, settle, resolution, refine, calib, model; "
                        "adaptive: the adaptive "
                        "scan and its regular subset, the costliest rows of a large job; default: none held)")
    p.add_argument("--eval-views", type=bounded_int(1, 256), default=None, metavar="N",
                   help="evaluation views (default 4 with --quick, else 8)")
    p.add_argument("--eval-lights", type=bounded_int(1, 4096), default=None, metavar="N",
                   help="lights per evaluation view (default 24 with --quick, else 48)")
    p.add_argument("--settle-check-steps", type=bounded_int(0, 100000), default=None, metavar="N",
                   help="steps per settle value on the emulated devices (0: none; default 12 with --quick, else 36)")
    p.add_argument("--calib", metavar="CALIB/<date>", default=None,
                   help="a calibration folder of the job's rig (btfrig calibrate rig): the calibration effort rows "
                        "solve from its board images instead of photographing the board again (default: photograph)")
    p.add_argument("--seed", type=bounded_int(0, 2**31 - 1), default=0, help="seed of the study's draws (default 0)")
    p.add_argument("--plan-budget", type=positive_float(600.0), default=0.5, metavar="S",
                   help="seconds of ordering work per planned night (default 0.5; the nights' estimates "
                        "change little beyond it)")
    g = p.add_argument_group("parallel execution")
    g.add_argument("--workers", type=bounded_int(1, 1024), default=None, metavar="N",
                   help="worker processes (default: one per core)")
    g.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="a Dask distributed scheduler (tcp://host:8786 or a scheduler file) to run the tasks on "
                        "(its workers must see --out at the same path; not with --workers; default: local processes)")
    p.add_argument("--no-decompose", action="store_true",
                   help="do not split each row's error into sampling, reconstruction and measurement (saves "
                        "rendering the truth at every measured pair and two fits per row)")
    p.add_argument("--dry-run", action="store_true", help="say how much work and time it would take, then stop")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=cmd_tradeoff, on_interrupt="interrupted; what was measured is cached in OUT/cache "
                   "and reused when the same command runs again")
    register_compare(sub)


def cmd_compare_rigs(args) -> int:
    from btfrig.core.io import remove_output
    from btfrig.core.lock import LockFile
    from btfrig.core.outputs import claim_output
    from btfrig.study.compare_rigs import COMPARE_OUTPUT, CompareOptions, compare_rigs, load_jobs

    out = Path(args.out)
    inputs = [Path(args.schedule), Path(args.scene), *map(Path, args.rigs)]
    jobs = load_jobs(*inputs[:2], inputs[2:])          # every input checked before the folder is touched
    btf = jobs[0].scene.sample.material.btf
    if btf is not None:
        inputs.append(Path(btf))                       # a measured material is an input too
    # a compare-rigs folder is continued (its cache reused) unless --force starts it afresh;
    # anything else that exists is refused (with --force too), as is a link, a held folder or
    # a folder holding one of the inputs
    recognised = COMPARE_OUTPUT.recognise(out) if not out.is_symlink() else False
    claim_output(out, COMPARE_OUTPUT, replace=args.force or recognised, inputs=inputs)
    if args.force and out.exists():
        remove_output(out)
    out.mkdir(parents=True, exist_ok=True)
    opts = CompareOptions(eval_views=args.eval_views, eval_lights=args.eval_lights, plan_budget_s=args.plan_budget,
                          workers=args.workers, seed=args.seed, progress=not args.quiet)
    with LockFile(out / ".lock", f"compare-rigs folder {out}"):
        res = compare_rigs(inputs[0], inputs[1], inputs[2:2 + len(args.rigs)], out, opts, jobs=jobs)
    if args.json:
        print_json(res)
        return EXIT_OK

    def f(x, spec):
        return "-" if x is None else format(x, spec)

    print(f"\nbtfrig compare-rigs: {len(res['rows'])} rigs, scene {res['scene_name']!r}, "
          f"{res['eval_pairs']} evaluation pairs, {res['seconds'] / 60:.1f} min")
    print(f"  {'rig':<22} {'night h':>8} {'unreach.':>8} {'view aim':>15} {'light aim':>15} {'MAE':>14} "
          f"{'at measured':>11}  vs {res['first_rig']}")
    print(f"  {'':<22} {'':>8} {'':>8} {'rms/max deg':>15} {'rms/max deg':>15} {'(+- SE)':>14}")
    for r in res["rows"]:
        vs = "-" if r.get("vs_first_diff") is None else \
            f"{r['vs_first_diff']:+.2f} +- {r['vs_first_se']:.2f} ({r['vs_first_verdict']})"
        mae = r.get("refused") or f"{f(r.get('mae'), '.2f')} +- {f(r.get('mae_se'), '.2f')}"
        print(f"  {r['rig']:<22} {r['night_h']:>8.3f} {100 * (r['unreachable_fraction'] or 0):>7.1f}% "
              f"{f(r['view_aim_rms_deg'], '.3f'):>7}/{f(r['view_aim_max_deg'], '.3f'):<7} "
              f"{f(r['light_aim_rms_deg'], '.3f'):>7}/{f(r['light_aim_max_deg'], '.3f'):<7} {mae:>14} "
              f"{f(r.get('mae_measured'), '.2f'):>11}  {vs}")
    print(f"  table           {res['csv']}")
    print(f"  figure          {res['figure']}")
    return EXIT_OK


def register_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare-rigs", help="one schedule and scene through several rigs: night hours, unreachable "
                                            "steps, aim error and the MAE against the truth (table, figure)")
    p.add_argument("schedule", help="the schedule TOML every rig scans")
    p.add_argument("scene", help="the simulated scene TOML (a measured material too: material = { btf = ... })")
    p.add_argument("rigs", nargs="+", metavar="RIG", help="rig TOML files (kinematic chains, as btfrig plan reads)")
    p.add_argument("--out", required=True, help="output folder (a compare-rigs folder is continued, its cache "
                                                "reused; --force starts it afresh)")
    p.add_argument("--force", action="store_true", help="replace an existing compare-rigs folder (never a folder "
                                                        "in use, one holding an input, or anything else)")
    p.add_argument("--eval-views", type=bounded_int(1, 256), default=4, metavar="N",
                   help="evaluation views (default 4, as tradeoff --quick)")
    p.add_argument("--eval-lights", type=bounded_int(1, 4096), default=24, metavar="N",
                   help="lights per evaluation view (default 24)")
    p.add_argument("--plan-budget", type=positive_float(600.0), default=0.5, metavar="S",
                   help="seconds of ordering work per rig's night (default 0.5)")
    p.add_argument("--workers", type=bounded_int(1, 1024), default=None, metavar="N",
                   help="worker processes (default: one per core)")
    p.add_argument("--seed", type=bounded_int(0, 2**31 - 1), default=0, help="seed of the evaluation design (default 0)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=cmd_compare_rigs, on_interrupt="interrupted; what was measured is cached in OUT/cache "
                   "and reused when the same command runs again on OUT")
