"""DYNAMIXEL driver (official dynamixel-sdk, unmodified) against the Protocol 2.0 emulator on a pty."""

import time
from pathlib import Path

import pytest
from btfrig.rig.config import load_rig_config
from btfrig.rig.dynamixel import DxlBus, DxlServo
from btfrig.rig.errors import (
    DeviceDisconnected,
    DeviceTimeout,
    DxlCommError,
    DxlHardwareError,
    DxlModelError,
    DxlStatusError,
    LimitError,
)
from btfrig.rig.motion import Trapezoid
from btfrig.sim.emulators.dynamixel import build_packet, crc16, stuff, unstuff
from btfrig.sim.emulators.process import dynamixel_process
from dynamixel_sdk import PacketHandler
from dynamixel_sdk.robotis_def import COMM_SUCCESS

CFG = load_rig_config(Path(__file__).resolve().parents[2] / "configs" / "sim-rig.toml")
SCALE = 20.0
pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def bus():
    # the emulator runs in its own process, as a real servo would (see sim.emulators.process)
    emu = dynamixel_process(CFG.servos, time_scale=SCALE, seed=3, initial_deg={1: 10.0}).start()
    b = DxlBus(CFG.servos, port=emu.port)
    b.open()
    try:
        yield emu, b
    finally:
        b.close()
        emu.stop()


def paused_in_motion(emu, dxl_id: int = 1, past_deg: float | None = None, timeout_s: float = 10.0) -> None:
    """Wait until servo ``dxl_id`` moves (beyond ``past_deg``, upwards), then pause the
    emulator's clock there (one call in the emulator's process, under its lock: the move cannot
    end between the look and the pause), so a fault the test injects next lands mid-move however
    loaded the machine. The caller resumes the clock."""
    deadline = time.monotonic() + timeout_s
    past = "True" if past_deg is None else f"emu.angle_deg({dxl_id}) > {float(past_deg)!r}"
    while not emu.get(f"(emu.pause_clock(), True)[1] if emu._moving(servos[{dxl_id}]) and {past} else False"):
        assert time.monotonic() < deadline, "the servo did not start moving"
        time.sleep(0.001)


def turntable(b):
    return DxlServo(b, CFG.servos.servos[0])


def test_stuffing_and_crc_match_the_sdk():
    pk = PacketHandler(2.0)
    payload = bytes([0x00, 0xFF, 0xFF, 0xFD, 0x12])
    pkt = build_packet(1, 0x55, payload)
    assert b"\xff\xff\xfd\xfd" in pkt[7:]
    assert unstuff(stuff(payload)) == payload
    assert crc16(pkt[:-2]) == pk.updateCRC(0, list(pkt[:-2]), len(pkt) - 2)


def test_sdk_ping_and_read_raw(bus, monkeypatch):
    # the SDK's own reply budget is twice its USB latency timer (16 ms, a module constant): raised
    # here as for a slower adapter, so a busy test host does not time the raw SDK call out
    import dynamixel_sdk.port_handler

    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 100)
    emu, b = bus
    model, result, error = b.pk.ping(b.ph, 1)
    assert (model, result, error) == (1020, COMM_SUCCESS, 0)
    pos, result, _ = b.pk.read4ByteTxRx(b.ph, 1, 132)
    assert result == COMM_SUCCESS and pos == round(10.0 / 360 * 4096)


def test_connect_checks_the_table_and_writes_the_profiles(bus):
    emu, b = bus
    s = turntable(b)
    assert s.connect() == 1020
    assert s.table[11] == 4 and s.table[9] == 250 and s.table[63] == 52    # commissioned servo
    assert emu.get("servos[1].table[11]") == 4 and emu.get("servos[1].table[64]") == 1
    assert emu.get("servos[1].u32(112)") == 44 and emu.get("servos[1].u32(108)") == 6         # 60 deg/s, 120 deg/s^2 in servo units
    assert s.position() == pytest.approx(10.0, abs=0.05)


