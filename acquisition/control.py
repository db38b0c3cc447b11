"""Steering a running capture from outside: pause and continue, and the operator's confirmations.

A capture's folder (a scan folder; a calibration's ``raw/``) holds the requests other processes
make to the capture running in it, each file written whole (temp + fsync + rename) by the command
that makes it and read, bounded and as untrusted input, by the capture:

``control.json``
    ``{"seq": n, "pause": true|false, "rebaseline": bool, "by": "...", "at": epoch, "at_iso": "..."}``,
    written by ``btfrig pause DIR`` / ``btfrig continue DIR``. A request counts when its ``seq``
    is new to the running capture (one left from an earlier run is not obeyed). SIGUSR1 and
    SIGUSR2 to the capturing process make the same requests (:meth:`RunControl.request`).
``prompt.json``
    the prompt the capture waits at (``{"token", "prompt": {...}, "asked", "asked_iso", "pid"}``),
    written by the capture (:class:`OperatorPrompter`) while it waits, left in place when a run
    without a terminal stopped at it (exit 7), removed once confirmed.
``confirm.json``
    ``{"token", "key", "by", "at", "at_iso"}``, written by ``btfrig confirm DIR`` for the prompt
    in ``prompt.json``: the waiting capture goes on; a capture that had stopped at that prompt
    takes it as given when the same command runs again.

:class:`RunControl` is what the engine (:mod:`btfrig.acquisition.engine`) asks between steps;
its clock and sleep are injected, so a test drives a pause and its limit on a virtual clock.
"""

from __future__ import annotations

import datetime as _dt
import os
import secrets
import select
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from btfrig.core.errors import InputError, OperatorNeeded, PausedTooLong
from btfrig.core.io import FileFormatError, parse_json, read_regular_file, write_json_atomic
from btfrig.rig.operator import Confirmation, Prompt

CONTROL_FILE = "control.json"
PROMPT_FILE = "prompt.json"
CONFIRM_FILE = "confirm.json"
MAX_CONTROL_BYTES = 64 * 1024


def iso_time(epoch: float | None) -> str | None:
    """ISO 8601 local time with its UTC offset (``2026-12-25T20:00:03+01:00``) of an epoch time."""
    if epoch is None:
        return None
    return _dt.datetime.fromtimestamp(float(epoch)).astimezone().isoformat(timespec="seconds")


def read_control_doc(path: Path) -> dict | None:
    """A control file's JSON object, or None when it is missing, unreadable or not an object
    (the files are requests: a bad one is not obeyed, and never stops a capture)."""
    try:
        doc = parse_json(read_regular_file(path, MAX_CONTROL_BYTES), path)
    except (OSError, FileFormatError):
        return None
    return doc if isinstance(doc, dict) else None


def write_request(root: Path, pause: bool, by: str, rebaseline: bool = False) -> dict:
    """``btfrig pause`` / ``btfrig continue``: a new request in ``root/control.json``."""
    path = Path(root) / CONTROL_FILE
    old = read_control_doc(path) or {}
    seq = old.get("seq") if isinstance(old.get("seq"), int) and not isinstance(old.get("seq"), bool) else 0
    now = time.time()
    doc = {"seq": seq + 1, "pause": bool(pause), "rebaseline": bool(rebaseline), "by": by, "at": round(now, 3),
           "at_iso": iso_time(now)}
    write_json_atomic(path, doc)
    return doc


def waiting_prompt(root: Path) -> dict | None:
    """The prompt a capture in ``root`` waits at (or stopped at), as ``prompt.json`` has it."""
    doc = read_control_doc(Path(root) / PROMPT_FILE)
    if doc is None or not isinstance(doc.get("token"), str) or not isinstance(doc.get("prompt"), dict):
        return None
    return doc


