"""``btfrig status``: what a scan folder says about its progress, its failures, the process that
holds it and its registration, read without changing anything."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

from btfrig.acquisition.control import iso_time, waiting_prompt
from btfrig.core.io import FileFormatError, open_regular, parse_json, read_regular_file
from btfrig.core.limits import MAX_JOURNAL_LINE_BYTES
from btfrig.formats.scan import (
    ScanFolder,
    verify_scan,
)
from btfrig.runtime import device_rig, progress_bar  # noqa: F401 - part of this facade

if TYPE_CHECKING:
    pass


#: The version of the status document (docs/operations.md, "btfrig status --json"): 2 added the
#: ISO 8601 times, ``activity``, ``stopped``, the pause, prompt and sentinel fields.
STATUS_SCHEMA = "btfrig-status/2"

#: What a running capture is doing, from the last of these events in its log.
ACTIVITY = {"connecting": "connecting", "homing": "homing", "scan_start": "capturing", "paused": "paused",
            "continued": "capturing", "prompt": "waiting for the operator", "confirmed": "capturing",
            "rehome": "homing"}


def _log_events(folder: ScanFolder, problems: list[str]) -> dict:
    """What scan.log says, read line by line (bounded): the failed attempts and the last error,
    whether the last run was interrupted, what the latest run is doing (``activity``), how the
    last run ended (``run_end``: exit code, reason, when) and its pauses."""
    out = {"failures": 0, "last_error": None, "interrupted": False, "activity": None, "run_end": None,
           "paused_since": None, "pauses": 0}
    try:
        f = open_regular(folder.log_path)
    except FileNotFoundError:
        return out
    except (OSError, FileFormatError) as exc:
        problems.append(f"{folder.log_path}: not read ({exc})")
        return out
    with f:
        while line := f.readline(MAX_JOURNAL_LINE_BYTES):
            try:
                ev = parse_json(line, folder.log_path)
            except FileFormatError:
                continue                  # the log is informative: a bad line is skipped
            if not isinstance(ev, dict) or not isinstance(ev.get("event"), str):
                continue
            kind = ev["event"]
            if kind == "step_failed":
                out["failures"] += 1
                err = ev.get("error")
                out["last_error"] = err[:500] if isinstance(err, str) else None
            elif kind == "interrupted":
                out["interrupted"] = True
            elif kind == "connecting":
                out.update(interrupted=False, run_end=None, paused_since=None)
            elif kind == "scan_start":
                out["interrupted"] = False
            elif kind == "run_end":
                code = ev.get("exit_code")
                t = ev.get("t")
                out["run_end"] = {"exit_code": code if isinstance(code, int) and not isinstance(code, bool) else None,
                                  "meaning": str(ev.get("meaning", ""))[:300], "reason": str(ev.get("reason", ""))[:2000],
                                  "at": t if isinstance(t, (int, float)) and not isinstance(t, bool) else None,
                                  "at_iso": iso_time(t) if isinstance(t, (int, float)) and not isinstance(t, bool)
                                  else None}
                if out["run_end"]["exit_code"] not in (0, None):
                    out["last_error"] = out["run_end"]["reason"][:500]
            if kind == "paused":
                out["pauses"] += 1
                out["paused_since"] = ev.get("t") if isinstance(ev.get("t"), (int, float)) else None
            elif kind == "continued":
                out["paused_since"] = None
            if kind in ACTIVITY:
                out["activity"] = ACTIVITY[kind]
    return out


def _lock_owner(folder: ScanFolder) -> dict | None:
    """The scan folder's lock holder (pid, host, started) or None; {} when unreadable."""
    lock = folder.root / ".lock"
    if not os.path.lexists(lock):
        return None
    try:
        doc = parse_json(read_regular_file(lock, 64 * 1024), lock)
    except (OSError, FileFormatError):
        return {}
    if not isinstance(doc, dict):
        return {}
    return {k: doc[k] for k in ("pid", "host", "started", "what") if isinstance(doc.get(k), (int, str))
            and not isinstance(doc.get(k), bool)}


