"""An Arduino running the stock StandardFirmata sketch (Firmata protocol 2.5), on a pty.

Every behaviour is read from the sketch and its library (firmata/arduino: ``StandardFirmata.ino``,
``Firmata.cpp``, ``FirmataParser.cpp``, ``Boards.h``) and the AVR Arduino core it calls
(``pinMode``, ``digitalWrite``, ``analogWrite``). The emulator keeps apart what the sketch *reports*
(its pin bookkeeping: ``Firmata.getPinMode`` / ``getPinState``, answered to a pin state query) and
what the pin physically *does* (its output driver and level: what an LED on it shows, :meth:`lit`):

* Start (power-up, or the reset that opening the port causes on an Uno): every pin is an input.
  ``setup()`` calls ``Firmata.begin(57600)``, which opens the serial port and runs
  ``blinkVersion()``: pin 13 (``VERSION_BLINK_PIN``) is made an output and flashes the firmware
  version, 2 then 5 flashes (``strobeBlinkPin``: 210 ms off, 40 ms on, each), 250 ms between the
  groups and 125 ms after; only then are the protocol version (``F9 02 05``) and the firmware
  report (``F0 79 02 05 name F7``) sent and ``systemResetCallback()`` run. Bytes received during
  the blink wait in the UART's receive buffer (63 bytes; more are lost) and are handled after.
* ``systemResetCallback()`` (at start, and for ``SYSTEM_RESET`` ``FF``): every analog-capable pin
  becomes ``PIN_MODE_ANALOG`` (``pinMode(INPUT)``: output driver off), every other digital pin
  ``setPinModeCallback(pin, OUTPUT)``. That sets the *reported* state to 0 and calls
  ``pinMode(OUTPUT)``, which leaves the output latch alone: **an output that is HIGH stays HIGH**
  (only a pin that was in PWM mode gets ``digitalWrite(LOW)``). So after ``FF`` a lit LED stays
  lit while its pin state query answers 0. No version is sent for ``FF``.
* ``F4 pin mode`` (``setPinModeCallback``): state := 0, then OUTPUT: ``pinMode(OUTPUT)`` (latch
  kept; ``digitalWrite(LOW)`` first if the pin was PWM); PWM: ``pinMode(OUTPUT)`` and
  ``analogWrite(0)`` (low); INPUT / ANALOG: ``pinMode(INPUT)``, which on the Arduino core since
  1.0.1 also clears the latch (no pull-up): the pin floats, the LED is off.
* ``9p lsb msb`` (``digitalWriteCallback``): writes the latch of every pin of port p that is in
  OUTPUT mode (``writePort``; pins in PWM, ANALOG or other modes untouched) and sets their state;
  ``F5 pin value`` one OUTPUT pin. ``Ep lsb msb`` / ``F0 6F pin lsb msb F7``
  (``analogWriteCallback``): on a pin in PWM mode, ``analogWrite`` (0 is ``digitalWrite(LOW)``,
  255 ``HIGH``, else the timer's duty) and the state := the value.
* ``F9`` -> version; ``F0 79 F7`` -> firmware; ``F0 6B F7`` -> capability response; ``F0 6D pin
  F7`` -> ``F0 6E pin mode state F7`` with the *reported* state in up to three 7-bit bytes.
* Parsing as ``FirmataParser::parse``: inside a sysex every byte up to ``F7`` is data (a command
  byte too); a command byte that interrupts a message starts the next one, but a command without
  data bytes (``F9``, ``FF``) leaves the interrupted message waiting for its remaining data bytes;
  a data byte with no message pending is ignored. ``C0``/``D0`` (report analog / digital) are
  accepted and not modelled (no input streaming).

Boards (``light_controller.board``, :data:`rig.config.FIRMATA_BOARDS`): ``"uno"`` (20 pins, PWM on
3, 5, 6, 9, 10, 11, analog 14-19) and ``"mega"`` (70 pins, PWM on 2-13 and 44-46, analog 54-69);
both blink pin 13. There is no watchdog: the stock sketch has none. :meth:`lit` maps the lit pins
back to (arc, LED) for the simulated camera; :meth:`lose` makes the board miss chosen messages.
"""

from __future__ import annotations

