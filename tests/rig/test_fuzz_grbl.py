"""Fuzzing the GRBL reply parsers and the driver's read path: any line, any byte stream from the
controller ends in a value or a DeviceError (no other exception, no hang, bounded memory)."""

from conftest import fuzz_settings, mutated_bytes, parses_or_refuses
from hypothesis import given
from hypothesis import strategies as st

from btfrig.rig.config import GantryConfig
from btfrig.rig.grbl import GrblGantry, parse_line, parse_status

VALID = [b"ok", b"error:9", b"ALARM:1", b"[MSG:'$H'|'$X' to unlock]", b"Grbl 1.1h ['$' for help]",
         b"<Idle|MPos:0.000,10.500,-3.250|FS:0,0>", b"<Run|MPos:1.000,2.000,3.000|FS:600,0|Ov:100,100,100>",
         b"<Hold:0|MPos:0.000,0.000,0.000|FS:0,0>", b"$110=6000.000", b"$22=1"]


def mutated(valid: list[bytes]):
    """A valid line with bytes flipped, dropped, inserted or the line cut (the faults a serial line
    really produces), or arbitrary bytes."""
    return st.one_of(mutated_bytes(valid, ops=("flip", "drop", "insert", "cut")), st.binary(max_size=300))


@fuzz_settings(300)
@given(line=st.one_of(mutated(VALID), st.text(max_size=300).map(str.encode)))
def test_parse_line_classifies_any_line(line):
    text = line.decode("ascii", "replace")
    kind, parsed = parses_or_refuses("grbl.parse_line", parse_line, text, max_bytes=1 << 20)
    assert kind == "value" and parsed.kind in ("ok", "error", "alarm", "message", "banner", "status", "setting",
                                               "malformed", "other")
    st_ = parse_status(text)
    if st_ is not None:
        assert len(st_.mpos) == 3 and parsed.kind == "status"


class StreamSerial:
    """A serial port whose controller side sends ``chunks`` then stays silent."""

    def __init__(self, chunks: list[bytes]):
        self.chunks = list(chunks)
        self.written = bytearray()

    @property
    def in_waiting(self):
        return len(self.chunks[0]) if self.chunks else 0

    def read(self, n):
        return self.chunks.pop(0) if self.chunks else b""

    def write(self, data):
        self.written += data

    def flush(self):
        pass

    def reset_input_buffer(self):
        pass

    def close(self):
        pass


CFG = GantryConfig.model_validate({"port": "fuzz", "reply_timeout_s": 0.002, "status_retries": 1, "axes": [
    {"joint": "camera", "letter": "X", "min": -100.0, "max": 100.0, "max_velocity": 10.0, "acceleration": 10.0}]})


def gantry(chunks) -> GrblGantry:
    g = GrblGantry(CFG)
    g.ser = StreamSerial(chunks)
    return g


lines = st.lists(mutated(VALID).map(lambda b: b + b"\r\n"), max_size=5)
streams = st.one_of(lines.map(b"".join), st.binary(max_size=600)).flatmap(
    lambda data: st.lists(st.integers(1, 64), max_size=20).map(lambda cuts: _split(data, cuts)))


def _split(data: bytes, cuts: list[int]) -> list[bytes]:
    out, i = [], 0
    for c in cuts:
        if i >= len(data):
            break
        out.append(data[i:i + c])
        i += c
    if i < len(data):
        out.append(data[i:])
    return out


@fuzz_settings(100)
@given(chunks=streams, op=st.sampled_from(["status", "command", "positions"]))
def test_driver_read_path_ends_in_a_value_or_a_device_error(chunks, op):
    g = gantry(chunks)
    call = {"status": g.status, "command": lambda: g.command("G21 G90"), "positions": g.positions}[op]
    kind, val = parses_or_refuses(f"grbl.driver.{op}", call, max_bytes=4 << 20)
    if kind == "value" and op == "status":
        assert val.state and len(val.mpos) == 3


def test_a_line_without_end_is_refused_not_buffered():
    g = gantry([b"<Idle|MPos:" + b"1" * 100_000])
    kind, err = parses_or_refuses("grbl.driver.status", g.status)
    assert kind == "error" and "no line end within 256 bytes" in str(err)
    assert len(g._buf) <= 256
