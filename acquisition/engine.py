"""The capture engine: one loop that runs a capture plan into a folder with a journal.

A plan (:class:`CapturePlan`) is data: an ordered list of steps (:class:`PlanStep`), each a set of
moves, lights and exposures that ends in one image or several, and the journal records the step
completes (its ``keys``). A scan step is one (view, light) with its exposure bracket; a dome's
flash group is one step of every image its flashes light (:mod:`btfrig.acquisition.dome`); a
calibration step is a target photographed at one pose under one or several lights
(:mod:`btfrig.acquisition.shots`). What a step does on the rig and on the host is its plan's
:class:`StepCapture`, in two halves: :meth:`StepCapture.expose` (the rig must be there: moves,
lights, exposures) and :meth:`StepCapture.finish` (host work: transfer, decode, merge, write,
checksum; returns the step's journal records). Everything else is the engine's, whatever the plan
is for (:func:`run_plan`):

prologue
    the folder's layout checked, the temporary files of writes a killed run left removed, the
    journal read (its bad lines reported with their line numbers), a torn last line (a power cut
    while it was written) dropped so the next record starts on a fresh line, the complete steps
    found (a record whose files no longer match their sha256 is captured again), free disk space
    checked for what is left. :func:`run_capture` adds the locks (the folder's, the rig's),
    SIGTERM as an interrupt and the rig session around it.
steps
    every step with a key that is not complete, in plan order: free space checked for it, its
    ``expose``, then its ``finish``; each record appended to the journal (fsynced) once its files
    are durable, in plan order, so the journal always holds exactly the complete steps and a
    resume captures exactly what is missing.
overlap
    with a capture whose ``overlap`` is true, a step's ``finish`` runs in a worker thread while
    the rig moves to the next step, whose first exposure waits until the camera is free (the
    worker has transferred the frames: ``camera_free``), not for the decoding; a step is handed
    to the worker once the one before it is journaled (at most one step is in the worker). The
    time model of this is in docs/planner.md.
fault path
    a step that raises (in either half) makes the rig safe (lights off, motion stopped), is
    logged, and is retried up to ``retries`` times after a back-off (``backoff_s``, doubling),
    the rig reconnected and re-homed first; what the worker holds is complete and kept. When the
    tries are spent, or the recovery fails, :class:`StepFailed` (exit 1) with the rig safe. A full
    disk is not retried: the capture stops (:class:`~btfrig.core.errors.NoSpace`, exit 4). Ctrl-C
    or SIGTERM: the rig made safe, the worker's step journaled if its files came out whole, then
    :class:`ScanInterrupted` (exit 130). Every way out leaves the journal consistent and the
    capture resumable.
between steps
    before each step to capture, in this order: a pause that was asked for
    (:class:`~btfrig.acquisition.control.RunControl`: ``btfrig pause DIR``, SIGUSR1, the drift
    sentinel) is taken: the step in progress finishes (the worker's step is journaled), the
    lights go off, the motors keep holding their positions (nothing is made "safe" by a feed
    hold or torque off, so nothing needs homing again); on the request to continue the rig is
    re-homed only if a device reports that it lost its position (``rig.position_lost()``), and a
    pause longer than the limit ends the capture (:class:`~btfrig.core.errors.PausedTooLong`,
    exit 6, resumable). Then the step's prompts (:class:`~btfrig.rig.operator.Prompt`: per slot,
    the last one at or before the step in plan order) not yet confirmed in this run are asked:
    the rig may do it itself (the simulator), else the run's ``prompter`` asks a person (a run
    without one, or without a terminal, stops: :class:`~btfrig.core.errors.OperatorNeeded`,
    exit 7, resumable). Then the drift sentinel (:class:`Sentinel`), when a check is due: at the
    first step of the run, every ``every_steps`` steps or ``every_s`` seconds, after a pause, and
    once after the last step; a check beyond its threshold pauses the capture or marks the
    images since the last good check, as the sentinel is configured. Each of these is logged.
manual settings
    a move to a target of a joint a person sets (``driver = "manual"``) that nobody has
    confirmed raises :class:`~btfrig.rig.errors.ManualSettingNeeded` before anything moves; the
    engine turns the lights off, asks each setting as a prompt the same way (the rig itself,
    else the prompter), has the rig check the confirmation against the joint's reading where it
    has one (``rig.confirm_manual``; a mismatch is asked again, at most ``MANUAL_ATTEMPTS``
    times) and starts the step again (:mod:`btfrig.rig.manual`).
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, ContextManager, Hashable, Iterable, Iterator, Protocol

from btfrig.acquisition.control import RunControl
from btfrig.core.errors import DeviceFault, Interrupted, NoSpace, OperatorNeeded, PausedTooLong
from btfrig.core.io import TEMP_GLOB, is_no_space, no_space_error
from btfrig.rig.errors import ManualSettingNeeded
from btfrig.rig.operator import Confirmation, Prompt, Prompter, perform

#: Errors that end a capture without a retry (each is resumable and says what to do).
NOT_RETRIED = (OperatorNeeded, PausedTooLong)

#: How many times one manual setting is asked again when the joint's reading disagrees.
MANUAL_ATTEMPTS = 5


class ScanInterrupted(Interrupted):
    """The operator (or a signal) stopped the capture; the journal is consistent."""


class DiskSpaceLow(NoSpace):
    """Free space is below what the rest of the capture needs; the capture stopped cleanly."""


class StepFailed(DeviceFault):
    """A step could not be completed; the rig has been made safe."""

    def __init__(self, step, cause: BaseException):
        self.step = step
        self.cause = cause
        super().__init__(f"{describe(step)}: {type(cause).__name__}: {cause}")


def describe(step) -> str:
    """How messages name a step: a :class:`PlanStep`'s label, or a schedule step's indices."""
    if isinstance(step, PlanStep):
        return step.label
    scale = getattr(step, "scale_index", None)
    at = "" if scale is None else f", scale {scale} ({step.scale_joint} {step.scale_value:g})"
    return f"step {step.index} (view {step.view_index}, light {step.light_index}{at})"


class ScanLog:
    """Structured log: one JSON object per line (a scan folder's scan.log, a calibration
    capture's raw/capture.log).

    The log is informative (the journal is the proof): a line that cannot be written because the
    disk is full is counted in ``lost`` rather than raised, so stopping cleanly on a full disk
    does not fail on its own log line."""

    def __init__(self, path: Path | None):
        self.path = path
        self.lost = 0
        self.events: list[dict] = []           # with no path (a dry run): the events in memory

    def __call__(self, event: str, **fields) -> None:
        rec = {"t": round(time.time(), 3), "event": event, **fields}
        if self.path is None:
            self.events.append(rec)
            return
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
    """What a run of a plan did (``steps_*`` count journal records)."""

    steps_total: int
    steps_done_before: int = 0
    steps_captured: int = 0
    steps_recaptured: int = 0
    frames: int = 0
    seconds: float = 0.0
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return self.__dict__.copy()


# -- plans -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanStep:
    """One step of a capture plan.

    ``keys`` are the journal records the step completes, in the order it journals them (a scan
    step: its step index; a dome flash group: the step index of every image it takes; a
    calibration step: its name). ``frames`` bounds the raw frames it takes (the disk check);
    ``what`` is the step's own data, read by its plan's :class:`StepCapture`; ``label`` names it
    in messages and the log. ``prompts`` are what a person must have done before this step and
    the steps after it (each holds until a later prompt of its slot: :mod:`btfrig.rig.operator`)."""

    keys: tuple[Hashable, ...]
    frames: int
    what: Any
    label: str
    prompts: tuple[Prompt, ...] = ()

    def frames_for(self, pending: tuple) -> int:
        """Frames of the step when only ``pending`` of its keys are still to be captured."""
        return self.frames if len(pending) == len(self.keys) else -(-self.frames * len(pending) // len(self.keys))


@dataclass
class StepContext:
    """What a step's capture may read: the records journaled so far (by key; a metered step
    starts from an earlier step's exposure), and ``wait_camera()`` (returns once the worker has
    transferred the previous step's frames: call it before the first exposure)."""

    records: dict
    wait_camera: Callable[[], None] = lambda: None


class StepCapture(Protocol):
    """How the steps of one kind of plan are captured.

    ``overlap``: whether :meth:`finish` may run in a worker while the next step is exposed."""

    overlap: bool

    def expose(self, rig, step: PlanStep, pending: tuple, ctx: StepContext) -> Any:
        """The part the rig must be present for (moves, lights, exposures) of the ``pending`` keys
        of ``step``; every light it switched on is off when it returns or raises."""
        ...

    def finish(self, front: Any, camera_free: threading.Event | None) -> list[dict]:
        """Host work on what :meth:`expose` returned (set ``camera_free`` once the frames are off
        the camera); returns one journal record per pending key, in order (not yet appended)."""
        ...


@dataclass
class CapturePlan:
    """A capture plan: its steps in capture order and how they are captured.

    ``interrupted`` is what an interrupt says (how to resume)."""

    steps: list[PlanStep]
    capture: StepCapture
    interrupted: str = "scan interrupted; resume with `btfrig scan --resume`"

    def keys(self) -> list:
        return [k for s in self.steps for k in s.keys]

    def summary(self) -> dict:
        """The plan without hardware: steps, records and frames."""
        return {"steps": len(self.steps), "records": sum(len(s.keys) for s in self.steps),
                "frames": sum(s.frames for s in self.steps), "overlap": bool(self.capture.overlap)}


@dataclass
class SentinelCheck:
    """One check of the drift sentinel: ``ok`` (within the thresholds), what it says, its values."""

    ok: bool
    message: str = ""
    values: dict = field(default_factory=dict)


class Sentinel(Protocol):
    """A reference re-measured while a capture runs (the drift sentinel; the workflow's
    :mod:`btfrig.scanning.sentinel` for scans). ``step`` names it (messages, a failure);
    ``every_steps`` / ``every_s``: how often a check is due (None: not by that measure);
    ``action``: what a check beyond the thresholds does, ``"pause"`` the capture or ``"mark"``
    the images since the last good check (the sentinel records them) and go on."""

    step: PlanStep
    every_steps: int | None
    every_s: float | None
    action: str

    def measure(self, rig, ctx: StepContext, mark: bool = False) -> SentinelCheck:
        """Capture the reference (every light it switched on is off when it returns) and compare;
        ``mark``: a check beyond the thresholds marks the images since the last good check
        whatever the ``action`` (the check after the last step: nothing is left to pause for)."""
        ...

    def rebaseline(self) -> None:
        """The next measurement becomes the reference (an operator accepted the change)."""
        ...


# -- the folder a plan journals into ------------------------------------------------------------
class Journal(Protocol):
    """What the engine needs of the folder it captures into (a scan folder through
    :class:`btfrig.acquisition.executor.ScanJournal`, a calibration capture's
    :class:`btfrig.formats.capture.CaptureFolder`). Records are read typed (``rec.step`` is the
    key, ``rec.exposures_s`` one exposure per raw frame); the records a capture hands the engine
    to append are JSON objects (``rec["step"]`` the key)."""

    root: Path
    log_path: Path

    def check_layout(self) -> None: ...

    def temp_dirs(self) -> Iterable[Path]:
        """Where a killed write may have left a temporary file."""
        ...

    def read_journal(self):
        """A state with ``records`` (key -> typed record), ``torn_tail``, ``problems``, ``n_problems``."""
        ...

    def repair_journal(self, state) -> None: ...

    def verify_record(self, rec) -> list[str]: ...

    def record_bytes(self, rec) -> int: ...

    def append_record(self, rec: dict): ...

    def frame_bytes_bound(self) -> int:
        """Bytes one raw frame (with its share of what is derived from it) takes at most."""
        ...


class MemoryJournal:
    """A :class:`Journal` that writes nothing (a dry run: no folder): records kept in memory, the
    log's events in ``log.events`` (``log_path`` None), no disk to check."""

    def __init__(self):
        self.root = None
        self.log_path = None
        self.log = ScanLog(None)
        self.records: dict = {}

    def check_layout(self) -> None:
        return None

    def temp_dirs(self) -> list:
        return []

    def read_journal(self):
        from types import SimpleNamespace

        return SimpleNamespace(records=dict(self.records), torn_tail=False, problems=[], n_problems=0)

    def repair_journal(self, state) -> None:
        return None

    def verify_record(self, rec) -> list[str]:
        return []

    def record_bytes(self, rec) -> int:
        return 0

    def append_record(self, rec: dict):
        from types import SimpleNamespace

        typed = SimpleNamespace(**{"exposures_s": [], **rec})
        self.records[rec["step"]] = typed
        return typed

    def frame_bytes_bound(self) -> int:
        return 0


def completed(journal: Journal, state=None, verify: bool = True, keys: set | None = None) -> tuple[set, list[str]]:
    """Keys whose journal record exists and whose files match their checksums, and the problems
    found on the way (bad journal lines with their line numbers, missing or altered files of the
    records of ``keys``, default all). Reads only: a torn last line is reported here and dropped
    by :func:`run_plan`."""
    st = state if state is not None else journal.read_journal()
    problems = []
    if st.torn_tail:
        problems.append("journal: last record was incomplete (dropped on resume)")
    problems.extend(f"{p} (ignored; the step is captured again)" for p in st.problems)
    if st.n_problems > len(st.problems):
        problems.append(f"journal: {st.n_problems - len(st.problems)} more bad lines")
    done = set()
    for key, rec in st.records.items():
        bad = journal.verify_record(rec) if verify else []
        if bad:
            if keys is None or key in keys:
                problems.extend(f"step {key}: {b}" for b in bad)
        else:
            done.add(key)
    return done, problems


def free_bytes(path: Path) -> int:
    return shutil.disk_usage(path).free


def check_disk(root: Path, frames_left: int, frame_bytes: int, min_free_mb: float) -> None:
    """:class:`DiskSpaceLow` unless ``frames_left`` frames of ``frame_bytes`` and the reserve fit."""
    need = frames_left * frame_bytes + int(min_free_mb * 1e6)
    free = free_bytes(root)
    if free < need:
        raise DiskSpaceLow(f"{root}: {free / 1e6:.0f} MB free, the remaining {frames_left} frames need "
                           f"about {need / 1e6:.0f} MB (including the {min_free_mb:.0f} MB reserve)")


def remove_unfinished_writes(journal: Journal, log: ScanLog) -> None:
    """Delete the temporary files of writes that a killed run did not finish."""
    for d in journal.temp_dirs():
        for tmp in sorted(Path(d).glob(TEMP_GLOB)):
            tmp.unlink()
            log("temp_removed", path=str(tmp.relative_to(journal.root)))


def frames_of(rec) -> int:
    """Raw frames of a typed journal record (one exposure each)."""
    return len(rec.exposures_s)


def _recover(rig, log: ScanLog) -> None:
    """After a fault: reconnect and re-home, so the next try starts from a known state."""
    try:
        rig.close()
    except Exception as exc:  # noqa: BLE001 - closing a faulted rig may fail; reconnecting decides
        log("recover_close_failed", error=f"{type(exc).__name__}: {exc}")
    rig.connect()
    rig.home()


def _no_space(exc: BaseException) -> None:
    """A full disk is not retried: it stops the capture cleanly (resumable, exit 4)."""
    if isinstance(exc, OSError) and is_no_space(exc):
        raise no_space_error(exc) from None


@dataclass
class _InFlight:
    """The step whose ``finish`` a worker runs."""

    step: PlanStep
    pending: tuple
    attempt: int
    future: Future
    camera_free: threading.Event


class _Run:
    """One run of a plan (:func:`run_plan`); its state is the run's, not a dict of closures."""

    def __init__(self, rig, journal: Journal, plan: CapturePlan, on_record, retries: int, backoff_s: float,
                 min_free_mb: float, sleep, overlap: bool, control: RunControl | None = None,
                 prompter: Prompter | None = None, sentinel: Sentinel | None = None):
        self.rig, self.journal, self.plan, self.capture = rig, journal, plan, plan.capture
        self.control = control if control is not None else RunControl(None)
        self.prompter, self.sentinel = prompter, sentinel
        self.confirmed: dict[str, str] = {}        # slot -> key of the prompt confirmed in this run
        self.checked_at: float | None = None       # the sentinel's last check (control clock)
        self.since_check = 0                       # steps journaled since it
        self.check_now = True                      # a check is due before the next step
        self.on_record = on_record
        self.retries, self.backoff_s, self.min_free_mb, self.sleep = retries, backoff_s, min_free_mb, sleep
        self.overlap = bool(overlap and plan.capture.overlap)
        self.inflight: _InFlight | None = None
        self.frame_bytes = 0
        self.measured = False
        self.records: dict = {}
        self.log = getattr(journal, "log", None) or ScanLog(journal.log_path)

    # -- the prologue -----------------------------------------------------------------------
    def prologue(self) -> set:
        j = self.journal
        j.check_layout()
        remove_unfinished_writes(j, self.log)
        st = j.read_journal()
        self.journaled = set(st.records)
        mine = set(self.plan.keys())
        # (the records of other plans in the same journal are theirs to report)
        done, problems = completed(j, st, keys=mine)
        if st.torn_tail:
            j.repair_journal(st)          # the next append must start on a fresh line
        self.records = {k: st.records[k] for k in done}
        self.summary = ScanSummary(steps_total=len(mine), steps_done_before=len(done & mine), problems=problems)
        for p in problems:
            self.log("recapture", problem=p)
        # the per-frame estimate from a journaled record, refined from the first capture
        for rec in st.records.values():
            size, n = j.record_bytes(rec), frames_of(rec)
            if size and n:
                self.frame_bytes, self.measured = int(size * 1.05 / n), True
                break
        else:
            self.frame_bytes = int(j.frame_bytes_bound())
        return done

    # -- the loop ---------------------------------------------------------------------------
    def run(self) -> ScanSummary:
        t0 = time.time()
        done = self.prologue()
        steps = self.plan.steps
        todo = [(s, tuple(k for k in s.keys if k not in done)) for s in steps]
        needs = prompts_needed(steps)
        self.control.start()
        self.log("scan_start", steps=len(self.plan.keys()), already_done=self.summary.steps_done_before,
                 overlap=self.overlap)
        worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="step-worker") if self.overlap else None
        try:
            self.check_disk(sum(s.frames_for(p) for s, p in todo if p))
            for (step, pending), need in zip(todo, needs):
                for k in step.keys:
                    if k in done and self.on_record:
                        self.on_record(k, None)
                if pending:
                    self.between_steps(need)
                    self.step(step, pending, worker)
            self.settle()
            if self.sentinel is not None and self.since_check:
                self.sentinel_check(final=True)   # the images after the last check are checked too
        except KeyboardInterrupt:
            self.leave("interrupted")
            raise ScanInterrupted(self.plan.interrupted) from None
        except NOT_RETRIED as exc:
            self.leave("stopped", reason=type(exc).__name__, error=str(exc))
            raise
        except NoSpace as exc:
            self.leave("disk_low", error=str(exc))
            raise
        except OSError as exc:
            if not is_no_space(exc):
                self.leave()
                raise
            err = no_space_error(exc)
            self.leave("disk_low", error=str(err))
            raise err from None
        except BaseException:
            self.leave()
            raise
        finally:
            if worker is not None:
                worker.shutdown(wait=True)
            self.summary.seconds = time.time() - t0
        self.log("scan_end", captured=self.summary.steps_captured, recaptured=self.summary.steps_recaptured,
                 seconds=round(self.summary.seconds, 3))
        return self.summary

    def check_disk(self, frames: int) -> None:
        if self.journal.root is None:          # nothing is written (a dry run)
            return
        check_disk(self.journal.root, frames, self.frame_bytes, self.min_free_mb)

    # -- between steps: a pause, the prompts, the drift sentinel ---------------------------
    def between_steps(self, need: dict[str, Prompt]) -> None:
        if self.control.poll():
            self.pause(self.control.by or "a request", "requested")
        for slot, prompt in need.items():
            if self.confirmed.get(slot) != prompt.key:
                self.ask(prompt)
        if self.sentinel is not None and self.sentinel_due():
            self.sentinel_check()

    def pause(self, by: str, reason: str) -> None:
        """The step in progress finished and journaled, the lights off, the motors holding; wait
        for the request to continue (or the pause limit); re-home only if a device lost its
        position. A sentinel check follows."""
        self.settle()
        self.rig.lights_off()
        self.log("paused", by=by, reason=reason, limit_s=self.control.pause_limit_s)
        waited = self.control.wait_while_paused(self.log, reason)
        lost = position_lost(self.rig)
        if lost:
            self.log("rehome", reasons=lost)
            # the engine's one recovery path: reconnected and homed (a controller in alarm needs both)
            self.guarded(PlanStep(("rehome",), 0, None, "homing again after a pause"), lambda: _recover(self.rig, self.log))
        if self.sentinel is not None and self.control.take_rebaseline():
            self.sentinel.rebaseline()
            self.log("sentinel_rebaseline", by=self.control.by)
        self.log("continued", by=self.control.by, paused_s=round(waited, 3), rehomed=bool(lost))
        self.check_now = True

    def ask(self, prompt: Prompt) -> Confirmation:
        """A prompt done by the rig itself, else confirmed by a person through the prompter."""
        self.settle()
        conf = perform(self.rig, prompt)
        if conf is None:
            if self.prompter is None:
                raise OperatorNeeded(f"{prompt.action}: a person must do this, and this capture has no way to ask "
                                     "(no prompter); nothing was guessed")
            conf = self.prompter(prompt, self.log)
        self.confirmed[prompt.slot] = prompt.key
        self.log("confirmed", key=prompt.key, how=conf.how, by=conf.by, **({"note": conf.note} if conf.note else {}))
        return conf

    def set_by_hand(self, need: ManualSettingNeeded) -> None:
        """The manual settings a move needs (:mod:`btfrig.rig.manual`), each a prompt asked like
        every other (the rig itself, else a person), with the lights off; a confirmation the
        joint's reading disagrees with is asked again, saying what was read."""
        self.rig.lights_off()
        for prompt in need.prompts:
            first = prompt
            for _ in range(MANUAL_ATTEMPTS):
                problem = self.rig.confirm_manual(prompt, self.ask(prompt))
                if problem is None:
                    break
                self.log("manual_mismatch", key=prompt.key, joint=prompt.joint, value=prompt.value, problem=problem)
                prompt = replace(first, detail=f"{first.detail}; asked again: {problem}")
            else:
                raise OperatorNeeded(f"{first.action}: confirmed {MANUAL_ATTEMPTS} times, and the joint's reading "
                                     f"still disagrees ({problem}); nothing was captured at it")

    def expose(self, step: PlanStep, pending: tuple, ctx: StepContext):
        """The step's :meth:`StepCapture.expose`; a move that needs a manual setting nobody has
        confirmed stops before anything moves, the setting is asked, and the step starts again."""
        while True:
            try:
                return self.capture.expose(self.rig, step, pending, ctx)
            except ManualSettingNeeded as need:
                self.set_by_hand(need)

    def sentinel_due(self) -> bool:
        s = self.sentinel
        if self.check_now:
            return True
        if s.every_steps and self.since_check >= s.every_steps:
            return True
        return bool(s.every_s) and self.checked_at is not None and self.control.clock() - self.checked_at >= s.every_s

    def sentinel_check(self, final: bool = False) -> None:
        """One check (retried through the fault path like a step); beyond the thresholds with
        ``action = "pause"`` the capture pauses, and is checked again when it continues (the
        check after the last step marks instead: ``final``)."""
        s = self.sentinel
        while True:
            self.settle()
            check = self.guarded(s.step, lambda: s.measure(self.rig, StepContext(self.records), mark=final))
            self.checked_at, self.since_check, self.check_now = self.control.clock(), 0, False
            self.log("sentinel", ok=check.ok, message=check.message, **check.values)
            if check.ok or s.action != "pause" or final:
                return
            self.control.request(True, "drift sentinel")
            self.pause("drift sentinel", check.message)

    def guarded(self, step: PlanStep, fn):
        """``fn()`` through the fault path (make safe, log, back off, recover, retry, StepFailed)."""
        attempt = 0
        while True:
            try:
                return fn()
            except KeyboardInterrupt:
                raise
            except ManualSettingNeeded as need:
                self.set_by_hand(need)
            except NOT_RETRIED:
                raise
            except Exception as exc:  # noqa: BLE001 - a fault of the reference capture
                _no_space(exc)
                attempt = self.failed_try(step, step.keys, exc, attempt)

    def step(self, step: PlanStep, pending: tuple, worker) -> None:
        inflight = self.inflight
        self.check_disk(step.frames_for(pending) + (inflight.step.frames_for(inflight.pending) if inflight else 0))
        ctx = StepContext(self.records, self.wait_camera)
        try:
            front = self.expose(step, pending, ctx)
            if worker is None:
                recs = self.capture.finish(front, None)
        except (KeyboardInterrupt, OperatorNeeded):
            raise
        except Exception as exc:
            if self.inflight is not None:
                self.rig.make_safe()          # safe now, not once the worker is done
                self.settle()                 # what the worker holds is complete: keep it
            self.journal_records(step, pending, *self.retry(step, pending, 0, exc))
            return
        if worker is None:
            self.journal_records(step, pending, recs, 1)
            return
        self.settle()
        free = threading.Event()
        self.inflight = _InFlight(step, pending, 0, worker.submit(self.capture.finish, front, free), free)

    def wait_camera(self) -> None:
        fl = self.inflight
        if fl is not None:
            fl.camera_free.wait()

    def settle(self) -> None:
        """Wait for the worker's step and journal it (retrying it if it failed there)."""
        fl = self.inflight
        if fl is None:
            return
        self.inflight = None
        try:
            recs, tries = fl.future.result(), fl.attempt + 1
        except Exception as exc:  # noqa: BLE001 - the worker's failure is this step's failure
            recs, tries = self.retry(fl.step, fl.pending, fl.attempt, exc)
        self.journal_records(fl.step, fl.pending, recs, tries)

    # -- the fault path ---------------------------------------------------------------------
    def retry(self, step: PlanStep, pending: tuple, attempt: int, exc: BaseException) -> tuple[list[dict], int]:
        """After a failed try ``attempt`` (0-based): make safe, log, back off, recover, and try
        again serially; returns the records and the number of tries."""
        while True:
            _no_space(exc)
            if isinstance(exc, NOT_RETRIED):
                raise exc
            attempt = self.failed_try(step, pending, exc, attempt)
            try:
                ctx = StepContext(self.records)
                return self.capture.finish(self.expose(step, pending, ctx), None), attempt + 1
            except (KeyboardInterrupt, OperatorNeeded):
                raise
            except Exception as e:  # noqa: BLE001 - the next try's failure
                exc = e

    def failed_try(self, step: PlanStep, pending: tuple, exc: BaseException, attempt: int) -> int:
        """The rig made safe and the failure logged; when the retries are spent, StepFailed; else
        a back-off, the rig recovered (a failed recovery is StepFailed too, with the rig safe),
        and the next attempt's number."""
        rig, log = self.rig, self.log
        rig.make_safe()
        more = {"steps": len(pending)} if len(step.keys) > 1 else {}
        log("step_failed", step=pending[0], **more, attempt=attempt + 1, error=f"{type(exc).__name__}: {exc}")
        if attempt >= self.retries:
            raise StepFailed(step, exc) from exc
        self.sleep(self.backoff_s * (2 ** attempt))
        try:
            _recover(rig, log)
        except KeyboardInterrupt:
            raise
        except Exception as exc2:
            rig.make_safe()
            log("recover_failed", step=pending[0], error=f"{type(exc2).__name__}: {exc2}")
            raise StepFailed(step, exc2) from exc2
        return attempt + 1

    def leave(self, event: str | None = None, **fields) -> None:
        """On the way out: the rig made safe, the worker's step journaled if its files came out
        whole, else dropped (its files, if any, are not journaled and are captured again)."""
        self.rig.make_safe()
        fl, self.inflight = self.inflight, None
        if fl is not None:
            try:
                recs = fl.future.result()
            except BaseException as exc:  # noqa: BLE001 - leaving anyway; the step is redone on resume
                self.log("step_dropped", step=fl.pending[0], error=f"{type(exc).__name__}: {exc}")
            else:
                try:
                    self.journal_records(fl.step, fl.pending, recs, fl.attempt + 1)
                except KeyboardInterrupt:
                    pass
        if event is not None:
            self.log(event, **fields)

    # -- the journal ------------------------------------------------------------------------
    def journal_records(self, step: PlanStep, pending: tuple, recs: list[dict], tries: int) -> None:
        if len(recs) != len(pending):
            raise RuntimeError(f"{step.label}: the capture returned {len(recs)} records for {len(pending)} keys")
        for key, rec in zip(pending, recs):
            if rec["step"] != key:
                raise RuntimeError(f"{step.label}: the capture's record is for {rec['step']!r}, not {key!r}")
            typed = self.journal.append_record(rec)
            n = frames_of(typed)
            if not self.measured and n:
                size = self.journal.record_bytes(typed)
                if size:
                    self.frame_bytes, self.measured = int(size * 1.05 / n), True
            self.records[key] = typed
            self.since_check += 1
            self.summary.frames += n
            if key in self.journaled:
                self.summary.steps_recaptured += 1
            else:
                self.summary.steps_captured += 1
            fields = {"step": key}
            if "view_index" in rec:
                fields.update(view=rec["view_index"], light=rec["light_index"])
            fields.update(attempts=tries, seconds=round((rec["t_end"] - rec["t_start"]) / len(pending), 4))
            if "valid_fraction" in rec:
                fields["valid_fraction"] = rec["valid_fraction"]
            self.log("step", **fields)
            if self.on_record:
                self.on_record(key, rec)


