"""A GRBL 1.1 emulator on a pty: the byte protocol of a real controller, trapezoidal motion.

Implemented: the startup banner (``Grbl 1.1h ['$' for help]``), the power-up alarm lock when
homing is enabled, real-time bytes (``?`` status, ``!`` feed hold, ``~`` resume, 0x18 soft reset),
``$X``, ``$H``, ``$$``, ``$N=V``, ``$I``, ``G90``/``G91``/``G21``, ``G0``/``G1`` with axis words and
``F`` (mm/min), ``ok`` / ``error:N`` replies, ``ALARM:N`` pushes and ``[MSG:...]`` lines, the
80-character line limit and soft limits (``ALARM:2``, motion not executed).

Motion: one linear move at a time from a queue, along a trapezoidal profile in path length with
speed ``min(F, axis max rates)`` and acceleration the smallest of the moving axes'. A feed hold
decelerates at that acceleration (``Hold:1`` then ``Hold:0``), ``~`` resumes from rest.

Faults: :meth:`stall` (an axis stops advancing and the move never ends, state stays ``Run``),
:meth:`alarm` (push ``ALARM:N``, halt), :meth:`disconnect` mid-move, and the base class's
garbled / dropped / muted output (kinds ``"status"``, ``"reply"``, ``"banner"``).
"""

from __future__ import annotations

import re

import numpy as np
from btfrig.rig.config import GantryConfig
from btfrig.rig.motion import Trapezoid
from btfrig.sim.emulators.base import PtyEmulator

AXES = "XYZ"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


