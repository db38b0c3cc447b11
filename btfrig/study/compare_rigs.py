"""Choosing a rig before building it: one schedule and one scene through several rigs.

``btfrig compare-rigs SCHEDULE SCENE RIG... --out DIR`` gives, for each rig (a kinematic chain,
:mod:`btfrig.rig.chain`; any rig file ``btfrig plan`` reads):

* **night hours**: the planner's estimate of the schedule on that rig
  (:func:`btfrig.scanning.plan.plan_schedule`, the figure ``btfrig plan`` prints, with the default
  ``[timing]``);
* **unreachable fraction**: the schedule's steps the rig's inverse kinematics cannot reach, over
  all its steps (each with its reason in ``compare-rigs.json``);
* **aim error**: per planned step, the angle between the schedule's view (light) and the direction
  the rig's chain gives at the planned joints with the light source the executor switches on (the
  planner's own verification, :attr:`btfrig.acquisition.planner.Plan.view_error_deg`): RMS and
  max over the planned steps. A rig of fixed LEDs lights a requested direction with the nearest
  LED within its ``light_tolerance_deg``: that distance is its light aim error;
* **MAE against the truth**: the trade-off study's accuracy (:mod:`btfrig.study.evaluate`) of the
  rig's scan at the job's settings, measured on the in-process simulated rig and scored at the
  study's evaluation pairs, over the hemisphere and at the measured directions. Every rig is
  scored at the *same* pairs (the evaluation design of the union of the rigs' domains), so two
  rigs are compared pair by pair (:func:`btfrig.study.results.paired_difference`, against the
  first rig).

What the MAE sees of a rig: the steps it reaches (an unreachable pair is interpolated from the
measured ones, as in the BTF a user gets) and the planned settle waits (with ``vibration_blur``).
The in-process simulated rig captures each reached step at the schedule's directions, so the aim
error is reported beside the MAE, not inside it.

Each rig's study is a trade-off study of one row (every knob held at the job's setting,
``DIR/rigs/<name>/``: its ``tradeoff.json`` and report); the studies share one cache
(``DIR/cache``: an image is keyed by its pair and the wait after the move, not by the rig; the
plans are keyed by the rig), so a second rig measures only the pairs the first did not take after
the same wait (with ``vibration_blur`` an image taken before the camera settled is the rig's own),
and a run that was interrupted continues from what is cached. Outputs: ``DIR/compare-rigs.json`` (one document), ``compare-rigs.csv`` and
``compare-rigs.png``.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from btfrig.core.errors import InputError
from btfrig.core.outputs import OutputKind, json_marker

#: ``compare-rigs.json``'s ``format``: how ``--force`` recognises a compare-rigs folder.
FORMAT = "btfrig-compare-rigs"

COMPARE_OUTPUT = OutputKind("compare-rigs folder",
                            lambda p: json_marker(p, "compare-rigs.json", ("format",), FORMAT))

COLUMNS = ("rig", "rig_file", "steps", "unreachable", "unreachable_fraction", "night_h", "processing_h",
           "view_aim_rms_deg", "view_aim_max_deg", "light_aim_rms_deg", "light_aim_max_deg",
           "images", "mae", "mae_se", "mae_measured", "mae_measured_se", "vs_first_diff", "vs_first_se",
           "vs_first_verdict", "refused")


@dataclass
class CompareOptions:
    """How ``compare-rigs`` runs.

    Parameters
    ----------
    eval_views, eval_lights : int
        The evaluation design (views on a Fibonacci cap x lights per view uniform in solid angle),
        as the trade-off study's ``--eval-views`` / ``--eval-lights``.
    plan_budget_s : float
        Each night's ordering budget.
    workers : int, optional
        Measuring processes (default one per core).
    seed : int
        The evaluation design's seed.
    progress : bool
        Notes on stderr.
    """

    eval_views: int = 4
    eval_lights: int = 24
    plan_budget_s: float = 0.5
    workers: int | None = None
    seed: int = 0
    progress: bool = True


def rig_names(paths) -> list[str]:
    """A short, unique folder name per rig file (its stem; a repeated stem gets ``-2``, ``-3``)."""
    out, seen = [], {}
    for p in paths:
        base = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(p).stem).strip(".-") or "rig"
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return out


def aim_figures(plan) -> dict:
    """RMS and max of the planned steps' view and light aim errors (degrees; None without any)."""
    out = {}
    for what, err in (("view", plan.view_error_deg), ("light", plan.light_error_deg)):
        e = np.asarray(err if err is not None else [], float)
        out[f"{what}_aim_rms_deg"] = float(np.sqrt(np.mean(e * e))) if len(e) else None
        out[f"{what}_aim_max_deg"] = float(e.max()) if len(e) else None
    return out


