"""DeviceRig: the RigBackend of a rig built from GRBL, DYNAMIXEL and light-controller devices.

Composes :class:`~rig.kinematics.Kinematics` (directions <-> joint targets) with the drivers
(:class:`~rig.grbl.GrblGantry`, :class:`~rig.dynamixel.DxlServo` on a :class:`~rig.dynamixel.DxlBus`,
:class:`~rig.lights.LightController`) and a camera object passed in (anything with
``capture(exposure_s, path) -> RawFrame``: the simulated DNG camera, :class:`~rig.gphoto.GphotoCamera`).
The same class runs the real rig and the emulated one; only the port paths differ.

Safety (the one guard, :class:`rig.session.SafetyGuard`): every method that moves or switches
light calls :meth:`DeviceRig.make_safe` on any exception, including KeyboardInterrupt, before
re-raising; ``make_safe`` (lights off, gantry feed hold, servos hold) is idempotent, reaches every
device and never raises; the context manager and :meth:`close` call it too, and a session
(:func:`rig.session.rig_session`) calls it on every way out. Targets are checked against every joint's limits before any device is sent anything.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Callable

from btfrig.rig.base import RawFrame, ReadyFrame
from btfrig.rig.config import RigConfig
from btfrig.rig.dynamixel import ADDR_TORQUE_ENABLE, DxlBus, DxlServo
from btfrig.rig.errors import Aborted, DeviceError, UnreachableError
from btfrig.rig.grbl import GrblGantry
from btfrig.rig.kinematics import Kinematics, Led, Pose
from btfrig.rig.firmata import FirmataLights
from btfrig.rig.lights import LightController
from btfrig.rig.manual import ManualJoints
from btfrig.rig.session import SafetyGuard

from btfrig.core.directions import Direction


def make_light_controller(cfg, port: str | None = None):
    """The light driver for ``cfg.protocol`` (a LightControllerConfig): :class:`LightController`
    (btfrig's line protocol) or :class:`rig.firmata.FirmataLights` (StandardFirmata)."""
    return (FirmataLights if cfg.protocol == "firmata" else LightController)(cfg, port)


def exit_on_sigterm() -> None:
    """Turn SIGTERM (systemd stopping a scheduled scan, ``kill``) into SystemExit in the main thread.

    Python's default SIGTERM action kills the process without unwinding, so no ``finally`` and
    no ``make_safe`` would run; with this, DeviceRig's context manager switches the lights off
    and stops motion as on Ctrl-C. (The light controller's watchdog is the last line of defence.)
    """
    def handler(signum, frame):
        raise SystemExit(128 + signum)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


def _join_worker(t: threading.Thread, cancelled: threading.Event, done: threading.Event) -> None:
    """Wait for a worker thread to end (``done``: set by the worker as it ends), also one whose
    ``start()`` an interrupt cut short: such a thread may run without being marked started yet
    (``join`` refuses it); ``cancelled`` then tells it to return at once (if it looked before, the
    caller's make_safe has stopped its device, and the device refuses to start: ``Aborted``).
    ``done`` and not ``join`` alone: a join that an interrupt cut short marks the thread stopped
    while it still runs (CPython 3.12 ``_wait_for_tstate_lock``), and a second join returns at once."""
    try:
        t.join()
    except RuntimeError:          # start() interrupted: the thread never runs, or returns at once
        cancelled.set()
        return
    done.wait()


class DeviceRig(SafetyGuard):
    """A rig of real (or emulated) devices implementing :class:`rig.base.RigBackend`.

    Parameters
    ----------
    cfg : RigConfig
        Ports must be device paths (for ``"sim"`` ports, pass the config returned by
        :func:`sim.emulators.start_emulators`, whose ports are the emulators' ptys).
    camera : btfrig.rig.camera.Camera, optional
        ``connect()``, ``capture(exposure_s, path) -> RawFrame`` and ``close()``.
    move_timeout_s : float, optional
        Override of every move's timeout (default: 1.5 x the trapezoid time + margin).
    settle_wait : callable, optional
        ``settle_wait(seconds)`` is how every driver waits for its joints to settle after a move
        (default ``time.sleep``). A real rig passes :class:`rig.motion.WallClock` (the same waits;
        knowing the clock, the drivers poll sparsely until a move is nearly over), an emulated rig
        the emulators' clock
        (:class:`sim.emulators.base.CompressedWaits`), which runs the wait ``time_scale`` times
        faster and remembers it, so the simulated camera can tell how long the rig waited.
    """

    def __init__(self, cfg: RigConfig, camera=None, move_timeout_s: float | None = None,
                 settle_wait: Callable[[float], None] | None = None, operator=None):
        for section in ("gantry", "servos"):
            sec = getattr(cfg, section)
            if sec is not None and sec.port == "sim":
                raise ValueError(f"{section}.port is 'sim': start the emulators first (sim.emulators.start_emulators)")
        if cfg.light_controller.port == "sim":
            raise ValueError("light_controller.port is 'sim': start the emulators first")
        self.cfg = cfg
        self.kin = Kinematics(cfg)
        self.camera = camera
        self.move_timeout_s = move_timeout_s
        self.gantry = GrblGantry(cfg.gantry) if cfg.gantry else None
        self.bus = DxlBus(cfg.servos) if cfg.servos else None
        self.servos = {s.joint: DxlServo(self.bus, s) for s in cfg.servos.servos} if cfg.servos else {}
        self.lights = make_light_controller(cfg.light_controller)
        # the joints a person sets (driver "manual"): prompts of the capture engine (rig.manual);
        # ``operator``: what else is at them (a reading, the simulated operator: rig.manual.Hands)
        self.manual = ManualJoints(cfg.name, [j for j in self.kin.nominal.joints if j.manual], operator)
        self.settle_wait = settle_wait or time.sleep
        for drv in ([self.gantry] if self.gantry else []) + list(self.servos.values()):
            drv.settle_wait = self.settle_wait
        self.joints: dict[str, float] = {}
        self.commanded: dict[str, float] = {}   # last target each joint reached (what it holds)
        self.last_pose: Pose | None = None
        self.found: dict[str, str] = {}
        self._connected = False

    # ---------------------------------------------------------------- safety (rig.session.SafetyGuard)
    def _before_safe(self) -> None:
        self.commanded = {}
        self.joints = {}                        # where the joints stopped is read again when needed

    def _safe_actions(self):
        """Lights off, gantry feed hold, servos hold position (make_safe: idempotent, never raises)."""
        out = [self.lights.safe_off]
        if self.gantry is not None:
            out.append(self.gantry.stop)
        if self.bus is not None and self.bus.ph is not None:
            out += [s.hold for s in self.servos.values()]
        return out

    def _join_safely(self, t: threading.Thread, cancelled: threading.Event, done: threading.Event) -> None:
        """Join a device's worker thread; an interrupt that lands while waiting for it (the
        caller's own work done first) makes the rig safe, which ends the worker's wait or stops
        its device before it starts, and the worker is still joined before the interrupt goes on."""
        try:
            _join_worker(t, cancelled, done)
        except BaseException:
            self.make_safe()
            _join_worker(t, cancelled, done)
            raise

    # ---------------------------------------------------------------- lifecycle
    def connect(self, recover: bool = False) -> dict[str, str]:
        """Open and identify every device, checking the controllers' settings against the
        config; returns what was found (device -> description). With ``recover``, servos in
        hardware error are rebooted (then :meth:`home` them)."""
        return self._guard(self._connect, recover)

    def _connect(self, recover: bool = False):
        found = {}
        ident = self.lights.connect()
        found["light_controller"] = f"{ident} on {self.lights.port}"
        self.lights.off()
        if self.gantry is not None:
            v = self.gantry.connect()
            found["gantry"] = f"GRBL {v} on {self.gantry.port}, axes " + ", ".join(
                f"{a.letter}={a.joint}" for a in self.cfg.gantry.axes) + ", settings match the config"
        if self.bus is not None:
            self.bus.open()
            for joint, s in self.servos.items():
                m = s.connect(recover=recover)
                found[f"servo {joint}"] = f"id {s.id} model {m} on {self.bus.port}, control table matches the config" + (
                    f"; rebooted to clear {', '.join(s.recovered)}" if s.recovered else "")
        if self.camera is not None:
            found["camera"] = str(self.camera.connect())
        self.found = found
        self._connected = True
        return found

    def home(self) -> dict[str, float]:
        """Home the gantry ($H) and bring every servo to its home angle, concurrently."""
        return self._guard(self._home)

    def _home(self):
        targets = {n: s.spec.home for n, s in self.servos.items()}
        err: list[BaseException] = []
        cancelled, done = threading.Event(), threading.Event()

        def gantry_home():
            try:
                if cancelled.is_set():
                    return
                # the stop is cleared here, in the caller's thread, not by the worker: a make_safe
                # that runs while the worker starts (an interrupt in the caller) stays in force, and
                # the worker neither starts the homing cycle nor the move after it (rig.grbl: Aborted)
                self.gantry.home(clear_stop=False)
                self.gantry.move_to({a.joint: a.home for a in self.cfg.gantry.axes}, self.move_timeout_s)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                err.append(exc)
            finally:
                done.set()

        t = threading.Thread(target=gantry_home, name="gantry-home") if self.gantry else None
        if t:
            self.gantry.clear_stop()
        try:
            if t:
                t.start()        # inside the try: an interrupt that lands in start() still joins
            self._servo_moves(targets)
        except BaseException:
            self.make_safe()
            raise
        finally:
            if t:
                self._join_safely(t, cancelled, done)
        if err:
            raise err[0]
        self.commanded = {**targets, **({a.joint: a.home for a in self.cfg.gantry.axes} if self.gantry else {})}
        return self.positions()

    def perform(self, prompt):
        """A prompt the rig does itself: a manual joint's setting by what is at the joint (the
        simulated operator), anything else by its camera's ``perform`` (the simulated camera
        confirms what its scene holds); None: a person must (:mod:`btfrig.rig.operator`)."""
        if prompt.kind == "manual_joint" and prompt.joint in self.manual.joints:
            return self.manual.perform(prompt)
        fn = getattr(self.camera, "perform", None)
        return fn(prompt) if fn is not None else None

    def confirm_manual(self, prompt, conf) -> str | None:
        """A manual joint's setting confirmed (``conf``) for ``prompt``: checked against the joint's
        reading where it has one (None: recorded; else what was read, and nothing recorded)."""
        problem = self.manual.confirm(prompt, conf)
        if problem is None and self.joints:
            self.joints.update(self.manual.positions())
        return problem

    def probe(self, recover: bool = False) -> list[tuple[str, str, str | None]]:
        """Every device opened and identified on its own, whatever the others do, then closed:
        ``(device, what was found, problem or None)`` for the light controller, the gantry, each
        servo (a bus that does not open is every servo's problem) and the camera, so that one
        look names every problem at once (``btfrig devices``). Nothing moves; every light is off."""
        out: list[tuple[str, str, str | None]] = []

        def one(name: str, open_fn, close_fn) -> None:
            try:
                out.append((name, str(open_fn()), None))
            except (DeviceError, OSError) as exc:
                out.append((name, "", str(exc)))
            finally:
                try:
                    close_fn()
                except Exception:  # noqa: BLE001 - closing what did not open
                    pass

        def lights():
            ident = self.lights.connect()
            self.lights.off()
            return f"{ident} on {self.lights.port}"

        one("light_controller", lights, self.lights.close)
        if self.gantry is not None:
            one("gantry", lambda: f"GRBL {self.gantry.connect()} on {self.gantry.port}, settings match the config",
                self.gantry.close)
        if self.bus is not None:
            try:
                self.bus.open()
            except (DeviceError, OSError) as exc:
                out += [(f"servo {j}", "", str(exc)) for j in self.servos]
            else:
                for joint, sv in self.servos.items():
                    one(f"servo {joint}", lambda sv=sv: f"id {sv.id} model {sv.connect(recover=recover)} on "
                        f"{self.bus.port}, control table matches the config"
                        + (f"; rebooted to clear {', '.join(sv.recovered)}" if sv.recovered else ""), lambda: None)
                self.bus.close()
        if self.camera is not None:
            one("camera", self.camera.connect, self.camera.close)
        return out

    def set_speed(self, speed: float) -> None:
        """Every later move at ``speed`` (0 < speed <= 1) of the joints' max_velocity (a dry run at
        reduced speed): the gantry's feed words, the servos' Profile Velocity. The controllers'
        stored settings and the accelerations are not changed."""
        if not 0 < speed <= 1:
            raise ValueError(f"speed {speed} is not in (0, 1]")
        if self.gantry is not None:
            self.gantry.speed = float(speed)
        for s in self.servos.values():
            self._guard(s.set_speed, speed)

    def position_lost(self) -> list[str]:
        """Why a device no longer knows where it is (empty: every joint holds its position): the
        gantry in alarm (a hard limit, a reset: GRBL's position is not to be trusted) or not
        homed, a servo with its torque off or a hardware error. A device that does not answer
        counts as lost. Asked after a pause: only then is the rig homed again."""
        out = []
        if self.gantry is not None:
            try:
                st = self.gantry.status().state
                if st == "Alarm" or st.startswith("Door") or not self.gantry.homed:
                    out.append(f"gantry: {st}" + ("" if self.gantry.homed else ", not homed"))
            except DeviceError as exc:
                out.append(f"gantry: {exc}")
        for joint, s in self.servos.items():
            try:
                err = s.hardware_error()
                torque = s._read(ADDR_TORQUE_ENABLE, 1)
                if err or not torque:
                    out.append(f"servo {joint}: " + (f"hardware error {err}" if err else "torque off"))
            except DeviceError as exc:
                out.append(f"servo {joint}: {exc}")
        return out

    def close(self) -> None:
        self.make_safe()
        self.lights.close()
        if self.gantry is not None:
            self.gantry.close()
        if self.bus is not None:
            self.bus.close()
        if self.camera is not None:
            self.camera.close()
        self._connected = False

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- motion
    def positions(self) -> dict[str, float]:
        """Every joint's present position read from the devices."""
        pos = {}
        if self.gantry is not None:
            pos.update(self.gantry.positions())
        for n, s in self.servos.items():
            pos[n] = s.position()
        pos.update(self.manual.positions())
        self.joints = pos
        return pos

    def plan(self, view: Direction, light: Direction) -> Pose:
        """Inverse kinematics from the present position (no motion)."""
        cur = self.joints or self.positions()
        return self.kin.inverse(view, light, cur)

    def move_to(self, view: Direction, light: Direction) -> dict[str, float]:
        """Move every joint for ``view`` / ``light``; returns the joint positions reached."""
        return self._guard(self._move_to, view, light)

    def _move_to(self, view, light):
        pose = self.plan(view, light)
        self._move_joints(pose.joints)
        self.last_pose = pose
        return dict(self.joints)

    def move_joints(self, targets: dict[str, float]) -> dict[str, float]:
        """Move joints to ``targets`` concurrently (gantry in a thread, servos together); every
        limit is checked before anything moves, and any failure leaves the rig safe."""
        return self._guard(self._move_joints, targets)

    def _move_joints(self, targets: dict[str, float]) -> dict[str, float]:
        # a joint already holding its target is sent nothing (it neither moves nor settles)
        targets = {j: v for j, v in targets.items() if self.commanded.get(j) != v}
        if not targets:
            # every joint holds the target it reached (and was measured at) in the last move
            return dict(self.joints) if self.joints else self.positions()
        mt = {j: v for j, v in targets.items() if j in self.manual.joints}
        gt = {j: v for j, v in targets.items() if j not in self.servos and j not in mt}
        st = {j: v for j, v in targets.items() if j in self.servos}
        # every limit checked before anything moves
        if mt:
            self.manual.check_limits(mt)
        if gt:
            if self.gantry is None:
                raise DeviceError("rig", "-", f"no device drives joints {sorted(gt)}")
            self.gantry.check_limits(gt)
        for j, v in st.items():
            self.servos[j].check_limits(v)
        if mt:
            # the manual joints first, before anything moves: a setting nobody has confirmed yet is
            # a prompt (ManualSettingNeeded, raised with every motor holding where it stood)
            self.manual.move(mt)
            self.commanded.update(mt)
        err: list[BaseException] = []
        abort = threading.Event()
        if gt:
            self.gantry.clear_stop()

        cancelled, done = threading.Event(), threading.Event()

        def gantry_move():
            try:
                if cancelled.is_set():
                    return
                self.gantry.move_to(gt, self.move_timeout_s)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                err.append(exc)
                abort.set()
            finally:
                done.set()

        t = threading.Thread(target=gantry_move, name="gantry-move") if gt else None
        try:
            if t:
                t.start()        # inside the try: an interrupt that lands in start() still joins
            self._servo_moves(st, abort)
        except BaseException as exc:
            err.append(exc)
            self.make_safe()          # stop the gantry now, not when its own wait times out
        finally:
            if t:
                self._join_safely(t, cancelled, done)
        if err:
            self.commanded = {}        # where the joints stopped is not known to be a target
            # report the cause, not the waits it aborted
            raise next((e for e in err if not isinstance(e, Aborted)), err[0])
        self.commanded.update(targets)
        return self._measure(gt, st)

    def _measure(self, moved_gantry: dict, moved_servos: dict) -> dict[str, float]:
        """The joint positions after a move: the controllers that moved are read again (after
        their settle), the others hold what was measured before."""
        if not self.joints:
            return self.positions()
        pos = dict(self.joints)
        pos.update(self.manual.positions())
        if moved_gantry:
            pos.update(self.gantry.positions())
        for n in moved_servos:
            pos[n] = self.servos[n].position()
        self.joints = pos
        return dict(pos)

    def _servo_moves(self, targets: dict[str, float], abort: threading.Event | None = None) -> None:
        started = time.monotonic()
        times = {j: self.servos[j].start_move(v) for j, v in targets.items()}
        for j, v in targets.items():
            s = self.servos[j]
            timeout = self.move_timeout_s if self.move_timeout_s is not None else \
                1.5 * times[j] + s.spec.move_timeout_margin_s
            s.wait(v, timeout, abort, expected_s=times[j], started=started)
        settle = max((self.servos[j].spec.settle_s for j in targets), default=0.0)
        if settle:
            self.settle_wait(settle)

    def directions(self, source: Led | None = None) -> tuple[Direction, Direction]:
        """(view, light) in the sample frame at the *measured* joint positions (for the journal).

        ``source`` (the LED) defaults to the LED chosen by the last move (or the first LED).
        """
        if source is None and self.last_pose is not None:
            source = self.last_pose.led
        # the positions measured at the end of the last move (the joints hold them since)
        return self.kin.forward(self.joints or self.positions(), source)

    # ---------------------------------------------------------------- light and camera
    def light_on(self, light: Direction, level: float = 1.0) -> Led:
        """Switch on (alone) the LED nearest ``light`` at the present pose."""
        return self._guard(self._light_on, light, level)

    def _light_on(self, light, level):
        cur = self.joints or self.positions()
        led, err = self.kin.nearest_led(cur, light)
        # at the measured pose the joints sit within their in-position windows of their targets:
        # the light (in the sample frame) may be that much further off than the plan's tolerance
        # (a lamp 0.05 deg from its step at the target, a DYNAMIXEL spin stage 0.09 deg off it)
        allowed = self.cfg.chain.limits.light_tolerance_deg + self.kin.positioning_slack_deg
        if err > allowed:
            raise UnreachableError(f"light (theta {light.theta_deg:.3f}, phi {light.phi_deg:.3f})",
                                   f"nearest LED (arc {led.arc}, index {led.index}) is {err:.2f} deg off at the "
                                   f"present pose (> {allowed:.2f}: the light tolerance plus the joints' in-position "
                                   "windows); move_to first")
        self.lights.solo(led.arc, led.index, level)
        return led

    def lights_off(self) -> None:
        self._guard(self.lights.off)

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        if self.camera is None:
            raise DeviceError("camera", "-", "no camera backend given to DeviceRig")
        return self._guard(self.camera.capture, exposure_s, path)

    def expose(self, exposure_s: float, path: Path):
        """Expose; the frame is fetched later (``fetch()``, in a worker) when the camera buffers
        its frames (``camera.expose``), else it is captured whole now."""
        if self.camera is None:
            raise DeviceError("camera", "-", "no camera backend given to DeviceRig")
        if hasattr(self.camera, "expose"):
            return self._guard(self.camera.expose, exposure_s, path)
        return ReadyFrame(self._guard(self.camera.capture, exposure_s, path))