def status(folder: ScanFolder, verify: bool = False) -> dict:
    """Progress, ETA, failures and whether a process is running the scan now (reads only).

    Parameters
    ----------
    folder : ScanFolder
    verify : bool
        Also check every journaled file's sha256 (``btfrig status --verify``).

    Returns
    -------
    dict
        ``state`` ("complete", "running", "stopped", ...), ``steps_total``, ``steps_done``,
        ``fraction``, ``mean_step_s``, ``eta_s``, ``planned_total_s``, ``failures``,
        ``last_error``, ``interrupted``, ``lock_owner``, ``registration`` (:func:`rectify_status`),
        ``journal_torn_tail``, ``journal_bad_lines`` and ``problems``.
    """
    from btfrig.acquisition.lock import lock_holder

    man = folder.manifest()
    total = man.n_steps
    st = folder.read_journal(man)
    recs = sorted(st.records.values(), key=lambda r: r.t_end)
    done = len(st.records)
    problems = [str(p) for p in st.problems]
    if st.n_problems > len(st.problems):
        problems.append(f"{folder.journal_path}: {st.n_problems - len(st.problems)} more bad lines")
    if verify:
        ver = verify_scan(folder)
        done = ver.steps_intact
        problems = [str(p) for p in ver.problems]
        if ver.n_problems > len(ver.problems):
            problems.append(f"{ver.n_problems - len(ver.problems)} more problems")
    # records that share their times were captured together (a dome's flash group): split the time
    spans: dict[tuple[float, float], int] = {}
    for r in recs:
        spans[(r.t_start, r.t_end)] = spans.get((r.t_start, r.t_end), 0) + 1
    durations = [(r.t_end - r.t_start) / spans[(r.t_start, r.t_end)] for r in recs]
    mean_step = float(np.mean(durations)) if durations else None
    log = _log_events(folder, problems)
    failures, last_error, interrupted = log["failures"], log["last_error"], log["interrupted"]
    complete = done >= total and not (verify and problems)
    state = "complete" if complete else "stopped"
    owner = _lock_owner(folder)
    alive = False
    if owner is not None and not complete:
        holder = lock_holder(folder.root / ".lock")          # a live process holds its flock
        alive = holder is not None and not holder.get("unjudged")
        state = "running" if alive else "stopped (stale lock: its process is gone)"
    activity = log["activity"] if alive else None
    prompt = waiting_prompt(folder.root)
    stopped = None
    if not alive and not complete:
        stopped = log["run_end"] or {"exit_code": None, "meaning": "no end recorded: the process was killed or the "
                                     "power was lost (or an older btfrig ran it)", "reason": None, "at": None,
                                     "at_iso": None}
    planned = man.plan.estimated_s if man.plan is not None else None
    registration = rectify_status(folder)
    if registration and registration.get("problem"):
        problems.append(registration["problem"])
    for v, l, why in registration["flagged_images"] if registration else []:
        problems.append(f"rectified image view {v} light {l}: {why}")
    for rs in registration["unregistered_states"] if registration else []:
        at = f"scale {rs['scale_index']} " if "scale_index" in rs else ""
        problems.append(f"{at}view {rs['view_index']} ({len(rs['images'])} images) not registered: {rs['reason']}")
    return {
        "schema": STATUS_SCHEMA,
        "folder": str(folder.root), "state": state, "steps_total": total, "steps_done": done,
        "registration": registration,
        "fraction": done / total, "complete": complete,
        "mean_step_s": mean_step,
        "eta_s": (total - done) * mean_step if mean_step is not None else None,
        "planned_total_s": planned,
        "last_step_end": recs[-1].t_end if recs else None,
        "last_step_end_iso": iso_time(recs[-1].t_end) if recs else None,
        "failures": failures, "last_error": last_error, "interrupted": interrupted,
        "activity": activity, "stopped": stopped,
        "paused_since": log["paused_since"] if activity == "paused" else None,
        "paused_since_iso": iso_time(log["paused_since"]) if activity == "paused" else None,
        "pauses": log["pauses"],
        "prompt": None if prompt is None else {"key": prompt["prompt"].get("key"), "action": prompt["prompt"].get("action"),
                                               "asked_iso": prompt.get("asked_iso"),
                                               "confirm": f"btfrig confirm {folder.root}"},
        "sentinel": _sentinel_status(folder),
        "lock_owner": owner,
        "journal_torn_tail": st.torn_tail, "journal_bad_lines": st.bad_lines, "problems": problems,
    }


