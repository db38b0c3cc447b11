"""DeviceRig (kinematics + all drivers) against the emulators of a whole rig on ptys."""

from pathlib import Path

import numpy as np
import pytest
from btfrig.rig.base import RigBackend
from btfrig.rig.config import load_rig_config, rig_config_from_dict
from conftest import chain_doc, joint_of
from btfrig.rig.errors import DxlHardwareError, LimitError
from btfrig.rig.hardware import DeviceRig
from btfrig.sim.emulators import start_emulators

from btfrig.core.directions import Direction, angle_between

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SCALE = 100.0        # the checks read the emulators' recorded states and instants, not the host's time
WINDOW_SCALE = 25.0  # a fault injected while a move runs: the move lasts the reaction of a loaded host
pytestmark = pytest.mark.timeout(60)


def fast_cfg(name):
    """The shipped config with settle times cut (settling is wall time, not emulated time)."""
    data = chain_doc(load_rig_config(CONFIGS / f"{'sim' if name == 'default' else name}-rig.toml"))
    for j in data["joints"]:
        j["settle_s"] = 0.01
    data["drivers"]["lights"]["reply_timeout_s"] = 0.3
    return rig_config_from_dict(data)


class FakeCamera:
    """Stands in for the lead's camera; raises a Ctrl-C mid-exposure when asked."""

    def __init__(self):
        self.interrupt = False
        self.calls = 0

    def connect(self):
        return "fake camera"

    def close(self):
        pass

    def capture(self, exposure_s, path):
        self.calls += 1
        if self.interrupt:
            raise KeyboardInterrupt
        return None


@pytest.mark.slow
@pytest.mark.parametrize("name", ["default", "bonn03", "yale03"])
def test_move_to_reaches_the_directions(name):
    cfg = fast_cfg(name)
    rng = np.random.default_rng(7)
    with start_emulators(cfg, time_scale=SCALE) as emu:
        rig = DeviceRig(emu.config, camera=FakeCamera())
        with rig:
            rig.home()
            moved = 0
            for _ in range(6):
                if moved == 3:
                    break
                view = Direction(rng.uniform(0, 60), rng.uniform(0, 360))
                light = Direction(rng.uniform(10, 60), rng.uniform(0, 360))
                try:
                    rig.plan(view, light)
                except Exception:
                    continue
                reached = rig.move_to(view, light)
                moved += 1
                v_meas, _ = rig.directions()
                assert angle_between(v_meas.unit(), view.unit()) < 0.2
                true = emu.joint_positions()
                for j, v in reached.items():
                    assert true[j] == pytest.approx(v, abs=0.1)
                # forward kinematics of the *emulated* pose gives the requested view
                led = rig.light_on(light)
                v_got, l_got = rig.kin.forward(true, led)
                assert angle_between(v_got.unit(), view.unit()) < 0.2
                assert angle_between(l_got.unit(), light.unit()) < cfg.chain.limits.light_tolerance_deg + 0.2
                assert emu.lit() == {(led.arc, led.index): 1.0}
                rig.lights_off()
                assert emu.lit() == {}
            assert moved == 3


@pytest.mark.parametrize("rig_class", ["DeviceRig", "SimulatedRig"])
def test_both_rigs_implement_every_method_of_the_protocol(rig_class):
    """RigBackend declares what the executor calls; both rigs define each of them with the same
    parameters (a structural check: a Protocol isinstance() would only look at the names)."""
    import inspect

    from btfrig.sim.rig import SimulatedRig

    cls = {"DeviceRig": DeviceRig, "SimulatedRig": SimulatedRig}[rig_class]
    declared = [n for n, v in vars(RigBackend).items() if callable(v) and not n.startswith("_")]
    assert {"move_to", "move_joints", "directions", "light_on", "capture", "make_safe"} <= set(declared)
    for name in declared:
        impl = getattr(cls, name, None)
        assert callable(impl), f"{rig_class} lacks {name}"
        want = list(inspect.signature(getattr(RigBackend, name)).parameters)
        got = list(inspect.signature(impl).parameters)
        assert got[:len(want)] == want, f"{rig_class}.{name}{got} vs RigBackend.{name}{want}"


