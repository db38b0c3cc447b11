"""GRBL driver against the GRBL emulator over a pty (the emulator's behaviours cite GRBL 1.1's
interface documents and what the 1.1h firmware was seen to do; see sim/emulators/grbl.py)."""

import time
from pathlib import Path

import numpy as np
import pytest
from btfrig.rig.config import GantryConfig, load_rig_config
from btfrig.rig.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    GrblAlarm,
    GrblError,
    GrblSettingsError,
    LimitError,
    ProtocolError,
)
from btfrig.rig.grbl import GrblGantry, expected_settings
from btfrig.rig.motion import RigMotion, Trapezoid, path_move_time
from btfrig.sim.emulators.grbl import FACTORY_SETTINGS, GrblEmulator, commissioned_settings

CFG = load_rig_config(Path(__file__).resolve().parents[2] / "configs" / "sim-rig.toml")
SCALE = 100.0      # emulated seconds per wall second: the checks read the emulator's clock, not the host's
pytestmark = pytest.mark.timeout(30)


def emulator(cfg=CFG.gantry, settings="commissioned", **kw):
    s = commissioned_settings(cfg) if settings == "commissioned" else settings
    return GrblEmulator(cfg, time_scale=kw.pop("time_scale", SCALE), seed=1, settings=s, **kw).start()


@pytest.fixture
def rig():
    emu = emulator()
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        yield emu, g
    finally:
        g.close()
        emu.stop()


def two_axis_cfg(**over) -> GantryConfig:
    """X and Y at 100 mm/s, 200 mm/s^2: the two-axis move measured on the 1.1h firmware."""
    ax = dict(min=-300.0, max=300.0, max_velocity=100.0, acceleration=200.0, settle_s=0.0, tolerance=0.01)
    data = {"port": "sim", "axes": [{"joint": "a", "letter": "X", **ax}, {"joint": "b", "letter": "Y", **ax}]}
    data.update(over)
    return GantryConfig.model_validate(data)


def paused_in_motion(emu: GrblEmulator, min_speed: float = 0.0, timeout_s: float = 10.0) -> None:
    """Wait until the emulator runs the queued block (at ``min_speed`` units/s or faster), then
    pause its clock there: the move cannot end, nor speed up, before what the test sends next is
    handled (:meth:`PtyEmulator.drain`), however loaded the machine. Waits on the emulator's
    state, not on a time; the caller resumes the clock."""
    deadline = time.monotonic() + timeout_s
    while True:
        with emu.lock:
            emu._advance()
            if emu.state == "Run" and emu.seg is not None and emu.seg[2].velocity(emu.now() - emu.seg[3]) >= min_speed:
                emu.pause_clock()
                return
        assert time.monotonic() < deadline, emu.state
        time.sleep(0.001)


def held_mid_move(g: GrblGantry, emu: GrblEmulator) -> None:
    """Start a long move, feed-hold it mid-way and wait for the completed hold (Hold:0)."""
    g.start_move({"camera": -800.0})
    paused_in_motion(emu)
    g.feed_hold()
    assert emu.drain()
    emu.resume_clock()
    deadline = time.monotonic() + 2
    while g.status().state != "Hold:0":
        assert time.monotonic() < deadline


def test_banner_alarm_lock_and_homing_sets_machine_and_work_coordinates(rig):
    emu, g = rig
    assert g.connect() == "1.1h"
    assert g.status().state == "Alarm"                     # homing enabled: locked at power-up
    with pytest.raises(GrblError) as ei:
        g.command("G0 X10")
    assert ei.value.code == 9 and "alarm" in ei.value.meaning
    assert g.port in str(ei.value) and "error:9" in str(ei.value)
    g.home()
    st = g.status()
    ax = CFG.gantry.axes[0]
    # GRBL after $H: MPos = -$27 with the switch at the positive end; machine range [-$130, 0]
    assert st.state == "Idle" and st.mpos[0] == pytest.approx(-CFG.gantry.homing_pulloff_mm)
    # the G54 offset makes work coordinates joint coordinates: machine 0 is the joint's max
    assert g.wco[0] == pytest.approx(-ax.max)
    assert g.positions()["camera"] == pytest.approx(ax.max - CFG.gantry.homing_pulloff_mm)
    assert emu.position()["camera"] == pytest.approx(ax.max - CFG.gantry.homing_pulloff_mm)   # physically
    g.move_to({"camera": ax.min})
    assert emu.machine_position()["camera"] == pytest.approx(-(ax.max - ax.min))           # = -$130
    assert emu.position()["camera"] == pytest.approx(ax.min)


