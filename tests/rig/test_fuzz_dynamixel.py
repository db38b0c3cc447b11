"""Fuzzing DYNAMIXEL Protocol 2.0 status packets through the official SDK's receiver and the
driver around it: whatever bytes the bus returns (garbled, cut, another id, a wrong length with
a valid CRC), a transaction ends in a value or a DeviceError, never another exception or a hang."""

from unittest import mock

from conftest import fuzz_settings, mutated_bytes, parses_or_refuses
from dynamixel_sdk import PortHandler
from hypothesis import given
from hypothesis import strategies as st

from btfrig.rig.config import ServoBusConfig
from btfrig.rig.dynamixel import DxlBus, DxlServo
from btfrig.sim.emulators.dynamixel import build_packet, crc16

BUS = ServoBusConfig.model_validate({"port": "fuzz", "retries": 1, "late_status_s": 0.0, "poll_interval_s": 0.001,
                                     "servos": [{"joint": "turntable", "id": 1, "min": -720.0, "max": 720.0,
                                                 "max_velocity": 60.0, "acceleration": 120.0}]})


class FuzzPort(PortHandler):
    """The SDK's port with the bus replaced by a finite byte stream (then silence): every wait
    ends when the stream is used up, so a receiver that loops shows up as a failure, not a hang."""

    def __init__(self, data: bytes):
        super().__init__("fuzz")
        self.is_open = True
        self.data = bytearray(data)
        self.polls = 0
        self.calls = 0

    def clearPort(self):
        pass

    def writePort(self, packet):
        return len(packet)

    def readPort(self, length):
        self.calls += 1
        assert self.calls < 100_000, "the receiver keeps reading: a hang"
        n = max(0, int(length))
        out = list(self.data[:n])
        del self.data[:n]
        return out

    def getBytesAvailable(self):
        return len(self.data)

    def setPacketTimeout(self, packet_length):
        self.polls = 0

    def setPacketTimeoutMillis(self, msec):
        self.polls = 0

    def isPacketTimeout(self):
        self.polls += 1
        return not self.data and self.polls > 1


def status(dxl_id: int, error: int, params: bytes) -> bytes:
    return build_packet(dxl_id, 0x55, bytes([error]) + params)


VALID = [status(1, 0, (4096).to_bytes(4, "little")), status(1, 0, bytes([0x44, 0x03, 0x2A])), status(1, 0x80, b"\x00"),
         status(2, 0, b"\x01\x02\x03\x04"), status(1, 4, b""), status(1, 0, b"\xff\xff\xfd\xfd\x00\x00")]


def with_crc(data: bytes) -> bytes:
    """The same bytes with a valid CRC over them (so the receiver's checks after the CRC run)."""
    if len(data) <= 2:
        return data
    c = crc16(data[:-2])
    return data[:-2] + bytes([c & 0xFF, c >> 8])


packet = st.tuples(mutated_bytes(VALID, ops=("set", "drop", "insert", "cut", "word"), max_ops=5), st.booleans()).map(
    lambda t: with_crc(t[0]) if t[1] else t[0])
stream = st.one_of(st.lists(packet, min_size=0, max_size=4).map(b"".join), st.binary(max_size=200))


@fuzz_settings(200)
@given(data=stream, n=st.sampled_from([1, 2, 4]))
def test_read_transaction_ends_in_a_value_or_a_device_error(data, n):
    bus = DxlBus(BUS)
    bus.ph = FuzzPort(data)
    with mock.patch("btfrig.rig.dynamixel.time.sleep"):      # the retry backoff: no wall time here
        kind, val = parses_or_refuses("dynamixel.bus.read", bus.read, "servo (fuzz)", 1, 132, n, True,
                                      max_bytes=4 << 20)
    if kind == "value":
        value, err = val
        assert -(1 << (8 * n - 1)) <= value < (1 << (8 * n - 1)) and 0 <= err <= 255


@fuzz_settings(100)
@given(data=stream, op=st.sampled_from(["ping", "position", "hardware_error"]))
def test_servo_calls_end_in_a_value_or_a_device_error(data, op):
    bus = DxlBus(BUS)
    bus.ph = FuzzPort(data)
    servo = DxlServo(bus, BUS.servos[0])
    with mock.patch("btfrig.rig.dynamixel.time.sleep"):
        parses_or_refuses(f"dynamixel.servo.{op}", getattr(servo, op), max_bytes=4 << 20)
