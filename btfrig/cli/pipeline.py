"""btfrig demo / plan / scan / status / verify / rectify / report."""

from __future__ import annotations

import argparse
from contextlib import contextmanager
from pathlib import Path

from btfrig.cli.args import bounded_int, positive_float
from btfrig.cli import err as _err
from btfrig.cli import print_json
from btfrig.core.errors import (
    EXIT_FAILED,
    EXIT_INCOMPLETE,
    EXIT_INTERRUPTED,
    EXIT_LOCKED,
    EXIT_NO_SPACE,
    EXIT_OK,
    EXIT_OPERATOR,
    EXIT_PAUSE_LIMIT,
    EXIT_USAGE,
    BtfrigError,
    NoSpace,
    OperatorNeeded,
    PausedTooLong,
)


class _Module:
    """A module imported when a command first uses one of its names, not when the command line
    is parsed: the scanner, rectification, the demo (with the stores and zarr) cost about a second
    of CPU to import, which ``btfrig status``, ``btfrig pause`` and every parser build of a rig
    command paid (each ``btfrig`` process). An attribute is looked up on the module at each use,
    so a name replaced on the module (a test's monkeypatch) is the one called."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr: str):
        import importlib

        return getattr(importlib.import_module(self._name), attr)


runtime = _Module("btfrig.runtime")
demo = _Module("btfrig.demo")
processing = _Module("btfrig.processing")
scanning = _Module("btfrig.scanning")
_executor = _Module("btfrig.acquisition.executor")


def ScanFolder(path: Path):  # noqa: N802 - the class's name, imported on first use
    """:class:`btfrig.formats.scan.ScanFolder` of ``path``."""
    from btfrig.formats.scan import ScanFolder as _ScanFolder

    return _ScanFolder(path)


def cmd_demo(args) -> int:
    from btfrig.core.io import remove_output
    from btfrig.core.outputs import claim_output
    from btfrig.formats.scan import SCAN_OUTPUT

    out = Path(args.out)
    if claim_output(out, SCAN_OUTPUT, replace=args.force).exists() and args.force:
        remove_output(out)               # a scan folder no process holds (claim_output checked)
    res = demo.demo(out, progress=not args.quiet, n_components=args.k,
                        calib_root=Path(args.calib_root) if args.calib_root else None,
                        oracle=args.oracle_calibration, camera=args.camera)
    if args.json:
        print_json(res)
        return EXIT_OK
    t = res["timings_s"]
    via = " through pylon's camera emulation" if res.get("camera") == "pylon" else ""
    print(f"\nbtfrig demo: simulated rig ({res['rig']}: drivers talking to emulated devices), "
          f"{res['steps']} steps ({res['frames']} raw frames{via})")
    plan = res.get("plan") or {}
    if plan:
        print(f"  plan            {plan['estimated_s'] / 60:.1f} min on the real rig in planned order, "
              f"{plan['naive_estimated_s'] / 60:.1f} min view-major, lower bound {plan['lower_bound_s'] / 60:.1f} min")
        aim = plan.get("kinematics") or {}
        if aim.get("model") == "calibrated":
            print(f"  aim             joints through the calibrated rig geometry: views off the pole within "
                  f"{aim.get('view_error_deg_max_off_pole') or 0.0:.4f} deg of the schedule's "
                  f"({aim.get('aim_floor_deg', 0.0):.3f} deg at the pole, out of the camera's reach)")
        else:
            print(f"  aim             joints from the nominal kinematics ({aim.get('reason', 'the rig config')})")
    cal = res.get("calibration") or {}
    if cal.get("oracle"):
        print("  calibration     oracle: the scene's true camera (comparison run)")
    else:
        print(f"  calibration     {cal.get('path')}  ({'reused: the rig is unchanged' if cal.get('reused') else 'new'})")
    print(f"  scan folder     {res['scan_folder']}")
    print(f"  BTF             {res['btf']}  (pitch {res['pixel_pitch_mm']:.3f} mm)")
    print(f"  ground truth    {res['truth']}")
    print(f"  model           {res['model']['path']}  (PCA RF, k = {res['model']['n_components']}, "
          f"{res['model']['compression_ratio']:.2f}:1)")
    print(f"  registration    corner RMS <= {res['registration_rms_px_max']:.3f} px, "
          f">= {res['registration_tags_min']} tags per view")
    print(f"  MAE CIE Lab     model vs measured {res['mae_lab_model_vs_measured']:.3f}, "
          f"measured vs truth {res['mae_lab_measured_vs_truth']:.3f} (nominal directions), "
          f"{res.get('mae_lab_measured_vs_truth_texel_dirs', float('nan')):.3f} (each texel's own)")
    print(f"  time (here)     plan {t['plan_s']:.1f} s, scan {t['scan_s']:.1f} s, rectify {t['rectify_s']:.1f} s, fit {t['fit_s']:.2f} s, "
          f"report {t['report_s']:.1f} s")
    cpu = res.get("cpu_s") or {}
    if cpu:
        stages = ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in cpu.items())
        print(f"  CPU (here)      {stages}; {sum(cpu.values()):.1f} s in all (this process and its children)")
    for f in res["figures"]:
        print(f"  figure          {f}")
    return EXIT_OK


def cmd_plan(args) -> int:
    from btfrig.job import load_job

    job = load_job(args.job)
    for flag, out in (("--reach", args.reach), ("--chain-figure", args.chain_figure)):
        if out and not Path(out).parent.is_dir():
            from btfrig.core.errors import InputError

            raise InputError(f"{flag} {out}: the folder {Path(out).parent} does not exist")
    calibration = None
    calib = Path(args.calib) if args.calib else job.calibration_path
    if calib is not None:
        from btfrig.calibrating.source import CalibrationSource

        calibration = CalibrationSource.for_job(job, calib)        # (another rig's calibration is refused)
    plan = scanning.plan_job(job, args.plan_budget, calibration)
    d = plan.summary()
    if args.reach:
        from btfrig.scanning.reach import reach_map, write_reach_figure

        vstep, lstep = args.reach_grid
        m = reach_map(job.rig, view_step_deg=vstep, light_step_deg=lstep)
        write_reach_figure(Path(args.reach), m)
        d["reach"] = {**m.summary(), "figure": str(args.reach)}
    if args.chain_figure:
        from btfrig.scanning.chainfigure import write_chain_figure

        first = plan.order[0].joints if plan.order and isinstance(plan.order[0].joints, dict) else None
        write_chain_figure(Path(args.chain_figure), job.rig, joints=first)
        d["chain_figure"] = str(args.chain_figure)
    if args.json:
        if args.steps:
            d["order"] = [{"step": p.step.index, "view_index": p.step.view_index, "light_index": p.step.light_index,
                           **({"scale_index": p.step.scale_index} if p.step.scale_index is not None else {}),
                           "joints": p.joints, "motion_s": round(p.motion_s, 4), "settle_s": round(p.settle_s, 4)}
                          for p in plan.order]
        print_json(d)
        return EXIT_OK
    from rich.console import Console
    from rich.table import Table

    from btfrig.acquisition.planner import hms

    dome = d.get("dome")
    naive = "one flash at a time" if dome else "view-major"
    t = Table(title=f"plan: {job.schedule.name} on {job.rig.name} ({d['steps']} steps)")
    t.add_column("")
    t.add_column("total", justify="right")
    kinds = list(d["breakdown"])
    for k in kinds:
        t.add_column(k.removesuffix("_s").replace("_", " "), justify="right")
    for name, tot, br in (("planned order", d["estimated_s"], d["breakdown"]),
                          (f"naive ({naive})", d["naive_estimated_s"], d["naive_breakdown"])):
        t.add_row(name, hms(tot), *(hms(br.get(k, 0.0)) for k in kinds))
    t.add_row("lower bound", hms(d["lower_bound_s"]), *([""] * len(kinds)))
    Console().print(t)
    if dome:
        print(f"{dome['shots']} shots (one flash, every camera with a step for it), flashes in groups of "
              f"{dome['group_flashes']} per exposure round")
        if dome.get("raw_images") and dome["raw_images"] < d["steps"] * len(dome.get("bracket_s") or [1]):
            print(f"{dome['raw_images']} raw images: a kaleidoscope's one image per shot holds all its views")
        print(f"planned order is {d['speedup_vs_naive']:.2f}x faster than {naive}; "
              f"planning took {d['planning_s']:.1f} s")
    elif d["steps"]:
        gap = d["gap_percent"]
        bounds = ", ".join(f"{k} {hms(v)}" for k, v in d["bounds_s"].items())
        mode = "capture overlapped with motion" if d["overlap"] else "capture after each move (serial)"
        print(f"estimated {hms(d['estimated_s'])} ({mode}), naive {hms(d['naive_estimated_s'])}, "
              f"best lower bound {hms(d['lower_bound_s'])}, gap {gap:.1f} %" if gap is not None else "")
        print(f"  bounds: {bounds}")
        if d["overlap"]:
            print(f"  serial executor: {hms(d['serial_estimated_s'])} "
                  f"({100 * (1 - d['estimated_s'] / d['serial_estimated_s']):.1f} % saved by overlapping)")
        sv = d["solver"]
        print(f"planned order is {d['speedup_vs_naive']:.2f}x faster than view-major; planning took "
              f"{d['planning_s']:.1f} s ({sv['nodes']} configurations, budget {sv['budget_s']:g} s, "
              f"stopped by {sv['stopped_by']})")
        if sv["stopped_by"] == "wall clock":
            print("  note: the machine was too slow for the budget's work; the order depends on its speed")
    aim = d.get("kinematics") or {}
    if aim.get("model") == "calibrated":
        src = aim.get("calibration") or aim.get("source", "")
        print(f"joint targets aim through the calibrated rig geometry ({src}): views off the pole within "
              f"{aim.get('view_error_deg_max_off_pole') or 0.0:.4f} deg of the schedule's "
              f"({aim['aim_floor_deg']:.3f} deg out of the camera's reach at the pole)")
    elif not dome:
        print(f"joint targets from the nominal kinematics ({aim.get('reason', 'the rig config')})")
    if d.get("estimated_bytes"):
        print(f"the scan writes about {d['estimated_bytes'] / 1e9:.2f} GB (raw DNG + HDR EXR)")
    if d["unreachable"]:
        print(f"{len(d['unreachable'])} unreachable steps:")
        for u in d["unreachable"][:20]:
            print(f"  step {u['step']}: view {u['view']}, light {u['light']}: {u['reason']}")
        if len(d["unreachable"]) > 20:
            print(f"  ... and {len(d['unreachable']) - 20} more (--json lists all)")
    if args.reach:
        r = d["reach"]
        why = ", ".join(f"{k} {v}" for k, v in r["by_reason"].items() if k != "reachable")
        print(f"reachability map: {r['reachable']} of {r['pairs']} view x light pairs reachable "
              f"({100 * r['reachable_fraction']:.1f} %; views reached up to theta "
              f"{r['max_view_theta_reached_deg']}, lights up to {r['max_light_theta_reached_deg']} deg); "
              f"{why or 'none unreachable'}; written to {r['figure']}")
    if args.chain_figure:
        print(f"chain figure written to {args.chain_figure}")
    return EXIT_OK


def cmd_scan(args) -> int:
    from btfrig.acquisition.lock import LockedError
    from btfrig.scanning.adaptive import is_adaptive_folder, run_adaptive
    from btfrig.rig.errors import DeviceError

    job = adaptive = folder = adaptive_calibration = None
    created = False                       # this command made the folder (a refused start removes it)
    night_notes: list[str] = []
    if args.resume_only and not args.night:
        _err("--resume-only goes with --night ROOT")
        return EXIT_USAGE
    if args.dry_run:
        if args.sample:
            _err("--sample goes with a scan, not with --dry-run (nothing is captured)")
            return EXIT_USAGE
        return _dry_run(args)
    if args.steps or args.speed is not None or args.with_camera:
        _err("--steps, --speed and --with-camera go with --dry-run")
        return EXIT_USAGE
    if args.night:
        if args.resume or args.out or not args.job:
            _err("--night ROOT takes JOB and no --out or --resume (the folder is chosen in ROOT)")
            return EXIT_USAGE
        from btfrig.job import load_job
        from btfrig.scanning.night import choose_night_folder

        job = load_job(args.job)
        choice = choose_night_folder(job, Path(args.night), resume_only=args.resume_only)
        night_notes = choice.notes
        for n in night_notes:
            _err(f"note: {n}")
        if choice.folder is None:
            if args.json:
                print_json({"folder": None, "resumed": False, "notes": night_notes})
            else:
                print(f"nothing to resume: no incomplete scan of {job.path.name} in {args.night}")
            return EXIT_OK
        if choice.resume:
            args.resume = str(choice.folder)
        else:
            args.out = str(choice.folder)
            Path(args.night).mkdir(parents=True, exist_ok=True)
    if args.resume:
        if is_adaptive_folder(Path(args.resume)):
            adaptive = Path(args.resume)
        else:
            folder = ScanFolder(Path(args.resume))
            folder.manifest()
            if args.job:
                from btfrig.job import load_job
                from btfrig.scanning.night import check_resume_job

                check_resume_job(job or load_job(args.job), folder)
            scanning.check_aim(folder, Path(args.calib) if args.calib else None)
    else:
        if not (args.job and args.out):
            _err("a new scan needs JOB and --out DIR (or --resume DIR)")
            return EXIT_USAGE
        ScanFolder(Path(args.out))          # a file there (or on the way) is refused before any planning
        from btfrig.job import load_job

        job = load_job(args.job)
        calib = Path(args.calib) if args.calib else None
        if job.schedule.adaptive is not None:
            if args.plan_budget is not None:
                job = job.model_copy(update={"executor": job.executor.model_copy(
                    update={"plan_budget_s": args.plan_budget})})
            from btfrig.calibrating.source import scan_calibration

            # refused here, as for any scan, when a simulated job has no calibration
            adaptive_calibration = scan_calibration(job, calib, args.oracle_calibration)
            adaptive = Path(args.out)       # passes are planned one at a time (unreachable pairs left out)
        else:
            try:
                folder = scanning.create_scan_from_job(Path(args.out), job, args.skip_unreachable,
                                                       args.plan_budget, calib=calib,
                                                       oracle=args.oracle_calibration)
                created = True
            except scanning.UnreachableSteps as exc:
                _err(str(exc))
                return EXIT_USAGE
    where = adaptive if adaptive is not None else folder.root
    if args.sample and adaptive is not None:
        _err("--sample: an adaptive scan has no prompt for the sample yet; place it before the command")
        return EXIT_USAGE
    notes: list[str] = []
    notifier = _notifier(folder)
    watch = None
    if folder is not None and notifier.enabled:
        from btfrig.notify import NightWatch

        watch = NightWatch(folder.root, notifier, _planned_step_s(folder)).start()
    failure, refused = None, False
    try:
        if adaptive is not None:
            res = run_adaptive(adaptive, job, progress=not args.quiet, notes=notes,
                               calibration=adaptive_calibration)
        else:
            summary = scanning.scan(folder, progress=not args.quiet, notes=notes,
                                    prompts=scanning.sample_prompts(folder, args.sample) if args.sample else None,
                                    notify=lambda title, body: notifier.send("prompt", title, body))
    except LockedError as exc:
        _err(str(exc))
        failure = (EXIT_LOCKED, str(exc))
        refused = True
    except _executor.ScanInterrupted as exc:
        _err(f"{exc} {where}")
        failure = (EXIT_INTERRUPTED, "interrupted (Ctrl-C or SIGTERM)")
    except NoSpace as exc:
        _err(f"{exc}\n  the rig was made safe; then `btfrig scan --resume {where}`")
        failure = (EXIT_NO_SPACE, str(exc))
    except PausedTooLong as exc:
        _err(f"{exc}; the scan folder is consistent: resume with `btfrig scan --resume {where}`")
        failure = (EXIT_PAUSE_LIMIT, str(exc))
    except OperatorNeeded as exc:
        _err(str(exc))
        failure = (EXIT_OPERATOR, str(exc))
    except _executor.StepFailed as exc:
        _err(f"{exc}\n  the rig was made safe; the scan folder is consistent: "
             f"resume with `btfrig scan --resume {where}`")
        failure = (EXIT_FAILED, str(exc))
    except DeviceError as exc:
        _err(f"device error while connecting or homing: {exc}\n  the rig was made safe; "
             f"resume with `btfrig scan --resume {where}` once it is fixed")
        failure = (EXIT_FAILED, f"device error while connecting or homing: {exc}")
        refused = True
    except BtfrigError as exc:
        _err(str(exc))
        failure = (exc.exit_code, str(exc))
    finally:
        if watch is not None:
            watch.stop()
    removed = False
    if refused and created and _nothing_captured(folder):
        # refused before its first step (the rig's lock, a device that does not connect): the
        # folder this command made holds nothing, and would block the same --out next time
        from btfrig.core.io import remove_output

        remove_output(folder.root)
        removed = True
        _err(f"nothing was captured: {folder.root} was removed (the same command starts the scan again)")
    elif folder is not None:
        _log_run_end(folder, failure)
        _write_night_report(folder)
    if failure is not None:
        code, why = failure
        from btfrig.notify import failure_message

        title, body = failure_message(Path(where), code, why, None if removed else _progress_line(folder))
        if removed:
            body = body.replace(f"Resume it with: btfrig scan --resume {where}", "Nothing was captured and the "
                                f"folder was removed: run the same command again once it is fixed")
        notifier.send("stopped" if code == EXIT_INTERRUPTED else "failure", title, body)
        return code
    if adaptive is not None:
        res["notes"] = notes
        if args.json:
            print_json(res)
        else:
            print(f"adaptive scan {res['folder']}: {res['images']} of {res['budget']} images in "
                  f"{len(res['passes'])} passes (" + ", ".join(str(p["images"]) for p in res["passes"]) +
                  f") over a {res['domain'][0]} x {res['domain'][1]} domain; planned "
                  f"{res['planned_total_s'] / 60:.1f} min on the rig")
            print(f"  BTF             {res['btf']}  (sparse: 'measured' says which images)")
            if res["truth"]:
                print(f"  ground truth    {res['truth']}")
            for n in notes:
                print(f"  note: {n}")
        return EXIT_OK
    d = summary.as_dict()
    d["folder"] = str(folder.root)
    d["notes"] = night_notes + notes
    d["truth"] = None
    from btfrig.acquisition.executor import measured_timing

    d["measured_timing"] = measured_timing(folder.log_path)
    if runtime.manifest_scene(folder) is not None:
        # a simulated scan gets its ground truth next to it, as the demo does
        d["truth"] = str(scanning.write_sim_truth(folder))
    notifier.send("finish", f"btfrig: scan {folder.root.name} finished",
                  f"The scan in {folder.root} is complete: {d['steps_captured']} steps captured, "
                  f"{d['steps_recaptured']} captured again, {d['steps_done_before']} done before, of "
                  f"{d['steps_total']}, in {d['seconds'] / 3600:.2f} h.\nNext: btfrig rectify {folder.root}")
    if args.json:
        print_json(d)
    else:
        print(f"scan {folder.root}: {d['steps_captured']} captured, {d['steps_recaptured']} recaptured, "
              f"{d['steps_done_before']} already done of {d['steps_total']} in {d['seconds']:.1f} s")
        for p in d["problems"] + notes:
            print(f"  note: {p}")
        if d["truth"]:
            print(f"  ground truth    {d['truth']}")
        m = d["measured_timing"]
        if m:
            timing = folder.manifest().timing
            planned = timing.as_json() if timing is not None else {}
            sug = m["suggested_timing"]
            print("  measured        per frame beyond its exposure " + f"{m['expose_beyond_exposure_s'] * 1e3:.1f} ms, "
                  f"transfer {m['transfer_s'] * 1e3:.1f} ms, host work {m['io_s'] * 1e3:.1f} ms (medians of "
                  f"{m['steps']} steps; scan.log 'frame_times')")
            print("  [timing]        measured: " + ", ".join(f"{k} = {v:.4f}" for k, v in sug.items())
                  + "; planned with: " + ", ".join(f"{k} = {planned.get(k, 'default')}" for k in sug))
    return EXIT_OK


def _dry_run(args) -> int:
    """``btfrig scan JOB --dry-run``: the plan's motion and lights, no exposure, nothing written."""
    from btfrig.job import load_job
    from btfrig.scanning.dryrun import dry_run

    if not args.job or args.out or args.resume or args.night:
        _err("--dry-run takes JOB and no --out, --resume or --night (it writes no folder)")
        return EXIT_USAGE
    job = load_job(args.job)
    calibration = None
    calib = Path(args.calib) if args.calib else job.calibration_path
    if calib is not None:
        from btfrig.formats.calib import reference

        calibration = reference(calib)
    rep = dry_run(job, args.steps, speed=args.speed if args.speed is not None else 1.0, with_camera=args.with_camera,
                  progress=not (args.quiet or args.json), calibration=calibration)
    d = rep.as_dict()
    if args.json:
        print_json(d)
        return EXIT_OK
    from rich.console import Console
    from rich.table import Table

    sm = d["summary"]
    t = Table(title=f"dry run of {job.path.name}: steps {sm['range'][0]}:{sm['range'][1]} of {sm['of']} at "
                    f"{100 * sm['speed']:g} % speed ({sm['clock']} clock)")
    for col in ("#", "step", "view", "light", "LED", "planned s", "measured s", "difference"):
        t.add_column(col, justify="right")
    for i, st in enumerate(rep.steps):
        diff = st["measured_s"] - st["planned_s"]
        t.add_row(str(sm["range"][0] + i), str(st["step"]), f"{st['view'][0]:.1f}/{st['view'][1]:.1f}",
                  f"{st['light'][0]:.1f}/{st['light'][1]:.1f}", "-" if st["led"] is None else f"{st['led'][0]}/{st['led'][1]}",
                  f"{st['planned_s']:.2f}", f"{st['measured_s']:.2f}",
                  f"{diff:+.2f}" + (f" ({100 * diff / st['planned_s']:+.0f} %)" if st["planned_s"] > 0.05 else ""))
    Console().print(t)
    ratio = f"{sm['ratio']:.3f} x the plan" if sm["ratio"] is not None else "-"
    print(f"moves: measured {sm['measured_s']:.1f} s against planned {sm['planned_s']:.1f} s ({ratio}; median step "
          f"{sm['ratio_median']}); worst step {sm['worst_step']} ({sm['worst_difference_s']:+.2f} s); "
          f"{sm['wall_s']:.1f} s on the wall; nothing was written")
    return EXIT_OK