def _sentinel_status(folder: ScanFolder) -> dict | None:
    """The drift sentinel's checks in brief (None when the scan has none)."""
    from btfrig.scanning.sentinel import read_checks

    checks = read_checks(folder)
    if not checks:
        return None
    last = checks[-1]
    marked = sorted({int(s) for c in checks for s in c.get("marked", []) if isinstance(s, int)})
    return {"checks": len(checks), "beyond_bounds": sum(1 for c in checks if not c.get("ok")),
            "last_ok": bool(last.get("ok")), "last_reason": last.get("reason"), "last_iso": last.get("t_iso"),
            "marked_steps": marked}


def rectify_status(folder: ScanFolder) -> dict | None:
    """What ``btf.zarr`` says about the registration (its attributes read as untrusted input,
    :func:`btfrig.formats.btfzarr.store_attributes`).

    Parameters
    ----------
    folder : ScanFolder

    Returns
    -------
    dict or None
        None before the first ``btfrig rectify``; else ``images_rectified``, ``flagged_images``
        ([view, light, why]: an uncertain pose, an image that moved), ``unregistered_states``
        and, for an unreadable store, ``problem``. A btf.zarr of scales (a scan with a ``[scale]``):
        every scale's store, summed, each flagged image's reason and each unregistered state
        saying its scale (``scale_index``).
    """
    from btfrig.formats.btfzarr import BTFFormatError, scale_group, scales_of

    path = folder.btf_path / "zarr.json"
    if not os.path.lexists(path):
        return None
    try:
        sc = scales_of(folder.btf_path)
    except BTFFormatError as exc:
        return {"problem": str(exc), "images_rectified": 0, "flagged_images": [], "unregistered_states": []}
    if sc is None:
        return _store_status(folder.btf_path)
    out = {"images_rectified": 0, "flagged_images": [], "unregistered_states": []}
    for k in range(len(sc["settings"])):
        sub = folder.btf_path / scale_group(k)
        if not os.path.lexists(sub / "zarr.json"):
            continue                      # that scale not rectified yet
        st = _store_status(sub)
        if "problem" in st:
            out.setdefault("problem", st["problem"])
        out["images_rectified"] += st["images_rectified"]
        out["flagged_images"] += [[v, l, f"scale {k}: {why}"] for v, l, why in st["flagged_images"]]
        out["unregistered_states"] += [{**u, "scale_index": k} for u in st["unregistered_states"]]
    return out


def _store_status(store) -> dict:
    """:func:`rectify_status` of one btf.zarr (the scan's, or one scale's)."""
    from btfrig.formats.btfzarr import BTFFormatError, store_attributes

    path = store / "zarr.json"
    try:
        reg = store_attributes(store)["registration"]
        flagged = [[int(r["image"][0]), int(r["image"][1]), str(r["flagged"])] for s in reg
                   for r in s.get("per_image", []) if r.get("flagged")]
        unregistered = [{"state": int(s["state"]), "view_index": int(s["view_index"]),
                         "images": [[int(v), int(l)] for v, l in s["images"]], "reason": str(s["reason"])}
                        for s in reg if not s.get("ok")]
        n = sum(1 for s in reg for r in s.get("per_image", []) if r.get("rt"))
    except (OSError, BTFFormatError) as exc:
        return {"problem": str(exc) if isinstance(exc, BTFFormatError) else f"{path}: {exc}",
                "images_rectified": 0, "flagged_images": [], "unregistered_states": []}
    except (KeyError, TypeError, ValueError, AttributeError):
        return {"problem": f"{path}: no registration report (rectified by an older btfrig?)",
                "images_rectified": 0, "flagged_images": [], "unregistered_states": []}
    return {"images_rectified": n, "flagged_images": flagged, "unregistered_states": unregistered}