def test_home_switch_at_min_end():
    data = CFG.gantry.model_dump()
    data["axes"][0]["home_switch"] = "min"
    cfg = GantryConfig.model_validate(data)
    assert {c.number: c.expected for c in expected_settings(cfg)}[23] == 1
    emu = emulator(cfg)
    g = GrblGantry(cfg, port=emu.port)
    try:
        g.connect()
        g.home()
        ax = cfg.axes[0]
        assert g.status().mpos[0] == pytest.approx(-(ax.max - ax.min) + cfg.homing_pulloff_mm)
        assert g.positions()["camera"] == pytest.approx(ax.min + cfg.homing_pulloff_mm)
        g.move_to({"camera": 100.0})
        assert emu.position()["camera"] == pytest.approx(100.0)
    finally:
        g.close()
        emu.stop()


def test_settings_mismatch_names_both_values_and_apply_settings_fixes_it():
    emu = emulator(settings=None)                          # factory-fresh 1.1h
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        with pytest.raises(GrblSettingsError) as ei:
            g.connect()
        msg = str(ei.value)
        assert "$110 (X max rate, mm/min) is 500 on the controller, 6000 in the config " \
               "(gantry.axes[0] (camera).max_velocity = 100 mm/s)" in msg
        assert "$22 (homing cycle) is 0 on the controller, 1 in the config" in msg
        assert "$130 (X max travel, mm) is 200 on the controller, 1680 in the config" in msg
        assert "--apply-settings" in msg and g.port in msg
        numbers = {m[0] for m in ei.value.mismatches}
        assert {20, 22, 110, 120, 130} <= numbers and 100 not in numbers      # steps/mm are not checked
        g.close()
        g.connect(check_settings=False)
        written = g.apply_settings()
        # $22 (homing) is written before $20 (soft limits): GRBL refuses $20=1 otherwise (error:10)
        order = [n for n, _, _ in written]
        assert order.index(22) < order.index(20)
        assert (110, 500.0, 6000.0) in written
        assert emu.settings[110] == 6000.0 and emu.settings[120] == 200.0 and emu.settings[130] == 1680.0
        assert emu.settings[100] == FACTORY_SETTINGS[100]            # nothing else touched
        g.close()
        g.connect()                                                  # now it checks clean
        g.home()
        assert g.move_to({"camera": 10.0})["camera"] == pytest.approx(10.0)
    finally:
        g.close()
        emu.stop()


def test_settings_are_refused_while_moving(rig):
    """``$N=V`` only in Idle or Alarm (error:8). The emulator's clock is paused once the move
    runs, so the move cannot end before the setting is tried, however loaded the machine."""
    emu, g = rig
    g.connect()
    g.home()
    g.command("G1 X-800.000 F6000.0")                 # a motion block (no G4 sync: the next line runs now)
    paused_in_motion(emu)
    try:
        with pytest.raises(GrblError) as ei:
            g.command("$110=100")
        assert ei.value.code == 8 and emu.state == "Run"
        assert emu.settings[110] == 6000.0
    finally:
        emu.resume_clock()
    assert g.wait_idle(30.0, {"camera": -800.0})["camera"] == pytest.approx(-800.0)
    assert emu.settings[110] == 6000.0