def _nothing_captured(folder) -> bool:
    """Whether no step of ``folder`` was journaled (a start that was refused)."""
    try:
        return not folder.read_journal().records
    except Exception:  # noqa: BLE001 - an unreadable journal is not "nothing": keep the folder
        return False


def _log_run_end(folder, failure) -> None:
    """How this run ended, in scan.log (``btfrig status`` keeps it: exit code, reason, when)."""
    from btfrig.acquisition.control import iso_time
    from btfrig.acquisition.executor import ScanLog
    from btfrig.core.errors import EXIT_CODES
    import time

    code, why = failure if failure is not None else (EXIT_OK, "complete")
    now = time.time()
    try:
        ScanLog(folder.log_path)("run_end", exit_code=code, meaning=EXIT_CODES.get(code, "unexpected"),
                                 reason=str(why)[:2000], at_iso=iso_time(now))
    except OSError:
        pass


def _notifier(folder):
    """The user's notifier (:mod:`btfrig.notify`); a settings file that cannot be read turns the
    notifications off with a warning (in scan.log too): it never stops a night."""
    from btfrig.core.errors import InputError
    from btfrig.notify import Notifier, load_notify_config

    log = None
    if folder is not None:
        from btfrig.acquisition.executor import ScanLog

        log = ScanLog(folder.log_path)
    try:
        cfg = load_notify_config()
    except (InputError, OSError) as exc:
        _err(f"warning: notifications are off: {exc}")
        if log is not None:
            log("notifications_off", error=str(exc))
        cfg = None
    return Notifier(cfg, log)


