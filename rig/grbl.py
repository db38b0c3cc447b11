"""Driver for a GRBL 1.1 motion controller (the camera gantry and any stepper stage).

Protocol (GRBL 1.1 interface docs): lines of G-code or ``$`` commands, each answered ``ok`` or
``error:N``; pushed ``ALARM:N`` and ``[MSG:...]`` lines; real-time single bytes ``?`` (status
report ``<State|MPos:x,y,z|FS:feed,speed>``), ``!`` feed hold, ``~`` cycle start / resume, 0x18
soft reset (answered with the ``Grbl 1.1x ['$' for help]`` banner).

The driver sends one block at a time and waits for its ``ok`` (no streaming: a rig move is a
single block), checks every target against the configured joint limits *before* sending, and
polls ``?`` until the controller is ``Idle`` at the target. Every wait has a deadline. A reply
that does not parse raises :class:`~rig.errors.ProtocolError` with the bytes; a lost or garbled
status report is re-polled up to ``status_retries`` times (``stats["status_retries"]`` counts).
"""

from __future__ import annotations

import re
import termios
import threading
import time
from dataclasses import dataclass

import serial
from btfrig.rig.config import GantryConfig
from btfrig.rig.errors import (
    Aborted,
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    GrblAlarm,
    GrblError,
    LimitError,
    ProtocolError,
)
from btfrig.rig.motion import move_time

GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Numeric value format is not valid or missing an expected value.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "EEPROM read failed. Reset and restored to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE.",
    9: "G-code locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Line was not processed and executed.",
    12: "Grbl '$' setting value exceeds the maximum step rate supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit.",
    15: "Jog target exceeds machine travel.",
    16: "Jog command with no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "Two G-code commands that both require the use of the XYZ axis words were detected in the block.",
    25: "A G-code word was repeated in the block.",
    26: "A G-code command implicitly or explicitly requires XYZ axis words in the block, but none were detected.",
    27: "N line number value is not within the valid range of 1 - 9,999,999.",
    28: "A G-code command was sent, but is missing some required P or L value words in the line.",
    29: "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are not supported.",
    30: "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be active.",
    31: "There are unused axis words in the block and G80 motion mode cancel is active.",
    32: "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected plane to trace the arc.",
    33: "The motion command has an invalid target.",
    34: "Arc radius value is invalid.",
    35: "A G2 or G3 arc, traced with the offset definition, is missing the IJK offset word.",
    36: "There are unused, leftover G-code words that aren't used by any command in the block.",
    37: "The G43.1 dynamic tool length offset command cannot apply an offset to an axis other than its configured axis.",
    38: "Tool number greater than max supported value.",
}

GRBL_ALARMS = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt. Re-homing is highly recommended.",
    2: "G-code motion target exceeds machine travel. Machine position safely retained. Alarm may be unlocked.",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely. Re-homing is highly recommended.",
    4: "Probe fail. The probe is not in the expected initial state before starting probe cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel.",
    6: "Homing fail. Reset during active homing cycle.",
    7: "Homing fail. Safety door was opened during active homing cycle.",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off.",
    9: "Homing fail. Could not find limit switch within search distance.",
    10: "Homing fail. On dual axis machines, could not find the second limit switch for self-squaring.",
}

_STATUS = re.compile(r"^<([A-Za-z]+(?::\d)?)\|MPos:(-?\d+\.\d+),(-?\d+\.\d+),(-?\d+\.\d+)(?:\|FS:(\d+),(\d+))?.*>$")
_BANNER = re.compile(r"^Grbl (\d+\.\d+\w?) \['\$' for help\]$")
_CODE = re.compile(r"^(\d{1,3})$")
_SETTING = re.compile(r"^\$(\d{1,3})=(-?\d{1,10}(?:\.\d{1,6})?)$")
#: A reply line longer than this is garbage (GRBL's longest, a status report with every field, is
#: under 100 characters; a ``$$`` line under 30): the driver gives up on it instead of buffering.
MAX_LINE_BYTES = 256


@dataclass(frozen=True)
class GrblStatus:
    """One parsed status report."""

    state: str                    # Idle, Run, Hold:0, Hold:1, Alarm, Home, Door:n, Check, Sleep, Jog
    mpos: tuple[float, float, float]
    feed: float
    raw: str