def test_move_timing_follows_trapezoid(rig):
    emu, g = rig
    g.connect()
    g.home()
    start = g.positions()["camera"]
    t0 = time.monotonic()
    pos = g.move_to({"camera": 400.0})
    wall = time.monotonic() - t0
    assert pos["camera"] == pytest.approx(400.0, abs=1e-3)
    ax = CFG.gantry.axes[0]
    model = Trapezoid(abs(400.0 - start), ax.max_velocity, ax.acceleration).duration
    move = emu.moves_done[-1]
    assert move["t_end"] - move["t_start"] == pytest.approx(model, rel=1e-9)
    assert wall >= model / SCALE                     # the move's wall time at the emulator's scale
    # the driver saw the end of motion at its first status poll or two after it (the emulator's
    # clock: a loaded host answers late in wall time, not in polls), none of them while moving
    polls = [(t, state) for t, state in emu.reports if t >= move["t_start"]]
    after = [state for t, state in polls if t >= move["t_end"]]
    assert 1 <= len(after) <= 2 and after[-1] == "Idle", polls


def test_multi_axis_move_is_one_path():
    """100 mm on X and Y at F6000 with $120=200: GRBL applies the feed to the path, so the move
    takes 1.77 s (seen on the 1.1h firmware), not the 1.50 s of either axis alone."""
    cfg = two_axis_cfg(homing=False, soft_limits=False)
    emu = emulator(cfg)
    g = GrblGantry(cfg, port=emu.port)
    try:
        g.connect()
        g.home()
        g.command("G1 X100 Y100 F6000")
        g.wait_idle(5.0)
        actual = emu.moves_done[-1]["profile"].duration
        assert Trapezoid(100.0, 100.0, 200.0).duration == pytest.approx(1.5)
        assert actual == pytest.approx(1.768, abs=1e-3)
        assert path_move_time([100.0, 100.0], [100.0, 100.0], [200.0, 200.0], feed=100.0) == pytest.approx(actual, rel=1e-6)
    finally:
        g.close()
        emu.stop()


@pytest.mark.parametrize("target", [{"a": 100.0, "b": 100.0}, {"a": -150.0, "b": 40.0}, {"a": 60.0, "b": -200.0}])
def test_driver_estimate_and_planner_model_match_the_emulated_path(target):
    """The driver sends the fastest path feed at which no axis exceeds its configured speed; its
    estimate and the planner's model (the gantry as one path group) match the emulator's
    motion within 2 percent. The axes differ: one limits the path speed, the other its acceleration."""
    cfg = two_axis_cfg(homing=False, soft_limits=False)
    data = cfg.model_dump()
    data["axes"][1].update(max_velocity=50.0, acceleration=1000.0)
    data["axes"][0].update(acceleration=100.0)
    cfg = GantryConfig.model_validate(data)
    emu = emulator(cfg)
    g = GrblGantry(cfg, port=emu.port)
    try:
        g.connect()
        g.home()
        cur = g.positions()
        t_est = g.start_move(target)
        g.wait_idle(10.0, target)
        actual = emu.moves_done[-1]["profile"].duration
        assert t_est == pytest.approx(actual, rel=0.02)
        motion = RigMotion({a.joint: a for a in cfg.axes}, {"gantry": [a.joint for a in cfg.axes]})
        assert float(motion.cost(motion.vec(cur), motion.vec(target))) == pytest.approx(actual, rel=0.02)
        alone = max(Trapezoid(abs(target[j] - cur[j]), v, a).duration
                    for j, v, a in (("a", 100.0, 100.0), ("b", 50.0, 1000.0)))
        assert actual >= alone - 1e-9              # a path is never faster than its slowest axis alone
    finally:
        g.close()
        emu.stop()


def test_stale_idle_right_after_ok_does_not_end_the_move(rig):
    emu, g = rig
    g.connect()
    g.home()
    emu.start_delay_s = 0.5               # emulated: the ok comes before the motion starts
    start = g.positions()["camera"]
    emu.pause_clock()                     # the poll lands within the delay, however loaded the machine
    g.start_move({"camera": 500.0})
    st = g.status()
    assert st.state == "Idle"             # the previous Idle, as the 1.1h firmware reports it
    assert g.positions()["camera"] == pytest.approx(start)
    emu.resume_clock()
    pos = g.wait_idle(10.0, {"camera": 500.0})   # the G4 P0 sync decides, not that report
    assert pos["camera"] == pytest.approx(500.0, abs=1e-3)


