"""A GRBL 1.1 emulator on a pty: the byte protocol of a real controller, its coordinates, its
alarm sequences and its path-speed motion.

Every behaviour below is our reading of the GRBL 1.1 documents (``doc/markdown/interface.md``:
responses, push messages, status reports; ``commands.md``: ``$$``, ``$#``, ``$H``, ``$X``,
real-time commands; ``settings.md``: ``$20``-``$27``, ``$110``-``$132``; the alarm and error
tables in ``doc/csv``), checked against the 1.1h firmware run as grbl-sim where the documents
are silent (marked *seen on 1.1h*):

* Start-up: banner ``Grbl 1.1h ['$' for help]``; with homing enabled (``$22=1``) the state is
  ``Alarm`` with ``[MSG:'$H'|'$X' to unlock]``. Settings start from the 1.1h factory defaults
  (:data:`FACTORY_SETTINGS`) unless ``settings`` overrides them (a commissioned controller).
* Lines: ``ok`` / ``error:N``; G-code is locked in ``Alarm`` (``error:9``); ``$N=V`` only in
  ``Idle`` or ``Alarm`` (``error:8``), ``$20=1`` needs ``$22=1`` (``error:10``); ``$H`` needs
  ``$22=1`` (``error:5``); 80 characters per line (``error:11``).
* Coordinates: the machine position ``MPos`` is 0 at power-up wherever the axes are; ``$H``
  seeks the switch (``$23`` bit clear: towards +), pulls off ``$27`` and sets ``MPos`` to
  ``-$27`` (or ``-$13x + $27`` with the bit set), so the machine range is ``[-$13x, 0]`` (*seen
  on 1.1h*). Work coordinates ``WPos = MPos - G54``; ``G10 L2 Pn`` sets the offset, ``G10 L20
  Pn`` sets it so that the present position gets the given value; ``$#`` reports them; the
  status report carries ``|WCO:`` every 10th report and after a change.
* Soft limits (``$20=1``): a target outside ``[-$13x, 0]`` is not executed: ``ALARM:2`` and
  ``[MSG:Reset to continue]``; everything but status reports waits for a soft reset, after which
  the line's ``ok`` and the banner follow. The check lets the range's ends through, 0 included
  (limits.c ``limits_soft_check``: ``target > 0 || target < -max_travel``).
* Hard limits (``$21=1``): each axis's limit switches sit at the config's ``limit_switches``
  (default the joint range's ends); machine 0 is the homing switch's trip point (homing locates
  it, then pulls off ``$27``: limits.c ``limits_go_home``). A change of a limit pin (a switch
  pressed *or* released: the default build has no ``HARD_LIMIT_FORCE_STATE_CHECK``), outside
  the Alarm state and outside homing, is ``ISR(LIMIT_INT_vect)``: ``mc_reset()`` and
  ``EXEC_ALARM_HARD_LIMIT``: the axes stop where the pin changed, ``ALARM:1`` and
  ``[MSG:Reset to continue]``, as for ALARM:2 (:meth:`alarm` injects the same by hand). So a
  move to a switch's trip point (a range's end when the switches are at the ends) trips it.
* Motion: one straight block at a time from a queue, a trapezoid in path length with path speed
  ``min(F, min_i $11i/|u_i|)`` and acceleration ``min_i $12i/|u_i|`` (the feed applies to the
  path: *seen on 1.1h*, 100 mm on X and Y at F6000 takes 1.77 s). A block's ``ok`` comes when it
  is queued; motion starts ``start_delay_s`` later, so a ``?`` right after the ``ok`` reports the
  previous ``Idle`` (*seen on 1.1h*). ``G4 P<s>`` waits until the queue is empty and then dwells:
  its ``ok`` marks the end of motion; lines sent meanwhile wait in the receive buffer.
* Feed hold ``!`` decelerates at the path acceleration (``Hold:1``, then ``Hold:0``); ``~``
  resumes. Soft reset 0x18 flushes everything: reset while moving or decelerating (``Run``,
  ``Jog``, ``Hold:1``) pushes ``ALARM:3``, while homing ``ALARM:6``; a completed hold (``Hold:0``)
  raises no alarm and leaves the position valid (*seen on 1.1h*). A line that was executing when
  the controller reset (a ``G4``, ``$H``) still gets its ``ok``, then the banner follows.
* Homing failure (:meth:`fail_homing`, or a homing direction that points away from the switch):
  ``ALARM:9``, then ``ok`` and the banner (the controller resets itself: *seen on 1.1h*).

* ``M8`` / ``M9`` (alone on a line): the flood-coolant pin on / off, after the motion queue has
  drained (gcode.c ``coolant_sync`` -> ``protocol_buffer_synchronize()``), the ``ok`` after the
  pin; a reset or an alarm turns it off (motion_control.c ``mc_reset``: ``coolant_stop()``).
  ``output_observers`` hear every edge (a camera's trigger line wired to the pin: sim/pylon.py).
  Other M words (spindle, program flow) are not emulated: ``error:20``.

Faults: :meth:`stall` (an axis stops advancing and the move never ends, state stays ``Run``),
:meth:`alarm`, :meth:`fail_homing`, :meth:`disconnect` mid-move, and the base class's garbled /
dropped / muted output (kinds ``"status"``, ``"reply"``, ``"banner"``, ``"alarm"``).
"""