from btfrig.rig.config import FIRMATA_BOARDS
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
REPORT_ANALOG, REPORT_DIGITAL = 0xC0, 0xD0
STRING_DATA = 0x71
#: The modes setPinModeCallback has a case for (ANALOG, INPUT, PULLUP, OUTPUT, PWM, SERVO, I2C,
#: SERIAL); any other answers the string "Unknown pin mode".
KNOWN_MODES = {0x00, 0x01, 0x02, 0x03, 0x04, 0x06, 0x0A, 0x0B}
#: (n_pins, PWM pins, analog pins) of each board, from :data:`rig.config.FIRMATA_BOARDS`.
BOARDS = {name: (b.n_pins, set(b.pwm), b.analog) for name, b in FIRMATA_BOARDS.items()}
FIRMWARE_NAME = "StandardFirmata.ino"
UART_RX_BYTES = 63            # HardwareSerial's 64-byte ring buffer holds 63
MAX_DATA_BYTES = 64           # FirmataParser's buffer (Firmata.h MAX_DATA_BYTES)


def blink_schedule(major: int = 2, minor: int = 5) -> tuple[list[tuple[float, int]], float]:
    """``Firmata.blinkVersion()``: ((seconds from start, level of the blink pin), end).

    ``strobeBlinkPin(pin, count, 40, 210)``: ``count`` times 210 ms low then 40 ms high; 250 ms
    between the major and the minor flashes, 125 ms after them."""
    t, events = 0.0, []
    for count, pause in ((major, 0.250), (minor, 0.125)):
        for _ in range(count):
            t += 0.210
            events.append((t, 1))
            t += 0.040
            events.append((t, 0))
        t += pause
    return events, t