def test_limits_checked_before_sending(rig):
    emu, g = rig
    g.connect()
    g.home()
    n = len(emu.rx_log)
    with pytest.raises(LimitError, match=r"camera = 900.0 mm outside \[-840.0, 840.0\]; nothing sent"):
        g.start_move({"camera": 900.0})
    assert len(emu.rx_log) == n                           # not a byte went out


def test_errors_carry_grbl_meaning(rig):
    emu, g = rig
    g.connect()
    g.home()
    with pytest.raises(GrblError) as ei:
        g.command("$Q")
    assert ei.value.code == 3 and "not recognized" in ei.value.meaning
    with pytest.raises(GrblError) as ei:
        g.command("G5 X1")
    assert ei.value.code == 20


def test_feed_hold_and_resume(rig):
    emu, g = rig
    g.connect()
    g.home()
    held_mid_move(g, emu)
    p1 = g.positions()["camera"]
    assert -800 < p1 < 839
    time.sleep(0.05)
    assert g.positions()["camera"] == pytest.approx(p1)   # held: not moving
    g.resume()
    assert g.wait_idle(5.0, {"camera": -800.0})["camera"] == pytest.approx(-800.0)


def test_reset_in_hold0_raises_no_alarm_and_keeps_position(rig):
    emu, g = rig
    g.connect()
    g.home()
    held_mid_move(g, emu)
    held = g.positions()["camera"]
    assert g.soft_reset() is None                          # Hold:0: no ALARM:3 (seen on 1.1h)
    st = g.status()
    assert st.state == "Idle" and g.positions()["camera"] == pytest.approx(held)
    assert g.move_to({"camera": 0.0})["camera"] == pytest.approx(0.0)    # still usable, no home needed


def test_reset_in_hold1_raises_alarm_3():
    # the emulator's clock is paused at 50 mm/s: the deceleration in feed hold (Hold:1) lasts
    # until the reset, however loaded the host
    emu = emulator()
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        g.connect()
        g.home()
        g.start_move({"camera": -800.0})
        paused_in_motion(emu, min_speed=50.0)
        g.feed_hold()
        assert g.status().state == "Hold:1"                    # decelerating
        assert g.soft_reset() == 3                             # reset while moving: ALARM:3
        assert "ALARM:3" in g.messages and g.status().state == "Alarm"
        emu.resume_clock()
    finally:
        g.close()
        emu.stop()