def write_confirmation(root: Path, by: str, key: str | None = None) -> dict:
    """``btfrig confirm DIR``: confirm the prompt ``prompt.json`` names (``key``, if given, must be
    its key). :class:`~btfrig.core.errors.InputError` when no prompt waits there."""
    root = Path(root)
    doc = waiting_prompt(root)
    if doc is None:
        raise InputError(f"{root}: no prompt waits for a confirmation here (no {PROMPT_FILE})")
    have = str(doc["prompt"].get("key"))
    if key is not None and key != have:
        raise InputError(f"{root}: the prompt waiting is {have!r}, not {key!r}; nothing confirmed")
    now = time.time()
    conf = {"token": doc["token"], "key": have, "by": by, "at": round(now, 3), "at_iso": iso_time(now)}
    write_json_atomic(root / CONFIRM_FILE, conf)
    return {**conf, "prompt": doc["prompt"]}


class RunControl:
    """Pause and continue requests for one run of a capture, and its pause limit.

    ``root``: the folder whose ``control.json`` is read (None: in-process requests only);
    ``pause_limit_s``: a pause longer than this ends the capture (:class:`PausedTooLong`, exit 6;
    None: no limit); ``poll_s``: how often a pause looks for the request to continue; ``clock``
    and ``sleep``: the time a pause is measured and waited on (a virtual clock in tests)."""

    def __init__(self, root: Path | None = None, *, pause_limit_s: float | None = None, poll_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.root = None if root is None else Path(root)
        self.pause_limit_s = pause_limit_s
        self.poll_s = float(poll_s)
        self.clock, self.sleep = clock, sleep
        self._lock = threading.Lock()
        self._wanted = False
        self._by: str | None = None
        self._rebaseline = False
        self._seq = 0
        self._stamp = None
        self.pauses: list[dict] = []          # every pause of the run: by, reason, seconds

    # -- requests --------------------------------------------------------------------------
    def start(self) -> None:
        """At the start of a run: requests already in the folder are an earlier run's (not obeyed)."""
        doc = self._doc()
        seq = doc.get("seq") if doc else None
        self._seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else 0

    def request(self, pause: bool, by: str, rebaseline: bool = False) -> None:
        """An in-process request (a signal handler, the drift sentinel): only flags are set."""
        self._wanted, self._by = bool(pause), by
        if rebaseline:
            self._rebaseline = True

    def _doc(self) -> dict | None:
        if self.root is None:
            return None
        return read_control_doc(self.root / CONTROL_FILE)

    def poll(self) -> bool:
        """Whether a pause is wanted now (a new request in the file counts once)."""
        if self.root is not None:
            path = self.root / CONTROL_FILE
            try:
                st = os.lstat(path)
                stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
            except OSError:
                stamp = None
            if stamp is not None and stamp != self._stamp:
                self._stamp = stamp
                doc = self._doc()
                seq = doc.get("seq") if doc else None
                if isinstance(seq, int) and not isinstance(seq, bool) and seq > self._seq:
                    self._seq = seq
                    by = doc.get("by") if isinstance(doc.get("by"), str) else "btfrig pause"
                    self.request(bool(doc.get("pause")), by[:200], bool(doc.get("rebaseline")))
        return self._wanted

    @property
    def by(self) -> str | None:
        return self._by

    def take_rebaseline(self) -> bool:
        """Whether the request that ended a pause asked for a new drift baseline (once)."""
        out, self._rebaseline = self._rebaseline, False
        return out

    # -- a pause ----------------------------------------------------------------------------
    def wait_while_paused(self, log, reason: str) -> float:
        """Wait until a request to continue; returns the seconds paused. Past ``pause_limit_s``
        :class:`PausedTooLong` (the caller leaves the rig safe and the folder consistent)."""
        t0 = self.clock()
        while self.poll():
            waited = self.clock() - t0
            if self.pause_limit_s is not None and waited >= self.pause_limit_s:
                log("pause_limit", seconds=round(waited, 3), limit_s=self.pause_limit_s, reason=reason)
                raise PausedTooLong(f"paused for {waited:.0f} s ({reason}), longer than the pause limit "
                                    f"({self.pause_limit_s:g} s); the rig was made safe and the capture stopped")
            self.sleep(self.poll_s)
        waited = self.clock() - t0
        self.pauses.append({"by": self._by, "reason": reason, "seconds": round(waited, 3)})
        return waited


class OperatorPrompter:
    """Brings a prompt to a person: written to ``root/prompt.json`` (``btfrig status`` shows it),
    shown on ``stream`` (stderr), sent with ``notify(title, body)`` (the event ``"prompt"``), then
    waits for Enter on a terminal (``interactive``, default: stdin is a terminal) or for
    ``btfrig confirm DIR`` (``confirm.json``). Without a terminal it waits ``wait_s`` (0: not at
    all) and then raises :class:`~btfrig.core.errors.OperatorNeeded` (exit 7) with what to do,
    leaving ``prompt.json`` in place: ``btfrig confirm DIR`` then confirms it for the next run.

    ``resume``: the command that continues the capture (for the messages); ``name``: what the
    messages call the capture (default: the folder's name).

    ``root = None``: a capture without a folder (``btfrig scan JOB --dry-run``). The prompt is
    shown and sent as above, but no file is written or read: only Enter on the terminal
    confirms it, and without a terminal the run stops at once with exit 7 (``wait_s`` has
    nothing to wait for, since no ``btfrig confirm`` can reach it)."""

    def __init__(self, root: Path | None, *, resume: str, notify: Callable[[str, str], object] | None = None,
                 interactive: bool | None = None, wait_s: float = 0.0, poll_s: float = 0.5,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 stream=None, stdin=None, name: str | None = None):
        self.root = None if root is None else Path(root)
        self.name = name or (self.root.name if self.root is not None else "the capture")
        self.resume = resume
        self.notify = notify
        self.stdin = stdin if stdin is not None else sys.stdin
        if interactive is None:
            try:
                interactive = bool(self.stdin.isatty())
            except (AttributeError, ValueError):
                interactive = False
        self.interactive = interactive
        self.wait_s, self.poll_s = float(wait_s), float(poll_s)
        self.clock, self.sleep = clock, sleep
        self.stream = stream

    def _say(self, text: str) -> None:
        out = self.stream if self.stream is not None else sys.stderr
        try:
            print(text, file=out, flush=True)
        except (OSError, ValueError):
            pass

    def _notify(self, prompt: Prompt, body: str) -> None:
        """Sends the prompt with ``notify`` (if any); a notification that fails never stops the capture."""
        if self.notify is None:
            return
        try:
            self.notify(f"btfrig: {self.name} needs a person: {prompt.action}", body)
        except Exception:  # noqa: BLE001 - a notification never stops the capture
            pass

    def _confirmed(self, token: str) -> dict | None:
        if self.root is None:
            return None
        doc = read_control_doc(self.root / CONFIRM_FILE)
        return doc if doc is not None and doc.get("token") == token else None

    def _line(self, timeout: float) -> bool:
        """Whether a line came on the terminal within ``timeout`` seconds. At the end of its input
        (the terminal closed: a dropped ssh session) the prompter is no longer ``interactive``:
        it goes on as a run without a terminal, instead of reading the end again and again."""
        try:
            ready, _, _ = select.select([self.stdin], [], [], max(timeout, 0.0))
        except (OSError, ValueError, TypeError):
            self.sleep(timeout)
            return False
        if ready:
            data = self._read_available()
            if data is None:
                self.interactive = False
                return False
            return "\n" in data or "\r" in data
        return False

    def _read_available(self) -> str | None:
        """What the terminal has ready, read from its descriptor (not through a buffer whose
        lines ``select`` no longer sees); None at the end of its input."""
        try:
            fd = self.stdin.fileno()
        except (AttributeError, OSError, ValueError):
            try:
                line = self.stdin.readline()
            except (OSError, ValueError):
                return None
            return line or None
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return ""
        except OSError:
            return None
        return data.decode("utf-8", "replace") if data else None

    def _drain(self) -> None:
        """Discards what was typed on the terminal before the prompt was shown: an Enter pressed
        earlier does not confirm a prompt nobody has read yet (nothing without a terminal)."""
        if not self.interactive:
            return
        for _ in range(64):
            try:
                ready, _, _ = select.select([self.stdin], [], [], 0)
            except (OSError, ValueError, TypeError):
                return
            if not ready:
                return
            if self._read_available() is None:
                self.interactive = False
                return

    def _done(self, prompt: Prompt, how: str, by: str, log) -> Confirmation:
        for name in (CONFIRM_FILE, PROMPT_FILE) if self.root is not None else ():
            try:
                os.unlink(self.root / name)
            except FileNotFoundError:
                pass
        return Confirmation(prompt.key, how, by)

    def _ask_terminal(self, prompt: Prompt, log) -> Confirmation:
        """A prompt of a capture without a folder: Enter on the terminal, or exit 7 at once."""
        log("prompt", key=prompt.key, kind=prompt.kind, action=prompt.action, interactive=self.interactive)
        detail = f"\n    {prompt.detail}" if prompt.detail else ""
        self._drain()
        if not self.interactive:
            log("prompt_unanswered", key=prompt.key, waited_s=0.0)
            raise OperatorNeeded(f"{prompt.action}: a person must do this and confirm it with Enter, and this run has "
                                 f"no terminal (it writes no folder, so `btfrig confirm` cannot reach it). Nothing "
                                 f"was guessed: run `{self.resume}` from a terminal")
        self._say(f"\n*** a person is needed: {prompt.action}{detail}\n    when it is done, press Enter here")
        self._notify(prompt, f"{self.name} waits for a person at its terminal: {prompt.action}.{detail}")
        while not self._line(self.poll_s):
            if not self.interactive:
                log("prompt_unanswered", key=prompt.key, waited_s=None)
                raise OperatorNeeded(f"{prompt.action}: the terminal closed while this run waited for Enter; "
                                     f"nothing was guessed: run `{self.resume}` again from a terminal")
        return self._done(prompt, "terminal", f"pid {os.getpid()}", log)

    def __call__(self, prompt: Prompt, log) -> Confirmation:
        if self.root is None:
            return self._ask_terminal(prompt, log)
        old = waiting_prompt(self.root)
        if old is not None and old["prompt"].get("key") == prompt.key:
            conf = self._confirmed(old["token"])
            if conf is not None:      # confirmed after an earlier run stopped at this very prompt
                return self._done(prompt, "btfrig confirm", str(conf.get("by", ""))[:200], log)
        token = secrets.token_hex(8)
        now = time.time()
        write_json_atomic(self.root / PROMPT_FILE, {"token": token, "prompt": prompt.as_dict(), "asked": round(now, 3),
                                                    "asked_iso": iso_time(now), "pid": os.getpid()})
        log("prompt", key=prompt.key, kind=prompt.kind, action=prompt.action, interactive=self.interactive)
        where = f"btfrig confirm {self.root}"
        self._drain()
        how = "press Enter here, or run" if self.interactive else "run"
        self._say(f"\n*** a person is needed: {prompt.action}" + (f"\n    {prompt.detail}" if prompt.detail else "")
                  + f"\n    when it is done, {how} `{where}`")
        self._notify(prompt, f"The capture in {self.root} waits for a person: {prompt.action}.\n"
                     + (f"{prompt.detail}\n" if prompt.detail else "")
                     + f"When it is done: {where}"
                     + ("" if self.interactive or self.wait_s > 0 else
                        f"\nThis run has no terminal and stops now (exit 7); after confirming, resume: {self.resume}"))
        t0 = self.clock()
        while True:
            conf = self._confirmed(token)
            if conf is not None:
                return self._done(prompt, "btfrig confirm", str(conf.get("by", ""))[:200], log)
            if self.interactive:
                if self._line(self.poll_s):
                    return self._done(prompt, "terminal", f"pid {os.getpid()}", log)
                if not self.interactive:       # the terminal closed: from now on as a run without one
                    log("prompt_terminal_closed", key=prompt.key)
                    self._say(f"    (the terminal closed; waiting {self.wait_s:g} s for `{where}`)")
                continue
            if self.clock() - t0 >= self.wait_s:
                log("prompt_unanswered", key=prompt.key, waited_s=round(self.clock() - t0, 3))
                raise OperatorNeeded(
                    f"{prompt.action}: a person must do this and confirm it, and this run has no terminal"
                    + (f" (waited {self.wait_s:g} s)" if self.wait_s else "")
                    + f". Nothing was guessed and the folder is consistent: do it, run `{where}`, then `{self.resume}`")
            self.sleep(min(self.poll_s, max(self.wait_s - (self.clock() - t0), 0.0)) or self.poll_s)
