"""Scan steps on the capture engine (:mod:`btfrig.acquisition.engine`): per step move -> light
on -> exposure bracket -> light off (:func:`expose_step`, the rig's half) -> transfer, decode, HDR
merge -> files written atomically -> checksums (:func:`finish_step`, the host's half) -> journal
record (with sha256) appended and fsynced by the engine.

:func:`scan_plan` makes a schedule's steps a :class:`~btfrig.acquisition.engine.CapturePlan` and
:func:`run_steps` runs it. The engine talks only to a :class:`rig.base.RigBackend`. Whatever happens
(an exception from a device, Ctrl-C) the rig is made safe (lights off, motion stopped) before the
error propagates, and the journal holds exactly the steps whose files are complete, so ``resume``
can continue.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from btfrig.acquisition.engine import (  # noqa: F401 - the engine's names, as the executor has always had them
    CapturePlan,
    DiskSpaceLow,
    PlanStep,
    ScanInterrupted,
    ScanLog,
    ScanSummary,
    StepContext,
    StepFailed,
    completed,
    describe,
    run_plan,
)
from btfrig.acquisition.hdr import AutoBracket, Exposure, NoiseModel, merge_linear
from btfrig.acquisition.schedule import Step
from btfrig.rig.base import RigBackend
from btfrig.rig.camera import demosaic_linear, saturated_mask

from btfrig.core.io import sha256_file, write_exr_atomic
from btfrig.formats.scan import ScanFolder, step_bytes_upper_bound


class ScanJournal:
    """A scan folder as the engine's :class:`~btfrig.acquisition.engine.Journal`: its
    journal.jsonl and scan.log, temporary files in raw/ and hdr/, a frame's size bounded from the
    camera model's resolution (a step of ``n_frames`` DNGs and its EXR)."""

    def __init__(self, folder: ScanFolder, n_frames: int = 1):
        self.folder = folder
        self.root = folder.root
        self.log_path = folder.log_path
        self.n_frames = max(int(n_frames), 1)

    def check_layout(self) -> None:
        self.folder.check_layout()

    def temp_dirs(self) -> list[Path]:
        return [self.root / "raw", self.root / "hdr"]

    def read_journal(self):
        return self.folder.read_journal()

    def repair_journal(self, state) -> None:
        self.folder.repair_journal(state)

    def verify_record(self, rec) -> list[str]:
        return self.folder.verify_record(rec)

    def record_bytes(self, rec) -> int:
        return self.folder.record_bytes(rec)

    def append_record(self, rec: dict):
        return self.folder.append_record(rec)

    def frame_bytes_bound(self) -> int:
        cam = self.folder.manifest().camera_model
        w, h = cam.resolution if cam is not None else (4000, 3000)
        return -(-step_bytes_upper_bound(w, h, self.n_frames) // self.n_frames)


class _Tagged:
    """A record of one folder of a :class:`ScanFolderSet`, keyed ``(folder index, step)``."""

    def __init__(self, index: int, rec):
        self.index, self.rec = index, rec
        self.step = (index, rec.step)

    def __getattr__(self, name):
        return getattr(self.rec, name)


class ScanFolderSet:
    """Several scan folders as one :class:`~btfrig.acquisition.engine.Journal`, for a plan whose
    steps go to different folders (the trade-off study exposes one view for several brackets in one
    pass over the lights). A key is ``(folder index, step)``; a record's ``step`` is that pair
    until it is appended to its folder's journal. ``root`` holds the set's log."""

    def __init__(self, folders: list[ScanFolder], root: Path, n_frames: int = 1):
        self.folders = [ScanJournal(f, n_frames) for f in folders]
        self.root = Path(root)
        self.log_path = self.root / "capture.log"

    def check_layout(self) -> None:
        for j in self.folders:
            j.check_layout()

    def temp_dirs(self) -> list[Path]:
        return [d for j in self.folders for d in j.temp_dirs()]

    def read_journal(self):
        from btfrig.formats.scan import JournalState

        out = JournalState()
        out.states = []                     # each folder's own, for repair_journal
        for i, j in enumerate(self.folders):
            st = j.read_journal()
            out.states.append(st)
            out.torn_tail = out.torn_tail or st.torn_tail
            for p in st.problems:
                out.add(p)
            out.n_problems += st.n_problems - len(st.problems)
            out.records.update({(i, k): _Tagged(i, r) for k, r in st.records.items()})
        return out

    def repair_journal(self, state) -> None:
        for j, st in zip(self.folders, state.states):
            j.repair_journal(st)

    def verify_record(self, rec: _Tagged) -> list[str]:
        return self.folders[rec.index].verify_record(rec.rec)

    def record_bytes(self, rec: _Tagged) -> int:
        return self.folders[rec.index].record_bytes(rec.rec)

    def append_record(self, rec: dict) -> _Tagged:
        i, step = rec["step"]
        return _Tagged(i, self.folders[i].append_record({**rec, "step": step}))

    def frame_bytes_bound(self) -> int:
        return max(j.frame_bytes_bound() for j in self.folders)


def completed_steps(folder: ScanFolder, verify: bool = True) -> tuple[set[int], list[str]]:
    """Steps whose journal record exists and whose files match their checksums, and the problems
    found on the way (bad journal lines with their line numbers, missing or altered files).
    Reads only: a torn last line is reported here and dropped before the next append."""
    return completed(ScanJournal(folder), verify=verify)


def expose_step(rig: RigBackend, folder: ScanFolder, step: Step, bracket, joints: dict | None = None,
                wait_camera: Callable[[], None] | None = None) -> dict:
    """The part of a step the rig must be present for: move, (wait until the camera is free),
    light on, the exposure bracket, light off. Returns what :func:`finish_step` needs; the frames
    may still sit in the camera (fixed brackets), an automatic bracket fetches each frame to meter
    the next one."""
    t_start = time.time()
    if joints is not None:
        axes = rig.move_joints(joints)
    else:
        axes = rig.move_to(step.view, step.light)
    if wait_camera is not None:
        wait_camera()
    led = rig.light_on(step.light)
    actual = None
    if led is not None:
        # the directions the rig really produced: the LED's, at the measured joint positions
        v_act, l_act = rig.directions(led)
        actual = {"view_actual": [v_act.theta_deg, v_act.phi_deg], "light_actual": [l_act.theta_deg, l_act.phi_deg],
                  "led": [int(led.arc), int(led.index)]}
    files: list[Path] = []
    pending: list[tuple[float, object]] = []
    notes: list[str] = []
    exposures = None
    frames: list = []                      # an automatic bracket's frames (each fetched to meter the next)
    expose_s: list[float] = []             # host seconds of each expose() call

    def capture(t: float) -> Exposure:
        path = folder.raw_path(step.view_index, step.light_index, len(files), step.scale_index)
        t0 = time.perf_counter()
        frame = rig.expose(t, path).fetch()
        expose_s.append(time.perf_counter() - t0)
        files.append(path)
        frames.append(frame)
        return Exposure(demosaic_linear(frame), saturated_mask(frame), frame_exposure(frame, t))

    try:
        if isinstance(bracket, AutoBracket):
            exposures, notes = bracket.run(capture)
        else:
            for t in bracket:
                path = folder.raw_path(step.view_index, step.light_index, len(files), step.scale_index)
                t0 = time.perf_counter()
                pending.append((t, rig.expose(t, path)))
                expose_s.append(time.perf_counter() - t0)
                files.append(path)
    finally:
        rig.lights_off()
    return {"step": step, "axes": axes, "actual": actual, "files": files, "pending": pending, "notes": notes,
            "exposures": exposures, "frames": frames, "expose_s": expose_s, "t_start": t_start,
            "t_exposed": time.time()}


def frame_exposure(frame, requested_s: float) -> float:
    """The exposure a frame had: the camera's (read back, or the shutter speed it chose) where it
    says, else the one asked for."""
    t = frame.exposure_s
    return float(t) if isinstance(t, float) and np.isfinite(t) and t > 0 else float(requested_s)


def frame_record(frame) -> dict | None:
    """What the journal keeps of a frame from a camera that reports per-frame data (a machine-
    vision camera: its exposure, the host time of its trigger, its own time stamp where it gives
    one, its serial and image number), or None."""
    m = frame.meta
    if "timestamp_source" not in m:
        return None
    rec = {"exposure_s": float(frame.exposure_s), "t_host": float(m["t_host"]), "timestamp_source": m["timestamp_source"]}
    if m.get("camera_timestamp"):
        rec["camera_timestamp"] = int(m["camera_timestamp"])
    for key in ("serial", "image_number"):
        if m.get(key) is not None:
            rec[key] = m[key]
    return rec


def finish_step(folder: ScanFolder, front: dict, noise: NoiseModel | None = None,
                camera_free: threading.Event | None = None) -> dict:
    """The part of a step that needs no rig: transfer the frames from the camera (then set
    ``camera_free``), decode, HDR merge, write the EXR atomically, checksum every file. Returns the
    journal record (not yet appended)."""
    step = front["step"]
    exposures = front["exposures"]
    got = []                               # (exposure, how to get the frame once the camera is free)
    t0 = time.perf_counter()
    try:
        for t, p in (front["pending"] if exposures is None else []):
            if hasattr(p, "transfer"):     # off the camera now, decoded below
                p.transfer()
                got.append((t, p.fetch))
            else:                          # the fetch is the transfer
                frame = p.fetch()
                got.append((t, lambda frame=frame: frame))
    finally:
        if camera_free is not None:
            camera_free.set()              # the camera may expose again; the rest is host work
    t_transfer = time.perf_counter() - t0
    frames = [(t, get()) for t, get in got]
    t_fetched = time.perf_counter() - t0
    if exposures is None:
        exposures = [Exposure(demosaic_linear(f), saturated_mask(f), frame_exposure(f, t)) for t, f in frames]
    bracket_s = [e.exposure_s for e in exposures]
    radiance, valid = merge_linear(exposures, noise)
    if front.get("extract") is not None:
        # one view of a kaleidoscope's one image: its region as a proper camera's image
        radiance, valid = front["extract"](radiance, valid)
    hdr = folder.hdr_path(step.view_index, step.light_index, step.scale_index)
    write_exr_atomic(hdr, radiance, valid)
    files = front["files"] + [hdr]
    notes = front["notes"]
    taken = [f for _, f in frames] if front.get("exposures") is None else front.get("frames", [])
    per_frame = front["frame_records"] if front.get("frame_records") is not None else [frame_record(f) for f in taken]
    log_frame_times(folder, step, front, [frame_meta_s(f) for f in taken], t_transfer, t_fetched,
                    time.perf_counter() - t0, bracket_s)
    return {
        "step": step.index,
        "view_index": step.view_index, "light_index": step.light_index,
        **({"scale_index": step.scale_index} if step.scale_index is not None else {}),
        "view": [step.view.theta_deg, step.view.phi_deg],
        "light": [step.light.theta_deg, step.light.phi_deg],
        "axes": {k: float(v) for k, v in front["axes"].items()},
        **(front["actual"] or {}),
        "exposures_s": list(map(float, bracket_s)),
        "valid_fraction": float(np.mean(valid)),
        **({"exposure_notes": notes} if notes else {}),
        **({"frames": per_frame} if per_frame and all(r is not None for r in per_frame) else {}),
        "files": [{"path": str(p.relative_to(folder.root)), "sha256": sha256_file(p)} for p in files],
        "t_start": round(front["t_start"], 3), "t_exposed": round(front["t_exposed"], 3),
        "t_end": round(time.time(), 3),
    }


def frame_meta_s(frame) -> float | None:
    """The camera's trigger-to-frame seconds, where the backend measures it (pylon)."""
    v = frame.meta.get("frame_s")
    return float(v) if v is not None else None


def log_frame_times(folder: ScanFolder, step: Step, front: dict, camera_s: list, transfer_s: float, fetch_s: float,
                    host_s: float, bracket_s: list[float]) -> None:
    """One ``frame_times`` line in scan.log per step: what the capture took here, measured, so an
    operator can set the job's ``[timing]`` from it (:func:`measured_timing` sums them up).
    ``expose_s``: each expose call (exposure, readout and, for a camera that hands the frame over
    at once, the transfer); ``camera_s``: the camera's trigger-to-frame time where the backend
    measures it; ``transfer_s``: the frames off the camera (the next exposure waits for it);
    ``fetch_s``: that plus writing and decoding the raw files; ``host_s``: all of the step's host
    work (fetch, demosaic, merge, EXR, checksums)."""
    n = max(1, len(bracket_s))
    rec = {"step": step.index, "frames": len(bracket_s), "exposure_s": [round(float(t), 6) for t in bracket_s],
           "expose_s": [round(t, 4) for t in front.get("expose_s", [])],
           "transfer_s": round(transfer_s / n, 4), "fetch_s": round(fetch_s / n, 4), "host_s": round(host_s, 4)}
    if camera_s and all(c is not None for c in camera_s):
        rec["camera_s"] = [round(c, 4) for c in camera_s]
    ScanLog(folder.log_path)("frame_times", **rec)


def measured_timing(log_path: Path) -> dict | None:
    """The scan's measured capture times from its ``frame_times`` log lines (medians over the
    steps), and the ``[timing]`` they suggest: ``readout_s`` = an expose call's time beyond its
    exposure (readout, the trigger's latency and, for cameras that hand the frame over at once,
    the transfer), ``transfer_s`` = the deferred transfer per frame, ``io_s`` = the rest of the
    host work per frame. None when the log has no such line."""
    over, transfer, io, camera, n = [], [], [], [], 0
    try:
        text = Path(log_path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("event") != "frame_times":
            continue
        n += 1
        over += [e - t for e, t in zip(rec.get("expose_s", []), rec.get("exposure_s", []))]
        camera += [c - t for c, t in zip(rec.get("camera_s", []), rec.get("exposure_s", []))]
        transfer.append(rec.get("transfer_s", 0.0))
        frames = max(1, rec.get("frames", 1))
        io.append(max(0.0, rec.get("host_s", 0.0) / frames - rec.get("transfer_s", 0.0)))
    if not n:
        return None
    med = lambda v: round(float(np.median(v)), 4) if v else None  # noqa: E731
    out = {"steps": n, "expose_beyond_exposure_s": med(over), "transfer_s": med(transfer), "io_s": med(io),
           "suggested_timing": {"readout_s": max(0.0, med(over) or 0.0), "transfer_s": med(transfer) or 0.0,
                                "io_s": med(io) or 0.0}}
    if camera:
        out["camera_beyond_exposure_s"] = med(camera)
    return out


def capture_step(rig: RigBackend, folder: ScanFolder, step: Step, bracket, joints: dict | None = None,
                 noise: NoiseModel | None = None) -> dict:
    """Capture one step and write its files; returns the journal record (not yet appended).

    ``bracket`` is a list of exposure times or an :class:`acquisition.hdr.AutoBracket`.
    ``joints`` are the planned axis targets: with them the rig goes to exactly those positions
    (so a resumed scan reproduces an uninterrupted one, whatever the path), otherwise it solves
    the directions from where it stands."""
    return finish_step(folder, expose_step(rig, folder, step, bracket, joints), noise)


@dataclass
class ScanSteps:
    """The :class:`~btfrig.acquisition.engine.StepCapture` of a scan: a step's ``what`` is its
    schedule :class:`~btfrig.acquisition.schedule.Step` and its planned joint targets (or None)."""

    folder: ScanFolder
    bracket: object                      # exposure times, or an AutoBracket
    noise: NoiseModel | None = None
    overlap: bool = True

    def expose(self, rig, step: PlanStep, pending: tuple, ctx: StepContext) -> dict:
        s, joints = step.what
        return expose_step(rig, self.folder, s, self.bracket, joints, ctx.wait_camera)

    def finish(self, front: dict, camera_free: threading.Event | None) -> list[dict]:
        return [finish_step(self.folder, front, self.noise, camera_free)]


def n_frames(bracket) -> int:
    """Frames a step of ``bracket`` takes at most."""
    return bracket.max_frames if isinstance(bracket, AutoBracket) else len(bracket)


def scan_plan(folder: ScanFolder, steps: list[Step], bracket, joints: dict[int, dict[str, float]] | None = None,
              noise: NoiseModel | None = None) -> CapturePlan:
    """The capture plan of a scan's ``steps`` in capture order: one plan step per schedule step,
    its joint targets from ``joints`` (step index -> targets; else solved from the directions)."""
    joints = joints or {}
    n = n_frames(bracket)
    return CapturePlan([PlanStep((s.index,), n, (s, joints.get(s.index)), describe(s)) for s in steps],
                       ScanSteps(folder, bracket, noise))


def run_steps(rig: RigBackend, folder: ScanFolder, steps: list[Step], bracket_s,
              on_step: Callable[[Step, dict | None], None] | None = None, retries: int = 0,
              backoff_s: float = 1.0, min_free_mb: float = 0.0,
              sleep: Callable[[float], None] = time.sleep,
              joints: dict[int, dict[str, float]] | None = None,
              noise: NoiseModel | None = None, overlap: bool = True) -> ScanSummary:
    """Capture every step not already complete in ``folder``, in the given order, on the capture
    engine (:func:`btfrig.acquisition.engine.run_plan`: the journal read and repaired first, the
    complete steps skipped, free disk space checked before the first capture and before every
    step, :class:`DiskSpaceLow`).

    With ``overlap`` a step's frames are fetched from the camera, merged, written and checksummed
    in a worker thread while the rig moves to the next step (which waits for the camera before its
    first exposure); a step is journaled, in order, only once its files are durable, so the
    journal always holds exactly the complete steps. At most one step is in the worker.

    A step that raises is retried up to ``retries`` times: the rig is made safe, the engine
    waits ``backoff_s`` (doubling each time), reconnects and re-homes the rig, and tries the step
    again (a step that failed in the worker is retried the same way, without overlap). When the
    tries are exhausted the rig is left safe and :class:`StepFailed` is raised; the journal holds
    every completed step, so the scan resumes from there. ``on_step(step, record)`` is called for
    every step in order (``record`` None for a step that was already complete).
    """
    by_index = {s.index: s for s in steps}
    on_record = (lambda key, rec: on_step(by_index[key], rec)) if on_step else None
    return run_plan(rig, ScanJournal(folder, n_frames(bracket_s)), scan_plan(folder, steps, bracket_s, joints, noise),
                    on_record=on_record, retries=retries, backoff_s=backoff_s, min_free_mb=min_free_mb, sleep=sleep,
                    overlap=overlap)