from __future__ import annotations

import re
from collections import deque

import numpy as np
from btfrig.rig.config import GantryConfig
from btfrig.rig.motion import Trapezoid
from btfrig.sim.emulators.base import PtyEmulator

AXES = "XYZ"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")

#: GRBL 1.1h factory settings (defaults.h, DEFAULTS_GENERIC; settings.md).
FACTORY_SETTINGS: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
    100: 250.0, 101: 250.0, 102: 250.0, 110: 500.0, 111: 500.0, 112: 500.0,
    120: 10.0, 121: 10.0, 122: 10.0, 130: 200.0, 131: 200.0, 132: 200.0,
}
_INTEGER = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
CRITICAL_ALARMS = {1, 2}
HOMING_SEARCH_SCALAR = 1.5      # GRBL searches 1.5 x max travel for the switch (config.h)


def commissioned_settings(cfg: GantryConfig) -> dict[int, float]:
    """The ``$$`` of a controller set up for ``cfg``: the factory values with every setting the
    config determines (:func:`rig.grbl.expected_settings`) written, as ``--apply-settings`` would."""
    from btfrig.rig.grbl import expected_settings

    out = dict(FACTORY_SETTINGS)
    for c in expected_settings(cfg):
        out[c.number] = c.value_to_write(out.get(c.number))
    return out


