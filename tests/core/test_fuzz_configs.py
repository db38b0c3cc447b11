"""Fuzzing every config kind: any bytes in a TOML file and any edit of a valid config's tree end
in a validated config or a ConfigError naming the file (no other exception, bounded memory)."""

import tempfile
import tomllib
from pathlib import Path

import pytest

from conftest import ROOT, fuzz_settings, mutated_bytes, mutated_doc, parses_or_refuses
from hypothesis import given
from hypothesis import strategies as st

from btfrig.acquisition.schedule import Schedule
from btfrig.calibration.camera import CameraModel
from btfrig.core.config import load_config, validate_config
from btfrig.job import JobFile
from btfrig.rig.config import RigConfig
from btfrig.sim.scene import Scene

KINDS = {     # every kind, seeded from a shipped config of each rig topology and schedule kind
    "rig": (RigConfig, ROOT / "configs" / "sim-rig.toml"),
    "rig.dome": (RigConfig, ROOT / "configs" / "dome-rig.toml"),
    "rig.firmata": (RigConfig, ROOT / "configs" / "firmata-rig.toml"),
    "schedule": (Schedule, ROOT / "configs" / "schedules" / "demo-9x9.toml"),
    "schedule.dome151": (Schedule, ROOT / "configs" / "schedules" / "dome151.toml"),
    "scene": (Scene, ROOT / "configs" / "scenes" / "lacquered-wood.toml"),
    "job": (JobFile, ROOT / "configs" / "real-scan.toml"),
}
TEXT = {k: p.read_bytes() for k, (_, p) in KINDS.items()}
DOCS = {k: tomllib.loads(t.decode()) for k, t in TEXT.items()}
TMP = Path(tempfile.mkdtemp(prefix="btfrig-fuzz-config-"))


@pytest.mark.parametrize("kind", sorted(KINDS))
@fuzz_settings(25)
@given(data=st.data())
def test_any_bytes_in_a_config_file_load_or_are_refused(kind, data):
    model, _ = KINDS[kind]
    raw = data.draw(st.one_of(mutated_bytes([TEXT[kind]], ops=("set", "drop", "dup", "insert"), min_ops=1, max_ops=8),
                              st.binary(max_size=500)))
    p = TMP / f"{kind}.toml"
    p.write_bytes(raw)
    res, val = parses_or_refuses(f"config.{kind}.bytes", load_config, p, model, max_bytes=32 << 20)
    if res == "error":
        assert str(p) in str(val)


@pytest.mark.parametrize("kind", sorted(KINDS))
@fuzz_settings(40)
@given(data=st.data())
def test_any_edit_of_a_config_validates_or_is_refused(kind, data):
    model, path = KINDS[kind]
    doc = data.draw(mutated_doc(DOCS[kind]))
    res, val = parses_or_refuses(f"config.{kind}.tree", validate_config, doc, model, path, max_bytes=32 << 20)
    if res == "value" and kind.startswith("schedule"):
        parses_or_refuses("config.schedule.steps", val.steps, max_bytes=256 << 20)


CAMERA = {"lensmodel": "LENSMODEL_OPENCV5", "intrinsics": [1200.0, 1200.0, 320.0, 240.0, -0.1, 0.01, 0.0, 0.0, 0.0],
          "resolution": [640, 480], "source": "fuzz"}


@fuzz_settings(60)
@given(doc=st.one_of(mutated_doc(CAMERA), mutated_doc({"K": [[900.0, 0, 320.0], [0, 900.0, 240.0], [0, 0, 1]],
                                                        "dist": [0.1, 0.0, 0.0, 0.0], "resolution": [640, 480]})))
def test_any_camera_model_document_loads_or_is_refused(doc):
    import json

    p = TMP / "camera.json"
    p.write_text(json.dumps(doc))
    parses_or_refuses("config.camera_model", CameraModel.load, p, max_bytes=32 << 20)
