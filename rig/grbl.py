"""Driver for a GRBL 1.1 motion controller (the camera gantry and any stepper stage).

Protocol (GRBL 1.1 ``doc/markdown/interface.md``, ``commands.md``, ``settings.md``): lines of
G-code or ``$`` commands, each answered ``ok`` or ``error:N``; pushed ``ALARM:N`` and
``[MSG:...]`` lines; real-time single bytes ``?`` (status report ``<State|MPos:x,y,z|FS:f,s>``,
``|WCO:x,y,z`` now and then), ``!`` feed hold, ``~`` resume, 0x18 soft reset (answered with the
``Grbl 1.1x ['$' for help]`` banner). The parsers are pure: :func:`parse_line` classifies any
line and never raises (:class:`GrblLine`), as do :func:`parse_status` and :func:`parse_banner`
(None: not one); :func:`parse_alarm`, :func:`parse_error`, :func:`parse_setting` and
:func:`parse_offsets` return None for a line of another kind and raise :class:`ReplyParseError`
(a ValueError) for a line of their kind that is malformed, which the driver turns into a
:class:`~rig.errors.ProtocolError` carrying the port and the bytes. Lines longer than
:data:`MAX_LINE_BYTES` are refused, and the kept messages are bounded.

Connect: soft reset, banner, ``$$``. The firmware's settings are compared with the rig config
(:func:`expected_settings`: max rates, accelerations, travel, soft/hard limits, homing enable,
direction and homing-direction masks, pull-off, report mask and units); a mismatch raises
:class:`~rig.errors.GrblSettingsError` naming both values, and :meth:`GrblGantry.apply_settings`
writes the config's values (``btfrig devices CFG --apply-settings``).

Coordinates: after ``$H`` GRBL's machine range is ``[-$130, 0]`` with the position at
``-$27`` (switch at the positive end, default ``$23``) or ``-$130 + $27`` (``$23`` bit set).
:meth:`GrblGantry.home` then sets the G54 work offset with ``G10 L20 P1`` so that work
coordinates are joint coordinates: machine 0 is the trip point of the switch at the max end
(``limit_switches[1]``, default the joint's ``max``) and ``-$130`` the one at the min end. With
hard limits (``$21=1``) any change of a limit pin halts the machine with ``ALARM:1`` and the soft
limits allow the trip point itself, so the config keeps the joint range more than ``$27``
inside the switches (rig.config.GantryConfig). Targets are sent in work coordinates; the driver
checks them against the joint limits before sending, and GRBL's soft limits (``$20=1``) check
the machine range again (``ALARM:2``): a second guard.

Moves: one ``G1`` block for all gantry joints (GRBL moves them as one straight path; the feed
is the fastest path speed at which no axis exceeds its configured speed), then ``G4 P0``: its
``ok`` comes only when the planner buffer is empty, which is how the end of motion is known.
A status report right after a motion block's ``ok`` can still say ``Idle`` (GRBL 1.1h), so an
``Idle`` report never ends a move by itself. Every wait has a deadline.

Faults: any ``ALARM:N`` is followed by reading on to the controller's reset banner (GRBL sends
``ok`` and the banner after an alarm that resets it, e.g. ``ALARM:9``; after ``ALARM:1`` /
``ALARM:2`` it prints ``[MSG:Reset to continue]`` and waits, and the driver sends the reset),
then one :class:`~rig.errors.GrblAlarm` is raised and the port is clean. After a move timeout
(the driver feed-holds) or any hold, :meth:`GrblGantry.recover` is the one recovery path: soft
reset (flushes the planner; a reset while moving or decelerating raises ``ALARM:3``, a reset in
a completed hold ``Hold:0`` does not), unlock and re-home (``$H``, or ``$X`` without homing), and
work offsets set again. A lost or garbled status report is re-polled ``status_retries`` times.
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass

from btfrig.rig.config import GantryConfig
from btfrig.rig.errors import (
    Aborted,
    DeviceError,
    DeviceTimeout,
    GrblAlarm,
    GrblError,
    GrblSettingsError,
    LimitError,
    ProtocolError,
)
from btfrig.rig.motion import path_limits, path_move_time, poll_pause, quiet_s
from btfrig.rig.serial_link import OnSerialLink, SerialLink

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

#: Alarms after which GRBL waits for a soft reset before doing anything ("[MSG:Reset to continue]").
CRITICAL_ALARMS = {1, 2}
AXES = "XYZ"

_STATUS = re.compile(r"^<([A-Za-z]+(?::\d)?)((?:\|[^|<>]*)*)>$")
_BANNER = re.compile(r"^Grbl (\d+\.\d+\w?) \['\$' for help\]$")
_NUM = r"[-+]?\d{1,10}(?:\.\d{0,6})?"
#: A reply line longer than this is garbage (GRBL's longest, a status report with every field, is
#: under 100 characters; a ``$$`` line under 30): the driver gives up on it instead of buffering.
MAX_LINE_BYTES = 256
MAX_MESSAGES = 1000
_VEC = re.compile(rf"^({_NUM}),({_NUM}),({_NUM})$")


class ReplyParseError(ValueError):
    """A line of a known kind (status report, alarm, error, setting) that is malformed."""


@dataclass(frozen=True)
class GrblStatus:
    """One parsed status report (machine position; ``wco`` when the report carried it)."""

    state: str                    # Idle, Run, Hold:0, Hold:1, Alarm, Home, Door:n, Check, Sleep, Jog
    mpos: tuple[float, float, float]
    feed: float
    raw: str
    wco: tuple[float, float, float] | None = None


def _vec(text: str, line: str) -> tuple[float, float, float]:
    m = _VEC.match(text)
    if not m:
        raise ReplyParseError(f"bad coordinate triple {text!r} in {line!r}")
    return tuple(float(m.group(i)) for i in (1, 2, 3))


def parse_status(line: str) -> GrblStatus | None:
    """A status report ``<State|MPos:x,y,z|FS:f,s|...>`` (``WCO`` read when present), or None if
    ``line`` is not a well-formed one. Needs ``MPos`` ($10 bit 0 set). Never raises."""
    if not (line.startswith("<") and line.endswith(">")):
        return None
    m = _STATUS.match(line)
    if not m:
        return None
    fields = {}
    for f in m.group(2).split("|")[1:]:
        key, sep, val = f.partition(":")
        if not sep:
            return None
        fields[key] = val
    try:
        mpos = _vec(fields["MPos"], line)
        wco = _vec(fields["WCO"], line) if "WCO" in fields else None
        feed = float((fields.get("FS") or fields.get("F") or "0").split(",")[0])
    except (KeyError, ValueError):
        return None
    return GrblStatus(m.group(1), mpos, feed, line, wco)


@dataclass(frozen=True)
class GrblLine:
    """One line from the controller, classified (the GRBL 1.1 interface document's message types).

    ``kind``: ``"ok"``, ``"error"`` (``code``), ``"alarm"`` (``code``), ``"message"`` (a
    ``[...]`` feedback line), ``"banner"`` (``text`` = the version), ``"status"`` (``status``),
    ``"setting"`` (``code`` = the setting number, ``value``), ``"malformed"`` (an ``error:``,
    ``ALARM:`` or ``$N=`` line whose number does not parse) or ``"other"``."""

    kind: str
    text: str
    code: int | None = None
    value: float | None = None
    status: GrblStatus | None = None


def parse_line(line: str) -> GrblLine:
    """Classify one received line (without its CR/LF). Never raises."""
    if line == "ok":
        return GrblLine("ok", line)
    try:
        for fn, kind in ((parse_error, "error"), (parse_alarm, "alarm")):
            code = fn(line)
            if code is not None:
                return GrblLine(kind, line, code)
        kv = parse_setting(line)
        if kv is not None:
            return GrblLine("setting", line, kv[0], kv[1])
    except ReplyParseError:
        return GrblLine("malformed", line)
    if line.startswith("[") and line.endswith("]"):
        return GrblLine("message", line)
    version = parse_banner(line)
    if version:
        return GrblLine("banner", version)
    st = parse_status(line)
    if st is not None:
        return GrblLine("status", line, status=st)
    return GrblLine("other", line)


def parse_banner(line: str) -> str | None:
    """The version of a ``Grbl 1.1h ['$' for help]`` banner, or None."""
    m = _BANNER.match(line)
    return m.group(1) if m else None


def _coded(line: str, prefix: str) -> int | None:
    if not line.startswith(prefix):
        return None
    if not re.fullmatch(r"\d{1,3}", line[len(prefix):]):
        raise ReplyParseError(f"malformed {prefix[:-1]} line {line!r}")
    return int(line[len(prefix):])


def parse_alarm(line: str) -> int | None:
    """N of an ``ALARM:N`` push, or None."""
    return _coded(line, "ALARM:")


def parse_error(line: str) -> int | None:
    """N of an ``error:N`` reply, or None."""
    return _coded(line, "error:")


def parse_setting(line: str) -> tuple[int, float] | None:
    """(number, value) of a ``$N=V`` line of ``$$``, or None."""
    if not line.startswith("$"):
        return None
    m = re.fullmatch(r"\$(\d{1,3})=(-?\d{1,10}(?:\.\d{0,6})?)", line)
    if not m:
        raise ReplyParseError(f"malformed setting line {line!r}")
    return int(m.group(1)), float(m.group(2))


def parse_offsets(lines: list[str]) -> dict[str, tuple[float, float, float]]:
    """``{"G54": (x, y, z), ...}`` from the ``[G54:x,y,z]`` lines of ``$#`` (other lines ignored)."""
    out = {}
    for line in lines:
        m = re.fullmatch(r"\[(G5[4-9]|G28|G30|G92):([^\]]*)\]", line)
        if m:
            out[m.group(1)] = _vec(m.group(2), line)
    return out


# ------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class SettingCheck:
    """One controller setting the rig config determines (``mask``: only these bits count)."""

    number: int
    what: str
    expected: float
    source: str
    mask: int | None = None

    def matches(self, actual: float | None) -> bool:
        if actual is None:
            return False
        if self.mask is not None:
            return (int(actual) & self.mask) == (int(self.expected) & self.mask)
        return abs(actual - self.expected) <= 1e-3 + 1e-6 * abs(self.expected)

    def value_to_write(self, actual: float | None) -> float:
        if self.mask is None or actual is None:
            return self.expected
        return float((int(actual) & ~self.mask) | (int(self.expected) & self.mask))


def expected_settings(cfg: GantryConfig) -> list[SettingCheck]:
    """The GRBL settings (``settings.md``) the rig config implies, steps/mm aside (a calibration)."""
    checks = [
        SettingCheck(10, "status report mask: MPos", 1, "the driver reads machine positions", mask=1),
        SettingCheck(13, "report inches", 0, "the driver works in mm"),
        SettingCheck(20, "soft limits", int(cfg.soft_limits), f"gantry.soft_limits = {str(cfg.soft_limits).lower()}"),
        SettingCheck(21, "hard limits", int(cfg.hard_limits), f"gantry.hard_limits = {str(cfg.hard_limits).lower()}"),
        SettingCheck(22, "homing cycle", int(cfg.homing), f"gantry.homing = {str(cfg.homing).lower()}"),
    ]
    dir_mask = inv = home_dir = 0
    for a in cfg.axes:
        bit = 1 << AXES.index(a.letter)
        dir_mask |= bit
        inv |= bit if a.invert_direction else 0
        home_dir |= bit if a.home_switch == "min" else 0
    checks.append(SettingCheck(3, "step direction invert mask", inv, "gantry.axes[*].invert_direction", mask=dir_mask))
    if cfg.homing:
        checks.append(SettingCheck(23, "homing direction invert mask", home_dir,
                                   "gantry.axes[*].home_switch (bit set for 'min')", mask=dir_mask))
        checks.append(SettingCheck(27, "homing pull-off, mm", cfg.homing_pulloff_mm,
                                   f"gantry.homing_pulloff_mm = {cfg.homing_pulloff_mm:g}"))
        checks.append(SettingCheck(24, "homing feed, mm/min", cfg.homing_feed_rate,
                                   f"gantry.homing_feed_rate = {cfg.homing_feed_rate:g}"))
        checks.append(SettingCheck(25, "homing seek, mm/min", cfg.homing_seek_rate,
                                   f"gantry.homing_seek_rate = {cfg.homing_seek_rate:g}"))
    for k, a in enumerate(cfg.axes):
        i = AXES.index(a.letter)
        src = f"gantry.axes[{k}] ({a.joint})"
        checks += [
            SettingCheck(110 + i, f"{a.letter} max rate, {a.units}/min", a.max_velocity * 60.0,
                         f"{src}.max_velocity = {a.max_velocity:g} {a.units}/s"),
            SettingCheck(120 + i, f"{a.letter} acceleration, {a.units}/s^2", a.acceleration,
                         f"{src}.acceleration = {a.acceleration:g} {a.units}/s^2"),
            SettingCheck(130 + i, f"{a.letter} max travel, {a.units}", a.switches[1] - a.switches[0],
                         f"{src}.limit_switches = [{a.switches[0]:g}, {a.switches[1]:g}]" if a.limit_switches is not None
                         else f"{src}.max - min = {a.max:g} - {a.min:g}"),
        ]
    return checks


def settings_mismatches(checks: list[SettingCheck], actual: dict[int, float]
                        ) -> list[tuple[int, str, float | None, float, str]]:
    """``(number, what, controller value, config value, source)`` of every check that fails."""
    return [(c.number, c.what, actual.get(c.number), c.expected, c.source)
            for c in checks if not c.matches(actual.get(c.number))]


def _write_order(numbers: list[int], values: dict[int, float]) -> list[int]:
    """GRBL refuses $20=1 while $22=0 (error:10): enable homing before soft limits, and disable
    soft limits before homing."""
    order = sorted(numbers)
    if 20 in order and 22 in order:
        order.remove(20)
        i = order.index(22)
        order.insert(i + 1 if values[20] else i, 20)
    return order


class GrblGantry(OnSerialLink):
    """A GRBL 1.1 controller on a serial port.

    Parameters
    ----------
    cfg : GantryConfig
        Port, axes (joint name, letter, limits, speeds), timeouts, the firmware settings.
    port : str, optional
        Overrides ``cfg.port`` (e.g. the emulator's pty path when ``cfg.port == "sim"``).
    """

    def __init__(self, cfg: GantryConfig, port: str | None = None):
        self.cfg = cfg
        self.port = port or cfg.port
        self.name = "gantry (GRBL)"
        self.link = SerialLink(self.name, self.port, cfg.baudrate)
        self.version = ""
        self.axes = {a.joint: a for a in cfg.axes}
        self.messages: list[str] = []
        self.stats = {"status_retries": 0, "polls": 0}
        self.settings: dict[int, float] = {}
        self.wco = (0.0, 0.0, 0.0)          # G54 work offset: joint = MPos - wco
        self.homed = False
        self._target: dict[str, float] | None = None
        self._sync_pending = False          # a G4 P0 whose ok has not arrived yet
        self._abort = threading.Event()
        # held while a block that stop() must not overtake is written (the $H of a homing cycle, a
        # move's G1): stop() then either comes first and the block is not sent, or comes after the
        # block and is the command that ends it (re-entrant: an interrupt inside it stops safely)
        self._stop_lock = threading.RLock()
        # the settle wait after a move (DeviceRig passes its own; an emulated rig compresses it)
        self.settle_wait = time.sleep
        self._homing = False            # a $H cycle was started and has not answered ok
        self.speed = 1.0                # fraction of every axis's max_velocity a move's feed may reach

    # ---------------------------------------------------------------- io (rig.serial_link)
    def _readline(self, deadline: float) -> str:
        """Next line (without CR/LF) before ``deadline`` (monotonic), else DeviceTimeout."""
        while True:
            raw = self.link.readline(deadline, MAX_LINE_BYTES)[:-1].rstrip(b"\r")
            if not raw:
                continue
            if len(raw) > MAX_LINE_BYTES:
                raise ProtocolError(self.name, self.port, f"reply line longer than {MAX_LINE_BYTES} bytes",
                                    raw[:MAX_LINE_BYTES])
            try:
                return raw.decode("ascii")
            except UnicodeDecodeError:
                raise ProtocolError(self.name, self.port, "non-ASCII reply", raw) from None

    def _parse(self, fn, line: str):
        try:
            return fn(line)
        except ReplyParseError as exc:
            raise ProtocolError(self.name, self.port, str(exc), line.encode()) from None

    def _note(self, line: str) -> None:
        """Keep a pushed or drained line (bounded: a chatty controller must not grow memory)."""
        if len(self.messages) >= MAX_MESSAGES:
            del self.messages[:MAX_MESSAGES // 2]
        self.messages.append(line)

    def _forget_motion(self) -> None:
        self._sync_pending = False
        self._target = None

    def _drain_to_banner(self, timeout_s: float | None = None) -> tuple[list[str], bool]:
        """Read everything up to the reset banner, sending the reset GRBL waits for after a
        critical alarm (or when it stays silent). Returns (lines read, whether we reset it)."""
        seen: list[str] = []
        reset_sent = False
        deadline = time.monotonic() + (timeout_s or self.cfg.reply_timeout_s)
        while True:
            try:
                line = self._readline(deadline)
            except DeviceTimeout:
                if reset_sent:
                    raise DeviceTimeout(self.name, self.port, "no startup banner after the alarm and a soft "
                                        "reset; power-cycle the controller", "\n".join(seen).encode()) from None
                self._write(b"\x18")                 # an alarm that does not reset by itself
                reset_sent = True
                deadline = time.monotonic() + self.cfg.reply_timeout_s
                continue
            seen.append(line)
            if parse_banner(line):
                break
            if line == "[MSG:Reset to continue]" and not reset_sent:
                self._write(b"\x18")
                reset_sent = True
        self._drain_messages()
        self._forget_motion()
        self.homed = False
        for line in seen:
            self._note(line)
        return seen, reset_sent

    def _on_alarm(self, code: int, raw: str) -> None:
        """Read on to the reset banner, then raise one GrblAlarm."""
        seen, reset_sent = self._drain_to_banner()
        how = "the driver sent the soft reset GRBL waits for" if reset_sent else "the controller reset itself"
        raise GrblAlarm(self.name, self.port, code, GRBL_ALARMS.get(code, "unknown alarm code"), raw.encode(),
                        note=f"{how} (read on to its banner: {' | '.join(seen)}); motion stopped, queued moves "
                             "lost, G-code locked: home again (`btfrig devices CFG`) before moving")

    def _on_banner(self, line: str) -> None:
        self._drain_messages()
        self._forget_motion()
        self.homed = False
        raise DeviceError(self.name, self.port, "controller reset itself (startup banner seen): queued motion is "
                          "lost and the position may be; home again", line.encode())

    def _async(self, line: str) -> bool:
        """Handle a line that can arrive at any time. True if it was one (and was handled)."""
        code = self._parse(parse_alarm, line)
        if code is not None:
            self._on_alarm(code, line)
        if line.startswith("[") and line.endswith("]"):
            self._note(line)
            return True
        if parse_banner(line):
            self._on_banner(line)
        return False

    # ---------------------------------------------------------------- lifecycle
    def connect(self, check_settings: bool = True) -> str:
        """Open the port, soft-reset, wait for the banner, read ``$$`` (and compare it with the
        config unless ``check_settings`` is False) and the work offsets. Returns the version."""
        self.link.open()
        self._forget_motion()
        self.homed = False
        self._write(b"\x18")
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        while True:
            line = self._readline(deadline)
            version = parse_banner(line)
            if version:
                self.version = version
                break
            # left over from an earlier session (ok, error, alarm, message, report, setting)
            if line in ("ok",) or line.startswith(("error:", "ALARM:", "$")) or \
                    (line.startswith("[") and line.endswith("]")) or (line.startswith("<") and line.endswith(">")):
                continue
            raise ProtocolError(self.name, self.port, "expected the 'Grbl 1.1x' banner", line.encode())
        if not self.version.startswith("1.1"):
            raise ProtocolError(self.name, self.port, f"GRBL {self.version} is not 1.1", line.encode())
        self._drain_messages()         # [MSG:'$H'|'$X' to unlock]
        self.settings = self.read_settings()
        if check_settings:
            self.check_settings()
        self.wco = self.work_offsets()
        return self.version

    def close(self) -> None:
        self.link.close()

    # ---------------------------------------------------------------- settings
    def read_settings(self) -> dict[int, float]:
        """``$$`` as ``{number: value}``."""
        out = {}
        for line in self.command("$$"):
            kv = self._parse(parse_setting, line)
            if kv is not None:
                out[kv[0]] = kv[1]
        if not out:
            raise ProtocolError(self.name, self.port, "'$$' listed no settings")
        return out

    def settings_mismatches(self) -> list[tuple[int, str, float | None, float, str]]:
        return settings_mismatches(expected_settings(self.cfg), self.settings)

    def check_settings(self, config_name: str = "CFG") -> None:
        """Raise :class:`GrblSettingsError` if the controller's settings differ from the config."""
        bad = self.settings_mismatches()
        if bad:
            raise GrblSettingsError(self.name, self.port, bad, config_name)

    def apply_settings(self) -> list[tuple[int, float | None, float]]:
        """Write the config's value of every mismatching setting (``$N=V``, GRBL stores it in
        EEPROM), read ``$$`` back and check. Returns ``(number, old, new)`` of each write."""
        checks = {c.number: c for c in expected_settings(self.cfg)}
        bad = [n for n, *_ in self.settings_mismatches()]
        values = {n: checks[n].value_to_write(self.settings.get(n)) for n in bad}
        written = []
        for n in _write_order(bad, values):
            v = values[n]
            self.command(f"${n}={int(v) if v == int(v) else f'{v:.3f}'}")
            written.append((n, self.settings.get(n), v))
        self.settings = self.read_settings()
        self.check_settings()
        return written

    def work_offsets(self) -> tuple[float, float, float]:
        """The G54 work offset from ``$#``."""
        offs = parse_offsets(self.command("$#")) if self.ser is not None else {}
        if "G54" not in offs:
            raise ProtocolError(self.name, self.port, "'$#' did not report G54")
        return offs["G54"]

    # ---------------------------------------------------------------- commands
    def command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one block and wait for ``ok``. Returns the informational lines before the ``ok``.

        Raises
        ------
        GrblError
            ``error:N``, with GRBL's meaning of N.
        GrblAlarm
            An ``ALARM:N`` arrived (the driver has read on to the controller's reset banner).
        ProtocolError, DeviceTimeout, DeviceDisconnected
        """
        self._check_block(line)
        self._write(line.encode("ascii") + b"\n")
        return self._await_ok(line, timeout_s)

    def _check_block(self, line: str) -> None:
        if "\n" in line or len(line) > 80:
            raise ValueError(f"not a single GRBL block (<= 80 chars): {line!r}")
        if self._sync_pending:
            raise DeviceError(self.name, self.port, f"cannot send {line!r}: a move is still in progress "
                              "(wait for it, or recover())")

    def _command_unless_stopped(self, line: str, what: str, timeout_s: float | None = None,
                                homing: bool = False) -> list[str]:
        """:meth:`command`, unless :meth:`stop` was called: the check and the write happen under
        the stop lock, so a stop() from another thread (make_safe while this one homes or starts
        a move) is either seen here, and nothing is sent, or is written after the block and ends
        it (a soft reset for ``$H``, a feed hold for a move)."""
        self._check_block(line)
        with self._stop_lock:
            if self._abort.is_set():
                raise Aborted(self.name, self.port, f"{what} not started: stop() was called (clear_stop() or home() first)")
            self._homing = homing
            self._write(line.encode("ascii") + b"\n")
        return self._await_ok(line, timeout_s)

    def _await_ok(self, line: str, timeout_s: float | None = None) -> list[str]:
        deadline = time.monotonic() + (timeout_s or self.cfg.reply_timeout_s)
        info: list[str] = []
        while True:
            reply = self._readline(deadline)
            if reply == "ok":
                return info
            code = self._parse(parse_error, reply)
            if code is not None:
                raise GrblError(self.name, self.port, code, GRBL_ERRORS.get(code, "unknown error code"),
                                reply.encode(), command=line)
            if self._async(reply):
                info.append(reply)
                continue
            if reply.startswith("$") or (reply.startswith("<") and reply.endswith(">")):
                info.append(reply)
                continue
            raise ProtocolError(self.name, self.port, f"unexpected reply to {line!r}", reply.encode())

    def status(self) -> GrblStatus:
        """Poll ``?`` and parse the report; lost or garbled reports are re-polled (bounded).

        An ``ok`` or ``error:N`` read meanwhile answers the pending ``G4 P0`` of a move."""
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
                    if self._sync_pending and line == "ok":
                        self._sync_pending = False
                        continue
                    if self._sync_pending and line.startswith("error:"):
                        code = self._parse(parse_error, line)
                        self._sync_pending = False
                        raise GrblError(self.name, self.port, code, GRBL_ERRORS.get(code, "unknown error code"),
                                        line.encode(), command="G4 P0")
                    if self._async(line):
                        continue
                    st = parse_status(line)
                    if st is not None:
                        if st.wco is not None:
                            self.wco = st.wco
                        return st
                    last = line.encode()
                    break  # garbled: poll again
            except DeviceTimeout as exc:
                last = exc.data or b""
                self._buf.clear()
        raise ProtocolError(self.name, self.port,
                            f"no valid status report after {self.cfg.status_retries + 1} polls", last)

    def _joints(self, st: GrblStatus) -> dict[str, float]:
        return {j: st.mpos[AXES.index(a.letter)] - self.wco[AXES.index(a.letter)] for j, a in self.axes.items()}

    def positions(self) -> dict[str, float]:
        """Work position (= joint position) of every configured joint."""
        return self._joints(self.status())

    def unlock(self) -> None:
        self.command("$X")

    def pulse_coolant(self) -> None:
        """One pulse on the flood-coolant pin: ``M8`` (pin high), ``M9`` (pin low). A camera whose
        trigger line is wired to that pin exposes on the edge (``camera.pylon.trigger.fired_by =
        "gantry.coolant"``). GRBL executes ``M8``/``M9`` only after the motion queue has drained
        (gcode.c -> coolant_control.c ``coolant_sync``: ``protocol_buffer_synchronize()``, then the
        pin), and answers ``ok`` after; the pulse is as long as the ``M9`` round trip."""
        self.command("M8")
        self.command("M9")

    def home(self, clear_stop: bool = True) -> None:
        """Home (``$H``) if configured, else unlock (``$X``); mm, absolute, G54; set the work offsets.

        From a hold, a move in progress or an alarm this is the recovery path: a soft reset first
        (see :meth:`recover`). ``clear_stop`` False: a :meth:`stop` called before (the caller
        cleared the stop itself, then homes in a worker thread while make_safe may run in its own)
        is kept, and the cycle is not started (:class:`Aborted`)."""
        self._drain_messages()
        if clear_stop:
            self._abort.clear()
        st = self.status()
        if self._sync_pending or st.state.startswith(("Hold", "Run", "Jog", "Door", "Home")):
            self.soft_reset()
        if self.cfg.homing:
            self._command_unless_stopped("$H", "homing cycle", timeout_s=self.cfg.homing_timeout_s, homing=True)
            self._homing = False
        elif self.status().state == "Alarm":
            self.unlock()
        self.command("G21 G90 G54")
        if self.cfg.homing:
            self._set_work_offsets()
        else:
            self.wco = self.work_offsets()
        self.homed = True

    def recover(self) -> None:
        """The one recovery path after a move timeout, a feed hold or an alarm: soft reset (the
        planner buffer is flushed; ``ALARM:3`` if the axes were still moving), unlock, re-home
        and set the work offsets again (:meth:`home`)."""
        self._abort.clear()
        if self.ser is None:
            self.connect()
        self.soft_reset()
        self.home()

    def _set_work_offsets(self) -> None:
        """G10 L20 P1: the present machine position gets its joint coordinate, so that the
        machine range [-$13x, 0] maps onto the joint range, anchored at the homing switch."""
        st = self.status()
        want = {}
        words = []
        for a in self.cfg.axes:
            i = AXES.index(a.letter)
            lo, hi = a.switches
            travel = self.settings.get(130 + i, hi - lo)
            anchor = hi if a.home_switch == "max" else lo + travel   # joint value at machine 0
            want[i] = -anchor
            words.append(f"{a.letter}{st.mpos[i] + anchor:.3f}")
        self.wco = self.work_offsets()
        if any(abs(self.wco[i] - w) > 2e-4 for i, w in want.items()):
            # G10 writes EEPROM (settings.md): only when the stored offset is not already right
            self.command("G10 L20 P1 " + " ".join(words))
            self.wco = self.work_offsets()
        off = {AXES[i]: (self.wco[i], w) for i, w in want.items() if abs(self.wco[i] - w) > 2e-3}
        if off:
            raise DeviceError(self.name, self.port, f"G54 work offset not as set (controller, expected): {off}")

    def _drain_messages(self) -> None:
        """Read whatever is pending for a moment (the recovery path: nothing here is an error)."""
        if self.ser is None:
            return
        deadline = time.monotonic() + 0.05
        try:
            while True:
                line = self._readline(deadline)
                if line.startswith("<") and line.endswith(">"):
                    continue                  # a late status report
                self._note(line)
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

    def plan_move(self, current: dict[str, float], targets: dict[str, float]) -> tuple[float, float]:
        """(path feed in units/min as sent, expected motion time in s) of one coordinated block;
        with ``speed`` below 1 every axis's speed limit is that fraction of its max_velocity (the
        feed word only: the controller's $11x and $12x settings are not touched)."""
        js = list(targets)
        d = [targets[j] - current.get(j, targets[j]) for j in js]
        v_max = [self.axes[j].max_velocity * self.speed for j in js]
        acc = [self.axes[j].acceleration for j in js]
        _, v, _ = path_limits(d, v_max, acc)
        feed = math.floor(v * 600.0) / 10.0          # mm/min, one decimal, never above the limit
        return feed, path_move_time(d, v_max, acc, feed / 60.0)

    def start_move(self, targets: dict[str, float]) -> float:
        """Check limits, send one ``G1`` block and the ``G4 P0`` sync; return the expected time (s)."""
        self.check_limits(targets)
        if not targets:
            return 0.0
        cur = self._target if self._target is not None else self.positions()
        words = " ".join(f"{self.axes[j].letter}{v:.3f}" for j, v in targets.items())
        feed, t = self.plan_move(cur, targets)
        self._command_unless_stopped(f"G1 {words} F{max(feed, 0.1):.1f}", "move")
        self._target = {**cur, **targets}
        self._write(b"G4 P0\n")        # its ok comes when the planner buffer is empty
        self._sync_pending = True
        return t

    def wait_idle(self, timeout_s: float, targets: dict[str, float] | None = None,
                  expected_s: float = 0.0) -> dict[str, float]:
        """Wait for the end of the move (the ``G4 P0`` answered, then ``Idle`` at ``targets``
        within tolerance); return the positions. Status polls are sparse
        (:func:`rig.motion.poll_pause`) until shortly before ``expected_s`` (the planned motion
        time, rig seconds) has passed, then every ``poll_interval_s``. On timeout the gantry is
        feed-held and :class:`DeviceTimeout` raised (then :meth:`recover`)."""
        deadline = time.monotonic() + timeout_s
        targets = targets or {}
        if not self._sync_pending:
            self._write(b"G4 P0\n")
            self._sync_pending = True
        quiet_until = time.monotonic() + quiet_s(expected_s, self.settle_wait)
        while True:
            st = self.status()
            pos = self._joints(st)
            if st.state == "Alarm":
                self._on_alarm(0, st.raw)     # its ALARM line was lost: same handling
            if not self._sync_pending and st.state == "Idle":
                off = {j: pos[j] - v for j, v in targets.items() if abs(pos[j] - v) > self.axes[j].tolerance}
                if not off:
                    return pos
                raise DeviceError(self.name, self.port, f"motion complete but not at target: offsets {off}",
                                  st.raw.encode())
            if self._abort.is_set():
                self.feed_hold()          # again: the first one may have come before the block
                raise Aborted(self.name, self.port, f"wait aborted by stop() (state {st.state}, position {pos}); "
                              "feed hold sent", st.raw.encode())
            if time.monotonic() > deadline:
                self.feed_hold()
                raise DeviceTimeout(self.name, self.port,
                                    f"motion not finished after {timeout_s:.2f} s (state {st.state}, position {pos}); "
                                    "feed hold sent; recover with a re-home (soft reset, unlock, $H)", st.raw.encode())
            self._abort.wait(poll_pause(quiet_until, self.cfg.poll_interval_s, self.settle_wait))

    def move_to(self, targets: dict[str, float], timeout_s: float | None = None) -> dict[str, float]:
        """Move and wait: returns the positions reached."""
        self.check_limits(targets)
        if self._target is None:
            self._target = self.positions()
        before = dict(self._target)
        t = self.start_move(targets)
        moving = [j for j, v in targets.items() if abs(v - before.get(j, math.inf)) > 1e-9]
        settle = max((self.axes[j].settle_s for j in moving), default=0.0)
        pos = self.wait_idle(timeout_s if timeout_s is not None else 1.5 * t + 2.0, targets, t)
        self.settle_wait(settle)
        return pos

    def feed_hold(self) -> None:
        """Real-time ``!``: decelerate to a stop, position kept."""
        self._write(b"!")

    def resume(self) -> None:
        """Real-time ``~``: resume after a feed hold."""
        self._write(b"~")

    def soft_reset(self) -> int | None:
        """0x18: abort everything and read on to the banner. Returns the alarm code GRBL raised
        (3 when reset while moving, 6 while homing), or None (e.g. reset in ``Hold:0``)."""
        self._write(b"\x18")
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        code = None
        while True:
            line = self._readline(deadline)
            if parse_banner(line):
                break
            c = parse_alarm(line) if line.startswith("ALARM:") and line[6:].isdigit() else None
            code = c if c is not None else code
            self._note(line)
        self._drain_messages()
        self._forget_motion()
        self.homed = False
        self._homing = False            # a reset ends a homing cycle too
        return code

    def clear_stop(self) -> None:
        """Allow moves again after :meth:`stop` (the caller starts a new operation)."""
        self._abort.clear()

    def stop(self) -> None:
        """Best-effort safe stop for make_safe: feed hold, never raises; ends a pending wait_idle.

        During a homing cycle GRBL ignores a feed hold (it executes only in Idle, Run or Jog,
        GRBL 1.1 interface, realtime commands), so a homing cycle that did not end is stopped
        with a soft reset (0x18, accepted at any time; the controller then wants homing again)."""
        with self._stop_lock:
            self._abort.set()
            try:
                if self.ser is not None:
                    self._write(b"\x18" if self._homing else b"!")
                    self._homing = False
            except DeviceError:
                pass
