"""A trade-off study's outputs: the table, the Pareto front, the recommendation, figures, report.

``OUT/tradeoff.csv`` and ``OUT/tradeoff.json``  one row per configuration (knob values, images,
                                                night / processing / total hours, MAE over the
                                                hemisphere and at the measured directions with
                                                their standard errors, the paired difference from the
                                                job's settings, registration px, view direction
                                                error, blurred frames; for a calibration pose
                                                count: its hours and the solved camera's error
                                                against the true one, or why it was refused;
                                                the JSON rows also hold the error at every
                                                evaluation pair, ``mae_per_pair``; the parts of
                                                the error, ``err_*``)
``OUT/figures/knob-<knob>.png``                 MAE against hours for each knob swept alone
``OUT/figures/pareto.png``                      every configuration, the Pareto front, the job's
                                                settings and the recommendation marked
``OUT/figures/pareto-measured.png``             the same for the MAE at the measured directions
``OUT/figures/error-parts.png``                 each row's error over the hemisphere as stacked
                                                sampling, reconstruction and measurement, by hours
``OUT/report.md``                               all of it for a person
``OUT/recommended-scan.toml``                   with ``--budget`` / ``--target-mae``: a job file
                                                for the recommended settings (with its
                                                ``recommended-schedule.toml`` and, when the settle
                                                times change, ``recommended-rig.toml``), which
                                                ``btfrig plan`` and ``btfrig scan`` take as is

The recommendation: with a budget, the configuration of lowest MAE whose hours (night plus
processing) fit; with a target, the cheapest whose MAE reaches it; with both, the cheapest that
does both. The MAE is the hemisphere's unless the options say ``target_at = "measured"``
(:data:`ACCURACIES`). Rows that could not be measured (a calibration the solve refused) are listed with
their reason and take no part in the front, the figures or the recommendation.

Comparisons are paired: every configuration is scored at the same evaluation pairs, so two rows
are compared by the mean over the pairs of the difference of their errors at each pair, with its
standard error (sample standard deviation of the per-pair differences / sqrt(n)); a difference
smaller than ``NOISE_SE`` standard errors is reported as within the noise of the evaluation. The
pairs share the evaluation views (each view's lights are drawn independently), so a difference
that comes from one view is less sure than its standard error says.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import fields
from pathlib import Path

import numpy as np

from btfrig.core.io import atomic_path, write_bytes_atomic, write_json_atomic
from btfrig.study.knobs import KNOBS, Config

COLUMNS = ("knob", "label", "sampling", "bracket", "settle", "resolution_px", "refine", "calib_poses", "method",
           "k", "clusters", "images", "night_h", "processing_h", "hours", "mae", "mae_se", "mae_measured",
           "mae_measured_se", "err_sampling", "err_sampling_se", "err_reconstruction", "err_reconstruction_se",
           "err_measurement", "err_measurement_se", "vs_job_diff",
           "vs_job_se", "vs_job_pairs", "vs_job_verdict", "reg_px", "dir_err_deg", "blurred", "frames_per_image",
           "measured_images", "calib_h", "cam_err_px", "cam_unc_px", "refused", "key")

NOISE_SE = 2.0      # a paired difference smaller than this many standard errors is within the noise

#: The error decomposition's figures of a row (:func:`btfrig.study.evaluate._decompose`).
ERROR_COLUMNS = ("err_sampling", "err_sampling_se", "err_reconstruction", "err_reconstruction_se", "err_measurement",
                 "err_measurement_se", "mae_true", "mae_true_se", "mae_true_per_pair", "mae_best", "mae_best_per_pair")
PART_LABELS = {"sampling": "sampling (the best reconstruction from the true images at the measured directions)",
               "reconstruction": "reconstruction (the row's model from those true images, minus the best)",
               "measurement": "measurement (the row's error minus its model from the true images)"}


def paired_difference(a: dict, b: dict) -> dict | None:
    """Row ``a``'s error minus row ``b``'s, pair by pair over the evaluation pairs both were scored
    at: the mean difference, its standard error (the sample standard deviation of the per-pair
    differences / sqrt(n)), n and a verdict: "within noise" when |mean| < NOISE_SE x SE, "beyond
    noise" otherwise, "identical" when every pair's error is the same. None when either row has no
    per-pair errors (not measured)."""
    pa, pb = a.get("mae_per_pair"), b.get("mae_per_pair")
    if pa is None or pb is None:
        return None
    if len(pa) != len(pb) or len(pa) < 2:
        raise ValueError(f"rows {a.get('label')!r} and {b.get('label')!r} were not scored at the same "
                         f"evaluation pairs ({len(pa)} and {len(pb)} errors)")
    d = np.asarray(pa, float) - np.asarray(pb, float)
    mean = float(d.mean())
    se = float(d.std(ddof=1) / np.sqrt(len(d)))
    verdict = ("identical" if not np.any(d) else "within noise" if abs(mean) < NOISE_SE * se else "beyond noise")
    return {"diff": mean, "se": se, "n": int(len(d)), "verdict": verdict}


def plus_minus(diff: float, se: float) -> str:
    """'+0.72 +- 0.56': two decimals, more when the standard error is smaller (two significant digits)."""
    places = 2 if se >= 0.01 or se == 0 else min(6, 1 - math.floor(math.log10(se)))
    return f"{diff:+.{places}f} +- {se:.{places}f}"


def paired_text(p: dict | None, first: str = "", second: str = "") -> str:
    """'+0.72 +- 0.56 (paired over 96 pairs): within noise', or with names 'adaptive - regular = ...'."""
    if p is None:
        return "-"
    names = f"{first} - {second} = " if first else ""
    return f"{names}{plus_minus(p['diff'], p['se'])} (paired over {p['n']} pairs): {p['verdict']}"


def more_pairs_hint(n_views: int, n_lights: int) -> str:
    """What to run to halve the paired standard error (four times the pairs)."""
    return (f"to tell such differences apart, score at more evaluation pairs: `--eval-views {2 * n_views} "
            f"--eval-lights {2 * n_lights}` (4x the pairs, about half the standard error)")


def compare_with_job(rows: list[dict], job_row: dict) -> None:
    """Set every measured row's ``vs_job_*`` columns: its paired difference from the job's settings."""
    for r in rows:
        p = None if r is job_row else paired_difference(r, job_row)
        r["vs_job_diff"] = p["diff"] if p else None
        r["vs_job_se"] = p["se"] if p else None
        r["vs_job_pairs"] = p["n"] if p else None
        r["vs_job_verdict"] = p["verdict"] if p else None


#: the two accuracies: the row key of each, and how the report names it
ACCURACIES = {"hemisphere": ("mae", "over the hemisphere"), "measured": ("mae_measured", "at the measured directions")}


def accuracy_key(at: str) -> str:
    """The row key of accuracy ``at`` ("hemisphere" or "measured"; a ValueError naming both otherwise)."""
    if at not in ACCURACIES:
        raise ValueError(f"unknown accuracy {at!r}: one of {', '.join(ACCURACIES)}")
    return ACCURACIES[at][0]


def pareto_front(rows: list[dict], at: str = "hemisphere") -> list[dict]:
    """The rows no other row beats on both hours and MAE ``at`` (the hemisphere's or the measured
    directions'), cheapest first; rows without that MAE take no part."""
    key = accuracy_key(at)
    front, best = [], math.inf
    for r in sorted((r for r in rows if r.get(key) is not None), key=lambda r: (r["hours"], r[key])):
        if r[key] < best - 1e-12:
            front.append(r)
            best = r[key]
    return front


def recommend(rows: list[dict], budget_h: float | None, target_mae: float | None,
              at: str = "hemisphere") -> tuple[dict | None, str]:
    """(row, why) for a budget and/or a target on the MAE ``at`` (see the module docstring);
    (None, why) when none fits."""
    if budget_h is None and target_mae is None:
        return None, ""
    key = accuracy_key(at)
    where = "" if at == "hemisphere" else f" {ACCURACIES[at][1]}"
    rows = [r for r in rows if r.get(key) is not None]
    if not rows:
        return None, f"no configuration has an MAE{where}"
    ok = [r for r in rows if (budget_h is None or r["hours"] <= budget_h) and
          (target_mae is None or r[key] <= target_mae)]
    if not ok:
        cheapest = min(rows, key=lambda r: r["hours"])
        best = min(rows, key=lambda r: r[key])
        why = []
        if budget_h is not None and cheapest["hours"] > budget_h:
            why.append(f"the cheapest configuration takes {cheapest['hours']:.2f} h (> {budget_h:g} h)")
        if target_mae is not None and best[key] > target_mae:
            why.append(f"the most accurate reaches MAE{where} {best[key]:.2f} (> {target_mae:g})")
        if not why:
            why.append("no configuration meets both the budget and the target")
        return None, "; ".join(why)
    if target_mae is not None:
        r = min(ok, key=lambda r: (r["hours"], r[key]))
        why = f"the cheapest configuration with MAE{where} <= {target_mae:g}" + \
              (f" within {budget_h:g} h" if budget_h is not None else "")
    else:
        r = min(ok, key=lambda r: (r[key], r["hours"]))
        why = f"the lowest MAE{where} within {budget_h:g} h"
    return r, why


# ---------------------------------------------------------------------------------- TOML


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML cannot hold {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {type(v).__name__}")


def to_toml(doc: dict, prefix: str = "") -> str:
    """A TOML document for nested dicts of scalars, lists, tables and lists of tables (None
    values are left out)."""
    lines, tables, arrays = [], [], []
    for k, v in doc.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}{k}"
        body = to_toml(v, name + ".")
        out += f"\n\n[{name}]\n{body}" if body.strip() else f"\n\n[{name}]"
    for k, items in arrays:
        name = f"{prefix}{k}"
        for item in items:
            out += f"\n\n[[{name}]]\n{to_toml(item, name + '.')}"
    return out.strip() + "\n"


def write_recommendation(study, row: dict, why: str, out: Path) -> dict:
    """Write ``recommended-scan.toml`` (and its schedule / rig) for a row; the job file is loaded
    back (every file validated) before this returns."""
    from btfrig.job import load_job
    from btfrig.study.timing import scaled_settle

    cfg = Config(**{f.name: row[f.name] for f in fields(Config)})
    job = study.job
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sch = study.knobs.schedule_of(cfg)
    sch_doc = sch.model_dump(mode="json", exclude_none=True)
    write_bytes_atomic(out / "recommended-schedule.toml",
                       (f"# the schedule of the recommended scan ({row['label']})\n" + to_toml(sch_doc)).encode())
    rig_ref = str(job.rig_path)
    if abs(cfg.settle - 1.0) > 1e-12:
        rig = scaled_settle(job.rig, cfg.settle)
        write_bytes_atomic(out / "recommended-rig.toml",
                           (f"# {job.rig_path.name} with every settle time x {cfg.settle:g}\n" +
                            to_toml(rig.model_dump(mode="json", exclude_none=True))).encode())
        rig_ref = "recommended-rig.toml"
    doc = {"rig": rig_ref, "schedule": "recommended-schedule.toml",
           "scene": str(job.scene_path) if job.scene_path else None,
           "sample_size_mm": list(job.sample_size_mm) if job.sample_size_mm else None,
           "camera_model": str(job.camera_model_path) if job.camera_model_path else None,
           "calibration": str(job.calibration_path) if getattr(job, "calibration_path", None) else None,
           "board": job.board.model_dump(mode="json") if job.board is not None else None,
           "noise": job.noise.model_dump(mode="json") if job.noise is not None else None,
           "timing": job.timing.model_dump(mode="json"), "executor": job.executor.model_dump(mode="json")}
    fit = "" if cfg.method == "measured" else (
        f"# then fit: btfrig fit SCAN/btf.zarr --method {cfg.method}" + (f" --k {cfg.k}" if cfg.k else "") +
        (f" --clusters {cfg.clusters}" if cfg.clusters else "") + "\n")
    if not cfg.refine:
        fit = "# rectify: btfrig rectify SCAN --no-edge-refinement --no-image-refinement\n" + fit
    if cfg.calib_poses:
        fit = (f"# the prediction used a camera calibrated from {cfg.calib_poses} board poses "
               f"(`btfrig calibrate rig` photographs every pose of its plan)\n") + fit
    head = (f"# Recommended by btfrig tradeoff {job.path.name}: {why}.\n"
            f"# {row['label']}: {row['images']} images, night {row['night_h']:.2f} h on {job.rig.name!r} "
            f"(+ {row['processing_h'] * 60:.1f} min processing), predicted MAE {row['mae']:.2f} "
            f"(+- {row['mae_se']:.2f}) in CIE Lab over the hemisphere"
            + (f", {row['mae_measured']:.2f} (+- {row['mae_measured_se']:.2f}) at the measured directions"
               if row.get("mae_measured") is not None else "") + "\n" + fit)
    if job.scene is not None and doc["calibration"] is None and doc["camera_model"] is None and not cfg.calib_poses:
        head += ("# The prediction used the simulator's true camera: scan with --calib CALIB/<date> "
                 "(btfrig calibrate rig) or --oracle-calibration\n")
    write_bytes_atomic(out / "recommended-scan.toml", (head + to_toml(doc)).encode())
    load_job(out / "recommended-scan.toml")
    return {"path": str((out / "recommended-scan.toml").resolve()), "why": why, "label": row["label"],
            "key": row["key"], "images": row["images"], "night_h": row["night_h"], "hours": row["hours"],
            "mae": row["mae"], "mae_se": row["mae_se"], "mae_measured": row.get("mae_measured"),
            "mae_measured_se": row.get("mae_measured_se"), "model": cfg.model_label}


# ---------------------------------------------------------------------------------- figures


def fig_cycle():
    import matplotlib

    return matplotlib.rcParams["axes.prop_cycle"]


def _savefig(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def plot_knob(path: Path, knob: str, rows: list[dict], job_row: dict) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.subplots()
    pts = sorted(rows + [job_row], key=lambda r: r["hours"])
    ax.errorbar([r["hours"] for r in pts], [r["mae"] for r in pts], yerr=[r["mae_se"] for r in pts], fmt="o-",
                lw=1, ms=5, capsize=3, color="tab:blue")
    for r in pts:
        ax.annotate(r["label"] if r is not job_row else "job", (r["hours"], r["mae"]), textcoords="offset points",
                    xytext=(4, 4), fontsize=7)
    ax.plot([job_row["hours"]], [job_row["mae"]], "*", ms=14, color="tab:red", label="job's settings")
    ax.set_xlabel("hours (planned night on the rig + processing)")
    ax.set_ylabel("MAE in CIE Lab against the true BTF")
    ax.set_title(f"{knob}: each value with the other knobs at the job's settings")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _savefig(fig, path)
    return path


def plot_pareto(path: Path, rows: list[dict], front: list[dict], job_row: dict, recs: dict,
                at: str = "hemisphere") -> Path:
    from matplotlib.figure import Figure

    key, where = ACCURACIES[at]
    rows = [r for r in rows if r.get(key) is not None]

    fig = Figure(figsize=(8, 5.2))
    ax = fig.subplots()
    colors = dict(zip(("job",) + KNOBS + ("joint",), fig_cycle().by_key()["color"] * 2))
    for knob in ("joint",) + KNOBS:
        rs = [r for r in rows if r["knob"] == knob]
        if rs:
            ax.plot([r["hours"] for r in rs], [r[key] for r in rs], "o", ms=5, alpha=0.75,
                    color=colors.get(knob), label=knob)
    if front:
        xs = [r["hours"] for r in front]
        ys = [r[key] for r in front]
        ax.step(xs + [max(r["hours"] for r in rows)], ys + [ys[-1]], where="post", color="k", lw=1.2,
                label="Pareto front")
    if at == "hemisphere" and any(r.get("mae_measured") is not None for r in rows):
        # the other accuracy beside it: each row at its measured directions, joined to its point
        both = [r for r in rows if r.get("mae_measured") is not None]
        for r in both:
            ax.plot([r["hours"]] * 2, [r["mae"], r["mae_measured"]], "-", color="0.6", lw=0.6, zorder=1)
        ax.plot([r["hours"] for r in both], [r["mae_measured"] for r in both], "o", ms=5, mfc="none", mec="0.35",
                label="at the measured directions", zorder=2)
        other = pareto_front(both, "measured")
        if other:
            xs = [r["hours"] for r in other]
            ys = [r["mae_measured"] for r in other]
            ax.step(xs + [max(r["hours"] for r in rows)], ys + [ys[-1]], where="post", color="0.35", lw=1.0,
                    ls="--", label="Pareto front at the measured directions")
        where = "filled: over the hemisphere; open: at the measured directions"
    ax.plot([job_row["hours"]], [job_row[key]], "*", ms=16, color="tab:red", label="job's settings", zorder=5)
    for name, rec in recs.items():
        if rec:
            ax.plot([rec["hours"]], [rec[key]], "D", ms=9, mfc="none", mec="k", mew=1.5, zorder=6)
            ax.annotate(f"recommended ({name})", (rec["hours"], rec[key]), textcoords="offset points",
                        xytext=(6, -12), fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("hours (planned night on the rig + processing), log scale")
    ax.set_ylabel(f"MAE in CIE Lab against the true BTF\n{where}", fontsize=9)
    ax.set_title("all configurations; Pareto front: nothing measured is cheaper and more accurate")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    _savefig(fig, path)
    return path


def plot_error_parts(path: Path, rows: list[dict]) -> Path:
    """Each configuration's error over the hemisphere as stacked bars (sampling, reconstruction,
    measurement; a negative part drawn down from the part below it, hatched), the rows sorted by
    hours, the total with its SE as a dot."""
    from matplotlib.figure import Figure

    rows = sorted((r for r in rows if r.get("err_sampling") is not None), key=lambda r: (r["hours"], r["label"]))
    fig = Figure(figsize=(max(7.0, 0.55 * len(rows) + 2.5), 5.6))
    ax = fig.subplots()
    x = np.arange(len(rows))
    colors = {"sampling": "tab:blue", "reconstruction": "tab:orange", "measurement": "tab:green"}
    base = np.zeros(len(rows))
    for name in ("sampling", "reconstruction", "measurement"):
        h = np.array([r[f"err_{name}"] for r in rows], float)
        ax.bar(x, h, 0.7, bottom=base, color=colors[name], label=name, edgecolor="k", linewidth=0.4)
        neg = h < 0
        if neg.any():
            ax.bar(x[neg], h[neg], 0.7, bottom=base[neg], color="none", edgecolor="k", hatch="//", linewidth=0.4)
        base = base + h
    ax.errorbar(x, [r["mae"] for r in rows], yerr=[r["mae_se"] for r in rows], fmt="o", color="k", ms=4,
                capsize=3, label="MAE over the hemisphere (+- SE)")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{r['label']}\n{r['hours']:.3g} h" for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("MAE in CIE Lab against the true BTF, over the hemisphere")
    ax.set_title("where the error comes from (rows by hours; hatched: a negative part)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)
    return path


# ---------------------------------------------------------------------------------- report


def _fmt(x, spec=".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _paired_cell(p: dict | None) -> str:
    return "-" if p is None else f"{plus_minus(p['diff'], p['se'])}, {p['verdict']}"


def _vs_job(r: dict) -> str:
    if r.get("vs_job_diff") is None:
        return "-"
    return _paired_cell({"diff": r["vs_job_diff"], "se": r["vs_job_se"], "verdict": r["vs_job_verdict"]})


def _table(rows: list[dict]) -> str:
    head = ("| knob | configuration | images | night h | processing min | MAE over the hemisphere (+- SE) | "
            "MAE at the measured directions (+- SE) | vs job's (hemisphere): paired diff +- SE | "
            "reg. px | dir. err deg | blurred |")
    out = [head, "|" + "---|" * 11]
    for r in rows:
        if r.get("mae") is None:
            out.append(f"| {r['knob']} | {r['label']} | {r['images']} | {r['night_h']:.2f} | "
                       f"{60 * r['processing_h']:.1f} | not measured: {r.get('refused') or '-'} | - | - | - | - | - |")
            continue
        at = ("-" if r.get("mae_measured") is None else f"{r['mae_measured']:.2f} (+- {r['mae_measured_se']:.2f})")
        out.append(f"| {r['knob']} | {r['label']} | {r['images']} | {r['night_h']:.2f} | {60 * r['processing_h']:.1f} | "
                   f"{r['mae']:.2f} (+- {r['mae_se']:.2f}) | {at} | {_vs_job(r)} | {_fmt(r['reg_px'], '.3f')} | "
                   f"{_fmt(r['dir_err_deg'], '.3f')} | {_fmt(r['blurred'], '.0%')} |")
    return "\n".join(out)


def adaptive_comparison(rows: list[dict]) -> list[dict]:
    """Adaptive scans against the regular subset of the same domain with as many images, each with
    the paired difference adaptive - regular over the evaluation pairs (:func:`paired_difference`)."""
    out = []
    for a in rows:
        if not a["sampling"].startswith("adaptive"):
            continue
        tag = a["sampling"][len("adaptive"):]
        same = [r for r in rows if r["sampling"] == f"regular{tag}" and all(
            r[k] == a[k] for k in ("bracket", "settle", "resolution_px", "refine", "calib_poses", "method"))]
        if same:
            r = same[0]
            out.append({"adaptive": a["label"], "regular": r["label"], "images": a["images"],
                        "regular_images": r["images"], "mae_adaptive": a["mae"], "mae_regular": r["mae"],
                        "ratio": r["mae"] / a["mae"] if a["mae"] > 0 else None,
                        "paired": paired_difference(a, r),
                        "night_h_adaptive": a["night_h"], "night_h_regular": r["night_h"]})
    return out


def calibration_table(rows: list[dict], job_row: dict) -> list[dict]:
    """The calibration effort rows (the true camera's first), each with its pose count, hours,
    MAE, registration error and the camera's error against the true one."""
    out = []
    for r in [job_row] + sorted((r for r in rows if r["knob"] == "calib"), key=lambda r: r["calib_poses"]):
        out.append({k: r.get(k) for k in ("label", "calib_poses", "hours", "night_h", "calib_h", "mae", "mae_se",
                                          "vs_job_diff", "vs_job_se", "vs_job_pairs", "vs_job_verdict",
                                          "reg_px", "cam_err_px", "cam_err_max_px", "cam_unc_px", "refused", "key")})
    return out


def table_row(m, p, rect_s_true: dict) -> dict:
    """The table row of configuration ``p`` (a :class:`~btfrig.study.measuring.Prepared`, measured
    and evaluated by the study's measuring ``m``): its hours (the planned night with the calibration's
    capture, the measured processing) and its errors. ``rect_s_true``: the rectification seconds per
    image of the true-camera rows, by configuration key (a calibration row takes its twin's)."""
    from dataclasses import asdict, replace

    r = p.result
    cfg = p.cfg
    n_images = len(p.plan.get("steps", []))
    night = float(p.plan.get("estimated_s", 0.0))
    if p.exposure.get("mode") == "auto" and r.get("frames_mean") is not None:
        night += m.planner.metered_correction_s(p.plan, r["frames_mean"], r["exposure_sum_s_mean"])
    n_views = len({s[0] for s in p.plan.get("steps", [])}) or 1
    rect_s = r.get("rectify_s_mean") or 0.0
    if cfg.calib_poses:
        rect_s = rect_s_true.get(replace(cfg, calib_poses=0).key(), rect_s)
    fit_s = r.get("fit_s", 0.0) * (n_views / r["fitted_views"] if r.get("fitted_views") else 1.0)
    adaptive_s = sum(a.get("estimate_s", 0.0) for a in p.passes)
    processing = n_images * rect_s + fit_s + adaptive_s
    # calibration effort: photographing the poses (the planner, on the rig) and the solve
    solve = m.calibration.get("solves", {}).get(cfg.calib_poses) if cfg.calib_poses else None
    calib_capture = float(solve.get("capture_planned_s", 0.0)) if solve else 0.0
    calib_solve = float(solve.get("solve_s", 0.0)) if solve else 0.0
    night += calib_capture
    processing += calib_solve
    err = (solve or {}).get("error_px") or {}
    return {"knob": p.knob, "label": p.label, "key": cfg.key(), **asdict(cfg),
            "sampling_label": m.grid.knobs.samplings[cfg.sampling].label,
            "images": n_images, "night_h": night / 3600.0, "processing_h": processing / 3600.0,
            "hours": (night + processing) / 3600.0,
            "calib_h": (calib_capture + calib_solve) / 3600.0 if solve else None,
            "cam_err_px": err.get("mean_px"), "cam_err_max_px": err.get("max_px"),
            "cam_unc_px": ((solve or {}).get("uncertainty_px") or {}).get("mean"),
            "refused": p.refused,
            "mae": r.get("mae"), "mae_se": r.get("mae_se"), "mae_per_pair": r.get("mae_per_pair"),
            "mae_measured": r.get("mae_measured"), "mae_measured_se": r.get("mae_measured_se"),
            "mae_measured_per_pair": r.get("mae_measured_per_pair"),
            **{k: r.get(k) for k in ERROR_COLUMNS},
            "reg_px": r.get("reg_px_mean"),
            "dir_err_deg": r.get("dir_err_deg_mean"), "blurred": r.get("blurred_mean"),
            "frames_per_image": r.get("frames_mean"), "measured_images": r.get("measured_images", 0),
            "missing_images": r.get("missing_images", 0), "fitted_views": r.get("fitted_views"),
            "passes": p.passes, "backend": "in-process simulated rig (planned waits)"}


def write_results(study, rows: list[dict], check: list[dict], seconds: float) -> dict:
    out = study.out
    opts = study.opts
    job_row = next(r for r in rows if r["knob"] == "job")
    every = rows
    rows = [r for r in every if r.get("mae") is not None]       # measured (a refused calibration is not)
    compare_with_job(every, job_row)
    front = pareto_front(rows)
    front_measured = pareto_front(rows, "measured")
    at = getattr(opts, "target_at", "hemisphere")
    recs = {}
    rec_row, why = recommend(rows, opts.budget_h, opts.target_mae, at)
    recommendation = None
    if opts.budget_h is not None or opts.target_mae is not None:
        name = "budget" if opts.target_mae is None else "target"
        if rec_row is not None:
            recommendation = write_recommendation(study, rec_row, why, out)
            recs[name] = recommendation
        else:
            recommendation = {"path": None, "why": why}
    figs = []
    for knob in KNOBS:
        rs = [r for r in rows if r["knob"] == knob]
        if rs:
            figs.append(str(plot_knob(out / "figures" / f"knob-{knob}.png", knob, rs, job_row)))
    figs.append(str(plot_pareto(out / "figures" / "pareto.png", rows, front, job_row,
                                recs if at == "hemisphere" else {})))
    if front_measured and job_row.get("mae_measured") is not None:
        figs.append(str(plot_pareto(out / "figures" / "pareto-measured.png", rows, front_measured, job_row,
                                    recs if at == "measured" else {}, at="measured")))
    if any(r.get("err_sampling") is not None for r in rows):
        figs.append(str(plot_error_parts(out / "figures" / "error-parts.png", rows)))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), extrasaction="ignore")
    w.writeheader()
    for r in every:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    write_bytes_atomic(out / "tradeoff.csv", buf.getvalue().encode())
    job = study.job
    adaptive = adaptive_comparison(rows)
    summary = {
        "job": str(job.path), "scene": study.scene.name, "rig": job.rig.name, "quick": opts.quick,
        "notes": study.notes,
        "knobs": [{"knob": n, "values": v, "status": st} for n, v, st in knob_frame(study)],
        "evaluation": {"views": len(study.eval_views), "lights_per_view": int(study.eval_lights.shape[1]),
                       "reference_resolution_px": study.res_ref, "white": study.white,
                       "max_view_theta_deg": study.max_view_theta, "max_light_theta_deg": study.max_light_theta},
        "rows": every, "pareto_front": [r["key"] for r in front],
        "pareto_front_measured": [r["key"] for r in front_measured], "job_row": job_row["key"],
        "calibration": {**_calibration_doc(study), "rows": calibration_table(every, job_row)},
        "recommendation": recommendation, "budget_h": opts.budget_h, "target_mae": opts.target_mae,
        "target_at": at,
        "settle_check": check, "adaptive_vs_regular": adaptive, "figures": figs,
        "costs_s": study.costs, "estimate": study.estimated, "phases_s": study.phases,
        "tasks_s": study.task_phases, "parallel": study.parallel, "seconds": round(seconds, 1),
        "csv": str((out / "tradeoff.csv").resolve()), "report": str((out / "report.md").resolve()),
    }
    write_json_atomic(out / "tradeoff.json", _finite(summary))
    write_bytes_atomic(out / "report.md", report_md(study, summary, every, front, job_row, front_measured).encode())
    return _finite(summary)


def _calibration_doc(study) -> dict:
    c = study.calibration
    solves = {str(n): {k: v for k, v in d.items() if k not in ("camera", "names")} for n, d in c.get("solves", {}).items()}
    return {"capture": c.get("capture"), "solves": solves, "lensmodel": c.get("lensmodel"),
            "plan_poses": study.calib_total, "job_poses": study.calib_job_poses, "job_source": study.calib_job_source,
            "not_swept": study.calib_why or None}


def _finite(x):
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def knob_frame(study) -> list[tuple[str, str, str]]:
    """(knob, values swept, status) for every knob of the study, those this btfrig cannot sweep
    included (marked not available)."""
    from btfrig.study.knobs import bracket_label

    k = study.knobs
    frame = [("angular sampling", "; ".join(s.label for s in k.samplings.values()), "swept"),
             ("HDR bracket", "; ".join(bracket_label(n, e) for n, e in k.brackets.items()), "swept"),
             ("settle time", ", ".join(f"x {f:g}" for f in k.settles) + " of the rig's settle_s",
              "swept (in-process with the planned waits; checked on the emulated devices)"),
             ("rectified resolution", ", ".join(f"{r} px" for r in k.resolutions), "swept"),
             ("registration refinement", ", ".join("on" if r else "off" for r in k.refine),
              "swept" if len(k.refine) > 1 else "not available: rectify cannot turn it off"),
             ("calibration effort (board poses)", ", ".join(study.calib_label(c) for c in k.calib) if len(k.calib) > 1
              else "the true camera", "swept (the board photographed on the device rig, the camera solved per count)"
              if len(k.calib) > 1 else f"not available: {study.calib_why or 'not swept'}; the study rectifies "
              "with the true camera"),
             ("model", ", ".join(Config(method=m, k=kk, clusters=c).model_label for m, kk, c in k.models),
              "swept" if study.knobs.samplings["job"].regular else
              "not swept: the job's sampling is not a full view x light product")]
    held = {"sampling": "angular sampling", "bracket": "HDR bracket", "settle": "settle time",
            "resolution": "rectified resolution", "refine": "registration refinement",
            "calib": "calibration effort (board poses)", "model": "model"}
    skipped = {held[n] for n in k.skipped if n in held}
    frame = [(n, v, "held at the job's setting (--skip)" if n in skipped else st) for n, v, st in frame]
    if "adaptive" in k.skipped and "sampling" not in k.skipped:
        frame[0] = (frame[0][0], frame[0][1], "swept, without the adaptive scan and its regular subset (--skip adaptive)")
    return frame


def report_md(study, summary: dict, rows: list[dict], front: list[dict], job_row: dict,
              front_measured: list[dict] | None = None) -> str:
    job = study.job
    ev = summary["evaluation"]
    lines = [f"# What accuracy costs in time: {job.path.name}", "",
             f"Rig {job.rig.name!r} (its motion and the job's capture timing plan every night), scene "
             f"{study.scene.name!r} on the simulated rig, {len(rows)} configurations"
             f"{' (quick)' if summary['quick'] else ''}, {summary['seconds'] / 60:.1f} min here.", "",
             f"Accuracy: mean Delta E*ab in CIE Lab against the simulator's true BTF at {ev['views']} evaluation "
             f"views x {ev['lights_per_view']} lights spread over the job's domain (views up to "
             f"{ev['max_view_theta_deg']:g} deg, lights up to {ev['max_light_theta_deg']:g} deg), at "
             f"{ev['reference_resolution_px']} texels per side; the white is a perfect diffuse white lit from "
             "the zenith. Two accuracies: over the hemisphere (at those pairs: the BTF a user gets, the "
             "reconstruction between the measured directions included) and at the measured directions (as many "
             "pairs spread over the configuration's measured views and lights, the same reconstruction asked "
             "there: what the rig and the processing got right). "
             "SE: standard error over the evaluation pairs. Every configuration is judged on the "
             "same pairs, so two are compared pair by pair: \"vs job's\" is the mean over the pairs of "
             "the row's error minus the job's settings' error at each pair, +- its standard error (the sample "
             f"standard deviation of the differences / sqrt(n)); within noise when smaller than {NOISE_SE:g} SE "
             "(beyond noise: these pairs tell the two apart, which is not to say the difference matters). "
             "Time: the planner's night on the rig plus the measured processing (rectification, fit, adaptive "
             "estimates), here.", ""]
    if study.notes:
        lines += ["Notes:", ""] + [f"* {n}" for n in study.notes] + [""]
    lines += ["## Knobs swept", "", "| knob | values | |", "|---|---|---|"] + [
        f"| {name} | {values} | {status} |" for name, values, status in knob_frame(study)] + [""]
    lines += ["## The job's settings", "", _table([job_row]), "",
              "## Each knob alone", "", _table([r for r in rows if r["knob"] not in ("job", "joint")]), "",
              *noise_md([r for r in rows if r["knob"] not in ("job", "joint")], ev),
              "## Jointly (sampled grid)", "", _table([r for r in rows if r["knob"] == "joint"]) if any(
                  r["knob"] == "joint" for r in rows) else "(none)", "",
              *calibration_md(summary["calibration"]),
              "## Pareto front", "", "Nothing measured is both cheaper and more accurate than these:", "",
              _table(front), "", "![Pareto front](figures/pareto.png)", ""]
    if front_measured:
        lines += ["## Pareto front at the measured directions", "",
                  "The same on the error at the measured directions (what the rig and processing got right, "
                  "without the reconstruction between them):", "",
                  _table(front_measured), "", "![Pareto front at the measured directions](figures/pareto-measured.png)",
                  ""]
    lines += error_parts_md(rows)
    rec = summary["recommendation"]
    if rec is not None:
        lines += ["## Recommendation", ""]
        if rec.get("path"):
            lines += [f"{rec['why']}: **{rec['label']}**, {rec['images']} images, night {rec['night_h']:.2f} h "
                      f"({rec['hours']:.2f} h with processing), predicted MAE {rec['mae']:.2f} (+- {rec['mae_se']:.2f}) "
                      "over the hemisphere" + (f", {rec['mae_measured']:.2f} (+- {rec['mae_measured_se']:.2f}) at the "
                                                "measured directions" if rec.get("mae_measured") is not None else "")
                      + "; "
                      f"model: {rec['model']}. Job file: `recommended-scan.toml` (`btfrig plan` / `btfrig scan` "
                      "take it as is).", ""]
        else:
            lines += [f"Nothing fits: {rec['why']}.", ""]
    if summary["adaptive_vs_regular"]:
        lines += ["## Adaptive against regular", "",
                  "Scored like every row at the evaluation pairs over the hemisphere (the BTF the user gets), not "
                  "at the domain's pairs: an adaptive scan chooses lights at the domain's views, and between the "
                  "views the error of the view interpolation, which no choice of lights changes, can outweigh "
                  "its gain (docs/tradeoff.md).", "",
                  "| adaptive | regular | images | MAE adaptive | MAE regular | regular / adaptive | "
                  "adaptive - regular (paired) |", "|---|---|---|---|---|---|---|"]
        for a in summary["adaptive_vs_regular"]:
            lines.append(f"| {a['adaptive']} | {a['regular']} | {a['images']} / {a['regular_images']} | "
                         f"{a['mae_adaptive']:.2f} | {a['mae_regular']:.2f} | {_fmt(a['ratio'])} | "
                         f"{_paired_cell(a.get('paired'))} |")
        lines.append("")
        for a in summary["adaptive_vs_regular"]:
            lines.append(f"* {a['adaptive']} against {a['regular']}: "
                         f"{paired_text(a.get('paired'), 'adaptive', 'regular')} Delta E.")
        if any((a.get("paired") or {}).get("verdict") == "within noise" for a in summary["adaptive_vs_regular"]):
            lines.append(f"* Within noise: {more_pairs_hint(ev['views'], ev['lights_per_view'])}.")
        lines.append("")
    if summary["settle_check"]:
        lines += ["## Settle time on the emulated devices", "",
                  "The first steps of the job's planned night at each settle factor, through the drivers and the "
                  "device emulators (the camera rings after every move; the emulators' clock counts the drivers' "
                  "settle waits at their full length), against the same steps on the in-process rig with the "
                  "planned waits plus the scene's capture delay. MAE at the measured pairs. Overhead: the "
                  "median time from the end of the planned settle wait to the first exposure on the emulated "
                  "rig (status polls, serial round trips, the LED: this machine's, at its present load).", "",
                  "| settle x | steps | emulated: blurred, MAE, overhead s | in-process: blurred, MAE, capture delay s |",
                  "|---|---|---|---|"]
        for c in summary["settle_check"]:
            e, i = c["emulated"], c["in_process"]
            lines.append(f"| {c['settle']:g} | {c['steps']} | {e['blurred']:.0%}, {_fmt(e['mae'])}, "
                         f"{_fmt(e.get('overhead_s'), '.3f')} | {i['blurred']:.0%}, {_fmt(i['mae'])}, "
                         f"{c['capture_delay_s']:.3f} |")
        lines.append("")
    lines += ["## Figures", ""] + [f"* `{Path(f).relative_to(study.out)}`" for f in summary["figures"]] + [""]
    lines += ["Table: `tradeoff.csv`, `tradeoff.json`."]
    return "\n".join(lines) + "\n"


def error_parts_md(rows: list[dict]) -> list[str]:
    """The report's section on where each row's error over the hemisphere comes from (none when
    the study did not decompose it)."""
    rows = sorted((r for r in rows if r.get("err_sampling") is not None), key=lambda r: (r["hours"], r["label"]))
    if not rows:
        return []

    def cell(r, name):
        return f"{r[f'err_{name}']:.2f} (+- {r[f'err_{name}_se']:.2f})"

    lines = ["## Where the error comes from", "",
             "Each row's MAE over the hemisphere split in three, pair by pair at the evaluation pairs (each part "
             "+- the standard error of its per-pair values); the three add up to the MAE. Sampling: "
             "the best reconstruction (basis-interp) from the simulator's true images at the directions the row "
             "measured, what these samples allow. Reconstruction: the row's own model from those true images, "
             "minus the best (negative where the row's model does better on these samples). Measurement: the "
             "row's MAE minus its model from the true images (bracket, settle, resolution, registration, "
             "calibration). Rows by hours.", "",
             "| configuration | hours | MAE over the hemisphere | sampling | reconstruction | measurement | "
             "MAE at the measured directions |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['hours']:.3g} | {r['mae']:.2f} (+- {r['mae_se']:.2f}) | "
                     f"{cell(r, 'sampling')} | {cell(r, 'reconstruction')} | {cell(r, 'measurement')} | "
                     f"{_fmt(r.get('mae_measured'))} |")
    return lines + ["", "![Where the error comes from](figures/error-parts.png)", ""]


def noise_md(rows: list[dict], ev: dict) -> list[str]:
    """A sentence on the rows whose paired difference from the job's settings is within the noise."""
    scored = [r for r in rows if r.get("vs_job_verdict") is not None]
    noisy = [r for r in scored if r["vs_job_verdict"] == "within noise"]
    if not noisy:
        return []
    n = scored[0]["vs_job_pairs"]
    return [f"{len(noisy)} of {len(scored)} rows differ from the job's settings by less than {NOISE_SE:g} standard "
            f"errors of the paired difference over {n} evaluation pairs (within noise: "
            + "; ".join(r["label"] for r in noisy)
            + f"); {more_pairs_hint(ev['views'], ev['lights_per_view'])}.", ""]


def calibration_md(cal: dict) -> list[str]:
    """The report's calibration effort section (none when the knob was not swept)."""
    rows = cal.get("rows") or []
    if len(rows) < 2:
        return []
    cap = cal.get("capture") or {}
    lines = ["## Calibration effort", ""]
    if cap.get("refused"):
        lines += [f"The board could not be photographed: {cap['refused']}.", ""]
    else:
        lines += [f"The ChArUco board photographed at the {cap.get('poses')} poses of the calibration plan on the device "
                  f"rig ({cap.get('source')}), the camera ({cal.get('lensmodel')}) solved by mrcal from a spread subset "
                  "of n of them, every image of the row rectified with that camera. Hours: the job's night plus the "
                  "planner's estimate of photographing the n poses (one frame each) and the solve. Camera error: the "
                  "solved camera's projection against the true one over the sample region (mean / max px); "
                  "uncertainty: mrcal's 1-sigma projection uncertainty there (mean px). The job calibrates from "
                  f"{cal.get('job_poses')} poses ({cal.get('job_source')}).", ""]
    lines += ["| calibration | hours | calibration min | MAE (+- SE) | vs true camera: paired diff +- SE | reg. px | "
              "camera error px (mean / max) | uncertainty px |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mae = (f"{r['mae']:.2f} (+- {r['mae_se']:.2f})" if r.get("mae") is not None else
               f"not measured: {r.get('refused')}")
        cal_min = "-" if r.get("calib_h") is None else f"{60 * r['calib_h']:.1f}"
        err = "-" if r.get("cam_err_px") is None else f"{r['cam_err_px']:.4f} / {r['cam_err_max_px']:.4f}"
        lines.append(f"| {r['label'] if r['calib_poses'] else 'true camera (job row)'} | {r['hours']:.3f} | {cal_min} | "
                     f"{mae} | {_vs_job(r)} | {_fmt(r.get('reg_px'), '.3f')} | {err} | "
                     f"{_fmt(r.get('cam_unc_px'), '.4f')} |")
    return lines + [""]
