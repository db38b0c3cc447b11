"""Fuzzing the EXR reader: a damaged or crafted OpenEXR file is read or refused with a
FileFormatError; a declared data window beyond the limits is refused before the pixels are read."""

import tempfile
from pathlib import Path

import numpy as np
from conftest import fuzz_settings, mutated_bytes, parses_or_refuses
from hypothesis import given
from hypothesis import strategies as st

from btfrig.core.io import read_exr, write_exr_atomic

TMP = Path(tempfile.mkdtemp(prefix="btfrig-fuzz-exr-"))
_src = TMP / "src.exr"
write_exr_atomic(_src, np.random.default_rng(0).random((12, 16, 3), np.float32), np.ones((12, 16), bool))
EXR = _src.read_bytes()


@fuzz_settings(150)
@given(data=st.one_of(mutated_bytes([EXR], ops=("set", "cut", "word", "insert"), min_ops=1), st.binary(max_size=1000)))
def test_a_damaged_exr_is_read_or_refused(data):
    p = TMP / "f.exr"
    p.write_bytes(data)
    kind, val = parses_or_refuses("exr.read_exr", read_exr, p)
    if kind == "value":
        rgb, valid = val
        assert rgb.ndim == 3 and rgb.shape[2] == 3 and (valid is None or valid.shape == rgb.shape[:2])


def test_a_huge_data_window_is_refused(tmp_path):
    data = bytearray(EXR)
    i = data.index(b"dataWindow\x00box2i\x00") + len(b"dataWindow\x00box2i\x00") + 4
    data[i + 8:i + 16] = (1_000_000).to_bytes(4, "little") * 2          # xMax, yMax
    p = tmp_path / "big.exr"
    p.write_bytes(bytes(data))
    kind, err = parses_or_refuses("exr.read_exr", read_exr, p)
    assert kind == "error" and "(refused)" in str(err), err