def study_options(opts: CompareOptions):
    """The trade-off study options of one rig's row: every knob held at the job's setting, no
    joint grid, no settle check on the emulated devices, the comparison's evaluation design."""
    from btfrig.study.knobs import SKIPPABLE
    from btfrig.study.study import StudyOptions

    return StudyOptions(quick=True, joint=0, settle_check_steps=0, eval_views=opts.eval_views,
                        eval_lights=opts.eval_lights, plan_budget_s=opts.plan_budget_s, workers=opts.workers,
                        seed=opts.seed, progress=opts.progress, skip=tuple(SKIPPABLE),
                        decompose=False)


def load_jobs(schedule: Path, scene: Path, rigs: list[Path]) -> list:
    """One job per rig (every file read and validated before anything is measured; an error names
    the file). Raises InputError for a rig without a simulated camera."""
    from btfrig.job import job_from_files

    jobs = []
    for r in rigs:
        job = job_from_files(r, schedule, scene)
        if job.scene is None:
            raise InputError(f"{r}: compare-rigs measures on the simulated rig; the scene {scene} was not loaded")
        jobs.append(job)
    return jobs


def common_design(jobs, opts: CompareOptions):
    """(eval views, eval lights): the study's evaluation design over the union of the rigs'
    domains (a schedule whose lights are the rig's own differs by rig), the same for every rig."""
    from btfrig.study.evaluate import eval_design

    vt = max(max(d.theta_deg for d in j.schedule.tables()[0]) for j in jobs)
    lt = max(max(d.theta_deg for d in j.schedule.tables()[1]) for j in jobs)
    return eval_design(vt, lt, opts.eval_views, opts.eval_lights, opts.seed)


def compare_rigs(schedule: Path, scene: Path, rigs: list[Path], out: Path, opts: CompareOptions,
                 jobs: list | None = None) -> dict:
    """Run the comparison (see the module docstring) into ``out`` (which the caller has claimed,
    :data:`COMPARE_OUTPUT`, and holds).

    Parameters
    ----------
    schedule, scene : path
        The schedule and the simulated scene every rig scans.
    rigs : list of path
        The rig files.
    out : path
        The folder (``rigs/``, ``cache/``, the table, the figure).
    opts : CompareOptions
    jobs : list of Job, optional
        The rigs' jobs (:func:`load_jobs`) when the caller has loaded them already.

    Returns
    -------
    dict
        The document written to ``out/compare-rigs.json``.
    """
    import time

    from btfrig.core.io import write_bytes_atomic, write_json_atomic
    from btfrig.scanning.plan import plan_schedule
    from btfrig.study.grid import StudyGrid
    from btfrig.study.results import paired_difference
    from btfrig.study.study import Study

    t0 = time.perf_counter()
    out = Path(out)
    quiet = not opts.progress
    jobs = jobs if jobs is not None else load_jobs(Path(schedule), Path(scene), [Path(r) for r in rigs])
    if not COMPARE_OUTPUT.recognise(out):
        # the folder says what it is from the start: an interrupted run's is continued (or, with
        # --force, replaced) like a finished one's
        write_json_atomic(out / "compare-rigs.json", {"format": FORMAT, "version": 1, "complete": False})
    names = rig_names(rigs)
    ev, el = common_design(jobs, opts)
    sopts = study_options(opts)
    rows = []
    for name, rig_path, job in zip(names, rigs, jobs):
        note(f"rig {name}: planning the schedule", quiet)
        plan = plan_schedule(job.rig, job.schedule, job.timing, budget_s=opts.plan_budget_s)
        n_steps = len(plan.order) + len(plan.unreachable)
        row = {"rig": name, "rig_file": str(Path(rig_path).resolve()), "steps": n_steps,
               "unreachable": len(plan.unreachable),
               "unreachable_fraction": len(plan.unreachable) / n_steps if n_steps else None,
               "night_h": plan.estimated_s / 3600.0, **aim_figures(plan),
               "unreachable_steps": plan.unreachable[:50], "refused": None}
        if not plan.order:
            row["refused"] = "no step of the schedule is reachable on this rig"
            rows.append(row)
            continue
        note(f"rig {name}: {len(plan.order)} of {n_steps} steps reachable, night {plan.estimated_s / 3600:.3f} h; "
             "measuring on the simulated rig", quiet)
        grid = replace(StudyGrid.build(job, sopts), eval_views=ev, eval_lights=el)
        folder = out / "rigs" / name
        folder.mkdir(parents=True, exist_ok=True)
        summary = Study(job, folder, sopts, grid=grid, cache=out / "cache").run()
        jr = next(r for r in summary["rows"] if r["key"] == summary["job_row"])
        row.update({k: jr.get(k) for k in ("images", "processing_h", "mae", "mae_se", "mae_measured",
                                           "mae_measured_se", "mae_per_pair", "mae_measured_per_pair",
                                           "reg_px", "dir_err_deg", "blurred")})
        row["study"] = str(folder / "tradeoff.json")
        rows.append(row)
    first = next((r for r in rows if r.get("mae") is not None), None)
    for r in rows:
        p = paired_difference(r, first) if first is not None and r is not first and r.get("mae") is not None else None
        r["vs_first_diff"], r["vs_first_se"], r["vs_first_verdict"] = (
            (p["diff"], p["se"], p["verdict"]) if p else (None, None, None))
    doc = {"format": FORMAT, "version": 1, "complete": True,
           "schedule": str(Path(schedule).resolve()), "scene": str(Path(scene).resolve()),
           "scene_name": jobs[0].scene.name, "first_rig": first["rig"] if first else None,
           "eval_views": ev.tolist(), "eval_lights": el.tolist(), "eval_pairs": int(ev.shape[0] * el.shape[1]),
           "rows": rows, "seconds": time.perf_counter() - t0,
           "csv": str(out / "compare-rigs.csv"), "figure": str(out / "compare-rigs.png")}
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    write_bytes_atomic(out / "compare-rigs.csv", buf.getvalue().encode())
    plot(out / "compare-rigs.png", rows)
    write_json_atomic(out / "compare-rigs.json", _strict(doc))
    return doc


