"""The Firmata lights backend (a client of the published Firmata messages) against the
StandardFirmata emulator on a pty (sim/emulators/firmata.py cites protocol.md)."""

import time
from pathlib import Path

import pytest
from btfrig.rig.config import LightControllerConfig, load_rig_config
from btfrig.rig.errors import DeviceError, LightError
from btfrig.rig.firmata import (
    FirmataLights,
    FirmataParseError,
    FirmataParser,
    encode_digital_port,
    encode_pwm,
    sysex,
)
from btfrig.sim.emulators.firmata import FirmataEmulator

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
pytestmark = pytest.mark.timeout(30)
PINS = [[2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]]


def cfg(**over) -> LightControllerConfig:
    data = {"port": "sim", "protocol": "firmata", "pins": PINS, "reply_timeout_s": 0.3, "heartbeat_s": 0.1,
            "watchdog_s": 0.5, **over}
    return LightControllerConfig.model_validate(data)


@pytest.fixture
def board():
    emu = FirmataEmulator(PINS, "uno").start()
    lights = FirmataLights(cfg(), port=emu.port)
    try:
        yield emu, lights
    finally:
        lights.close()
        emu.stop()


def test_parser_decodes_the_published_messages():
    p = FirmataParser()
    name = b"".join(bytes([c, 0]) for c in b"StandardFirmata.ino")
    msgs = p.feed(bytes([0xF9, 2, 5, 0xF0, 0x79, 2, 5]) + name + bytes([0xF7]) + encode_digital_port(1, 0b101)
                  + bytes([0xF0, 0x6E, 13, 1, 1, 0xF7, 0xF0, 0x6C, 0, 1, 1, 1, 0x7F, 0x7F, 0xF7]))
    assert [m.kind for m in msgs] == ["version", "firmware", "digital", "pin_state", "capability"]
    assert msgs[0].args == (2, 5) and msgs[1].args == (2, 5, "StandardFirmata.ino")
    assert msgs[2].args == (1, 0b101) and msgs[3].args == (13, 1, 1)
    assert msgs[4].args == ({0: 1, 1: 1}, {})
    ext = p.feed(encode_pwm(20, 200))                     # pins above 15: extended analog sysex
    assert ext[0].kind == "sysex" and ext[0].args == (0x6F, bytes([20, 200 & 0x7F, 200 >> 7]))
    assert encode_pwm(9, 200) == bytes([0xE9, 200 & 0x7F, 1]) and sysex(0x6D, 9) == bytes([0xF0, 0x6D, 9, 0xF7])


@pytest.mark.parametrize("bad", [bytes([0x05]), bytes([0xF0, 0x6E, 1, 0x90]), bytes([0xF0, 0x6C, 1, 0xF7]),
                                 bytes([0xC5, 1, 2])])
def test_parser_error_contract(bad):
    p = FirmataParser()
    with pytest.raises(FirmataParseError) as ei:
        p.feed(bad + bytes([0xF9, 2, 5]))
    assert isinstance(ei.value, ValueError)
    # the parser resynchronises on the next command byte: the version after the junk is kept
    assert [m.kind for m in ei.value.messages] == ["version"]


def test_connect_identifies_the_sketch_and_solo_lights_one_pin(board):
    emu, lights = board
    ident = lights.connect()
    assert "StandardFirmata.ino 2.5" in ident and "LEDS 12" in ident
    assert emu.modes[2] == 1 and emu.modes[13] == 1                 # OUTPUT
    lights.solo(0, 7)                                                 # pin 9, port 1
    assert emu.lit() == {(0, 7): 1.0}
    lights.solo(0, 3)                                                 # pin 5, port 0
    assert emu.lit() == {(0, 3): 1.0}
    assert lights.state()["on"] == {(0, 3): 1.0}
    lights.off()
    assert emu.lit() == {}
    with pytest.raises(LightError, match=r"level 0.5: these LEDs are switched on or off only"):
        lights.solo(0, 1, 0.5)
    with pytest.raises(LightError, match="no LED 12 on arc 0"):
        lights.solo(0, 12)
    with pytest.raises(LightError, match="no temperature sensing"):
        lights.temperatures()


def test_pwm_dimming_on_pwm_pins():
    pins = [[3, 5, 6]]
    emu = FirmataEmulator(pins, "uno").start()
    lights = FirmataLights(cfg(pins=pins, pwm=True), port=emu.port)
    try:
        lights.connect()
        lights.solo(0, 1, 0.5)
        assert emu.lit() == {(0, 1): pytest.approx(128 / 255)}
        lights.solo(0, 2, 1.0)
        assert emu.lit() == {(0, 2): 1.0}
    finally:
        lights.close()
        emu.stop()


def test_pwm_on_a_pin_without_pwm_is_refused_at_connect():
    emu = FirmataEmulator([[2, 3]], "uno").start()
    lights = FirmataLights(cfg(pins=[[2, 3]], pwm=True), port=emu.port)
    try:
        with pytest.raises(LightError, match=r"pin 2 \(arc 0, LED 0\) cannot be PWM on this board"):
            lights.connect()
    finally:
        lights.close()
        emu.stop()


def test_a_garbled_reply_is_caught_by_the_read_back(board):
    emu, lights = board
    lights.connect()
    r0 = lights.stats["retries"]
    emu.inject("reply", "garble", 1)
    lights.solo(0, 5)
    assert emu.lit() == {(0, 5): 1.0}
    emu.inject("rx", "drop", 1)                 # a byte of the write lost on the way to the board
    lights.solo(0, 6)
    assert emu.lit() == {(0, 6): 1.0}
    assert lights.stats["retries"] > r0


def test_safe_off_resets_the_board_and_the_next_command_restores_the_modes(board):
    emu, lights = board
    lights.connect()
    lights.solo(0, 0)
    lights.safe_off()                             # make_safe: pins low, then SYSTEM_RESET
    assert emu.lit() == {}
    lights.solo(0, 11)
    assert emu.lit() == {(0, 11): 1.0}


def test_heartbeat_detects_a_dead_board(board):
    emu, lights = board
    lights.connect()
    deadline = time.monotonic() + 5                 # a loaded host delays the heartbeat thread
    while lights.stats["heartbeats"] < 2:
        assert time.monotonic() < deadline, lights.stats
        time.sleep(0.05)
    assert lights.heartbeat_error is None
    emu.disconnect()
    deadline = time.monotonic() + 5
    while lights.heartbeat_error is None:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    with pytest.raises(DeviceError):
        lights.solo(0, 1)


def test_firmata_rig_config_maps_pins_to_leds():
    rig = load_rig_config(CONFIGS / "firmata-rig.toml")
    assert rig.light_controller.protocol == "firmata" and rig.light_controller.serial_baudrate == 57600
    bad = rig.model_dump()
    bad["light_controller"]["pins"] = [[2, 3]]
    from btfrig.core.config import ConfigError
    from btfrig.rig.config import rig_config_from_dict

    with pytest.raises(ConfigError, match=r"light_controller.pins\[0\]: arc 0 has 12 LEDs, 2 pins given"):
        rig_config_from_dict(bad)