def _write_night_report(folder) -> None:
    """The morning report after every scan, whatever its end; it never changes the exit code."""
    from btfrig.acquisition.executor import ScanLog
    from btfrig.scanning.morning import night_report

    try:
        res = night_report(folder)
        _err(f"night report: {res['html']}")
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - a report that cannot be written is noted, the scan's result stands
        try:
            ScanLog(folder.log_path)("night_report_failed", error=f"{type(exc).__name__}: {exc}")
        except OSError:
            pass
        _err(f"note: the night report was not written ({type(exc).__name__}: {exc})")


def _planned_step_s(folder) -> float | None:
    man = folder.manifest()
    est = man.plan.estimated_s if man.plan is not None else None
    return float(est) / man.n_steps if est is not None else None


def _progress_line(folder) -> str | None:
    if folder is None:
        return None
    try:
        st = scanning.status(folder)
    except Exception:  # noqa: BLE001 - a message without its progress line is still sent
        return None
    return f"{st['steps_done']} of {st['steps_total']} steps are done."


def cmd_status(args) -> int:
    st = scanning.status(ScanFolder(Path(args.dir)), verify=args.verify)
    if args.json:
        print_json(st)
    else:
        eta = f"{st['eta_s']:.0f} s" if st["eta_s"] is not None else "unknown"
        doing = f" ({st['activity']}" + (f" since {st['paused_since_iso']}" if st["paused_since_iso"] else "") + ")" \
            if st["activity"] else ""
        print(f"{st['folder']}: {st['state']}{doing}, {st['steps_done']}/{st['steps_total']} steps "
              f"({100 * st['fraction']:.1f} %), eta {eta}")
        if st["prompt"]:
            print(f"  waiting for a person: {st['prompt']['action']} (asked {st['prompt']['asked_iso']}); when it is "
                  f"done: {st['prompt']['confirm']}")
        stop = st["stopped"]
        if stop:
            code = "" if stop["exit_code"] is None else f"exit {stop['exit_code']}, "
            when = f" at {stop['at_iso']}" if stop.get("at_iso") else ""
            print(f"  the last run ended{when}: {code}{stop['meaning']}" + (f": {stop['reason']}" if stop["reason"] and
                                                                            stop["reason"] != stop["meaning"] else ""))
        if st["failures"]:
            print(f"  {st['failures']} failed attempts; last: {st['last_error']}")
        elif st["last_error"] and not stop:
            print(f"  last error: {st['last_error']}")
        if st["sentinel"]:
            sn = st["sentinel"]
            print(f"  drift sentinel: {sn['checks']} checks, {sn['beyond_bounds']} beyond the bounds; last "
                  f"({sn['last_iso']}): {sn['last_reason']}" + (f"; {len(sn['marked_steps'])} images marked"
                                                                 if sn["marked_steps"] else ""))
        if st["interrupted"]:
            print("  the last run was interrupted; resume with `btfrig scan --resume`")
        for p in st["problems"]:
            print(f"  problem: {p}")
    return EXIT_OK if st["complete"] else EXIT_INCOMPLETE


