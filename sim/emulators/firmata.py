"""An Arduino running the stock StandardFirmata sketch (Firmata protocol 2.5), on a pty.

Follows firmata/protocol ``protocol.md`` (message table, sysex framing, 7-bit data bytes) and its
feature documents as StandardFirmata 2.5 implements them:

* at start-up (and after SYSTEM_RESET, ``FF``) every digital pin is an OUTPUT driven low and the
  sketch reports its protocol version (``F9 02 05``) and firmware (``F0 79 02 05 name F7``);
* ``F9`` -> version; ``F0 79 F7`` -> firmware report; ``F0 6B F7`` -> capability response (per
  pin: ``mode resolution`` pairs, ``7F``); ``F0 6D pin F7`` -> pin state response (pin, mode,
  state in 7-bit chunks: for an output the last value written, for PWM the duty);
* ``F4 pin mode`` sets a pin mode the pin supports (others are ignored); ``9p lsb msb`` writes
  the OUTPUT pins of port p (pins in other modes are untouched); ``F5 pin value`` one pin;
  ``Ep lsb msb`` and ``F0 6F pin lsb msb F7`` set a PWM duty 0..255 on a pin in PWM mode.

Boards: ``"uno"`` (20 pins, PWM on 3, 5, 6, 9, 10, 11, analog 14-19) and ``"mega"`` (70 pins,
PWM on 2-13 and 44-46, analog 54-69). There is no watchdog: the stock sketch has none.
:meth:`lit` maps the driven pins back to (arc, LED) for the simulated camera.
"""

from __future__ import annotations

from btfrig.rig.firmata import (
    ANALOG_MESSAGE,
    CAPABILITY_QUERY,
    CAPABILITY_RESPONSE,
    DIGITAL_MESSAGE,
    END_SYSEX,
    EXTENDED_ANALOG,
    MODE_OUTPUT,
    MODE_PWM,
    PIN_STATE_QUERY,
    PIN_STATE_RESPONSE,
    REPORT_FIRMWARE,
    REPORT_VERSION,
    SET_DIGITAL_PIN_VALUE,
    SET_PIN_MODE,
    START_SYSEX,
    SYSTEM_RESET,
)
from btfrig.sim.emulators.base import PtyEmulator

MODE_INPUT, MODE_ANALOG = 0x00, 0x02
BOARDS = {
    "uno": (20, {3, 5, 6, 9, 10, 11}, range(14, 20)),
    "mega": (70, set(range(2, 14)) | {44, 45, 46}, range(54, 70)),
}
FIRMWARE_NAME = "StandardFirmata.ino"