def test_move_joints_refused_by_a_limit_leaves_the_rig_safe():
    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            rig.lights.solo(0, 3, 1.0)
            assert emu.lit()
            with pytest.raises(LimitError):
                rig.move_joints({"turntable": 9999.0})
            assert emu.lit() == {}          # move_joints goes through the make-safe guard


def test_limits_checked_before_anything_moves():
    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            n_g = len(emu.grbl.rx_log)
            before = emu.joint_positions()
            with pytest.raises(LimitError, match="turntable"):
                rig.move_joints({"camera": 100.0, "turntable": 9999.0})
            # no motion command went out: the gantry saw only the make-safe feed hold and status
            # polls, and no joint moved
            assert set(bytes(emu.grbl.rx_log[n_g:])) <= set(b"!?")
            after = emu.joint_positions()
            assert all(after[j] == pytest.approx(before[j], abs=1e-6) for j in before)


def test_fault_mid_move_leaves_rig_safe():
    # the camera rail at half speed: the driver has the time of a loaded host to see the fault
    data = chain_doc(fast_cfg("default"))
    joint_of(data, "camera")["speed"] = 50.0
    cfg = rig_config_from_dict(data)
    with start_emulators(cfg, time_scale=WINDOW_SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            rig.move_to(Direction(30.0, 0.0), Direction(45.0, 90.0))
            rig.light_on(Direction(45.0, 90.0))
            assert emu.lit()
            # the turntable overloads while the next move is under way
            rig.move_timeout_s = 5.0
            import threading
            import time
            def overload_once_the_gantry_runs():
                deadline = time.monotonic() + 5.0
                while not emu.grbl.state.startswith("Run") and time.monotonic() < deadline:
                    time.sleep(0.002)
                emu.dynamixel.overload(1)

            threading.Thread(target=overload_once_the_gantry_runs, daemon=True).start()
            with pytest.raises(DxlHardwareError, match="overload"):
                rig.move_to(Direction(60.0, 200.0), Direction(30.0, 10.0))
            assert emu.lit() == {}                                  # lights off
            # the feed hold stopped the gantry mid-move: it decelerates (Hold:1) to a complete
            # hold (Hold:0) and then stays put
            assert emu.grbl.state in ("Hold:0", "Hold:1")
            deadline = time.monotonic() + 2.0
            while emu.grbl.state != "Hold:0" and time.monotonic() < deadline:
                time.sleep(0.01)
            assert emu.grbl.state == "Hold:0"
            held = emu.joint_positions()["camera"]
            time.sleep(0.1)
            assert emu.joint_positions()["camera"] == pytest.approx(held, abs=1e-6)
            rig.make_safe()
            rig.make_safe()                                         # idempotent
            # documented recovery: reboot the servo, home again, carry on
            rig.servos["turntable"].recover()
            rig.home()
            rig.move_to(Direction(20.0, 10.0), Direction(30.0, 10.0))


def test_ctrl_c_during_capture_turns_lights_off(tmp_path):
    cfg = fast_cfg("default")
    cam = FakeCamera()
    with start_emulators(cfg, time_scale=SCALE) as emu:
        rig = DeviceRig(emu.config, camera=cam)
        with pytest.raises(KeyboardInterrupt):
            with rig:
                rig.home()
                rig.move_to(Direction(0.0, 0.0), Direction(30.0, 0.0))
                rig.light_on(Direction(30.0, 0.0))
                assert emu.lit()
                cam.interrupt = True
                rig.capture(0.01, tmp_path / "f.dng")
        assert emu.lit() == {}
        assert emu.lights.history[-1][1] == {}


def test_disconnected_light_controller_make_safe_does_not_raise():
    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=SCALE) as emu:
        rig = DeviceRig(emu.config)
        rig.connect()
        emu.lights.disconnect()
        rig.make_safe()
        rig.close()