def cmd_verify(args) -> int:
    from btfrig.processing.verify import verify

    rep = verify(ScanFolder(Path(args.dir)))
    if args.json:
        print_json(rep)
    else:
        state = "ok" if rep["ok"] else "NOT ok"
        print(f"{rep['folder']}: {state}: {rep['steps_intact']}/{rep['steps_total']} steps intact, "
              f"{rep['files_checked']} files ({rep['bytes_checked'] / 1e6:.1f} MB) checked")
        if rep["missing_steps"]:
            print(f"  {len(rep['missing_steps'])} steps not captured (first: {rep['missing_steps'][:5]})")
        if rep["btf"]:
            b = rep["btf"]
            print(f"  btf.zarr: {'sealed' if b['sealed'] else 'NOT sealed'}, "
                  f"{'made from the journal' + chr(39) + 's images' if b['sources_match'] else 'sources do NOT match'}")
        for m in rep["models"]:
            print(f"  model {m['path']}: {'fitted from this btf.zarr' if m['source_matches'] else 'NOT verified'}")
        for p in rep["problems"]:
            print(f"  problem: {p}")
        if rep["n_problems"] > len(rep["problems"]):
            print(f"  ... and {rep['n_problems'] - len(rep['problems'])} more problems (--json lists them)")
    return EXIT_OK if rep["ok"] else EXIT_INCOMPLETE