def test_multi_turn_move_timing_follows_trapezoid(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    t0 = time.monotonic()
    pos = s.move_to(400.0)                                  # more than one turn
    wall = time.monotonic() - t0
    assert pos == pytest.approx(400.0, abs=CFG.servos.servos[0].tolerance)
    assert emu.angle_deg(1) == pytest.approx(400.0, abs=0.05)
    v, a = s.profile
    model = Trapezoid(390.0, v, a).duration
    mv = emu.get("servos[1].moves[-1]")
    assert mv["t_end"] - mv["t_start"] == pytest.approx(model, rel=1e-3)
    assert wall >= model / SCALE                     # the move's wall time at the emulator's scale
    # the driver saw the end of motion at its first poll of Moving (122) or two after it (the
    # emulator's clock: a loaded host answers late in wall time, not in polls)
    polls = [(t, moving) for t, addr, n, moving in emu.get("servos[1].reads")
             if t >= mv["t_start"] and addr <= 122 < addr + n]
    after = [moving for t, moving in polls if t >= mv["t_end"]]
    assert 1 <= len(after) <= 2 and after[-1] == 0, polls


def test_wrong_model_number():
    emu = dynamixel_process(CFG.servos, time_scale=SCALE, model_override={1: 1060}).start()
    b = DxlBus(CFG.servos, port=emu.port)
    b.open()
    try:
        with pytest.raises(DxlModelError, match=r"model number 1060 \(XL430-W250\) but the config expects 1020"):
            turntable(b).connect()
        assert emu.get("servos[1].table[64]") == 0          # nothing was enabled
    finally:
        b.close()
        emu.stop()


def test_out_of_range_target_sends_nothing(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    n = emu.get("packets_in")
    with pytest.raises(LimitError, match=r"target 721.0 deg outside \[-720.0, 720.0\]; nothing sent"):
        s.start_move(721.0)
    assert emu.get("packets_in") == n


def test_status_error_is_named(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    with pytest.raises(DxlStatusError, match=r"error 7 \(access error\)") as ei:
        b.write(s.name, 1, 11, 1, 3)                        # EEPROM while torque is on
    assert ei.value.data[:4] == b"\xff\xff\xfd\x00" and emu.port in str(ei.value)


@pytest.mark.slow
def test_garbled_and_dropped_status_retried(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    r0 = b.stats["retries"]
    emu.inject("status", "garble", 1)
    assert s.position() == pytest.approx(10.0, abs=0.05)
    emu.inject("status", "drop", 1)
    assert s.position() == pytest.approx(10.0, abs=0.05)
    emu.inject("status", "mute", 2)
    assert s.position() == pytest.approx(10.0, abs=0.05)
    assert b.stats["retries"] - r0 == 4
    emu.inject("status", "mute", 10)
    with pytest.raises(DxlCommError, match=r"no valid status after 6 attempts.*There is no status packet"):
        s.position()


def test_late_status_is_awaited_not_resent():
    """A status that comes after the SDK's ~34 ms is awaited (``late_status_s``), not answered
    by a resend. The emulator holds the status until the driver is in that wait (its
    ``late_waits`` count), so the test does not depend on how loaded the machine is."""
    import threading

    emu = dynamixel_process(CFG.servos, time_scale=SCALE, seed=3, initial_deg={1: 10.0}).start()
    b = DxlBus(CFG.servos.model_copy(update={"late_status_s": 30.0}), port=emu.port)
    b.open()
    try:
        s = turntable(b)
        s.connect()
        r0, n0 = b.stats["retries"], emu.get("packets_in")
        w0, l0 = b.stats["late_waits"], b.stats["late_status"]     # (connect may have met a slow reply)
        emu.inject("status", "hold", 1)

        def release_when_waiting():
            deadline = time.monotonic() + 20
            while b.stats["late_waits"] == w0 and time.monotonic() < deadline:
                time.sleep(0.002)
            emu.release()

        t = threading.Thread(target=release_when_waiting)
        t.start()
        t0 = time.monotonic()
        assert s.position() == pytest.approx(10.0, abs=0.05)
        assert time.monotonic() - t0 >= 0.03              # the SDK's own wait ran out first
        t.join()
        assert b.stats["late_waits"] == w0 + 1 and b.stats["late_status"] == l0 + 1 and b.stats["retries"] == r0
        assert emu.get("packets_in") == n0 + 1            # the instruction went out once
    finally:
        b.close()
        emu.stop()


def test_overload_then_reboot_recovery(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    s.move_to(380.0)
    s.start_move(500.0)
    paused_in_motion(emu, past_deg=400.0)
    emu.overload(1)
    emu.resume_clock()
    with pytest.raises(DxlHardwareError, match="overload") as ei:
        s.wait(500.0, 5.0)
    assert ei.value.status == 0x20 and emu.get("servos[1].table[64]") == 0     # torque off: safe
    here = emu.angle_deg(1)
    assert 380.0 < here < 500.0
    pos = s.recover()
    assert pos == pytest.approx(here, abs=0.1)             # multi-turn offset restored after reboot
    assert emu.get("servos[1].table[70]") == 0
    assert s.move_to(450.0) == pytest.approx(450.0, abs=0.3)
    assert emu.angle_deg(1) == pytest.approx(450.0, abs=0.05)


def test_hardware_error_at_connect(bus):
    emu, b = bus
    emu.overload(1)
    with pytest.raises(DxlHardwareError, match="0x20 \\(overload\\)"):
        turntable(b).connect()


def test_stalled_servo_times_out_and_holds(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    s.start_move(200.0)
    paused_in_motion(emu, past_deg=50.0)
    emu.stall(1)
    emu.resume_clock()
    with pytest.raises(DeviceTimeout, match="not at 200.000 deg after 0.30 s"):
        s.wait(200.0, 0.3)
    emu.stall(1, False)
    # the goal was reset to where the horn stopped: it does not lunge on
    time.sleep(0.05)
    assert emu.angle_deg(1) < 200.0 - 1.0
    assert s.wait(s.position(), 1.0) < 200.0


def test_disconnect_mid_move(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    s.start_move(300.0)
    emu.disconnect()
    with pytest.raises((DeviceDisconnected, DxlCommError)) as ei:
        s.wait(300.0, 2.0)
    assert emu.port in str(ei.value)
    s.torque_off()                                          # safe path never raises


def test_unknown_status_error_number(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    emu.replace_next("status", list(build_packet(1, 0x55, bytes([0x09, 0, 0, 0, 0]))))
    with pytest.raises(DxlStatusError, match=r"error 9 \(unknown error number\)") as ei:
        s.position()
    assert ei.value.data == build_packet(1, 0x55, bytes([0x09, 0, 0, 0, 0]))


def test_garbled_instruction_gets_crc_error_and_is_resent(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    r0 = b.stats["retries"]
    for _ in range(6):
        emu.inject("rx", "garble", 1)             # the servo receives a corrupted READ
        assert s.position() == pytest.approx(10.0, abs=0.05)
    # a hit in the body fails the CRC (status error 3: resent); a hit in the header or id goes
    # unanswered (SDK timeout: resent); either way exactly one retry per corrupted packet
    assert emu.get("crc_errors") >= 1 and b.stats["retries"] - r0 == 6


def test_factory_servo_is_a_mismatch_and_apply_settings_fixes_it():
    """A servo from the factory is in Position mode (11 = 3): the driver says so instead of
    silently rewriting EEPROM; apply_settings writes the config's values with torque off."""
    data = CFG.servos.model_dump()
    data["servos"][0].update(return_delay_us=0, reverse=True)
    from btfrig.rig.config import ServoBusConfig
    from btfrig.rig.errors import DxlSettingsError

    cfg = ServoBusConfig.model_validate(data)
    emu = dynamixel_process(cfg, time_scale=SCALE, eeprom=None).start()
    b = DxlBus(cfg, port=emu.port)
    b.open()
    try:
        s = DxlServo(b, cfg.servos[0])
        with pytest.raises(DxlSettingsError) as ei:
            s.connect()
        msg = str(ei.value)
        assert "Operating Mode (address 11) is 3 on the servo, 4 in the config" in msg
        assert "Return Delay Time (2 us) (address 9) is 250 on the servo, 0 in the config" in msg
        assert "Drive Mode" in msg and "reverse = true" in msg and "--apply-settings" in msg
        assert emu.get("servos[1].table[64]") == 0                  # nothing was enabled
        s.connect(check_settings=False)
        written = s.apply_settings()
        assert {(a, old, new) for a, old, new in written} == {(11, 3, 4), (9, 250, 0), (10, 0, 1)}
        assert emu.get("servos[1].table[11]") == 4 and emu.get("servos[1].table[9]") == 0
        s.connect()                                                   # checks clean now
        assert emu.get("servos[1].table[64]") == 1
    finally:
        b.close()
        emu.stop()


def test_shutdown_and_velocity_limit_are_checked(bus):
    emu, b = bus
    s = turntable(b)
    s.connect()
    s.torque_off()
    b.write(s.name, 1, 63, 1, 0x04)           # only overheating drops torque
    b.write(s.name, 1, 44, 4, 20)             # Velocity Limit below the profile (44 units)
    from btfrig.rig.errors import DxlSettingsError

    with pytest.raises(DxlSettingsError) as ei:
        s.connect()
    msg = str(ei.value)
    assert "Shutdown (address 63) is 4 on the servo, 52 in the config" in msg
    assert "Velocity Limit (0.229 rev/min) (address 44) is 20 on the servo, >= 44 in the config" in msg


def test_recover_at_connect_without_a_known_angle(bus):
    """A new process (``btfrig devices --recover``) has no last angle: the servo's own count,
    read before the reboot, says which turn it is in, and the reboot's lost turns go into
    Homing Offset, so the next process reads the same angle."""
    emu, b = bus
    s = turntable(b)
    s.connect()
    s.move_to(-300.0)
    emu.overload(1)
    s2 = turntable(b)                                   # no memory of the angle
    with pytest.raises(DxlHardwareError):
        s2.connect()
    s2.connect(recover=True)
    assert s2.recovered == ["overload"] and emu.get("servos[1].table[70]") == 0
    assert s2.position() == pytest.approx(-300.0, abs=0.1)   # not 60 (the reboot's one-turn reading)
    assert emu.get("servos[1].table[64]") == 1
    s3 = turntable(b)                                   # the next process
    s3.connect()
    assert s3.position() == pytest.approx(-300.0, abs=0.1)


@pytest.mark.parametrize("stood", [300.0, -60.0, 660.0])
def test_recover_in_a_fresh_process_homes_the_turntable_the_short_way(bus, stood):
    """The turntable stood at 300 deg; a fresh --recover took it for -60 (the reading nearest
    home of the four inside [-720, 720]) and homed it a full turn away (next process: 360)."""
    emu, b = bus
    s = turntable(b)
    s.connect()
    s.move_to(stood)
    emu.overload(1)
    s2 = turntable(b)
    s2.connect(recover=True)
    assert s2.position() == pytest.approx(stood, abs=0.1)
    s2.home()
    assert emu.angle_deg(1) == pytest.approx(0.0, abs=0.3)        # physically home, not a turn away
    s3 = turntable(b)
    s3.connect()
    assert s3.position() == pytest.approx(0.0, abs=0.3)


def test_the_servo_reads_within_one_turn_after_power_up_and_reboot():
    """e-Manual, Present Position(132): reset to an absolute position within one full rotation
    at power-up and on REBOOT, plus Homing Offset(20); continuous otherwise."""
    emu = dynamixel_process(CFG.servos, time_scale=SCALE, initial_deg={1: -300.0, 2: 20.0},
                            eeprom={2: {20: (4, 4096)}}).start()
    b = DxlBus(CFG.servos, port=emu.port)
    b.open()
    try:
        p1, _ = b.read("t", 1, 132, 4, signed=True)
        p2, _ = b.read("a", 2, 132, 4, signed=True)
        assert p1 * 360 / 4096 == pytest.approx(60.0, abs=0.1)         # -300 powers up as 60
        assert p2 * 360 / 4096 == pytest.approx(380.0, abs=0.1)        # 20 + one turn of Homing Offset
        b.write("t", 1, 11, 1, 4)
        b.write("t", 1, 64, 1, 1)
        b.write("t", 1, 116, 4, 4096 + 2048)                             # 540 in the servo's count
        deadline = time.monotonic() + 5
        while b.read("t", 1, 122, 1)[0] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.angle_deg(1) == pytest.approx(180.0, abs=0.1)       # true -300 + 480
        b.transact("t", 1, 0x08, [])                                     # REBOOT
        deadline = time.monotonic() + 5
        while True:
            try:
                p1, _ = b.read("t", 1, 132, 4, signed=True)
                break
            except DxlCommError:
                assert time.monotonic() < deadline
        assert p1 * 360 / 4096 == pytest.approx(180.0, abs=0.1)        # 540 restarts as 180
    finally:
        b.close()
        emu.stop()


def test_a_power_up_reading_outside_the_limits_takes_the_only_turn_inside_them():
    """The arc (limits [-200, 200]) powered up at -30 deg reads 330: the only equivalent inside
    the limits is -30, written into Homing Offset; homing then turns it 30 deg, not 330."""
    emu = dynamixel_process(CFG.servos, time_scale=SCALE, initial_deg={2: -30.0}).start()
    b = DxlBus(CFG.servos, port=emu.port)
    b.open()
    try:
        arc = DxlServo(b, CFG.servos.servos[1])
        arc.connect()
        assert arc.position() == pytest.approx(-30.0, abs=0.1) and "Homing Offset" in arc.turn_note
        assert b.read("a", 2, 20, 4, signed=True)[0] == -4096
        arc.home()
        assert emu.angle_deg(2) == pytest.approx(0.0, abs=0.3)
        assert len(emu.get("servos[2].moves")) == 1
    finally:
        b.close()
        emu.stop()


def test_an_ambiguous_turn_is_refused_and_names_the_candidates():
    """Turntable limits [-720, 720]: a power-up reading outside them (Homing Offset 3 turns)
    has four equivalents inside; and a servo whose angle cannot be read before its reboot is
    not rebooted (it keeps its count)."""
    from btfrig.rig.errors import DeviceError

    from btfrig.sim.emulators.dynamixel import commissioned_eeprom

    eeprom = commissioned_eeprom(CFG.servos)
    eeprom[1][20] = (4, 3 * 4096)
    emu = dynamixel_process(CFG.servos, time_scale=SCALE, initial_deg={1: 90.0}, eeprom=eeprom).start()
    b = DxlBus(CFG.servos.model_copy(update={"retries": 1, "late_status_s": 0.0}), port=emu.port)
    b.open()
    try:
        s = turntable(b)
        with pytest.raises(DeviceError, match=r"reads 1170.00 deg, and -630.00, -270.00, 90.00, 450.00 deg are all "
                                              r"inside the joint's limits \[-720, 720\]"):
            s.connect()
        assert emu.get("servos[1].moves") == [] and emu.get("servos[1].table[64]") == 0   # nothing moved
        b.write("t", 1, 20, 4, 0)
        s.connect()
        emu.overload(1)
        s2 = turntable(b)
        emu.inject("status", "mute", 2)                              # the read before the reboot fails
        with pytest.raises(DeviceError, match="could not be read before the REBOOT.*Not rebooted"):
            s2.recover()
        assert emu.get("servos[1].table[70]") == 0x20                 # still in error: count kept
        assert s2.recover() == pytest.approx(90.0, abs=0.1)
    finally:
        b.close()
        emu.stop()


@pytest.mark.slow
def test_one_read_gives_moving_and_position_and_a_clocked_wait_polls_sparsely():
    """The block read 122-135 gives what the two separate reads give; a wait that knows the rig's
    clock (real time here) polls every 100 ms until shortly before the planned end (a bare
    time.sleep polls every poll_interval_s all the way, about 70 times on this move), and still
    ends on time."""
    from btfrig.rig.motion import WallClock

    emu = dynamixel_process(CFG.servos, time_scale=1.0, seed=3, initial_deg={1: 10.0}).start()
    b = DxlBus(CFG.servos, port=emu.port)
    b.open()
    try:
        s = turntable(b)
        s.connect()
        assert s.moving_position() == (0, pytest.approx(s.position(), abs=1e-9))
        s.settle_wait = WallClock()
        polls: list[float] = []                              # when each poll was made
        read = s.moving_position

        def timed_read():
            polls.append(time.monotonic())
            return read()

        s.moving_position = timed_read
        t0 = time.monotonic()
        expected = s.start_move(40.0)                        # 30 deg: a 1 s triangle
        s.wait(40.0, 5.0, expected_s=expected, started=t0)
        wall = time.monotonic() - t0
        assert emu.angle_deg(1) == pytest.approx(40.0, abs=0.05)
        # sparse (every 100 ms) until shortly before the planned end; the fast polls after it, as
        # many as the end takes to be seen, depend on the host's load
        early = [t for t in polls if t - t0 < 0.9 * expected]
        assert len(early) <= 0.9 * expected / 0.1 + 2, (len(early), [round(t - t0, 3) for t in polls])
        assert len(polls) < 0.5 * expected / CFG.servos.poll_interval_s, len(polls)   # a bare sleep: every poll
        assert wall >= expected
        # and still ends on time: the end of motion seen at the first poll of Moving after it or
        # the next (the emulator's clock; a loaded host answers late in wall time, not in polls)
        mv = emu.get("servos[1].moves[-1]")
        after = [moving for t, addr, n, moving in emu.get("servos[1].reads")
                 if t >= mv["t_end"] and addr <= 122 < addr + n]
        assert 1 <= len(after) <= 2 and after[-1] == 0, after
    finally:
        b.close()
        emu.stop()


def test_a_call_to_the_emulator_process_cut_short_leaves_no_reply_for_the_next():
    """An interrupt between a request to the emulator's process and its reply (Ctrl-C while the
    simulated camera reads the servos' angles) leaves that reply in the pipe; the next call reads
    past it and returns its own (before, it returned the stale reply: the rig's stop saw the
    angles where it asked whether the servos move)."""
    emu = dynamixel_process(CFG.servos, time_scale=SCALE, initial_deg={1: 10.0}).start()
    try:
        real = emu._proc.stdout

        class CutShort:
            def readline(self):
                emu._proc.stdout = real           # once: as if the interrupt came before the reply
                raise KeyboardInterrupt

        emu._proc.stdout = CutShort()
        with pytest.raises(KeyboardInterrupt):
            emu.position()
        assert emu.get("[emu._moving(s) for s in emu.servos.values()]") == [0, 0]
        assert emu.angle_deg(1) == pytest.approx(10.0)
    finally:
        emu.stop()