class GrblEmulator(PtyEmulator):
    """Emulated GRBL 1.1 controller for the axes of a :class:`~rig.config.GantryConfig`.

    The config gives the *physical* machine: each axis's joint range, and the end where its
    homing switch is (``home_switch``). ``settings`` are the controller's ``$$`` (factory values
    for any not given). :meth:`position` is the physical joint position (``MPos`` plus the offset
    that homing established between the machine and the mechanics).
    """

    start_delay_s = 0.002     # emulated seconds from a block's ok to the start of motion

    def __init__(self, cfg: GantryConfig, time_scale: float = 1.0, seed: int = 0,
                 settings: dict[int, float] | None = None):
        super().__init__("grbl", time_scale, seed)
        self.cfg = cfg
        self.axes = {a.letter: a for a in cfg.axes}
        self.settings = dict(FACTORY_SETTINGS)
        self.settings.update({int(k): float(v) for k, v in (settings or {}).items()})
        self.pos = np.zeros(3)                 # machine position (MPos)
        self.m2j = np.zeros(3)                 # physical joint = MPos + m2j
        for a in cfg.axes:                     # powered up somewhere near the switch, not at home
            i = AXES.index(a.letter)
            end = a.switches[1] if a.home_switch == "max" else a.switches[0]
            self.m2j[i] = end - 0.2 * (end - a.home)
        self.hard_limit_trips = 0
        self.homing_cycles = 0                 # $H cycles started (a test tells a re-home by it)
        self.offsets = {p: np.zeros(3) for p in range(1, 7)}   # G54..G59 (EEPROM)
        self.cs = 1
        self.state = "Alarm" if self.settings[22] else "Idle"
        self.queue: list[tuple[np.ndarray, float]] = []   # (machine target, path feed units/s)
        self.seg = None      # (start, unit, profile, t0, target)
        self.hold = None     # (start, unit, v0, a, t0, target)
        self.start_at: float | None = None
        self.stalled: set[str] = set()
        self.homing = None   # (t_end, success, alarm code, new machine pos, new m2j)
        self.homing_failure: int | None = None
        self.executing: str | None = None    # "sync" / "home" / "critical": a line that holds the buffer
        self.dwell_until: float | None = None
        self.dwell_s = 0.0
        self.waiting: list[str] = []         # lines received while one is executing
        self.critical = False
        self.absolute = True
        self.feed = 0.0
        self._line = bytearray()
        self._reports = 0
        #: (emulated time, state) of the latest status reports: when the driver polled, on the
        #: emulated clock (a test counts the polls after a move's end, whatever the host's load)
        self.reports: deque[tuple[float, str]] = deque(maxlen=1000)
        self._wco_changed = True
        self._last_feed = float("inf")
        self.moves_done: list[dict] = []    # for timing checks: {target, t_start, t_end, profile}
        self.outputs: dict[str, bool] = {"coolant": False}     # M8 / M9
        self.pending_output: tuple[str, bool] | None = None     # set when the executing sync completes
        self.output_observers: list = []    # callables (pin, on), called on every edge (emulator thread)
        self._banner()

    # ---------------------------------------------------------------- api for tests and sim camera
    def position(self) -> dict[str, float]:
        """Physical position of every configured axis, by joint name (thread-safe)."""
        with self.lock:
            self._advance()
            return {a.joint: float(self.pos[AXES.index(a.letter)] + self.m2j[AXES.index(a.letter)])
                    for a in self.cfg.axes}

    def machine_position(self) -> dict[str, float]:
        """``MPos`` of every configured axis, by joint name."""
        with self.lock:
            self._advance()
            return {a.joint: float(self.pos[AXES.index(a.letter)]) for a in self.cfg.axes}

    def stall(self, letter: str) -> None:
        """From now on axis ``letter`` does not advance; a move needing it never completes."""
        with self.lock:
            self._advance()
            self.stalled.add(letter)

    def alarm(self, code: int = 1) -> None:
        """Push ``ALARM:code`` and halt at once (1: a hard limit switch). Codes 1 and 2 wait for
        a soft reset (``[MSG:Reset to continue]``); any other resets the controller at once."""
        with self.lock:
            self._advance()
            self._halt()
            self.state = "Alarm"
            self.send(f"ALARM:{code}\r\n".encode(), "alarm")
            if code in CRITICAL_ALARMS:
                self._critical()
            else:
                self._reinit()

    def fail_homing(self, code: int = 9) -> None:
        """The next ``$H`` fails with ``ALARM:code`` (9: switch not found) after its search."""
        with self.lock:
            self.homing_failure = code

    # ---------------------------------------------------------------- protocol
    def _banner(self):
        self.send(b"\r\nGrbl 1.1h ['$' for help]\r\n", "banner")
        if self.state == "Alarm":
            self.send(b"[MSG:'$H'|'$X' to unlock]\r\n", "banner")

    def _halt(self):
        """Everything a reset or an alarm stops (motion_control.c ``mc_reset``: the coolant too)."""
        self.pending_output = None
        self._set_output("coolant", False)
        self.seg = self.hold = None
        self.start_at = None
        self.queue.clear()
        self.homing = None
        self.dwell_until = None

    def _critical(self):
        self.critical = True
        self.executing = self.executing or "critical"
        self.send(b"[MSG:Reset to continue]\r\n", "reply")

    def _reinit(self):
        """What GRBL does after a reset or an alarm that resets it: the executing line's ok,
        the receive buffer flushed, the banner."""
        if self.executing is not None:
            self._reply("ok")
        self.executing = None
        self.waiting.clear()
        self._line.clear()
        self.critical = False
        self.absolute = True
        self.cs = 1
        self._wco_changed = True
        self._banner()

    def on_bytes(self, data: bytes) -> None:
        for b in data:
            if b == 0x3F:          # ?
                self._status()
            elif b == 0x21:        # !
                self._feed_hold()
            elif b == 0x7E:        # ~
                self._resume()
            elif b == 0x18:        # soft reset
                self._reset()
            elif b in (0x0A, 0x0D):
                if self._line:
                    line = self._line.decode("ascii", "replace")
                    self._line.clear()
                    if self.executing is not None:
                        self.waiting.append(line)      # waits in the receive buffer
                    else:
                        self._execute(line)
            else:
                self._line.append(b)

    def _status(self):
        self._advance()
        p = self.pos
        fs = 0.0
        if self.seg is not None and self.state == "Run":
            start, unit, prof, t0, target = self.seg
            fs = prof.velocity(self.now() - t0) * 60.0
        msg = f"<{self.state}|MPos:{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}|FS:{fs:.0f},0"
        self._reports += 1
        self.reports.append((self.now(), self.state))
        if self._wco_changed or self._reports % 10 == 0:
            w = self.offsets[self.cs]
            msg += f"|WCO:{w[0]:.3f},{w[1]:.3f},{w[2]:.3f}"
            self._wco_changed = False
        self.send((msg + ">\r\n").encode(), "status")

    def _reset(self):
        self._advance()
        alarm = None
        if self.state == "Home":
            alarm = 6
        elif self.state in ("Run", "Jog", "Hold:1") or self.seg is not None:
            alarm = 3
        self._halt()
        if alarm is not None:
            self.state = "Alarm"
            self.send(f"ALARM:{alarm}\r\n".encode(), "alarm")
        elif self.state != "Alarm":
            self.state = "Idle"        # e.g. a completed hold: position kept, no alarm
        self._reinit()

    def _feed_hold(self):
        self._advance()
        if self.state == "Run" and self.seg is not None:
            start, unit, prof, t0, target = self.seg
            t = self.now() - t0
            s, v = prof.position(t), prof.velocity(t)
            here = start + unit * s
            self.pos = here
            self.hold = (here, unit, v, prof.accel, self.now(), target)
            self.seg = None
            self.state = "Hold:1" if v > 0 else "Hold:0"
        elif self.state == "Run" or (self.state == "Idle" and self.start_at is not None):
            self.start_at = None
            self.state = "Hold:0"

    def _resume(self):
        self._advance()
        if self.state.startswith("Hold"):
            if self.hold is not None:
                here, unit, v0, a, t0, target = self.hold
                self.hold = None
                self.queue.insert(0, (target, self._last_feed))
            self.state = "Run" if (self.queue or self.seg) else "Idle"
            self._next_move()

    def _reply(self, text: str):
        self.send((text + "\r\n").encode(), "reply")

    def _error(self, n: int):
        self._reply(f"error:{n}")

    def _motion_pending(self) -> bool:
        return bool(self.queue) or self.seg is not None or self.hold is not None or self.start_at is not None

    def _execute(self, line: str):
        self._advance()
        line = line.strip()
        if len(line) > 80:
            return self._error(11)
        up = line.upper().replace(" ", "")
        if up.startswith("$"):
            return self._dollar(up)
        if self.state == "Alarm":
            return self._error(9)
        words = _WORD.findall(up)
        if "".join(l + v for l, v in words) != up:
            return self._error(2 if re.search(r"[A-Z]$|[A-Z][^-+.\d]", up) else 1)
        letters = [l for l, _ in words]
        if len(set(letters) - {"G"}) != len([l for l in letters if l != "G"]):
            return self._error(25)                   # a word repeated
        if "M" in letters:
            return self._m_word(words)
        vals = {l: float(v) for l, v in words if l != "G"}
        gs = [float(v) for l, v in words if l == "G"]
        motion = None
        dwell = l_word = None
        for g in gs:
            if g in (0, 1):
                motion = int(g)
            elif g == 90:
                self.absolute = True
            elif g == 91:
                self.absolute = False
            elif g in (54, 55, 56, 57, 58, 59):
                self.cs = int(g) - 53
                self._wco_changed = True
            elif g == 4:
                dwell = True
            elif g == 10:
                l_word = True
            elif g in (21, 17, 94):
                pass
            else:
                return self._error(20)
        for letter in vals:
            if letter not in "XYZFPL":
                return self._error(20)
        if "F" in vals:
            if vals["F"] <= 0:
                return self._error(4)
            self.feed = vals["F"]
        if l_word:
            return self._g10(vals)
        if dwell:
            if "P" not in vals:
                return self._error(28)
            self.executing = "sync"
            self.dwell_s = max(vals["P"], 0.0)
            self._advance()
            return
        axis_words = {l: v for l, v in vals.items() if l in AXES}
        if axis_words:
            target = self._queued_end().copy()
            off = self.offsets[self.cs]
            for letter, v in axis_words.items():
                i = AXES.index(letter)
                target[i] = v + off[i] if self.absolute else target[i] + v
            if motion is None:
                motion = 0
            if motion == 1 and self.feed <= 0:
                return self._error(22)
            if self.settings[20]:
                for letter in self.axes:
                    i = AXES.index(letter)
                    if not (-self.settings[130 + i] - 1e-6 <= target[i] <= 1e-6):
                        self._halt()
                        self.state = "Alarm"
                        self.executing = "critical"
                        self.send(b"ALARM:2\r\n", "alarm")
                        return self._critical()         # the line's ok comes after the reset
            rate = (self.feed if motion == 1 else float("inf")) / 60.0
            self.queue.append((target, rate))
            if self.state == "Idle" and self.seg is None and self.start_at is None:
                self.start_at = self.now() + self.start_delay_s
        self._reply("ok")

    def _m_word(self, words):
        """``M8`` / ``M9`` alone on a line: the flood-coolant pin on / off. GRBL syncs first
        (gcode.c: ``coolant_sync`` -> ``protocol_buffer_synchronize()``: the queued motion
        completes, then ``coolant_set_state``), so the pin changes, and the ``ok`` comes, when the
        machine has stopped. Other M words (spindle, program flow) are not emulated: error:20."""
        if len(words) != 1 or words[0][1] not in ("8", "9"):
            return self._error(20)
        self.executing = "sync"
        self.dwell_s = 0.0
        self.pending_output = ("coolant", words[0][1] == "8")
        self._advance()

    def _set_output(self, pin: str, on: bool) -> None:
        """A pin of the controller changes: observers (a camera's trigger line wired to it, the
        simulated rig) hear the edge."""
        if self.outputs.get(pin, False) == on:
            return
        self.outputs[pin] = on
        for observer in list(self.output_observers):
            observer(pin, on)

    def _g10(self, vals: dict[str, float]):
        lv, p = vals.get("L"), vals.get("P")
        if lv not in (2, 20) or p is None or not 1 <= p <= 6 or p != int(p):
            return self._error(28 if p is None or lv is None else 29)
        off = self.offsets[int(p)]
        for letter in AXES:
            if letter in vals:
                i = AXES.index(letter)
                off[i] = vals[letter] if lv == 2 else self.pos[i] - vals[letter]
        self._wco_changed = True
        self._reply("ok")

    def _dollar(self, up: str):
        if up == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._reply("[MSG:Caution: Unlocked]")
            return self._reply("ok")
        if up == "$H":
            return self._start_homing()
        if up == "$$":
            for k in sorted(self.settings):
                v = self.settings[k]
                self._reply(f"${k}={int(v)}" if k in _INTEGER else f"${k}={v:.3f}")
            return self._reply("ok")
        if up == "$#":
            for p in range(1, 7):
                w = self.offsets[p]
                self._reply(f"[G{53 + p}:{w[0]:.3f},{w[1]:.3f},{w[2]:.3f}]")
            for name in ("G28", "G30", "G92"):
                self._reply(f"[{name}:0.000,0.000,0.000]")
            self._reply("[TLO:0.000]")
            self._reply("[PRB:0.000,0.000,0.000:0]")
            return self._reply("ok")
        if up == "$I":
            self._reply("[VER:1.1h.20190825:btfrig-emulator]")
            self._reply("[OPT:V,15,128]")
            return self._reply("ok")
        m = re.fullmatch(r"\$(\d+)=([-+]?\d+\.?\d*)", up)
        if m:
            if self.state not in ("Idle", "Alarm"):
                return self._error(8)
            n, v = int(m.group(1)), float(m.group(2))
            if n not in self.settings:
                return self._error(3)
            if v < 0:
                return self._error(4)
            if n == 20 and v and not self.settings[22]:
                return self._error(10)
            self.settings[n] = v
            return self._reply("ok")
        return self._error(3)

    # ---------------------------------------------------------------- homing
    def _start_homing(self):
        if not self.settings[22]:
            return self._error(5)
        if self.state not in ("Idle", "Alarm"):
            return self._error(8)
        self.state = "Home"
        self.homing_cycles += 1
        self.executing = "home"
        seek = self.settings[25] / 60.0
        feed = self.settings[24] / 60.0
        pull = self.settings[27]
        t = 0.0
        new_pos, new_m2j = self.pos.copy(), self.m2j.copy()
        ok, code = True, self.homing_failure
        for letter, a in self.axes.items():
            i = AXES.index(letter)
            towards_min = bool(int(self.settings[23]) >> i & 1)
            switch = a.switches[1] if a.home_switch == "max" else a.switches[0]
            here = self.pos[i] + self.m2j[i]
            search = HOMING_SEARCH_SCALAR * self.settings[130 + i]
            if towards_min != (a.home_switch == "min") or abs(switch - here) > search:
                ok, code = False, code or 9
                t = max(t, search / seek)
                continue
            t = max(t, abs(switch - here) / seek + 3.0 * pull / feed)
            new_pos[i] = -self.settings[130 + i] + pull if towards_min else -pull
            phys = switch + pull if towards_min else switch - pull
            new_m2j[i] = phys - new_pos[i]
        if code is not None:
            ok = False
        self.homing_failure = None
        self.homing = (self.now() + t, ok, code, new_pos, new_m2j)

    def _homing_done(self):
        t_end, ok, code, new_pos, new_m2j = self.homing
        self.homing = None
        if ok:
            self.pos, self.m2j = new_pos, new_m2j
            self.state = "Idle"
            self.executing = None
            self._reply("ok")
            self._run_waiting()
        else:
            self.state = "Alarm"
            self.send(f"ALARM:{code}\r\n".encode(), "alarm")
            self._reinit()

    # ---------------------------------------------------------------- motion
    def _queued_end(self) -> np.ndarray:
        if self.queue:
            return self.queue[-1][0]
        if self.seg is not None:
            return self.seg[4]
        if self.hold is not None:
            return self.hold[5]
        return self.pos

    def _run_waiting(self):
        while self.waiting and self.executing is None:
            self._execute(self.waiting.pop(0))

    def _next_move(self):
        if self.seg is not None or self.hold is not None:
            return
        if not self.queue:
            if self.state == "Run":
                self.state = "Idle"
            return
        target, rate = self.queue.pop(0)
        self._last_feed = rate
        delta = target - self.pos
        dist = float(np.linalg.norm(delta))
        moving = [l for l in self.axes if abs(delta[AXES.index(l)]) > 1e-9]
        if dist < 1e-9 or not moving:
            self.pos = target.copy()
            return self._next_move()
        unit = delta / dist
        # path speed limited so that no axis exceeds its own max rate / acceleration
        vmax = min([rate] + [self.settings[110 + AXES.index(l)] / 60.0 / abs(unit[AXES.index(l)]) for l in moving])
        acc = min(self.settings[120 + AXES.index(l)] / abs(unit[AXES.index(l)]) for l in moving)
        prof = Trapezoid(dist, vmax, acc)
        t0 = self.now()
        self.state = "Run"
        self.seg = (self.pos.copy(), unit, prof, t0, target.copy())
        self.moves_done.append({"target": target.copy(), "t_start": t0, "t_end": None, "profile": prof})

    # ---------------------------------------------------------------- limit switches
    def _pressed(self, pos: np.ndarray) -> dict[str, bool]:
        """Limit pin of each configured axis (either switch of the axis pressed) at machine ``pos``."""
        out = {}
        for letter, a in self.axes.items():
            i = AXES.index(letter)
            lo, hi = a.switches
            p = pos[i] + self.m2j[i]
            out[letter] = p >= hi - 1e-6 or p <= lo + 1e-6
        return out

    def _limit_change(self, old: np.ndarray, new: np.ndarray) -> np.ndarray | None:
        """The first point on the straight way from ``old`` to ``new`` where a limit pin changes
        (a switch is reached or left), or None. Only with $21=1, outside Alarm and homing."""
        if not int(self.settings[21]) or self.state == "Alarm" or self.homing is not None:
            return None
        before = self._pressed(old)
        if self._pressed(new) == before:
            return None
        best = None
        for letter, a in self.axes.items():
            i = AXES.index(letter)
            d = new[i] - old[i]
            if abs(d) < 1e-12:
                continue
            for sw in a.switches:
                f = (sw - self.m2j[i] - old[i]) / d          # fraction of the way where the pin flips
                if -1e-9 <= f <= 1 + 1e-9 and (best is None or f < best):
                    best = f
        f = min(max(best if best is not None else 1.0, 0.0), 1.0)
        return old + (new - old) * f

    def _hard_limit(self, where: np.ndarray) -> None:
        """ISR(LIMIT_INT_vect): mc_reset() (the axes stop at once) and EXEC_ALARM_HARD_LIMIT."""
        self.pos = where.copy()
        if self.seg is not None and self.moves_done and self.moves_done[-1]["t_end"] is None:
            self.moves_done[-1]["t_end"] = self.now()
        self.hard_limit_trips += 1
        self._halt()
        self.state = "Alarm"
        self.executing = self.executing or "critical"
        self.send(b"ALARM:1\r\n", "alarm")
        self._critical()

    def _move_to(self, new: np.ndarray) -> bool:
        """Set the machine position along a straight way; False if a limit pin changed on it
        (the machine stopped there, in ALARM:1)."""
        at = self._limit_change(self.pos, new)
        if at is not None:
            self._hard_limit(at)
            return False
        self.pos = new
        return True

    def _advance(self):
        now = self.now()
        if self.homing is not None and now >= self.homing[0]:
            self._homing_done()
        if self.start_at is not None and now >= self.start_at and self.state == "Idle":
            self.start_at = None
            self._next_move()
        if self.hold is not None:
            here, unit, v0, a, t0, target = self.hold
            t = min(now - t0, v0 / a)
            if not self._move_to(here + unit * (v0 * t - 0.5 * a * t * t)):
                return
            if now - t0 >= v0 / a and self.state == "Hold:1":
                self.state = "Hold:0"
        while self.seg is not None:
            start, unit, prof, t0, target = self.seg
            t = now - t0
            new = start + unit * prof.position(t)
            for l in self.stalled:
                i = AXES.index(l)
                new[i] = self.pos[i]
            if not self._move_to(new):
                return
            if t >= prof.duration and not self.stalled:
                if not self._move_to(target.copy()):
                    return
                self.moves_done[-1]["t_end"] = t0 + prof.duration
                self.seg = None
                self._next_move()
                if self.seg is None:
                    self.state = "Idle"
            else:
                break
        if self.executing == "sync" and not self._motion_pending() and self.state == "Idle":
            if self.dwell_until is None:
                self.dwell_until = now + self.dwell_s
            if now >= self.dwell_until:
                self.dwell_until = None
                self.executing = None
                if self.pending_output is not None:
                    pin, on = self.pending_output
                    self.pending_output = None
                    self._set_output(pin, on)
                self._reply("ok")
                self._run_waiting()

    def on_tick(self):
        self._advance()