@contextmanager
def _state_mapper(args):
    """``btfrig rectify --scheduler ADDRESS``: the joint states as tasks on that Dask cluster
    (``map_unordered``; its workers must see the scan folder at the same path). Without it: None,
    rectify's own process pool (``--workers``)."""
    if not args.scheduler:
        yield None, None
        return
    from btfrig.scale.cluster import dask_session, map_unordered

    with dask_session(args.scheduler, args.workers, quiet=bool(args.json or args.quiet)) as session:
        yield (lambda fn, tasks: map_unordered(session, fn, [(t,) for t in tasks])), session.describe()


def cmd_rectify(args) -> int:
    from btfrig.rectify.scan import RectifyOptions

    folder = ScanFolder(Path(args.dir))
    camera = None
    if args.camera:
        from btfrig.calibration.camera import CameraModel

        camera = CameraModel.load(args.camera)
    opt = RectifyOptions(detector=args.detector, refine_edges=not args.no_edge_refinement,
                         refine_images=not args.no_image_refinement)
    with _state_mapper(args) as (mapper, dask_info):
        summ = processing.rectify(folder, camera, progress=not args.quiet, options=opt, workers=args.workers, mapper=mapper)
    failed = summ.failed
    resampled = None
    if args.resample_directions and not failed and not summ.images_pending:
        resampled = processing.resample_directions(folder).as_dict()
    if args.json:
        print_json({"out": str(summ.out), "shape": summ.shape, "pitch_mm": summ.pitch_mm,
                    "valid_fraction": summ.valid_fraction, "seconds": round(summ.seconds, 3),
                    "workers": summ.workers, "images_total": summ.images_total,
                    "images_pending": summ.images_pending, "states_processed": summ.states_processed,
                    "states_reused": summ.states_reused, "states": [s.as_dict() for s in summ.states],
                    "failed_states": [s.state for s in failed],
                    "flagged_images": [list(f) for f in summ.flagged], "dask": dask_info,
                    **({"scales": [{"scale_index": r.scale_index, "out": str(r.out),
                                    "failed_states": [s.state for s in r.failed],
                                    "images_pending": r.images_pending} for r in summ.scales]}
                       if summ.scales else {}),
                    "resampled": resampled})
    else:
        print(f"rectified {summ.shape} -> {summ.out} (pitch {summ.pitch_mm:.4f} mm, "
              f"{100 * summ.valid_fraction:.1f} % valid texels; {summ.states_processed} joint states done, "
              f"{summ.states_reused} unchanged, {summ.seconds:.1f} s on "
              f"{summ.workers} processes{' (Dask)' if dask_info else ''})")
        for sub in summ.scales or [summ]:            # a scan with a scale dimension: scale by scale
            at = "" if sub.scale_index is None else f"scale {sub.scale_index} "
            for s in sub.states:
                where = f"{at}view {s.view_index:3d} state {s.state:3d} ({len(s.images)} images)"
                if s.ok:
                    print(f"  {where}: {s.n_tag_ids} tags, corner RMS {s.rms_px:.3f} px, "
                          f"pose 1-sigma {s.sigma_px:.3f} px")
                else:
                    print(f"  {where}: NOT REGISTERED, {s.reason}")
            for v, l, why in sub.flagged:
                print(f"  image {at}view {v} light {l}: {why}")
        if resampled:
            cv, cl = resampled["view_correction_deg"], resampled["light_correction_deg"]
            print(f"resampled to the nominal directions -> {resampled['out']}: texels moved by {cv[0]:.2f} deg "
                  f"(max {cv[1]:.2f}) in view, {cl[0]:.2f} deg (max {cl[1]:.2f}) in light; values changed by "
                  f"{100 * resampled['relative_change_rms']:.1f} % RMS (interpolation error: docs/rectify.md)")
    if failed:
        n = sum(len(s.images) for s in failed)
        views = sorted({s.view_index for s in failed})
        _err(f"{folder.root}: {n} images in {len(failed)} joint states (views {', '.join(map(str, views))}) "
             "could not be registered; they are marked not measured in btf.zarr, the rest is rectified")
        return EXIT_USAGE
    if args.resample_directions and resampled is None:
        _err("--resample-directions: not done, the cube is not complete")
    if summ.images_pending:
        _err(f"{folder.root}: {summ.images_pending} of {summ.images_total} images are not captured yet; "
             "run `btfrig rectify` again when the scan has gone on (what is done is kept)")
        return EXIT_INCOMPLETE
    return EXIT_OK


