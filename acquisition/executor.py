"""Running a scan: per step move -> light on -> exposure bracket -> light off -> HDR merge ->
files written atomically -> journal record (with sha256) appended and fsynced.

The executor talks only to a :class:`rig.base.RigBackend`. Whatever happens (an exception from a
device, Ctrl-C) the rig is made safe (lights off, motion stopped) before the error propagates, and
the journal holds exactly the steps whose files are complete, so ``resume`` can continue.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from acquisition.hdr import Exposure, merge_linear
from acquisition.schedule import Step
from acquisition.store import ScanFolder, sha256_file, write_exr_atomic
from rig.base import RigBackend
from rig.camera import demosaic_linear, saturated_mask

EXIT_OK = 0
EXIT_FAILED = 1          # a device or I/O fault; the scan folder is consistent and resumable
EXIT_USAGE = 2           # bad command line or config; nothing was run
EXIT_INTERRUPTED = 130   # Ctrl-C / SIGTERM; resumable


class ScanInterrupted(Exception):
    """The operator (or a signal) stopped the scan; the journal is consistent."""


class StepFailed(RuntimeError):
    """A step could not be completed; the rig has been made safe."""

    def __init__(self, step: Step, cause: BaseException):
        self.step = step
        self.cause = cause
        super().__init__(f"step {step.index} (view {step.view_index}, light {step.light_index}): "
                         f"{type(cause).__name__}: {cause}")


class ScanLog:
    """Structured log: one JSON object per line in the scan folder's scan.log."""

    def __init__(self, path: Path):
        self.path = path

    def __call__(self, event: str, **fields) -> None:
        rec = {"t": round(time.time(), 3), "event": event, **fields}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec, separators=(",", ":")) + "\n")


@dataclass
class ScanSummary:
    steps_total: int
    steps_done_before: int = 0
    steps_captured: int = 0
    steps_recaptured: int = 0
    frames: int = 0
    seconds: float = 0.0
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return self.__dict__.copy()


def completed_steps(folder: ScanFolder, verify: bool = True) -> tuple[set[int], list[str]]:
    """Steps whose journal record exists and whose files match their checksums."""
    st = folder.read_journal()
    problems = []
    if st.torn_tail:
        problems.append("journal: last record was incomplete (dropped)")
        folder.repair_journal(st)
    for no in st.bad_lines:
        problems.append(f"journal line {no}: not a valid record (ignored)")
    done = set()
    for idx, rec in st.records.items():
        bad = folder.verify_record(rec) if verify else []
        if bad:
            problems.extend(f"step {idx}: {b}" for b in bad)
        else:
            done.add(idx)
    return done, problems


def capture_step(rig: RigBackend, folder: ScanFolder, step: Step, bracket_s: list[float]) -> dict:
    """Capture one step and write its files; returns the journal record (not yet appended)."""
    t_start = time.time()
    axes = rig.move_to(step.view, step.light)
    rig.light_on(step.light)
    exposures, files = [], []
    try:
        for ei, t in enumerate(bracket_s):
            path = folder.raw_path(step.view_index, step.light_index, ei)
            frame = rig.capture(t, path)
            exposures.append(Exposure(demosaic_linear(frame), saturated_mask(frame), t))
            files.append(path)
    finally:
        rig.lights_off()
    radiance, valid = merge_linear(exposures)
    hdr = folder.hdr_path(step.view_index, step.light_index)
    write_exr_atomic(hdr, radiance, valid)
    files.append(hdr)
    return {
        "step": step.index,
        "view_index": step.view_index, "light_index": step.light_index,
        "view": [step.view.theta_deg, step.view.phi_deg],
        "light": [step.light.theta_deg, step.light.phi_deg],
        "axes": {k: float(v) for k, v in axes.items()},
        "exposures_s": list(map(float, bracket_s)),
        "valid_fraction": float(np.mean(valid)),
        "files": [{"path": str(p.relative_to(folder.root)), "sha256": sha256_file(p)} for p in files],
        "t_start": round(t_start, 3), "t_end": round(time.time(), 3),
    }


def run_steps(rig: RigBackend, folder: ScanFolder, steps: list[Step], bracket_s: list[float],
              on_step: Callable[[Step, dict | None], None] | None = None) -> ScanSummary:
    """Capture every step not already complete in ``folder``, in the given order."""
    log = ScanLog(folder.log_path)
    t0 = time.time()
    st = folder.read_journal()
    journaled = set(st.records)
    done, problems = completed_steps(folder, verify=True)
    summary = ScanSummary(steps_total=len(steps), steps_done_before=len(done), problems=problems)
    for p in problems:
        log("recapture", problem=p)
    log("scan_start", steps=len(steps), already_done=len(done))
    try:
        for step in steps:
            if step.index in done:
                if on_step:
                    on_step(step, None)
                continue
            try:
                rec = capture_step(rig, folder, step, bracket_s)
            except KeyboardInterrupt:
                raise
            except Exception as exc:
                rig.make_safe()
                log("step_failed", step=step.index, error=f"{type(exc).__name__}: {exc}")
                raise StepFailed(step, exc) from exc
            folder.append_record(rec)
            summary.frames += len(bracket_s)
            if step.index in journaled:
                summary.steps_recaptured += 1
            else:
                summary.steps_captured += 1
            log("step", step=step.index, view=step.view_index, light=step.light_index,
                seconds=round(rec["t_end"] - rec["t_start"], 4), valid_fraction=rec["valid_fraction"])
            if on_step:
                on_step(step, rec)
    except KeyboardInterrupt:
        rig.make_safe()
        log("interrupted")
        raise ScanInterrupted("scan interrupted; resume with `btfrig scan --resume`") from None
    finally:
        summary.seconds = time.time() - t0
    log("scan_end", captured=summary.steps_captured, recaptured=summary.steps_recaptured,
        seconds=round(summary.seconds, 3))
    return summary