class GrblEmulator(PtyEmulator):
    """Emulated GRBL 1.1 controller for the axes of a :class:`~rig.config.GantryConfig`."""

    def __init__(self, cfg: GantryConfig, time_scale: float = 1.0, seed: int = 0, homing_enabled: bool = True):
        super().__init__("grbl", time_scale, seed)
        self.cfg = cfg
        self.axes = {a.letter: a for a in cfg.axes}
        self.pos = np.zeros(3)
        # the machine powers up somewhere: not at home
        for a in cfg.axes:
            self.pos[AXES.index(a.letter)] = a.home + 0.25 * (a.max - a.home)
        self.settings = {20: 1, 21: 0, 22: 1 if homing_enabled else 0}
        for a in cfg.axes:
            i = AXES.index(a.letter)
            self.settings[110 + i] = a.max_velocity * 60.0
            self.settings[120 + i] = a.acceleration
            self.settings[130 + i] = a.max - a.min
        self.state = "Alarm" if self.settings[22] else "Idle"
        self.queue: list[tuple[np.ndarray, float]] = []   # (target, feed mm/s)
        self.seg = None      # (start, unit, profile, t0, target)
        self.hold = None     # (start, unit, v0, a, t0, target)
        self.stalled: set[str] = set()
        self.homing_until = None
        self.absolute = True
        self.feed = 0.0
        self._line = bytearray()
        self.moves_done: list[dict] = []    # for timing checks: {target, t_start, t_end, profile}
        self._banner()

    # ---------------------------------------------------------------- api for tests and sim camera
    def position(self) -> dict[str, float]:
        """Machine position of every configured axis, by joint name (thread-safe)."""
        with self.lock:
            self._advance()
            return {a.joint: float(self.pos[AXES.index(a.letter)]) for a in self.cfg.axes}

    def stall(self, letter: str) -> None:
        """From now on axis ``letter`` does not advance; a move needing it never completes."""
        with self.lock:
            self._advance()
            self.stalled.add(letter)

    def alarm(self, code: int = 1) -> None:
        """Push ``ALARM:code`` (1 = hard limit) and halt at once, as a limit switch would."""
        with self.lock:
            self._advance()
            self.seg = self.hold = None
            self.queue.clear()
            self.state = "Alarm"
            self.send(f"ALARM:{code}\r\n".encode(), "alarm")

    # ---------------------------------------------------------------- protocol
    def _banner(self):
        self.send(b"\r\nGrbl 1.1h ['$' for help]\r\n", "banner")
        if self.state == "Alarm":
            self.send(b"[MSG:'$H'|'$X' to unlock]\r\n", "banner")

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
        msg = f"<{self.state}|MPos:{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}|FS:{fs:.0f},0>\r\n"
        self.send(msg.encode(), "status")

    def _reset(self):
        self._advance()
        moving = self.seg is not None or self.hold is not None or self.state in ("Run", "Home")
        self.seg = self.hold = None
        self.queue.clear()
        self.homing_until = None
        self._line.clear()
        if moving:
            self.state = "Alarm"
            self.send(b"ALARM:3\r\n", "alarm")
        elif self.state != "Alarm":
            self.state = "Idle"
        self._banner()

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
        elif self.state == "Run":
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
        if self.state == "Home":
            return self._error(9)
        words = _WORD.findall(up)
        if "".join(l + v for l, v in words) != up:
            return self._error(2 if re.search(r"[A-Z]$|[A-Z][^-+.\d]", up) else 1)
        target = self._queued_end().copy()
        motion = None
        has_axis = False
        for letter, val in words:
            v = float(val)
            if letter == "G":
                g = int(v) if v == int(v) else v
                if g in (0, 1):
                    motion = g
                elif g == 90:
                    self.absolute = True
                elif g == 91:
                    self.absolute = False
                elif g in (21, 17, 94):
                    pass
                else:
                    return self._error(20)
            elif letter == "F":
                if v <= 0:
                    return self._error(4)
                self.feed = v
            elif letter in AXES:
                i = AXES.index(letter)
                target[i] = v if self.absolute else target[i] + v
                has_axis = True
            elif letter == "M" and int(v) in (2, 30):
                pass
            else:
                return self._error(20)
        if has_axis:
            if motion is None:
                motion = 0
            if motion == 1 and self.feed <= 0:
                return self._error(22)
            if self.settings[20]:
                for letter, a in self.axes.items():
                    i = AXES.index(letter)
                    if not (a.min - 1e-6 <= target[i] <= a.max + 1e-6):
                        self.seg = self.hold = None
                        self.queue.clear()
                        self.state = "Alarm"
                        self.send(b"ALARM:2\r\n", "alarm")
                        return self._reply("ok")  # GRBL: alarm pushed, the line itself is consumed
            rate = (self.feed if motion == 1 else float("inf")) / 60.0
            self.queue.append((target, rate))
            if self.state == "Idle":
                self.state = "Run"
                self._next_move()
        self._reply("ok")

    def _dollar(self, up: str):
        if up == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._reply("[MSG:Caution: Unlocked]")
            return self._reply("ok")
        if up == "$H":
            if not self.settings[22]:
                return self._error(5)
            if self.state not in ("Idle", "Alarm"):
                return self._error(8)
            self.state = "Home"
            dist = max((abs(self.pos[AXES.index(l)] - a.home) for l, a in self.axes.items()), default=0.0)
            rate = min(a.max_velocity for a in self.axes.values()) / 2.0
            self.homing_until = self.now() + 0.5 + dist / rate
            return  # ok comes when homing ends
        if up == "$$":
            for k in sorted(self.settings):
                self._reply(f"${k}={self.settings[k]:g}")
            return self._reply("ok")
        if up == "$I":
            self._reply("[VER:1.1h.20190825:btfrig-emulator]")
            self._reply("[OPT:V,15,128]")
            return self._reply("ok")
        m = re.fullmatch(r"\$(\d+)=([-+]?\d+\.?\d*)", up)
        if m:
            if self.state != "Idle" and self.state != "Alarm":
                return self._error(8)
            self.settings[int(m.group(1))] = float(m.group(2))
            return self._reply("ok")
        return self._error(3)

    # ---------------------------------------------------------------- motion
    _last_feed = float("inf")

    def _queued_end(self) -> np.ndarray:
        if self.queue:
            return self.queue[-1][0]
        if self.seg is not None:
            return self.seg[4]
        if self.hold is not None:
            return self.hold[5]
        return self.pos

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
        self.seg = (self.pos.copy(), unit, prof, t0, target.copy())
        self.moves_done.append({"target": target.copy(), "t_start": t0, "t_end": None, "profile": prof})

    def _advance(self):
        now = self.now()
        if self.state == "Home" and self.homing_until is not None and now >= self.homing_until:
            for l, a in self.axes.items():
                self.pos[AXES.index(l)] = a.home
            self.homing_until = None
            self.state = "Idle"
            self._reply("ok")
        if self.hold is not None:
            here, unit, v0, a, t0, target = self.hold
            t = min(now - t0, v0 / a)
            self.pos = here + unit * (v0 * t - 0.5 * a * t * t)
            if now - t0 >= v0 / a and self.state == "Hold:1":
                self.state = "Hold:0"
            return
        while self.seg is not None:
            start, unit, prof, t0, target = self.seg
            t = now - t0
            new = start + unit * prof.position(t)
            for l in self.stalled:
                i = AXES.index(l)
                new[i] = self.pos[i]
            self.pos = new
            if t >= prof.duration and not self.stalled:
                self.pos = target.copy()
                self.moves_done[-1]["t_end"] = t0 + prof.duration
                self.seg = None
                self._next_move()
                if self.seg is None:
                    self.state = "Idle"
            else:
                break

    def on_tick(self):
        self._advance()