def run_plan(rig, journal: Journal, plan: CapturePlan, *, on_record: Callable[[Hashable, dict | None], None] | None = None,
             retries: int = 0, backoff_s: float = 1.0, min_free_mb: float = 0.0,
             sleep: Callable[[float], None] = time.sleep, overlap: bool = True, control: RunControl | None = None,
             prompter: Prompter | None = None, sentinel: Sentinel | None = None) -> ScanSummary:
    """Capture every key of ``plan`` not already complete in ``journal``, step by step in plan
    order, on ``rig`` (connected and homed); see the module docstring for the prologue, the
    overlap, the fault path and what happens between steps (``control``: pause and continue
    requests and the pause limit; ``prompter``: how a prompt reaches a person; ``sentinel``:
    the drift sentinel). ``on_record(key, record)`` is called for every key in plan order
    (``record`` None for a key that was already complete). Returns what was done."""
    return _Run(rig, journal, plan, on_record, retries, backoff_s, min_free_mb, sleep, overlap, control, prompter,
                sentinel).run()


def prompts_needed(steps: list[PlanStep]) -> list[dict[str, Prompt]]:
    """For each step, the prompts it needs: per slot, the last prompt at or before it in plan order."""
    current: dict[str, Prompt] = {}
    out = []
    for s in steps:
        for p in s.prompts:
            current[p.slot] = p
        out.append(dict(current))
    return out


