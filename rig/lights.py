"""Driver for the LED light controller, and the definition of its line protocol.

Protocol (version 1), 115200 8N1, ASCII lines terminated by ``\\n``. Every line in either
direction ends with ``*CK``: two upper-case hex digits, the XOR of all payload bytes before the
``*`` (NMEA style), so a garbled byte is detected rather than obeyed.

Host -> controller (``level`` is an integer 0..1000, per mille of full drive current). Every
reply echoes the command word, so a late reply to an earlier command is recognised and skipped::

    ID?                    -> OK ID? BTFLIGHT <fw> ARCS <n> LEDS <n0>,<n1>,...
    SET <arc> <led> <lvl>  -> OK SET            set one LED (others unchanged)
    SOLO <arc> <led> <lvl> -> OK SOLO           all others off, then this one (atomic)
    OFF                    -> OK OFF            all LEDs off
    STATE?                 -> OK STATE? <n> [<arc>:<led>:<lvl> ...] [WDT] [HOT]
    TEMP?                  -> OK TEMP? <t_arc0> <t_arc1> ...   (degrees C, one decimal)
    HB                     -> OK HB             heartbeat: resets the watchdog
    WDT <ms>               -> OK WDT            watchdog timeout, 100..60000 ms
    CLR                    -> OK CLR            clear the latched WDT / HOT flags

Errors: ``ERR <cmd> <n> <text>`` (``<cmd>`` is ``?`` when the line could not be read) with
n = 1 unknown command, 2 bad argument, 3 no such LED, 4 over temperature, 5 checksum. Pushed lines (unsolicited): ``!WATCHDOG`` (no command for the
watchdog time: every LED was switched off) and ``!OVERTEMP`` (an arc exceeded its temperature
limit: every LED was switched off). Any received command resets the watchdog.

The driver sends a heartbeat from a background thread every ``heartbeat_s`` (at most half the
watchdog time), so the LEDs go dark within ``watchdog_s`` of the host process dying or hanging.
It turns everything off on :meth:`close`, and :class:`~rig.hardware.DeviceRig` calls
:meth:`LightController.off` from ``make_safe`` on Ctrl-C and on any fault.
"""

from __future__ import annotations

import atexit
import re
import termios
import threading
import time

import serial
from btfrig.rig.config import LightControllerConfig
from btfrig.rig.errors import DeviceDisconnected, DeviceError, DeviceTimeout, LightError, ProtocolError

LIGHT_ERRORS = {1: "unknown command", 2: "bad argument", 3: "no such LED", 4: "over temperature", 5: "checksum"}


def checksum(payload: str) -> str:
    c = 0
    for b in payload.encode("ascii"):
        c ^= b
    return f"{c:02X}"


def frame(payload: str) -> bytes:
    """``payload*CK\\n`` as bytes."""
    return f"{payload}*{checksum(payload)}\n".encode("ascii")


def unframe(raw: bytes) -> str | None:
    """Payload of a received line, or None if its checksum is missing or wrong."""
    try:
        text = raw.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        return None
    m = re.fullmatch(r"(.*)\*([0-9A-F]{2})", text)
    if not m or checksum(m.group(1)) != m.group(2):
        return None
    return m.group(1)