def cmd_report(args) -> int:
    folder = ScanFolder(Path(args.dir))
    if args.night:
        from btfrig.scanning.morning import night_report

        res = night_report(folder)
        if args.json:
            print_json(res)
        else:
            print(f"night report -> {res['markdown']}, {res['html']}: {res['steps_done']} of {res['steps_total']} "
                  f"steps in {len(res['runs'])} run(s), {res['failed_tries']} failed tries")
            print(f"  next: {res['next']}")
        return EXIT_OK
    from btfrig.models import pca_rf

    model_dir = folder.root / "models" / "pca-rf"
    model = pca_rf.load(model_dir)
    info = {"method": "pca-rf", "path": str(model_dir), "stored_bytes": int(model.stored_bytes),
            "compression_ratio": float(model.compression_ratio)}
    res = processing.report(folder, model, info)
    if args.json:
        print_json(res)
    else:
        print(f"report -> {folder.root / 'report'}: MAE CIE Lab {res['mae_lab_model_vs_measured']:.3f}")
        for f in res["figures"]:
            print(f"  figure {f}")
    return EXIT_OK


def _scan_interrupted(args) -> str:
    if getattr(args, "dry_run", False):
        return "dry run interrupted; the rig was made safe (lights off, motion stopped); nothing was written"
    where = getattr(args, "resume", None) or getattr(args, "out", None) or "DIR"
    return ("interrupted; the rig was made safe and the scan folder is consistent (resume it with "
            f"`btfrig scan --resume {where}`)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="scan, rectify, fit and report on the embedded simulated rig")
    p.add_argument("--out", default="btfrig-demo", help="scan folder to create (default: ./btfrig-demo)")
    p.add_argument("--k", type=bounded_int(1, 4096), default=4, help="PCA RF components per view (default 4)")
    p.add_argument("--force", action="store_true", help="replace an existing demo folder")
    p.add_argument("--calib-root", metavar="DIR",
                   help="where the simulated rig's calibrations live (default: btfrig-calib beside --out); "
                        "the newest one of an unchanged rig is reused, else one is made first")
    p.add_argument("--camera", choices=("sim", "pylon"), default="sim",
                   help="pylon: the frames reach btfrig through pylon's camera emulation (needs pypylon; default: "
                        "sim, the simulated camera)")
    p.add_argument("--oracle-calibration", action="store_true",
                   help="rectify with the scene's true camera, poses and lights instead (comparisons)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=cmd_demo, on_interrupt=_scan_interrupted)

    p = sub.add_parser("plan", help="order a job's steps for the least scan time and estimate it")
    p.add_argument("job", help="scan job TOML (rig, schedule, scene)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--steps", action="store_true", help="with --json: list every step's joints and times")
    p.add_argument("--calib", metavar="DIR", help="calibration folder whose rig geometry the joint targets aim "
                                                   "through (default: the job's calibration; none: the nominal model)")
    p.add_argument("--plan-budget", type=float, metavar="S",
                   help="seconds of ordering work (default: the job's executor.plan_budget_s); "
                        "deterministic for a given budget and executor.plan_seed")
    p.add_argument("--reach", metavar="PNG", help="also write the rig's reachability map over the view x light "
                                                  "hemisphere (reachable pairs, the reason of the others) to PNG; "
                                                  "with --json its numbers under 'reach' (default: no map)")
    p.add_argument("--chain-figure", metavar="PNG", help="also draw the rig's kinematic chain (joints, links, "
                                                         "cameras, lights) at the first planned step to PNG "
                                                         "(default: no figure)")
    p.add_argument("--reach-grid", nargs=2, type=positive_float(90.0), default=(15.0, 5.0), metavar=("VIEW", "LIGHT"),
                   help="theta steps of the map's view and light grids in degrees (default 15 5; phi every "
                        "30 and 10 deg)")
    p.set_defaults(handler=cmd_plan)

    p = sub.add_parser("scan", help="run (or resume) a scan")
    p.add_argument("job", nargs="?", help="scan job TOML (rig, schedule, scene)")
    p.add_argument("--out", help="new scan folder (default: none; a new scan needs it, or --night)")
    p.add_argument("--skip-unreachable", action="store_true",
                   help="capture only the steps the rig can reach (the BTF is then sparse)")
    p.add_argument("--resume", metavar="DIR", help="continue the scan in DIR (with JOB: refused unless DIR was made "
                   "from JOB; default: a new scan)")
    p.add_argument("--night", metavar="ROOT", help="tonight's scan of JOB in ROOT: the newest incomplete scan of JOB "
                   "there is resumed, else a new folder ROOT/<job>-<YYYYMMDD-HHMMSS> is made (restarts after a "
                   "fault, past midnight or after a reboot continue the same folder; default: not a night)")
    p.add_argument("--resume-only", action="store_true",
                   help="with --night: resume an incomplete scan if there is one, never start a new one (exit 0)")
    p.add_argument("--plan-budget", type=float, metavar="S", help="seconds of ordering work for a new scan (default: the "
                   "job's executor.plan_budget_s)")
    p.add_argument("--dry-run", action="store_true",
                   help="home, move through the plan's joint targets and light each step's LED, with no camera and "
                        "no exposure; the measured time of every move against the plan; writes no folder")
    p.add_argument("--steps", metavar="A:B", default=None,
                   help="with --dry-run: only the plan's steps A to B-1 in capture order (default: all; 100: or :-10 "
                        "as in Python)")
    p.add_argument("--speed", type=float, metavar="F", default=None,
                   help="with --dry-run: move at F (0 < F <= 1) of every joint's speed limit (default 1: full speed)")
    p.add_argument("--with-camera", action="store_true",
                   help="with --dry-run: connect the camera too (it answers; no exposure is taken)")
    p.add_argument("--calib", metavar="DIR", help="calibration folder to rectify with (btfrig calibrate rig; default: "
                   "the job's calibration; recorded in the manifest, used by btfrig rectify)")
    p.add_argument("--oracle-calibration", action="store_true",
                   help="simulated rig: rectify with the scene's true camera, poses and lights (comparisons)")
    p.add_argument("--sample", metavar="TEXT", default=None,
                   help="a person must put TEXT (the sample) in the sample's place: a prompt before the first step "
                        "of this run (the terminal, `btfrig confirm DIR`, a notification; the simulated rig confirms "
                        "it from its scene; without a terminal exit 7); default: no prompt")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=cmd_scan, on_interrupt=_scan_interrupted)

    p = sub.add_parser("status", help="progress of a scan folder (exit 0 complete, 3 incomplete)")
    p.add_argument("dir")
    p.add_argument("--verify", action="store_true", help="re-check every file's checksum")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_status)

    p = sub.add_parser("verify", help="check a scan folder and its products without changing anything "
                                      "(exit 0 all is well, 3 not intact or incomplete)")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_verify)

    p = sub.add_parser("rectify", help="detect fiducials and warp a scan's HDR images into btf.zarr "
                       "(exit 2: images not registered, 3: scan not complete yet)")
    p.add_argument("dir")
    p.add_argument("--camera", help="camera model (.cameramodel or JSON; default: the manifest's)")
    p.add_argument("--workers", type=bounded_int(1, 256), default=None, help="processes (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run the joint states on this Dask distributed scheduler (tcp://host:8786 or a scheduler "
                        "file; its workers must see the scan folder at the same path; default: local processes)")
    p.add_argument("--detector", choices=("apriltag", "aruco"), default="apriltag",
                   help="fiducial detector (default: apriltag, pupil-apriltags; aruco: cv2.aruco)")
    p.add_argument("--no-edge-refinement", action="store_true",
                   help="use the detector's tag corners as they are (no sub-pixel edge fit on the HDR image)")
    p.add_argument("--no-image-refinement", action="store_true",
                   help="fiducial registration only (no per-image shift against the joint state's reference)")
    p.add_argument("--resample-directions", action="store_true",
                   help="also write DIR/btf_nominal.zarr: every texel interpolated from the directions it was "
                        "measured at to the nominal table (nine weights), with the correction it made")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=cmd_rectify)

    p = sub.add_parser("report", help="figures and numbers for a scan's fitted PCA RF model; --night: the "
                       "morning report of the night's capture")
    p.add_argument("dir")
    p.add_argument("--night", action="store_true",
                   help="the morning report (report/night.md and a self-contained report/night.html): what was "
                        "captured, each run and how it ended, failures, retries, time planned against taken, "
                        "thumbnails, the first rectified image, the next command (also written after every scan)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_report)