def position_lost(rig) -> list[str]:
    """What the rig's devices say about a lost position (``rig.position_lost()``; none without it)."""
    fn = getattr(rig, "position_lost", None)
    return list(fn()) if fn is not None else []


# -- a whole capture: locks, signals, the rig session, the loop -----------------------------------
@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (systemd stop, kill) ends the capture like Ctrl-C: the current step is abandoned
    cleanly (a context manager; the handler is installed on entry, in the main thread, and the
    previous one restored on exit).

    Yields
    ------
    None
    """
    import signal

    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None):
        yield                    # the command line's handler already makes SIGTERM an interrupt
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextmanager
def pause_signals(control: RunControl | None) -> Iterator[None]:
    """SIGUSR1 asks the capture to pause, SIGUSR2 to continue (as ``btfrig pause`` / ``continue``);
    the handlers only set the control's flags, the engine acts between steps."""
    import signal

    if control is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {signal.SIGUSR1: signal.signal(signal.SIGUSR1, lambda s, f: control.request(True, "SIGUSR1")),
           signal.SIGUSR2: signal.signal(signal.SIGUSR2, lambda s, f: control.request(False, "SIGUSR2"))}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)


def run_capture(session: Callable[[], ContextManager], journal: Journal,
                plan: CapturePlan | Callable[[Any], CapturePlan], *, locks: Iterable = (),
                notes: list[str] | None = None, before: Callable[[Any, ScanLog], None] | None = None,
                after: Callable[[Any, ScanLog], None] | None = None, **options) -> ScanSummary:
    """A whole capture: ``locks`` taken (a stale one is logged and noted in ``notes``), SIGTERM
    made an interrupt, the rig ``session()`` entered (a :func:`btfrig.rig.session.rig_session`:
    connected and homed; made safe and closed on any way out), ``before(rig, log)``, the plan
    (or ``plan(rig)``, for a plan that needs the rig's kinematics) run by :func:`run_plan` with
    ``options``, then ``after(rig, log)``; with a ``control`` in ``options``, SIGUSR1 and SIGUSR2
    pause and continue (:func:`pause_signals`). Returns :func:`run_plan`'s summary."""
    log = getattr(journal, "log", None) or ScanLog(journal.log_path)
    with ExitStack() as stack:
        for lock in locks:
            stack.enter_context(lock)
            if getattr(lock, "stale_report", None):
                log("stale_lock", report=lock.stale_report)
                if notes is not None:
                    notes.append(lock.stale_report)
        stack.enter_context(sigterm_as_interrupt())
        stack.enter_context(pause_signals(options.get("control")))
        log("connecting")
        rig = stack.enter_context(session())
        if before is not None:
            before(rig, log)
        summary = run_plan(rig, journal, plan if isinstance(plan, CapturePlan) else plan(rig), **options)
        if after is not None:
            after(rig, log)
        return summary