def test_axes_move_concurrently():
    from btfrig.rig.motion import Trapezoid

    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            targets = {"camera": 400.0, "turntable": 270.0, "arc": 180.0}
            reached = rig.move_joints(targets)
            assert reached["camera"] == pytest.approx(400.0) and reached["arc"] == pytest.approx(180.0, abs=0.3)
            # wall-clock intervals of the three moves (CLOCK_MONOTONIC is shared by processes)
            g = emu.grbl.moves_done[-1]
            t0g = emu.grbl._t0
            spans = {"camera": (t0g + g["t_start"] / SCALE, t0g + g["t_end"] / SCALE)}
            t0d = emu.dynamixel.get("_t0")
            for joint, i in (("turntable", 1), ("arc", 2)):
                m = emu.dynamixel.get(f"servos[{i}].moves[-1]")
                spans[joint] = (t0d + m["t_start"] / SCALE, t0d + m["t_end"] / SCALE)
            # the moves overlap: all started before any ended
            assert max(a for a, _ in spans.values()) < min(b for _, b in spans.values())
            # and each took its trapezoid time (emulated)
            assert g["t_end"] - g["t_start"] == pytest.approx(Trapezoid(400.0, 100.0, 200.0).duration)


@pytest.mark.timeout(180)
def test_sigterm_in_a_child_process_turns_lights_off(tmp_path):
    """A scan process killed by SIGTERM (systemd) still switches the lights off. The
    controller's watchdog is set long, so however slowly a loaded machine runs the child it is
    the host that switches the lights off; the waits only bound a hang."""
    import os
    import signal
    import subprocess
    import sys

    data = chain_doc(fast_cfg("default"))
    data["drivers"]["lights"].update(watchdog_s=60.0, heartbeat_s=0.5)
    cfg = rig_config_from_dict(data)
    with start_emulators(cfg, time_scale=SCALE) as emu:
        script = tmp_path / "scan.py"
        script.write_text(
            "import sys, time\n"
            "from btfrig.rig.config import rig_config_from_dict\n"
            "from btfrig.rig.hardware import DeviceRig, exit_on_sigterm\n"
            "import json\n"
            f"cfg = rig_config_from_dict(json.loads({emu.config.model_dump_json()!r}))\n"
            "exit_on_sigterm()\n"
            "with DeviceRig(cfg) as rig:\n"
            "    rig.lights.solo(0, 2, 1.0)\n"
            "    print('lit', flush=True)\n"
            "    time.sleep(30)\n")
        p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                             cwd=Path(__file__).resolve().parents[2])
        try:
            assert p.stdout.readline().strip() == "lit"
            assert emu.lit() == {(0, 2): 1.0}
            os.kill(p.pid, signal.SIGTERM)
            assert p.wait(timeout=120) == 128 + signal.SIGTERM
        finally:
            if p.poll() is None:
                p.kill()
        assert emu.lit() == {} and emu.lights.history[-1][1] == {}
        assert "WDT" not in emu.lights.flags      # switched off by the host, not by the watchdog


def test_gantry_alarm_aborts_servo_moves_and_recovers():
    import threading
    import time

    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=WINDOW_SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            rig.lights.solo(0, 3, 1.0)
            threading.Timer(0.03, emu.grbl.alarm, args=(1,)).start()
            from btfrig.rig.errors import GrblAlarm
            with pytest.raises(GrblAlarm, match="ALARM:1"):
                rig.move_joints({"camera": 800.0, "turntable": 700.0})   # turntable alone: ~0.47 s wall
            assert emu.lit() == {}
            true = emu.dynamixel.angle_deg(1)
            assert true < 650.0                                          # the servo did not run to the end
            time.sleep(0.05)
            assert emu.dynamixel.angle_deg(1) == pytest.approx(true, abs=0.5)   # servo held
            rig.home()                                                   # $H clears the alarm
            assert rig.move_joints({"camera": 50.0})["camera"] == pytest.approx(50.0)


def test_firmata_lights_on_a_device_rig_follow_the_moves_and_go_off_on_a_fault():
    data = chain_doc(fast_cfg("default"))
    data["drivers"]["lights"] = chain_doc(load_rig_config(CONFIGS / "firmata-rig.toml"))["drivers"]["lights"]
    cfg = rig_config_from_dict(data)
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            light = Direction(45.0, 90.0)
            rig.move_to(Direction(30.0, 0.0), light)
            led = rig.light_on(light)
            assert emu.lit() == {(led.arc, led.index): 1.0}
            _, l_got = rig.kin.forward(emu.joint_positions(), led)
            assert angle_between(l_got.unit(), light.unit()) < cfg.chain.limits.light_tolerance_deg + 0.2
            with pytest.raises(LimitError):
                rig.move_joints({"turntable": 9999.0})
            assert emu.lit() == {}                      # make_safe: off and SYSTEM_RESET
            led = rig.light_on(light)                   # the pin modes are set again
            assert emu.lit() == {(led.arc, led.index): 1.0}