def test_soft_reset_while_moving_raises_alarm_3(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": -600.0})
    paused_in_motion(emu)                          # a queued block not yet started is no motion
    assert g.soft_reset() == 3
    emu.resume_clock()
    assert any(m == "ALARM:3" for m in g.messages)
    assert g.status().state == "Alarm"


def test_homing_fail_alarm_9_drains_to_banner_and_reports_one_error(rig):
    emu, g = rig
    g.connect()
    emu.fail_homing(9)
    with pytest.raises(GrblAlarm) as ei:
        g.home()
    e = ei.value
    assert e.code == 9 and "Could not find limit switch" in e.meaning
    assert "reset itself" in str(e) and "Grbl 1.1h" in str(e) and "home again" in str(e)
    # GRBL sent ALARM:9, ok, the banner and the unlock message: all read, nothing left over
    assert g._buf == bytearray() and g.ser.in_waiting == 0
    assert g.status().state == "Alarm"                     # the next call works
    g.home()
    assert g.status().state == "Idle"
    g.close()
    assert g.connect(check_settings=True) == "1.1h"        # and so does a new connect


def test_wrong_homing_direction_fails_with_alarm_9():
    settings = commissioned_settings(CFG.gantry)
    settings[23] = 1                                       # seeks towards -: the switch is at +
    emu = emulator(settings=settings)
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        with pytest.raises(GrblSettingsError, match=r"\$23 \(homing direction invert mask\) is 1 on the controller, 0"):
            g.connect()
        g.close()
        g.connect(check_settings=False)
        with pytest.raises(GrblAlarm) as ei:
            g.home()
        assert ei.value.code == 9
    finally:
        g.close()
        emu.stop()


def test_garbled_status_is_repolled(rig):
    emu, g = rig
    g.connect()
    g.home()
    emu.inject("status", "garble", 2)
    st = g.status()
    assert st.state == "Idle"
    assert g.stats["status_retries"] == 2
    emu.inject("status", "mute", 1)
    assert g.status().state == "Idle"
    assert g.stats["status_retries"] == 3


def test_garbled_ok_is_a_protocol_error_with_bytes(rig):
    emu, g = rig
    g.connect()
    g.home()
    emu.inject("reply", "drop", 1)
    with pytest.raises(ProtocolError) as ei:
        g.command("G90")
    assert ei.value.data in (b"o", b"k")


def test_timeout_holds_and_recover_is_the_way_back(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": 300.0})
    emu.stall("X")
    with pytest.raises(DeviceTimeout, match="motion not finished after 0.30 s.*feed hold sent; recover"):
        g.wait_idle(0.3, {"camera": 300.0})
    assert g.status().state.startswith("Hold")            # rig left safe: motion stopped
    with pytest.raises(DeviceError, match="a move is still in progress"):
        g.command("G1 X0 F600")                           # would queue behind the hold
    emu.stalled.clear()                                   # the operator freed the axis
    g.recover()                                           # soft reset, unlock, re-home
    assert g.status().state == "Idle" and g.homed
    assert g.move_to({"camera": 10.0})["camera"] == pytest.approx(10.0)


def test_hard_limit_alarm_mid_move_is_one_error_and_home_recovers(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": -600.0})
    paused_in_motion(emu)
    emu.alarm(1)
    emu.resume_clock()
    with pytest.raises(GrblAlarm) as ei:
        g.wait_idle(5.0)
    assert ei.value.code == 1 and "Hard limit" in ei.value.meaning
    assert "soft reset GRBL waits for" in str(ei.value)      # [MSG:Reset to continue] answered
    assert "[MSG:Reset to continue]" in g.messages
    g.home()
    assert g.move_to({"camera": 10.0})["camera"] == pytest.approx(10.0)


def test_disconnect_mid_move(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": -600.0})
    emu.disconnect()
    with pytest.raises((DeviceDisconnected, DeviceTimeout, ProtocolError)) as ei:
        g.wait_idle(2.0)
    assert g.port in str(ei.value)
    g.stop()                                              # make_safe path never raises


def test_unknown_error_code_and_malformed_reply(rig):
    emu, g = rig
    g.connect()
    g.home()
    emu.replace_next("reply", b"error:99\r\n")
    with pytest.raises(GrblError) as ei:
        g.command("G90")
    assert ei.value.code == 99 and ei.value.meaning == "unknown error code"
    emu.replace_next("reply", b"okay\r\n")
    with pytest.raises(ProtocolError, match="unexpected reply to 'G90'") as ei:
        g.command("G90")
    assert ei.value.data == b"okay" and g.port in str(ei.value)
    emu.replace_next("alarm", b"ALARM:42\r\n")
    emu.alarm(4)
    with pytest.raises(GrblAlarm) as ei:
        g.status()
    assert ei.value.code == 42 and ei.value.meaning == "unknown alarm code"


def test_wrong_banner_is_rejected():
    emu = emulator()
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        emu.replace_next("banner", b"\r\nMarlin 2.1 ready\r\n")
        with pytest.raises(ProtocolError, match="expected the 'Grbl 1.1x' banner") as ei:
            g.connect()
        assert b"Marlin" in ei.value.data
    finally:
        g.close()
        emu.stop()


def test_homing_disabled_on_controller():
    settings = commissioned_settings(CFG.gantry)
    settings[20] = settings[22] = 0
    emu = emulator(settings=settings)
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        with pytest.raises(GrblSettingsError, match=r"\$22 \(homing cycle\) is 0 on the controller, 1 in the config"):
            g.connect()
        g.close()
        g.connect(check_settings=False)
        assert g.status().state == "Idle"
        with pytest.raises(GrblError) as ei:
            g.home()
        assert ei.value.code == 5 and "Homing cycle is not enabled" in ei.value.meaning
    finally:
        g.close()
        emu.stop()


def test_controller_soft_limits_are_a_second_guard(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.move_to({"camera": 0.0})
    # bypassing the driver's own check, the controller's soft limits still catch it
    with pytest.raises(GrblAlarm) as ei:
        g.command("G1 X900 F600")          # joint 900 = machine +60: beyond [-$130, 0]
    assert ei.value.code == 2 and "exceeds machine travel" in ei.value.meaning
    assert "soft reset GRBL waits for" in str(ei.value)
    assert emu.position()["camera"] == pytest.approx(0.0)    # nothing moved
    assert g.status().state == "Alarm"
    g.home()
    assert g.move_to({"camera": 5.0})["camera"] == pytest.approx(5.0)


def test_parsers_are_pure_with_a_clear_error_contract():
    from btfrig.rig.grbl import (
        ReplyParseError,
        parse_alarm,
        parse_banner,
        parse_error,
        parse_line,
        parse_offsets,
        parse_setting,
        parse_status,
    )

    st = parse_status("<Idle|MPos:-1.000,0.000,2.500|FS:0,0|WCO:-840.000,0.000,0.000>")
    assert st.state == "Idle" and st.mpos == (-1.0, 0.0, 2.5) and st.wco == (-840.0, 0.0, 0.0)
    assert parse_status("<Hold:1|MPos:1,2,3|Bf:15,128|FS:500,0>").state == "Hold:1"
    assert parse_status("ok") is None and parse_alarm("ok") is None and parse_setting("ok") is None
    assert parse_banner("Grbl 1.1h ['$' for help]") == "1.1h" and parse_banner("Grbl") is None
    assert parse_setting("$110=6000.000") == (110, 6000.0)
    assert parse_offsets(["[G54:-840.000,0.000,0.000]", "[TLO:0.000]"]) == {"G54": (-840.0, 0.0, 0.0)}
    for bad in ["<Idle|WPos:1,2,3|FS:0,0>", "<Idle|MPos:1,2|FS:0,0>", "<Idle|MPos:a,b,c>", "<>"]:
        assert parse_status(bad) is None                     # never raises
    for bad, fn in [("ALARM:x", parse_alarm), ("error:1234", parse_error), ("$110=abc", parse_setting)]:
        with pytest.raises(ReplyParseError):
            fn(bad)
    assert issubclass(ReplyParseError, ValueError)
    kinds = {line: parse_line(line).kind for line in
             ["ok", "error:9", "ALARM:9", "ALARM:x", "[MSG:Reset to continue]", "Grbl 1.1h ['$' for help]",
              "<Idle|MPos:0.000,0.000,0.000|FS:0,0>", "$110=6000.000", "okay", ""]}
    assert kinds == {"ok": "ok", "error:9": "error", "ALARM:9": "alarm", "ALARM:x": "malformed",
                     "[MSG:Reset to continue]": "message", "Grbl 1.1h ['$' for help]": "banner",
                     "<Idle|MPos:0.000,0.000,0.000|FS:0,0>": "status", "$110=6000.000": "setting",
                     "okay": "other", "": "other"}


def test_commissioned_settings_agree_with_the_config():
    s = commissioned_settings(CFG.gantry)
    assert s[110] == 6000.0 and s[120] == 200.0 and s[130] == 1680.0 and s[22] == 1 and s[20] == 1
    assert np.isclose(s[27], CFG.gantry.homing_pulloff_mm)


def hard_limit_cfg(**axis) -> GantryConfig:
    data = CFG.gantry.model_dump()
    data["hard_limits"] = True
    data["axes"][0].update(axis)
    return GantryConfig.model_validate(data)


def test_hard_limits_refuse_a_range_that_reaches_the_switches_within_the_pull_off():
    """With $21=1 GRBL's soft limits let a target at the switch's trip point through (limits.c
    limits_soft_check) and the pin change trips ALARM:1: the config keeps the range more than
    $27 inside the switches, naming the field and both values."""
    from btfrig.core.config import ConfigError
    from btfrig.rig.config import rig_config_from_dict

    from conftest import chain_doc, joint_of

    data = chain_doc(CFG)
    data["drivers"]["gantry"]["hard_limits"] = True
    with pytest.raises(ConfigError, match=r"gantry.axes\[0\] \(camera\).max = 840 is 0 mm from the limit switch at "
                                          r"840 \(the switches at the range's ends.*not more than "
                                          r"gantry.homing_pulloff_mm = 1 \(\$27\)"):
        rig_config_from_dict(data)
    joint_of(data, "camera")["grbl"] = {"limit_switches": [-841.0, 841.0]}      # exactly the pull-off: not more
    with pytest.raises(ConfigError, match=r"\.max = 840 is 1 mm from the limit switch at 841 \(gantry.axes\[0\]"
                                          r"\.limit_switches = \[-841, 841\]\)"):
        rig_config_from_dict(data)
    joint_of(data, "camera")["grbl"] = {"limit_switches": [-845.0, 839.0]}
    with pytest.raises(ConfigError, match=r"limit_switches \[-845, 839\] must contain the range \[-840, 840\]"):
        rig_config_from_dict(data)
    joint_of(data, "camera")["grbl"] = {"limit_switches": [-845.0, 845.0]}
    cfg = rig_config_from_dict(data)
    checks = {c.number: c for c in expected_settings(cfg.gantry)}
    assert checks[130].expected == 1690.0 and "limit_switches = [-845, 845]" in checks[130].source
    from btfrig.rig.config import load_rig_config as load

    for name in ("sim", "real", "firmata", "bonn03", "yale03"):        # the shipped rigs load
        load(Path(__file__).resolve().parents[2] / "configs" / f"{name}-rig.toml")


def test_a_move_to_the_switch_trips_alarm_1_as_the_firmware_does():
    """The controller has $21=1 while the range ends at the switches (the settings check
    skipped): a move to max reaches the trip point and GRBL halts with ALARM:1 there."""
    emu = emulator(settings={**commissioned_settings(CFG.gantry), 21: 1})
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        g.connect(check_settings=False)
        g.home()
        ax = CFG.gantry.axes[0]
        assert g.move_to({"camera": ax.max - 5.0})["camera"] == pytest.approx(ax.max - 5.0)   # inside: fine
        g.move_to({"camera": 0.0})
        with pytest.raises(GrblAlarm, match=r"ALARM:1 \(Hard limit triggered"):
            g.move_to({"camera": ax.max})
        assert emu.hard_limit_trips == 1
        assert emu.position()["camera"] == pytest.approx(ax.max, abs=1e-6)      # stopped at the trip point
        g.recover()                                                             # reset, $H pulls off the switch
        assert g.move_to({"camera": 100.0})["camera"] == pytest.approx(100.0)
        with pytest.raises(GrblAlarm, match="ALARM:1"):
            g.move_to({"camera": ax.min})                                       # the far switch too
    finally:
        g.close()
        emu.stop()


def test_with_the_switches_beyond_the_range_the_whole_range_is_reachable():
    cfg = hard_limit_cfg(limit_switches=[-845.0, 845.0])
    emu = emulator(cfg)
    g = GrblGantry(cfg, port=emu.port)
    try:
        g.connect()                                      # $130 = 1690, $21 = 1 agree with the config
        g.home()
        assert emu.position()["camera"] == pytest.approx(845.0 - cfg.homing_pulloff_mm)   # pulled off the switch
        assert g.positions()["camera"] == pytest.approx(845.0 - cfg.homing_pulloff_mm)
        for target in (840.0, -840.0, 0.0):
            assert g.move_to({"camera": target})["camera"] == pytest.approx(target)
            assert emu.position()["camera"] == pytest.approx(target)
        assert emu.hard_limit_trips == 0
    finally:
        g.close()
        emu.stop()
