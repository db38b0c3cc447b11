"""``btfrig devices CONFIG`` end to end on the emulated rig."""

import argparse
from pathlib import Path

import pytest

from btfrig.cli import devices

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
pytestmark = pytest.mark.timeout(60)


def run(argv):
    p = argparse.ArgumentParser()
    devices.register(p.add_subparsers())
    args = p.parse_args(argv)
    return args.handler(args)


@pytest.mark.parametrize("name", ["default", "bonn03", "yale03"])
def test_devices_identifies_and_homes(name, capsys):
    assert run(["devices", str(CONFIGS / f"{'sim' if name == 'default' else name}-rig.toml"), "--time-scale", "40"]) == 0
    out = capsys.readouterr().out
    assert "GRBL 1.1h" in out and "model 1020" in out and "BTFLIGHT 1.0" in out
    assert "homed" in out and "all devices ready" in out


def test_devices_bad_config(tmp_path, capsys):
    p = tmp_path / "x-rig.toml"
    p.write_text((CONFIGS / "sim-rig.toml").read_text().replace("id = 2", "id = 300"))
    assert run(["devices", str(p)]) == 2
    out = capsys.readouterr().out
    assert "x-rig.toml" in out and "servos.servos[1].id" in out


def test_devices_missing_port(tmp_path, capsys):
    p = tmp_path / "y-rig.toml"
    text = (CONFIGS / "sim-rig.toml").read_text()
    text = text.replace('[light_controller]\nport = "sim"', '[light_controller]\nport = "/dev/does-not-exist"')
    p.write_text(text)
    assert run(["devices", str(p)]) == 1
    out = capsys.readouterr().out
    assert "light controller on /dev/does-not-exist" in out and "cannot open port" in out