@pytest.mark.slow
def test_bonn03_gantry_moves_match_the_coordinated_path_model():
    """bonn03 puts the camera rail and the tilt stage on one GRBL controller: the model's path
    time for that group agrees with the emulated motion within 2 percent, move by move."""
    import numpy as np
    from btfrig.rig.motion import RigMotion, Trapezoid

    cfg = fast_cfg("bonn03")
    names = [a.joint for a in cfg.gantry.axes]
    motion = RigMotion.from_config(cfg)
    idx = motion.groups["gantry"]
    rng = np.random.default_rng(3)
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.home()
            checked = 0
            for _ in range(12):
                if checked == 4:
                    break
                view = Direction(rng.uniform(10, 60), rng.uniform(0, 360))
                light = Direction(rng.uniform(20, 60), rng.uniform(0, 360))
                try:
                    pose = rig.plan(view, light)
                except Exception:
                    continue
                cur = rig.positions()
                d = np.array([pose.joints[n] - cur[n] for n in names])
                if min(abs(d)) < 1.0:
                    continue                               # want both axes moving
                n0 = len(emu.grbl.moves_done)
                rig.move_joints(pose.joints)
                assert len(emu.grbl.moves_done) == n0 + 1  # one block for both axes
                actual = emu.grbl.moves_done[-1]["profile"].duration
                dd = motion.delta(motion.vec(cur), motion.vec(pose.joints))
                t, st = motion.joint_times(dd)
                model = motion.group_time("gantry", dd[idx], t[idx], st[idx]) - st[idx].max()
                assert float(model) == pytest.approx(actual, rel=0.02)
                alone = max(Trapezoid(abs(x), a.max_velocity, a.acceleration).duration
                            for x, a in zip(d, cfg.gantry.axes))
                assert actual >= alone * (1 - 1e-5)        # targets sent to 0.001, feed to 0.1/min
                checked += 1
            assert checked == 4


@pytest.mark.parametrize("where", ["thread start", "servo moves"])
def test_an_interrupt_while_the_gantry_worker_starts_homing_leaves_the_gantry_unhomed_and_still(where, monkeypatch):
    """Ctrl-C in the caller's thread while the gantry's worker thread is on its way to ``$H``: the
    caller's make_safe stops the gantry before the worker sends it (made certain here: the worker
    starts homing only once the stop was sent), so the worker starts neither the homing cycle nor
    the move after it, and home() raises only once the worker has ended (before, the worker's
    home() cleared the stop and homed and moved the gantry after the rig was made safe, or was
    still homing when the session closed the rig: GRBL left in ``Home``). The interrupt lands at
    the end of ``Thread.start`` (where a signal sent by the worker itself lands when the caller is
    slower to return from ``start``, as on a loaded machine) or in the servos' moves."""
    import threading
    import types

    from btfrig.rig import hardware
    from btfrig.rig.errors import Aborted
    from btfrig.rig.grbl import GrblGantry

    stopped = threading.Event()
    real_stop, real_home = GrblGantry.stop, GrblGantry.home

    def stop(self):
        real_stop(self)
        stopped.set()

    def home(self, *a, **kw):
        assert stopped.wait(20), "make_safe did not stop the gantry"
        return real_home(self, *a, **kw)

    monkeypatch.setattr(GrblGantry, "stop", stop)
    monkeypatch.setattr(GrblGantry, "home", home)
    if where == "thread start":
        class InterruptedStart(threading.Thread):
            def start(self):
                super().start()
                if self.name == "gantry-home":
                    raise KeyboardInterrupt

        monkeypatch.setattr(hardware, "threading", types.SimpleNamespace(**{**vars(threading), "Thread": InterruptedStart}))
    else:
        def servo_moves(self, targets, abort=None):
            raise KeyboardInterrupt

        monkeypatch.setattr(DeviceRig, "_servo_moves", servo_moves)
    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.connect()
            with pytest.raises(KeyboardInterrupt):
                rig.home()
            workers = [t for t in threading.enumerate() if t.name == "gantry-home"]
            for t in workers:
                t.join(30)
            assert emu.grbl.drain()
            assert workers == [], "home() returned while its gantry worker still ran"
            assert emu.grbl.homing_cycles == 0 and emu.grbl.state == "Alarm"
            assert emu.grbl.moves_done == []
            assert b"$H" not in bytes(emu.grbl.rx_log)
            with pytest.raises(Aborted, match="homing cycle not started"):
                rig.gantry.home(clear_stop=False)      # the stop stays in force until cleared
            assert b"$H" not in bytes(emu.grbl.rx_log)


