"""Running a scan: per step move -> light on -> exposure bracket -> light off -> HDR merge ->
files written atomically -> journal record (with sha256) appended and fsynced.

The executor talks only to a :class:`rig.base.RigBackend`. Whatever happens (an exception from a
device, Ctrl-C) the rig is made safe (lights off, motion stopped) before the error propagates, and
the journal holds exactly the steps whose files are complete, so ``resume`` can continue.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from btfrig.acquisition.hdr import AutoBracket, Exposure, NoiseModel, merge_linear
from btfrig.acquisition.schedule import Step
from btfrig.rig.base import RigBackend
from btfrig.rig.camera import demosaic_linear, saturated_mask

from btfrig.core.errors import DeviceFault, Interrupted, NoSpace
from btfrig.core.io import is_no_space, no_space_error, sha256_file, write_exr_atomic
from btfrig.formats.scan import ScanFolder, step_bytes_upper_bound


class ScanInterrupted(Interrupted):
    """The operator (or a signal) stopped the scan; the journal is consistent."""


class DiskSpaceLow(NoSpace):
    """Free space is below what the rest of the scan needs; the scan stopped cleanly."""


class StepFailed(DeviceFault):
    """A step could not be completed; the rig has been made safe."""

    def __init__(self, step: Step, cause: BaseException):
        self.step = step
        self.cause = cause
        super().__init__(f"step {step.index} (view {step.view_index}, light {step.light_index}): "
                         f"{type(cause).__name__}: {cause}")


class ScanLog:
    """Structured log: one JSON object per line in the scan folder's scan.log.

    The log is informative (the journal is the proof): a line that cannot be written because the
    disk is full is counted in ``lost`` rather than raised, so stopping cleanly on a full disk
    does not fail on its own log line."""

    def __init__(self, path: Path):
        self.path = path
        self.lost = 0

    def __call__(self, event: str, **fields) -> None:
        rec = {"t": round(time.time(), 3), "event": event, **fields}
        line = (json.dumps(rec, separators=(",", ":"), default=str) + "\n").encode()
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            try:
                os.write(fd, line)
            finally:
                os.close(fd)
        except OSError as exc:
            if not is_no_space(exc):
                raise
            self.lost += 1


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
    """Steps whose journal record exists and whose files match their checksums, and the problems
    found on the way (bad journal lines with their line numbers, missing or altered files).
    Reads only: a torn last line is reported here and dropped by :func:`run_steps`."""
    st = folder.read_journal()
    problems = []
    if st.torn_tail:
        problems.append("journal: last record was incomplete (dropped on resume)")
    problems.extend(f"{p} (ignored; the step is captured again)" for p in st.problems)
    if st.n_problems > len(st.problems):
        problems.append(f"journal: {st.n_problems - len(st.problems)} more bad lines")
    done = set()
    for idx, rec in st.records.items():
        bad = folder.verify_record(rec) if verify else []
        if bad:
            problems.extend(f"step {idx}: {b}" for b in bad)
        else:
            done.add(idx)
    return done, problems


def capture_step(rig: RigBackend, folder: ScanFolder, step: Step, bracket, joints: dict | None = None,
                 noise: NoiseModel | None = None) -> dict:
    """Capture one step and write its files; returns the journal record (not yet appended).

    ``bracket`` is a list of exposure times or an :class:`acquisition.hdr.AutoBracket`.
    ``joints`` are the planned axis targets: with them the rig goes to exactly those positions
    (so a resumed scan reproduces an uninterrupted one, whatever the path), otherwise it solves
    the directions from where it stands."""
    t_start = time.time()
    if joints is not None:
        axes = rig.move_joints(joints)
    else:
        axes = rig.move_to(step.view, step.light)
    led = rig.light_on(step.light)
    actual = None
    if led is not None:
        # the directions the rig really produced: the LED's, at the measured joint positions
        v_act, l_act = rig.directions(led)
        actual = {"view_actual": [v_act.theta_deg, v_act.phi_deg], "light_actual": [l_act.theta_deg, l_act.phi_deg],
                  "led": [int(led.arc), int(led.index)]}
    files = []
    notes: list[str] = []

    def capture(t: float) -> Exposure:
        path = folder.raw_path(step.view_index, step.light_index, len(files))
        frame = rig.capture(t, path)
        files.append(path)
        return Exposure(demosaic_linear(frame), saturated_mask(frame), t)

    try:
        if isinstance(bracket, AutoBracket):
            exposures, notes = bracket.run(capture)
        else:
            exposures = [capture(t) for t in bracket]
    finally:
        rig.lights_off()
    bracket_s = [e.exposure_s for e in exposures]
    radiance, valid = merge_linear(exposures, noise)
    hdr = folder.hdr_path(step.view_index, step.light_index)
    write_exr_atomic(hdr, radiance, valid)
    files.append(hdr)
    return {
        "step": step.index,
        "view_index": step.view_index, "light_index": step.light_index,
        "view": [step.view.theta_deg, step.view.phi_deg],
        "light": [step.light.theta_deg, step.light.phi_deg],
        "axes": {k: float(v) for k, v in axes.items()},
        **(actual or {}),
        "exposures_s": list(map(float, bracket_s)),
        "valid_fraction": float(np.mean(valid)),
        **({"exposure_notes": notes} if notes else {}),
        "files": [{"path": str(p.relative_to(folder.root)), "sha256": sha256_file(p)} for p in files],
        "t_start": round(t_start, 3), "t_end": round(time.time(), 3),
    }


def step_bytes_estimate(folder: ScanFolder, n_frames: int, records: dict) -> int:
    """Bytes one step writes: measured from a journaled step where there is one, else from the
    camera resolution (uncompressed 16-bit DNG per frame + half-float RGB EXR)."""
    for rec in records.values():
        size = folder.record_bytes(rec)
        if size:
            return int(size * 1.05)
    w, h = (folder.manifest().camera_model or {}).get("resolution", (4000, 3000))
    return step_bytes_upper_bound(w, h, n_frames)


def free_bytes(path: Path) -> int:
    return shutil.disk_usage(path).free


def check_disk(folder: ScanFolder, steps_left: int, step_bytes: int, min_free_mb: float) -> None:
    need = steps_left * step_bytes + int(min_free_mb * 1e6)
    free = free_bytes(folder.root)
    if free < need:
        raise DiskSpaceLow(f"{folder.root}: {free / 1e6:.0f} MB free, the remaining {steps_left} steps need "
                           f"about {need / 1e6:.0f} MB (including the {min_free_mb:.0f} MB reserve)")


def _recover(rig: RigBackend, log: ScanLog) -> None:
    """After a fault: reconnect and re-home, so the next try starts from a known state."""
    try:
        rig.close()
    except Exception as exc:  # noqa: BLE001 - closing a faulted rig may fail; reconnecting decides
        log("recover_close_failed", error=f"{type(exc).__name__}: {exc}")
    rig.connect()
    rig.home()


def run_steps(rig: RigBackend, folder: ScanFolder, steps: list[Step], bracket_s,
              on_step: Callable[[Step, dict | None], None] | None = None, retries: int = 0,
              backoff_s: float = 1.0, min_free_mb: float = 0.0,
              sleep: Callable[[float], None] = time.sleep,
              joints: dict[int, dict[str, float]] | None = None,
              noise: NoiseModel | None = None) -> ScanSummary:
    """Capture every step not already complete in ``folder``, in the given order.

    A step that raises is retried up to ``retries`` times: the rig is made safe, the executor
    waits ``backoff_s`` (doubling each time), reconnects and re-homes the rig, and tries the step
    again. When the tries are exhausted the rig is left safe and :class:`StepFailed` is raised;
    the journal holds every completed step, so the scan resumes from there. Free disk space is
    checked before the first capture and before every step (:class:`DiskSpaceLow`).
    """
    folder.check_layout()
    log = ScanLog(folder.log_path)
    t0 = time.time()
    for sub in ("raw", "hdr"):
        for tmp in (folder.root / sub).glob(".*.tmp-*"):
            tmp.unlink()                 # a write that a killed run did not finish
            log("temp_removed", path=str(tmp.relative_to(folder.root)))
    st = folder.read_journal()
    journaled = set(st.records)
    done, problems = completed_steps(folder, verify=True)
    if st.torn_tail:
        folder.repair_journal(st)        # the next append must start on a fresh line
    summary = ScanSummary(steps_total=len(steps), steps_done_before=len(done), problems=problems)
    for p in problems:
        log("recapture", problem=p)
    log("scan_start", steps=len(steps), already_done=len(done))
    left = sum(1 for s in steps if s.index not in done)
    n_frames = bracket_s.max_frames if isinstance(bracket_s, AutoBracket) else len(bracket_s)
    try:
        # the journal is read once here; the per-step estimate is then refined from the first capture
        step_bytes = step_bytes_estimate(folder, n_frames, st.records)
        measured = bool(st.records)
        check_disk(folder, left, step_bytes, min_free_mb)
        for step in steps:
            if step.index in done:
                if on_step:
                    on_step(step, None)
                continue
            check_disk(folder, 1, step_bytes, min_free_mb)
            attempt = 0
            while True:
                try:
                    rec = capture_step(rig, folder, step, bracket_s, (joints or {}).get(step.index), noise)
                    break
                except KeyboardInterrupt:
                    raise
                except OSError as exc:
                    if not is_no_space(exc):
                        raise
                    raise no_space_error(exc) from None      # retrying cannot help: resumable, exit 4
                except Exception as exc:
                    rig.make_safe()
                    log("step_failed", step=step.index, attempt=attempt + 1, error=f"{type(exc).__name__}: {exc}")
                    if attempt >= retries:
                        raise StepFailed(step, exc) from exc
                    sleep(backoff_s * (2 ** attempt))
                    attempt += 1
                    try:
                        _recover(rig, log)
                    except KeyboardInterrupt:
                        raise
                    except Exception as exc2:
                        rig.make_safe()
                        log("recover_failed", step=step.index, error=f"{type(exc2).__name__}: {exc2}")
                        raise StepFailed(step, exc2) from exc2
            typed = folder.append_record(rec)
            if not measured:
                step_bytes, measured = int(folder.record_bytes(typed) * 1.05), True
            summary.frames += len(rec["exposures_s"])
            if step.index in journaled:
                summary.steps_recaptured += 1
            else:
                summary.steps_captured += 1
            left -= 1
            log("step", step=step.index, view=step.view_index, light=step.light_index, attempts=attempt + 1,
                seconds=round(rec["t_end"] - rec["t_start"], 4), valid_fraction=rec["valid_fraction"])
            if on_step:
                on_step(step, rec)
    except KeyboardInterrupt:
        rig.make_safe()
        log("interrupted")
        raise ScanInterrupted("scan interrupted; resume with `btfrig scan --resume`") from None
    except NoSpace as exc:
        rig.make_safe()
        log("disk_low", error=str(exc))
        raise
    except OSError as exc:
        if not is_no_space(exc):
            raise
        rig.make_safe()
        err = no_space_error(exc)
        log("disk_low", error=str(err))
        raise err from None
    finally:
        summary.seconds = time.time() - t0
    log("scan_end", captured=summary.steps_captured, recaptured=summary.steps_recaptured,
        seconds=round(summary.seconds, 3))
    return summary
