"""``btfrig devices CONFIG`` end to end on the emulated rig."""

import json
from pathlib import Path

import pytest
from btfrig.rig.config import load_rig_config

from btfrig.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("name", ["default", "bonn03", "yale03"])
def test_devices_identifies_and_homes(name, capsys):
    path = CONFIGS / f"{'sim' if name == 'default' else name}-rig.toml"
    assert main(["devices", str(path), "--time-scale", "40", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    cfg = load_rig_config(path)
    assert res["ok"] and res["homed"]
    assert res["found"]["light_controller"].startswith("BTFLIGHT 1.0")
    if cfg.gantry is not None:
        assert res["found"]["gantry"].startswith("GRBL 1.1h")
    for s in cfg.servos.servos:
        assert f"id {s.id} model 1020" in res["found"][f"servo {s.joint}"]
    # every joint reported at its configured home after homing
    homes = {a.joint: a.home for a in (cfg.gantry.axes if cfg.gantry else [])}
    homes |= {s.joint: s.home for s in cfg.servos.servos}
    assert set(res["positions"]) == set(homes)
    for j, h in homes.items():
        assert res["positions"][j] == pytest.approx(h, abs=0.2), j


def test_devices_bad_config(tmp_path, capsys):
    p = tmp_path / "x-rig.toml"
    p.write_text((CONFIGS / "sim-rig.toml").read_text().replace("id = 2", "id = 300"))
    assert main(["devices", str(p)]) == 2
    err = capsys.readouterr().err
    assert "x-rig.toml" in err and "servos.servos[1].id" in err


def test_devices_missing_port(tmp_path, capsys):
    p = tmp_path / "y-rig.toml"
    text = (CONFIGS / "sim-rig.toml").read_text()
    text = text.replace('[light_controller]\nport = "sim"', '[light_controller]\nport = "/dev/does-not-exist"')
    p.write_text(text)
    assert main(["devices", str(p), "--json"]) == 1
    res = json.loads(capsys.readouterr().out)
    assert res["ok"] is False
    assert "light controller on /dev/does-not-exist" in res["error"] and "cannot open port" in res["error"]
