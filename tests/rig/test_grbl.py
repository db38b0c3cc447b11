"""GRBL driver against the GRBL emulator over a pty."""

import time
from pathlib import Path

import pytest
from btfrig.rig.config import load_rig_config
from btfrig.rig.errors import DeviceDisconnected, DeviceTimeout, GrblAlarm, GrblError, LimitError, ProtocolError
from btfrig.rig.grbl import GrblGantry
from btfrig.rig.motion import Trapezoid
from btfrig.sim.emulators.grbl import GrblEmulator

CFG = load_rig_config(Path(__file__).resolve().parents[2] / "configs" / "sim-rig.toml")
SCALE = 20.0
pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def rig():
    emu = GrblEmulator(CFG.gantry, time_scale=SCALE, seed=1).start()
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        yield emu, g
    finally:
        g.close()
        emu.stop()


def test_banner_alarm_lock_and_homing(rig):
    emu, g = rig
    assert g.connect() == "1.1h"
    assert g.status().state == "Alarm"                     # homing enabled: locked at power-up
    with pytest.raises(GrblError) as ei:
        g.command("G0 X10")
    assert ei.value.code == 9 and "alarm" in ei.value.meaning
    assert g.port in str(ei.value) and "error:9" in str(ei.value)
    g.home()
    st = g.status()
    assert st.state == "Idle" and st.mpos[0] == pytest.approx(CFG.gantry.axes[0].home)


def test_move_timing_follows_trapezoid(rig):
    emu, g = rig
    g.connect()
    g.home()
    t0 = time.monotonic()
    pos = g.move_to({"camera": 400.0})
    wall = time.monotonic() - t0
    assert pos["camera"] == pytest.approx(400.0, abs=1e-3)
    ax = CFG.gantry.axes[0]
    model = Trapezoid(400.0, ax.max_velocity, ax.acceleration).duration       # 4.5 s emulated
    move = emu.moves_done[-1]
    assert move["t_end"] - move["t_start"] == pytest.approx(model, rel=1e-9)
    # the driver saw the end of motion within a few polls of the model (wall clock, scaled)
    assert model / SCALE <= wall < model / SCALE + 0.5 + ax.settle_s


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
    g.start_move({"camera": 800.0})
    time.sleep(0.05)
    g.feed_hold()
    deadline = time.monotonic() + 2
    while g.status().state != "Hold:0":
        assert time.monotonic() < deadline
    p1 = g.positions()["camera"]
    assert 0 < p1 < 800
    time.sleep(0.05)
    assert g.positions()["camera"] == pytest.approx(p1)   # held: not moving
    g.resume()
    assert g.wait_idle(5.0, {"camera": 800.0})["camera"] == pytest.approx(800.0)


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


def test_stalled_axis_times_out_and_holds(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": 300.0})
    emu.stall("X")
    with pytest.raises(DeviceTimeout, match="motion not finished after 0.30 s.*feed hold sent"):
        g.wait_idle(0.3, {"camera": 300.0})
    assert g.status().state.startswith("Hold")            # rig left safe: motion stopped


def test_alarm_mid_move(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": 600.0})
    time.sleep(0.02)
    emu.alarm(1)
    with pytest.raises(GrblAlarm) as ei:
        g.wait_idle(5.0)
    assert ei.value.code == 1 and "Hard limit" in ei.value.meaning
    # recovery: re-home clears the alarm and the gantry moves again
    g.home()
    assert g.move_to({"camera": 10.0})["camera"] == pytest.approx(10.0)


def test_disconnect_mid_move(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": 600.0})
    emu.disconnect()
    with pytest.raises((DeviceDisconnected, DeviceTimeout, ProtocolError)) as ei:
        g.wait_idle(2.0)
    assert g.port in str(ei.value)
    g.stop()                                              # make_safe path never raises


def test_soft_reset_while_moving_raises_alarm_3(rig):
    emu, g = rig
    g.connect()
    g.home()
    g.start_move({"camera": 600.0})
    g.soft_reset()
    assert any(m == "ALARM:3" for m in g.messages)
    assert g.status().state == "Alarm"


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
    emu.alarm(1)
    with pytest.raises(GrblAlarm) as ei:
        g.status()
    assert ei.value.code == 42 and ei.value.meaning == "unknown alarm code"


def test_wrong_banner_is_rejected():
    emu = GrblEmulator(CFG.gantry, time_scale=SCALE)
    emu.start()
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        emu.replace_next("banner", b"\r\nMarlin 2.1 ready\r\n")
        with pytest.raises(ProtocolError, match="expected the 'Grbl 1.1x' banner") as ei:
            g.connect()
        assert b"Marlin" in ei.value.data
    finally:
        g.close()
        emu.stop()


def test_homing_disabled_on_controller_is_error_5():
    emu = GrblEmulator(CFG.gantry, time_scale=SCALE, homing_enabled=False).start()
    g = GrblGantry(CFG.gantry, port=emu.port)
    try:
        g.connect()
        assert g.status().state == "Idle"
        with pytest.raises(GrblError) as ei:
            g.home()
        assert ei.value.code == 5 and "Homing cycle is not enabled" in ei.value.meaning
    finally:
        g.close()
        emu.stop()


def test_controller_soft_limit_alarm_2(rig):
    emu, g = rig
    g.connect()
    g.home()
    # bypassing the driver's own check, the controller's soft limits still catch it
    with pytest.raises(GrblAlarm) as ei:
        g.command("G1 X2000 F600")
    assert ei.value.code == 2 and "exceeds machine travel" in ei.value.meaning
    assert g.positions()["camera"] == pytest.approx(0.0)   # nothing moved