def note(msg: str, quiet: bool = False) -> None:
    """A line of the comparison's progress on stderr (``quiet``: none)."""
    import sys

    if not quiet:
        print(f"btfrig compare-rigs: {msg}", file=sys.stderr)


def _strict(x):
    """``x`` with non-finite numbers as None (the document is strict JSON)."""
    if isinstance(x, dict):
        return {k: _strict(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_strict(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def plot(path: Path, rows: list[dict]) -> Path:
    """The figure: MAE (+- SE) over the hemisphere and at the measured directions against the
    night's hours per rig; beside it the unreachable fraction and the aim errors per rig."""
    from matplotlib.figure import Figure

    from btfrig.study.results import _savefig

    fig = Figure(figsize=(11, 4.6))
    ax, bx = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1]})
    scored = [r for r in rows if r.get("mae") is not None]
    for r in scored:
        ax.errorbar([r["night_h"]], [r["mae"]], yerr=[r["mae_se"] or 0.0], fmt="o", ms=7, capsize=3)
        ax.annotate(r["rig"], (r["night_h"], r["mae"]), textcoords="offset points", xytext=(6, 4), fontsize=8)
        if r.get("mae_measured") is not None:
            ax.plot([r["night_h"]], [r["mae_measured"]], "s", mfc="none", mec="k", ms=6)
    ax.plot([], [], "s", mfc="none", mec="k", ms=6, label="at the measured directions")
    ax.plot([], [], "o", color="0.4", label="over the hemisphere (+- SE), a colour per rig")
    ax.set_xlabel("night (planner's estimate), hours")
    ax.set_ylabel("MAE in CIE Lab against the true BTF")
    ax.set_title("accuracy against the night, per rig")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    x = np.arange(len(rows))
    frac = [r["unreachable_fraction"] or 0.0 for r in rows]
    bx.bar(x - 0.2, frac, 0.4, color="tab:red", label="unreachable fraction")
    bx.set_ylim(0, 1.05)
    bx.set_ylabel("unreachable fraction of the schedule's steps")
    bx.set_xticks(x, [r["rig"] for r in rows], rotation=20, fontsize=8)
    cx = bx.twinx()
    cx.bar(x + 0.2, [r["light_aim_max_deg"] or 0.0 for r in rows], 0.2, color="tab:orange", label="light aim max")
    cx.bar(x + 0.4, [r["view_aim_max_deg"] or 0.0 for r in rows], 0.2, color="tab:green", label="view aim max")
    cx.set_ylabel("aim error, degrees (max over the planned steps)")
    h1, l1 = bx.get_legend_handles_labels()
    h2, l2 = cx.get_legend_handles_labels()
    bx.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    bx.set_title("what each rig reaches")
    for r, xi in zip(rows, x):
        if r.get("refused"):
            bx.annotate("nothing reachable", (xi, 0.5), ha="center", fontsize=7, rotation=90)
    fig.tight_layout()
    _savefig(fig, path)
    return path