class FirmataEmulator(PtyEmulator):
    """A StandardFirmata board with LEDs on ``pins[arc][led]``."""

    def __init__(self, pins: list[list[int]], board: str = "uno", time_scale: float = 1.0, seed: int = 0):
        super().__init__("firmata", time_scale, seed)
        self.n_pins, self.pwm_pins, self.analog_pins = BOARDS[board]
        self.led_of = {p: (a, i) for a, arc in enumerate(pins) for i, p in enumerate(arc)}
        self._cmd: int | None = None
        self._data = bytearray()
        self.history: list[tuple[float, dict]] = []
        self._reset()

    def caps(self, pin: int) -> dict[int, int]:
        if pin in (0, 1):
            return {}                                  # the serial port
        c = {MODE_INPUT: 1, MODE_OUTPUT: 1}
        if pin in self.pwm_pins:
            c[MODE_PWM] = 8
        if pin in self.analog_pins:
            c[MODE_ANALOG] = 10
        return c

    def _reset(self):
        self.modes = {p: (MODE_ANALOG if p in self.analog_pins else MODE_OUTPUT) for p in range(2, self.n_pins)}
        self.values = dict.fromkeys(range(self.n_pins), 0)
        self._changed()
        self.send(bytes([REPORT_VERSION, 2, 5]), "reply")
        self._firmware()

    def _firmware(self):
        name = b"".join(bytes([c & 0x7F, c >> 7]) for c in FIRMWARE_NAME.encode())
        self.send(bytes([START_SYSEX, REPORT_FIRMWARE, 2, 5]) + name + bytes([END_SYSEX]), "reply")

    # ---------------------------------------------------------------- for tests and the sim camera
    def lit(self) -> dict[tuple[int, int], float]:
        """LEDs currently on: {(arc, led): level 0..1}."""
        with self.lock:
            return self._lit()

    def _lit(self):
        out = {}
        for p, key in self.led_of.items():
            v, m = self.values.get(p, 0), self.modes.get(p)
            if m == MODE_OUTPUT and v:
                out[key] = 1.0
            elif m == MODE_PWM and v:
                out[key] = v / 255.0
        return out

    def _changed(self):
        self.history.append((self.now(), self._lit()))

    # ---------------------------------------------------------------- protocol
    def on_bytes(self, data: bytes) -> None:
        for b in data:
            if b & 0x80:
                if self._cmd == START_SYSEX and b == END_SYSEX:
                    self._sysex(bytes(self._data))
                    self._cmd, self._data = None, bytearray()
                    continue
                if b == REPORT_VERSION:
                    self.send(bytes([REPORT_VERSION, 2, 5]), "reply")
                    self._cmd = None
                    continue
                if b == SYSTEM_RESET:
                    self._cmd, self._data = None, bytearray()
                    self._reset()
                    continue
                self._cmd, self._data = b, bytearray()      # a new command drops a cut-off one
                continue
            if self._cmd is None:
                continue                                     # stray data byte: ignored
            self._data.append(b)
            if self._cmd == START_SYSEX:
                if len(self._data) > 1024:
                    self._cmd, self._data = None, bytearray()
                continue
            if len(self._data) == 2:
                self._fixed(self._cmd, self._data[0], self._data[1])
                self._cmd, self._data = None, bytearray()

    def _fixed(self, cmd: int, d0: int, d1: int):
        hi = cmd & 0xF0
        if hi == DIGITAL_MESSAGE:
            port, mask = cmd & 0x0F, d0 | (d1 << 7)
            for k in range(8):
                p = port * 8 + k
                if self.modes.get(p) == MODE_OUTPUT:
                    self.values[p] = (mask >> k) & 1
            self._changed()
        elif hi == ANALOG_MESSAGE:
            self._pwm(cmd & 0x0F, d0 | (d1 << 7))
        elif cmd == SET_PIN_MODE:
            if d1 in self.caps(d0):
                self.modes[d0] = d1
                self.values[d0] = 0
                self._changed()
        elif cmd == SET_DIGITAL_PIN_VALUE:
            if self.modes.get(d0) == MODE_OUTPUT:
                self.values[d0] = 1 if d1 else 0
                self._changed()

    def _pwm(self, pin: int, value: int):
        if self.modes.get(pin) == MODE_PWM:
            self.values[pin] = min(value, 255)
            self._changed()

    def _sysex(self, body: bytes):
        if not body:
            return
        cmd, data = body[0], body[1:]
        if cmd == REPORT_FIRMWARE:
            self._firmware()
        elif cmd == CAPABILITY_QUERY:
            out = bytearray([START_SYSEX, CAPABILITY_RESPONSE])
            for p in range(self.n_pins):
                for mode, res in self.caps(p).items():
                    out += bytes([mode, res])
                out.append(0x7F)
            out.append(END_SYSEX)
            self.send(bytes(out), "reply")
        elif cmd == PIN_STATE_QUERY and len(data) == 1:
            p = data[0]
            if p >= self.n_pins:
                return
            v = self.values.get(p, 0)
            state = bytearray([v & 0x7F])
            v >>= 7
            while v:
                state.append(v & 0x7F)
                v >>= 7
            self.send(bytes([START_SYSEX, PIN_STATE_RESPONSE, p, self.modes.get(p, MODE_INPUT)]) + bytes(state)
                      + bytes([END_SYSEX]), "reply")
        elif cmd == EXTENDED_ANALOG and len(data) >= 2:
            self._pwm(data[0], sum(b << (7 * k) for k, b in enumerate(data[1:])))