@dataclass(frozen=True)
class GrblLine:
    """One line from the controller, classified (the GRBL 1.1 interface document's message types).

    ``kind``: ``"ok"``, ``"error"`` (``code``), ``"alarm"`` (``code``), ``"message"`` (a
    ``[...]`` feedback line), ``"banner"`` (``text`` = the version), ``"status"`` (``status``),
    ``"setting"`` (``code`` = the setting number, ``value``), ``"malformed"`` (an ``error:`` or
    ``ALARM:`` line whose code does not parse) or ``"other"``."""

    kind: str
    text: str
    code: int | None = None
    value: float | None = None
    status: GrblStatus | None = None


def parse_status(line: str) -> GrblStatus | None:
    """A status report ``<State|MPos:x,y,z|FS:f,s|...>``, or None if ``line`` is not one."""
    m = _STATUS.match(line)
    if not m:
        return None
    return GrblStatus(m.group(1), (float(m.group(2)), float(m.group(3)), float(m.group(4))),
                      float(m.group(5) or 0), line)


def parse_line(line: str) -> GrblLine:
    """Classify one received line (without its CR/LF). Never raises."""
    if line == "ok":
        return GrblLine("ok", line)
    for prefix, kind in (("error:", "error"), ("ALARM:", "alarm")):
        if line.startswith(prefix):
            m = _CODE.match(line[len(prefix):])
            return GrblLine(kind, line, int(m.group(1))) if m else GrblLine("malformed", line)
    if line.startswith("[") and line.endswith("]"):
        return GrblLine("message", line)
    m = _BANNER.match(line)
    if m:
        return GrblLine("banner", m.group(1))
    st = parse_status(line)
    if st is not None:
        return GrblLine("status", line, status=st)
    m = _SETTING.match(line)
    if m:
        return GrblLine("setting", line, int(m.group(1)), float(m.group(2)))
    return GrblLine("other", line)