class LightController:
    """The LED controller on a serial port.

    Parameters
    ----------
    cfg : LightControllerConfig
    port : str, optional
        Overrides ``cfg.port``.
    """

    def __init__(self, cfg: LightControllerConfig, port: str | None = None):
        self.cfg = cfg
        self.port = port or cfg.port
        self.name = "light controller"
        self.ser: serial.Serial | None = None
        self.leds_per_arc: list[int] = []
        self.firmware = ""
        self.pushed: list[str] = []
        self.stats = {"retries": 0, "heartbeats": 0, "stale": 0}
        self._lock = threading.Lock()
        self._buf = bytearray()
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.heartbeat_error: DeviceError | None = None
        self._tripped: str | None = None

    # ---------------------------------------------------------------- io
    def _readline(self, deadline: float) -> bytes:
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                raw = bytes(self._buf[: i + 1])
                del self._buf[: i + 1]
                return raw
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, self.port, "no complete reply in time", bytes(self._buf))
            try:
                self._buf += self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError, termios.error) as exc:
                raise DeviceDisconnected(self.name, self.port, f"read failed: {exc}", bytes(self._buf)) from None

    def transact(self, payload: str) -> str:
        """Send one command, return the payload after ``OK`` (stripped). Retries garbled replies.

        Raises LightError for ``ERR n`` and for a latched watchdog / over-temperature push.
        """
        if self.ser is None:
            raise DeviceDisconnected(self.name, self.port, "not connected")
        last = b""
        cmd = payload.split(" ", 1)[0]
        with self._lock:
            for attempt in range(self.cfg.retries + 1):
                if attempt:
                    self.stats["retries"] += 1
                try:
                    self.ser.write(frame(payload))
                except (serial.SerialException, OSError, termios.error) as exc:
                    raise DeviceDisconnected(self.name, self.port, f"write failed: {exc}", frame(payload)) from None
                deadline = time.monotonic() + self.cfg.reply_timeout_s
                try:
                    while True:
                        raw = self._readline(deadline)
                        text = unframe(raw)
                        if text is None:
                            last = raw
                            break                       # garbled: retry the (idempotent) command
                        if text.startswith("!"):
                            self.pushed.append(text)
                            self._tripped = text
                            continue
                        if text.startswith("OK "):
                            _, echo, *rest = text.split(" ", 2)
                            if echo != cmd:
                                self.stats["stale"] += 1
                                continue                # a late reply to an earlier command
                            reply = rest[0] if rest else ""
                            break
                        if text.startswith("ERR "):
                            parts = text.split(" ", 3)
                            if len(parts) >= 2 and parts[1] not in (cmd, "?"):
                                self.stats["stale"] += 1
                                continue
                            try:
                                code = int(parts[2])
                            except (IndexError, ValueError):
                                raise ProtocolError(self.name, self.port, f"malformed error reply to {payload!r}", raw) from None
                            if code == 5:               # our command arrived garbled: resend
                                last = raw
                                break
                            raise LightError(self.name, self.port,
                                             f"{payload!r} failed: ERR {code} "
                                             f"({LIGHT_ERRORS.get(code, 'unknown error code')})", raw)
                        raise ProtocolError(self.name, self.port, f"unexpected reply to {payload!r}", raw)
                    else:
                        continue
                except DeviceTimeout as exc:
                    last = exc.data or b""
                    self._buf.clear()
                    continue
                if text is None or text.startswith("ERR"):
                    continue
                if self._tripped:
                    why, self._tripped = self._tripped, None
                    raise LightError(self.name, self.port,
                                     f"controller reported {why}: every LED was switched off", why.encode())
                return reply
        raise ProtocolError(self.name, self.port, f"no valid reply to {payload!r} after {self.cfg.retries + 1} attempts", last)

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> str:
        """Open, identify, arm the watchdog, switch everything off, start the heartbeat."""
        try:
            self.ser = serial.Serial(self.port, self.cfg.baudrate, timeout=0.01, write_timeout=1.0)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(self.name, self.port, f"cannot open port: {exc}") from None
        self.ser.reset_input_buffer()
        ident = self.transact("ID?")
        m = re.fullmatch(r"BTFLIGHT (\S+) ARCS (\d+) LEDS ([\d,]+)", ident)
        if not m:
            raise ProtocolError(self.name, self.port, "not a BTFLIGHT controller", ident.encode())
        self.firmware = m.group(1)
        self.leds_per_arc = [int(x) for x in m.group(3).split(",")]
        self.transact(f"WDT {int(self.cfg.watchdog_s * 1000)}")
        self.transact("CLR")
        self.transact("OFF")
        self._hb_stop.clear()
        self._hb_thread = threading.Thread(target=self._heartbeat, name="light-heartbeat", daemon=True)
        self._hb_thread.start()
        atexit.register(self.close)      # lights off even if the caller forgets close()
        return ident

    def _heartbeat(self) -> None:
        while not self._hb_stop.wait(self.cfg.heartbeat_s):
            try:
                self.transact("HB")
                self.stats["heartbeats"] += 1
            except DeviceError as exc:
                self.heartbeat_error = exc
                return

    def stop_heartbeat(self) -> None:
        """Stop the heartbeat thread (close() does this; tests use it to play a hung host)."""
        self._hb_stop.set()
        if self._hb_thread is not None and self._hb_thread is not threading.current_thread():
            self._hb_thread.join(timeout=2.0)
        self._hb_thread = None

    def close(self) -> None:
        """All LEDs off (best effort), stop the heartbeat, close the port. Idempotent."""
        atexit.unregister(self.close)
        self.stop_heartbeat()
        if self.ser is not None:
            try:
                self.transact("OFF")
            except DeviceError:
                pass
            try:
                self.ser.close()
            finally:
                self.ser = None

    # ---------------------------------------------------------------- commands
    def _check(self, arc: int, led: int, level: float) -> int:
        if self.heartbeat_error is not None:
            raise self.heartbeat_error
        if not 0 <= arc < len(self.leds_per_arc) or not 0 <= led < self.leds_per_arc[arc]:
            raise LightError(self.name, self.port, f"no LED {led} on arc {arc} (controller has {self.leds_per_arc})")
        if not 0.0 <= level <= 1.0:
            raise LightError(self.name, self.port, f"level {level} outside [0, 1]")
        return int(round(level * 1000))

    def solo(self, arc: int, led: int, level: float = 1.0) -> None:
        """This LED at ``level`` (0..1), every other LED off."""
        self.transact(f"SOLO {arc} {led} {self._check(arc, led, level)}")

    def set(self, arc: int, led: int, level: float) -> None:
        self.transact(f"SET {arc} {led} {self._check(arc, led, level)}")

    def off(self) -> None:
        self.transact("OFF")

    def safe_off(self) -> None:
        """``OFF`` for make_safe: never raises; retries once more on a fresh attempt."""
        for _ in range(2):
            try:
                if self.ser is not None:
                    self.transact("OFF")
                return
            except DeviceError:
                continue

    def state(self) -> dict:
        """``{"on": {(arc, led): level}, "flags": [...]}`` as the controller reports it."""
        parts = self.transact("STATE?").split()
        try:
            n = int(parts[0])
            on = {}
            for p in parts[1:1 + n]:
                a, i, lv = (int(x) for x in p.split(":"))
                on[(a, i)] = lv / 1000.0
        except (IndexError, ValueError):
            raise ProtocolError(self.name, self.port, "malformed STATE? reply", " ".join(parts).encode()) from None
        return {"on": on, "flags": parts[1 + n:]}

    def temperatures(self) -> list[float]:
        reply = self.transact("TEMP?")
        try:
            return [float(x) for x in reply.split()]
        except ValueError:
            raise ProtocolError(self.name, self.port, "malformed TEMP? reply", reply.encode()) from None
