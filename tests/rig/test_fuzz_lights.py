"""Fuzzing the light controller's line protocol: framed replies (checksums), the ID?, STATE? and
TEMP? payloads, and the driver's transaction loop on any byte stream."""

from conftest import fuzz_settings, parses_or_refuses
from hypothesis import given
from hypothesis import strategies as st
from test_fuzz_grbl import StreamSerial, _split, mutated

from btfrig.rig.config import LightControllerConfig
from btfrig.rig.lights import LightController, frame, parse_ident, parse_reply, parse_state, parse_temperatures

PAYLOADS = ["OK ID? BTFLIGHT 1.2 ARCS 2 LEDS 12,12", "OK SOLO", "OK OFF", "OK STATE? 2 0:3:1000 1:0:500 WDT",
            "OK TEMP? 31.5 29.0", "ERR SET 3 no such LED", "ERR ? 5 checksum", "!WATCHDOG", "!OVERTEMP", "OK HB"]
VALID = [frame(p).rstrip(b"\n") for p in PAYLOADS]


@fuzz_settings(300)
@given(line=mutated(VALID))
def test_parse_reply_classifies_any_line(line):
    kind, r = parses_or_refuses("lights.parse_reply", parse_reply, line, max_bytes=1 << 20)
    assert kind == "value" and r.kind in ("ok", "err", "push", "garbled", "malformed", "other")
    if r.kind == "ok":
        for fn, name in ((parse_ident, "ident"), (parse_state, "state"), (parse_temperatures, "temperatures")):
            parses_or_refuses(f"lights.parse_{name}", fn, r.rest, max_bytes=1 << 20)


@fuzz_settings(200)
@given(text=st.one_of(st.text(max_size=200),
                      st.sampled_from(["BTFLIGHT 1.2 ARCS 2 LEDS 12,12", "2 0:3:1000 1:0:500 WDT", "31.5 29.0"])
                      .flatmap(lambda t: st.just(t) | st.text(max_size=40).map(lambda x: t + x))))
def test_payload_parsers_return_a_value_or_none(text):
    for fn, name in ((parse_ident, "ident"), (parse_state, "state"), (parse_temperatures, "temperatures")):
        kind, val = parses_or_refuses(f"lights.parse_{name}", fn, text, max_bytes=1 << 20)
        assert kind == "value"
    st_ = parse_state(text)
    if st_ is not None:
        assert all(0.0 <= v <= 1.0 for v in st_["on"].values())


CFG = LightControllerConfig.model_validate({"port": "fuzz", "reply_timeout_s": 0.002, "retries": 1,
                                            "heartbeat_s": 0.5, "watchdog_s": 2.0})
streams = st.lists(mutated(VALID).map(lambda b: b + b"\n"), max_size=5).map(b"".join).flatmap(
    lambda data: st.lists(st.integers(1, 64), max_size=20).map(lambda cuts: _split(data, cuts)))


@fuzz_settings(100)
@given(chunks=streams, cmd=st.sampled_from(["ID?", "STATE?", "TEMP?", "OFF", "SOLO 0 1 1000"]))
def test_transaction_ends_in_a_value_or_a_device_error(chunks, cmd):
    lc = LightController(CFG)
    lc.ser = StreamSerial(chunks)
    lc.leds_per_arc = [12, 12]
    call = {"STATE?": lc.state, "TEMP?": lc.temperatures}.get(cmd, lambda: lc.transact(cmd))
    parses_or_refuses(f"lights.driver.{cmd.split()[0]}", call, max_bytes=4 << 20)