class FirmataEmulator(PtyEmulator):
    """A StandardFirmata board with LEDs on ``pins[arc][led]``.

    Parameters
    ----------
    pins : list of list of int
        The pin of each LED, per arc.
    board : str
        ``"uno"`` or ``"mega"``.
    boot : bool
        Start with the sketch's start-up (the version blink on pin 13, then the reports); False
        starts in the state right after it (for tests of the protocol alone).
    """

    def __init__(self, pins: list[list[int]], board: str = "uno", time_scale: float = 1.0, seed: int = 0,
                 boot: bool = True):
        super().__init__("firmata", time_scale, seed)
        self.board = FIRMATA_BOARDS[board]
        self.n_pins, self.pwm_pins, self.analog_pins = BOARDS[board]
        self.led_of = {p: (a, i) for a, arc in enumerate(pins) for i, p in enumerate(arc)}
        # the sketch's bookkeeping (what it reports) ...
        self.modes: dict[int, int] = dict.fromkeys(range(self.n_pins), MODE_INPUT)
        self.states: dict[int, int] = dict.fromkeys(range(self.n_pins), 0)
        # ... and the pins (AVR DDR bit, PORT latch, PWM duty when a timer drives the pin)
        self.output = dict.fromkeys(range(self.n_pins), False)
        self.latch = dict.fromkeys(range(self.n_pins), 0)
        self.duty: dict[int, int | None] = dict.fromkeys(range(self.n_pins), None)
        # FirmataParser state
        self._parsing_sysex = False
        self._sysex = bytearray()
        self._wait = 0
        self._multi: int | None = None
        self._channel = 0
        self._data = [0, 0]
        self.history: list[tuple[float, dict]] = []
        self._boot_events: list[tuple[float, int]] = []
        self._boot_end: float | None = None
        self._rx_pending = bytearray()
        self.rx_overrun = 0
        if boot:
            events, end = blink_schedule()
            t0 = self.now()
            self._boot_events = [(t0 + t, v) for t, v in events]
            self._boot_end = t0 + end
            self._pin_mode_output(self.board.blink_pin)          # blinkVersion: pinMode(13, OUTPUT)
        else:
            self._started()

    # ---------------------------------------------------------------- pins (Arduino core)
    def _pin_mode_output(self, p: int) -> None:
        self.output[p] = True                       # pinMode(OUTPUT): the latch is kept

    def _pin_mode_input(self, p: int) -> None:
        self.output[p] = False                      # pinMode(INPUT): driver off, pull-up off
        self.latch[p] = 0
        self.duty[p] = None

    def _digital_write(self, p: int, v: int) -> None:
        self.duty[p] = None                         # turnOffPWM
        self.latch[p] = 1 if v else 0

    def _analog_write(self, p: int, v: int) -> None:
        self._pin_mode_output(p)                    # analogWrite begins with pinMode(OUTPUT)
        if v <= 0:
            self._digital_write(p, 0)
        elif v >= 255:
            self._digital_write(p, 1)
        else:
            self.duty[p] = v

    def level(self, p: int) -> float:
        """What the pin drives, 0..1 (a PWM duty as its mean)."""
        if not self.output[p]:
            return 0.0
        if self.duty[p] is not None:
            return self.duty[p] / 255.0
        return float(self.latch[p])

    # ---------------------------------------------------------------- sketch
    def _started(self) -> None:
        """The end of ``setup()``: reports sent, ``systemResetCallback()``."""
        self.send(bytes([REPORT_VERSION, 2, 5]), "reply")
        self._firmware()
        self._system_reset()
        self._changed()

    def _system_reset(self) -> None:
        """``systemResetCallback()``: analog pins to ANALOG, every other digital pin to OUTPUT."""
        for p in range(self.n_pins):
            if p in self.analog_pins:
                self._set_pin_mode(p, MODE_ANALOG)
            elif p in self.board.digital:
                self._set_pin_mode(p, MODE_OUTPUT)

    def _set_pin_mode(self, p: int, mode: int) -> None:
        """``setPinModeCallback(pin, mode)`` for the modes a LED board meets."""
        if p >= self.n_pins:
            return
        self.states[p] = 0                          # Firmata.setPinState(pin, 0), whatever follows
        if p not in self.board.digital:
            return
        if mode == MODE_ANALOG and p in self.analog_pins or mode == MODE_INPUT:
            self._pin_mode_input(p)
            self.modes[p] = mode
        elif mode == MODE_OUTPUT:
            if self.modes[p] == MODE_PWM:
                self._digital_write(p, 0)           # "Disable PWM if pin mode was previously set to PWM"
            self._pin_mode_output(p)
            self.modes[p] = MODE_OUTPUT
        elif mode == MODE_PWM and p in self.pwm_pins:
            self._pin_mode_output(p)
            self._analog_write(p, 0)
            self.modes[p] = MODE_PWM
        elif mode not in KNOWN_MODES:
            self.send(bytes([START_SYSEX, STRING_DATA]) + b"".join(bytes([c & 0x7F, c >> 7]) for c in b"Unknown pin mode")
                      + bytes([END_SYSEX]), "reply")

    def _firmware(self):
        name = b"".join(bytes([c & 0x7F, c >> 7]) for c in FIRMWARE_NAME.encode())
        self.send(bytes([START_SYSEX, REPORT_FIRMWARE, 2, 5]) + name + bytes([END_SYSEX]), "reply")

    def caps(self, pin: int) -> dict[int, int]:
        if pin not in self.board.digital:
            return {}                                  # 0, 1: the serial port
        c = {MODE_INPUT: 1, MODE_OUTPUT: 1}
        if pin in self.pwm_pins:
            c[MODE_PWM] = 8
        if pin in self.analog_pins:
            c[MODE_ANALOG] = 10
        return c

    # ---------------------------------------------------------------- for tests and the sim camera
    def lit(self) -> dict[tuple[int, int], float]:
        """LEDs physically on now: {(arc, led): level 0..1}."""
        with self.lock:
            self._boot_tick()
            return self._lit()

    def _lit(self):
        return {key: v for p, key in self.led_of.items() if (v := self.level(p)) > 0}

    def reported(self, pin: int) -> tuple[int, int]:
        """(mode, state) the sketch would answer to a pin state query of ``pin``."""
        with self.lock:
            return self.modes.get(pin, MODE_INPUT), self.states.get(pin, 0)

    @property
    def booting(self) -> bool:
        with self.lock:
            self._boot_tick()
            return self._boot_end is not None

    def _changed(self, at: float | None = None):
        """Record the lit pins if they changed, at emulated time ``at`` (default now)."""
        lit = self._lit()
        if not self.history or self.history[-1][1] != lit:
            self.history.append((self.now() if at is None else at, lit))

    def _boot_tick(self) -> None:
        now = self.now()
        while self._boot_events and self._boot_events[0][0] <= now:
            t, v = self._boot_events.pop(0)
            self._digital_write(self.board.blink_pin, v)
            # at the blink's own time: the sketch's delay() loop wrote the pin then, however late
            # this thread (on a loaded host) catches up with the emulated clock
            self._changed(t)
        if self._boot_end is not None and now >= self._boot_end:
            self._boot_end = None
            self._started()
            pending, self._rx_pending = bytes(self._rx_pending), bytearray()
            self._parse(pending)

    def on_tick(self) -> None:
        self._boot_tick()

    # ---------------------------------------------------------------- protocol
    def on_bytes(self, data: bytes) -> None:
        self._boot_tick()
        if self._boot_end is not None:             # in setup(): the UART buffers, the sketch is busy
            room = UART_RX_BYTES - len(self._rx_pending)
            self._rx_pending += data[:max(room, 0)]
            self.rx_overrun += max(len(data) - max(room, 0), 0)
            return
        self._parse(data)

    def _parse(self, data: bytes) -> None:
        """``FirmataParser::parse``, byte by byte."""
        for b in data:
            if self._parsing_sysex:
                if b == END_SYSEX:
                    self._parsing_sysex = False
                    body, self._sysex = bytes(self._sysex), bytearray()
                    if not self.lost_message():
                        self._sysex_message(body)
                elif len(self._sysex) < MAX_DATA_BYTES:
                    self._sysex.append(b)
            elif self._wait > 0 and b < 0x80:
                self._wait -= 1
                self._data[self._wait] = b             # bufferDataAtPosition(inputData, waitForData)
                if self._wait == 0 and self._multi is not None:
                    cmd, self._multi = self._multi, None
                    if not self.lost_message():
                        self._fixed(cmd, self._channel, (self._data[0] << 7) + self._data[1],
                                    self._data[1], self._data[0])
            else:
                command = b & 0xF0 if b < 0xF0 else b
                if b < 0xF0:
                    self._channel = b & 0x0F
                if command in (ANALOG_MESSAGE, DIGITAL_MESSAGE, SET_PIN_MODE, SET_DIGITAL_PIN_VALUE):
                    self._wait, self._multi = 2, command
                elif command in (REPORT_ANALOG, REPORT_DIGITAL):
                    self._wait, self._multi = 1, command
                elif command == START_SYSEX:
                    self._parsing_sysex, self._sysex = True, bytearray()
                elif command == SYSTEM_RESET:
                    # FirmataParser::systemReset: the parser's state too, then the sketch's callback
                    self._wait, self._multi, self._parsing_sysex = 0, None, False
                    if not self.lost_message():
                        self._system_reset()
                        self._changed()
                elif command == REPORT_VERSION:
                    if not self.lost_message():
                        self.send(bytes([REPORT_VERSION, 2, 5]), "reply")

    def _fixed(self, cmd: int, channel: int, value: int, first: int, second: int) -> None:
        if cmd == DIGITAL_MESSAGE:
            self._digital_port(channel, value)
        elif cmd == ANALOG_MESSAGE:
            self._pwm(channel, value)
        elif cmd == SET_PIN_MODE:
            self._set_pin_mode(first, second)
        elif cmd == SET_DIGITAL_PIN_VALUE:
            if first < self.n_pins and first in self.board.digital and self.modes[first] == MODE_OUTPUT:
                self.states[first] = second
                self._digital_write(first, second)
        self._changed()

    def _digital_port(self, port: int, value: int) -> None:
        """``digitalWriteCallback``: the OUTPUT pins of the port get the bits of (byte)value."""
        for k in range(8):
            p = port * 8 + k
            if p >= self.n_pins or p not in self.board.digital:
                continue
            if self.modes[p] in (MODE_OUTPUT, MODE_INPUT):
                bit = (value >> k) & 1
                if self.modes[p] == MODE_OUTPUT:
                    self.latch[p] = bit                  # writePort: PORTx bits of the output pins
                self.states[p] = bit

    def _pwm(self, pin: int, value: int) -> None:
        if pin < self.n_pins and self.modes[pin] == MODE_PWM:
            self._analog_write(pin, value)
            self.states[pin] = value

    def _sysex_message(self, body: bytes):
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
        elif cmd == PIN_STATE_QUERY and data:
            p = data[0]
            out = bytearray([START_SYSEX, PIN_STATE_RESPONSE, p])
            if p < self.n_pins:
                st = self.states[p]
                out += bytes([self.modes[p], st & 0x7F])
                if st & 0xFF80:
                    out.append((st >> 7) & 0x7F)
                if st & 0xC000:
                    out.append((st >> 14) & 0x7F)
            out.append(END_SYSEX)
            self.send(bytes(out), "reply")
        elif cmd == EXTENDED_ANALOG and len(data) >= 2:
            self._pwm(data[0], sum(b << (7 * k) for k, b in enumerate(data[1:])))
            self._changed()