def test_a_stop_during_the_homing_cycle_soft_resets_it_into_alarm_6():
    """make_safe while GRBL homes: a feed hold does nothing during homing (GRBL 1.1 interface.md,
    real-time commands: ``!`` acts in Idle, Run or Jog), so the driver sends the soft reset, which
    ends the cycle in ``ALARM:6`` (homing fail: reset during an active homing cycle, doc/csv
    alarm_codes_en_US.csv); the worker's home() reports that alarm."""
    import threading
    import time

    from btfrig.rig.errors import GrblAlarm

    cfg = fast_cfg("default")
    with start_emulators(cfg, time_scale=SCALE) as emu:
        with DeviceRig(emu.config) as rig:
            rig.connect()
            emu.grbl.pause_clock()             # the cycle cannot end before the stop, whatever the load
            err = []

            def home():
                try:
                    rig.gantry.home()
                except GrblAlarm as exc:
                    err.append(exc)

            t = threading.Thread(target=home)
            t.start()
            deadline = time.monotonic() + 20
            while emu.grbl.state != "Home" and time.monotonic() < deadline:
                time.sleep(0.001)              # the emulator's state, not a time: held by the paused clock
            assert emu.grbl.state == "Home"
            rig.make_safe()
            t.join(20)
            emu.grbl.resume_clock()
            assert emu.grbl.drain()
            assert emu.grbl.state == "Alarm" and emu.grbl.homing_cycles == 1
            assert len(err) == 1 and err[0].code == 6


def test_an_interrupt_while_home_waits_for_its_gantry_worker_still_joins_it(monkeypatch):
    """The servos are home and the caller waits for the gantry's worker (``join``) when Ctrl-C
    lands: the rig is made safe there, so the worker does not home the gantry after it, and
    home() raises only once the worker has ended (before, the interrupt left the join at once
    and the worker ran on while the rig was made safe and closed; and a join an interrupt cut
    short marks the thread stopped while it runs, so the wait is on the worker's own flag)."""
    import os
    import signal
    import sys
    import threading
    import time

    from btfrig.rig.grbl import GrblGantry

    main = threading.main_thread().ident
    stopped, returned, order = threading.Event(), threading.Event(), []
    real_stop, real_home = GrblGantry.stop, GrblGantry.home

    def stop(self):
        real_stop(self)
        stopped.set()

    def home(self, *a, **kw):
        deadline = time.monotonic() + 20
        while sys._current_frames()[main].f_code.co_name != "_wait_for_tstate_lock":   # the caller joins
            assert time.monotonic() < deadline, "the caller never waited for the worker"
            time.sleep(0.001)
        os.kill(os.getpid(), signal.SIGINT)
        assert stopped.wait(20), "the interrupt did not make the rig safe"
        try:
            returned.wait(0.3)          # a caller that does not wait for the worker returns meanwhile
            return real_home(self, *a, **kw)
        finally:
            order.append("worker ended")

    monkeypatch.setattr(GrblGantry, "stop", stop)
    monkeypatch.setattr(GrblGantry, "home", home)
    monkeypatch.setattr(DeviceRig, "_servo_moves", lambda self, targets, abort=None: None)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with start_emulators(fast_cfg("default"), time_scale=SCALE) as emu:
            with DeviceRig(emu.config) as rig:
                rig.connect()
                with pytest.raises(KeyboardInterrupt):
                    rig.home()
                order.append("home() raised")
                returned.set()
                deadline = time.monotonic() + 30           # (an interrupted join marks a running thread stopped)
                while len(order) < 2 and time.monotonic() < deadline:
                    time.sleep(0.01)
                assert emu.grbl.drain()
                assert order == ["worker ended", "home() raised"], "home() returned while its gantry worker still ran"
                assert emu.grbl.homing_cycles == 0 and b"$H" not in bytes(emu.grbl.rx_log)
    finally:
        signal.signal(signal.SIGINT, previous)