class GrblGantry:
    """A GRBL 1.1 controller on a serial port.

    Parameters
    ----------
    cfg : GantryConfig
        Port, axes (joint name, letter, limits, speeds), timeouts.
    port : str, optional
        Overrides ``cfg.port`` (e.g. the emulator's pty path when ``cfg.port == "sim"``).
    """

    def __init__(self, cfg: GantryConfig, port: str | None = None):
        self.cfg = cfg
        self.port = port or cfg.port
        self.name = "gantry (GRBL)"
        self.ser: serial.Serial | None = None
        self.version = ""
        self.axes = {a.joint: a for a in cfg.axes}
        self._buf = bytearray()
        self.messages: list[str] = []
        self.stats = {"status_retries": 0, "polls": 0}
        self._target: dict[str, float] | None = None
        self._abort = threading.Event()

    # ---------------------------------------------------------------- io
    def _write(self, data: bytes) -> None:
        if self.ser is None:
            raise DeviceDisconnected(self.name, self.port, "not connected")
        try:
            self.ser.write(data)
            self.ser.flush()
        except (serial.SerialException, OSError, termios.error) as exc:
            raise DeviceDisconnected(self.name, self.port, f"write failed: {exc}", data) from None

    def _readline(self, deadline: float) -> str:
        """Next line (without CR/LF) before ``deadline`` (monotonic), else DeviceTimeout."""
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                raw = bytes(self._buf[:i])
                del self._buf[: i + 1]
                raw = raw.rstrip(b"\r")
                if not raw:
                    continue
                if len(raw) > MAX_LINE_BYTES:
                    raise ProtocolError(self.name, self.port, f"reply line longer than {MAX_LINE_BYTES} bytes",
                                        raw[:MAX_LINE_BYTES])
                try:
                    return raw.decode("ascii")
                except UnicodeDecodeError:
                    raise ProtocolError(self.name, self.port, "non-ASCII reply", raw) from None
            if len(self._buf) > MAX_LINE_BYTES:
                data = bytes(self._buf[:MAX_LINE_BYTES])
                self._buf.clear()
                raise ProtocolError(self.name, self.port, f"no line end within {MAX_LINE_BYTES} bytes", data)
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, self.port, "no complete reply in time", bytes(self._buf))
            try:
                chunk = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError, termios.error) as exc:
                raise DeviceDisconnected(self.name, self.port, f"read failed: {exc}", bytes(self._buf)) from None
            self._buf += chunk

    def _push(self, line: str) -> bool:
        """Handle pushed messages. Returns True if the line was one."""
        parsed = parse_line(line)
        if parsed.kind == "alarm":
            code = parsed.code
            raise GrblAlarm(self.name, self.port, code, GRBL_ALARMS.get(code, "unknown alarm code"), line.encode())
        if parsed.kind == "malformed" and line.startswith("ALARM:"):
            raise ProtocolError(self.name, self.port, "malformed alarm", line.encode())
        if parsed.kind == "message":
            if len(self.messages) >= 1000:
                del self.messages[:500]          # a chatty controller must not grow memory
            self.messages.append(line)
            return True
        if parsed.kind == "banner":
            raise DeviceError(self.name, self.port, "controller reset itself (startup banner seen): "
                              "queued motion is lost and the position may be; home again", line.encode())
        return False

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> str:
        """Open the port, soft-reset, wait for the banner; return the GRBL version string."""
        try:
            self.ser = serial.Serial(self.port, self.cfg.baudrate, timeout=0.01, write_timeout=1.0)
        except (serial.SerialException, OSError, termios.error) as exc:
            raise DeviceDisconnected(self.name, self.port, f"cannot open port: {exc}") from None
        self.ser.reset_input_buffer()
        self._buf.clear()
        self._write(b"\x18")
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        while True:
            line = self._readline(deadline)
            m = _BANNER.match(line)
            if m:
                self.version = m.group(1)
                break
            if line.startswith("ALARM:") or (line.startswith("[") and line.endswith("]")):
                continue  # e.g. ALARM:3 after resetting a moving machine
            raise ProtocolError(self.name, self.port, "expected the 'Grbl 1.1x' banner", line.encode())
        if not self.version.startswith("1.1"):
            raise ProtocolError(self.name, self.port, f"GRBL {self.version} is not 1.1", line.encode())
        # a [MSG:'$H'|'$X' to unlock] may follow; it is picked up by the next read
        return self.version

    def close(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            finally:
                self.ser = None

    # ---------------------------------------------------------------- commands
    def command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one block and wait for ``ok``. Returns the informational lines before the ``ok``.

        Raises
        ------
        GrblError
            ``error:N``, with GRBL's meaning of N.
        GrblAlarm
            An ``ALARM:N`` arrived.
        ProtocolError, DeviceTimeout, DeviceDisconnected
        """
        if "\n" in line or len(line) > 80:
            raise ValueError(f"not a single GRBL block (<= 80 chars): {line!r}")
        self._write(line.encode("ascii") + b"\n")
        deadline = time.monotonic() + (timeout_s or self.cfg.reply_timeout_s)
        info: list[str] = []
        while True:
            reply = self._readline(deadline)
            parsed = parse_line(reply)
            if parsed.kind == "ok":
                return info
            if parsed.kind == "error":
                code = parsed.code
                raise GrblError(self.name, self.port, code, GRBL_ERRORS.get(code, "unknown error code"),
                                reply.encode(), command=line)
            if parsed.kind == "malformed" and reply.startswith("error:"):
                raise ProtocolError(self.name, self.port, f"malformed error reply to {line!r}", reply.encode())
            if self._push(reply):
                info.append(reply)
                continue
            if reply.startswith("$") or (reply.startswith("<") and reply.endswith(">")):
                info.append(reply)
                continue
            raise ProtocolError(self.name, self.port, f"unexpected reply to {line!r}", reply.encode())

    def status(self) -> GrblStatus:
        """Poll ``?`` and parse the report; lost or garbled reports are re-polled (bounded)."""
        last = b""
        for attempt in range(self.cfg.status_retries + 1):
            if attempt:
                self.stats["status_retries"] += 1
            self.stats["polls"] += 1
            self._write(b"?")
            deadline = time.monotonic() + min(self.cfg.reply_timeout_s, 0.5)
            try:
                while True:
                    line = self._readline(deadline)
                    if self._push(line):
                        continue
                    st = parse_status(line)
                    if st is not None:
                        return st
                    last = line.encode()
                    break  # garbled: poll again
            except DeviceTimeout as exc:
                last = exc.data or b""
                self._buf.clear()
        raise ProtocolError(self.name, self.port,
                            f"no valid status report after {self.cfg.status_retries + 1} polls", last)

    def positions(self) -> dict[str, float]:
        """Machine position of every configured joint."""
        st = self.status()
        return {j: st.mpos["XYZ".index(a.letter)] for j, a in self.axes.items()}

    def unlock(self) -> None:
        self.command("$X")

    def home(self) -> None:
        """Home (``$H``) if configured, else unlock (``$X``); then set absolute mm mode."""
        self._drain_messages()
        self._abort.clear()
        st = self.status()
        if st.state.startswith(("Hold", "Run", "Jog", "Door")):
            # after a feed hold (make_safe) the queue still holds the interrupted move: flush it
            # with a soft reset (GRBL then reports ALARM:3 and wants $H / $X, which follows)
            self.soft_reset()
            self._drain_messages()
        if self.cfg.homing:
            self.command("$H", timeout_s=self.cfg.homing_timeout_s)
        else:
            st = self.status()
            if st.state == "Alarm":
                self.unlock()
        self.command("G21 G90")

    def _drain_messages(self):
        deadline = time.monotonic() + 0.05
        try:
            while True:
                line = self._readline(deadline)
                if line.startswith("<") and line.endswith(">"):
                    continue                  # a late status report
                if line.startswith("ALARM:") or _BANNER.match(line):
                    self.messages.append(line)  # already being recovered from
                    continue
                if not self._push(line):
                    raise ProtocolError(self.name, self.port, "unexpected unsolicited line", line.encode())
        except DeviceTimeout:
            pass

    def check_limits(self, targets: dict[str, float]) -> None:
        """Raise :class:`LimitError` (nothing sent) if any target is outside its joint's limits."""
        for j, v in targets.items():
            if j not in self.axes:
                raise LimitError(self.name, self.port, f"no GRBL axis drives joint {j!r}")
            a = self.axes[j]
            if not (a.min <= v <= a.max) or v != v:
                raise LimitError(self.name, self.port,
                                 f"target {j} = {v} {a.units} outside [{a.min}, {a.max}]; nothing sent")

    def start_move(self, targets: dict[str, float]) -> float:
        """Check limits, send one ``G1`` block; return the expected motion time (s)."""
        self.check_limits(targets)
        if not targets:
            return 0.0
        cur = self._target if self._target is not None else self.positions()
        words = " ".join(f"{self.axes[j].letter}{v:.3f}" for j, v in targets.items())
        feed = min(self.axes[j].max_velocity for j in targets) * 60.0
        self._abort.clear()
        self.command(f"G1 {words} F{feed:.1f}")
        self._target = {**cur, **targets}
        return max(move_time(abs(v - cur.get(j, v)), self.axes[j].max_velocity, self.axes[j].acceleration)
                   for j, v in targets.items())

    def wait_idle(self, timeout_s: float, targets: dict[str, float] | None = None) -> dict[str, float]:
        """Poll until ``Idle`` (and at ``targets`` within tolerance); return the positions.

        On timeout the gantry is feed-held and :class:`DeviceTimeout` raised.
        """
        deadline = time.monotonic() + timeout_s
        targets = targets or {}
        while True:
            st = self.status()
            pos = {j: st.mpos["XYZ".index(a.letter)] for j, a in self.axes.items()}
            if st.state == "Idle":
                off = {j: pos[j] - v for j, v in targets.items() if abs(pos[j] - v) > self.axes[j].tolerance}
                if not off:
                    return pos
                raise DeviceError(self.name, self.port, f"idle but not at target: offsets {off}", st.raw.encode())
            if st.state == "Alarm":
                raise GrblAlarm(self.name, self.port, 0, "controller in Alarm state", st.raw.encode())
            if self._abort.is_set():
                raise Aborted(self.name, self.port, f"wait aborted by stop() (state {st.state}, position {pos})",
                                  st.raw.encode())
            if time.monotonic() > deadline:
                self.feed_hold()
                raise DeviceTimeout(self.name, self.port,
                                    f"motion not finished after {timeout_s:.2f} s (state {st.state}, position {pos}); "
                                    "feed hold sent", st.raw.encode())
            time.sleep(self.cfg.poll_interval_s)

    def move_to(self, targets: dict[str, float], timeout_s: float | None = None) -> dict[str, float]:
        """Move and wait: returns the positions reached."""
        t = self.start_move(targets)
        settle = max((self.axes[j].settle_s for j in targets), default=0.0)
        pos = self.wait_idle(timeout_s if timeout_s is not None else 1.5 * t + 2.0, targets)
        time.sleep(settle)
        return pos

    def feed_hold(self) -> None:
        """Real-time ``!``: decelerate to a stop, position kept."""
        self._write(b"!")

    def resume(self) -> None:
        """Real-time ``~``: resume after a feed hold."""
        self._write(b"~")

    def soft_reset(self) -> None:
        """0x18: abort everything; GRBL answers with its banner (and ALARM:3 if it was moving)."""
        self._write(b"\x18")
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        while True:
            line = self._readline(deadline)
            if _BANNER.match(line):
                return
            if line.startswith("ALARM:") or line.startswith("["):
                self.messages.append(line)
                continue

    def stop(self) -> None:
        """Best-effort safe stop for make_safe: feed hold, never raises; ends a pending wait_idle."""
        self._abort.set()
        try:
            if self.ser is not None:
                self._write(b"!")
        except DeviceError:
            pass
