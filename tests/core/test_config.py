"""Config files are validated on load; errors name the file, the field and the expectation."""

from pathlib import Path

import pytest
from btfrig.acquisition.schedule import load_schedule
from btfrig.sim.scene import load_scene
from conftest import ROOT

from btfrig.cli import main
from btfrig.core.config import ConfigError


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_shipped_configs_load():
    from btfrig.job import load_job

    for p in sorted((ROOT / "configs").glob("*-scan.toml")):
        job = load_job(p)
        assert job.rig.name and job.schedule.steps()
    for p in sorted((ROOT / "configs" / "scenes").glob("*.toml")):
        assert load_scene(p).name
    for p in sorted((ROOT / "configs" / "schedules").glob("*.toml")):
        sch = load_schedule(p)
        assert len(sch.views.resolve()) >= 1 and len(sch.lights.resolve()) >= 1


def test_wrong_type_names_file_field_and_expectation(tmp_path):
    p = write(tmp_path, "bad.toml", 'name = "x"\n[camera]\nresolution = [480, "wide"]\n')
    with pytest.raises(ConfigError) as ei:
        load_scene(p)
    msg = str(ei.value)
    assert str(p) in msg
    assert "camera.resolution[1]" in msg
    assert "integer" in msg and "'wide'" in msg


def test_unknown_field_is_an_error(tmp_path):
    p = write(tmp_path, "typo.toml", 'name = "x"\n[sensor]\nblack_levle = 12\n')
    with pytest.raises(ConfigError) as ei:
        load_scene(p)
    assert "sensor.black_levle: unknown field" in str(ei.value)


def test_missing_required_field(tmp_path):
    p = write(tmp_path, "s.toml", '[views]\nkind = "bonn81"\n[lights]\nkind = "bonn81"\n')
    with pytest.raises(ConfigError) as ei:
        load_schedule(p)
    msg = str(ei.value)
    assert "name: required field is missing" in msg
    assert "exposure: required field is missing" in msg


def test_cross_field_rules(tmp_path):
    p = write(tmp_path, "s.toml", 'name = "x"\n[views]\nkind = "rings"\ntheta_deg = [0, 30]\nn_phi = [1]\n'
              '[lights]\nkind = "bonn81"\n[exposure]\nbracket_s = [0.04, 0.01]\n')
    with pytest.raises(ConfigError) as ei:
        load_schedule(p)
    msg = str(ei.value)
    assert "views" in msg and "theta_deg has 2 entries but n_phi has 1" in msg
    assert "exposure" in msg and "strictly increasing" in msg


def test_scene_geometry_rules(tmp_path):
    p = write(tmp_path, "s.toml", 'name = "x"\n[sample]\nsize_mm = [70.0, 70.0]\n')
    with pytest.raises(ConfigError, match="overlaps the tag ring"):
        load_scene(p)
    p = write(tmp_path, "s2.toml", 'name = "x"\n[sensor]\nblack_level = 5000\nwhite_level = 4095\n')
    with pytest.raises(ConfigError, match="white_level must be above black_level"):
        load_scene(p)


def test_toml_syntax_and_unreadable(tmp_path):
    p = write(tmp_path, "broken.toml", 'name = "x\n')
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_scene(p)
    with pytest.raises(ConfigError, match="cannot read file"):
        load_scene(tmp_path / "nope.toml")


def test_cli_invalid_config_runs_nothing(tmp_path, capsys):
    bad = write(tmp_path, "bad.toml", 'name = "x"\n[camera]\nfocal_px = -3\n')
    job = write(tmp_path, "job.toml", f'rig = "{ROOT}/configs/sim-rig.toml"\n'
                f'schedule = "{ROOT}/configs/schedules/demo-9x9.toml"\nscene = "bad.toml"\n')
    out = tmp_path / "scan"
    rc = main(["scan", str(job), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(bad) in err and "camera.focal_px" in err and "greater than 0" in err
    assert not out.exists()


def test_job_file_errors_name_the_referenced_file(tmp_path, capsys):
    job = write(tmp_path, "job.toml", 'rig = "missing-rig.toml"\nschedule = "s.toml"\n')
    assert main(["plan", str(job)]) == 2
    err = capsys.readouterr().err
    assert str(job) in err and "rig: file 'missing-rig.toml' not found" in err
    job = write(tmp_path, "job2.toml", f'rig = "{ROOT}/configs/sim-rig.toml"\n'
                f'schedule = "{ROOT}/configs/schedules/demo-9x9.toml"\n')
    assert main(["scan", str(job), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "scene: required when the rig's camera backend is 'sim'" in capsys.readouterr().err


def test_real_rig_example_validates_and_fails_cleanly_without_devices(capsys):
    from btfrig.rig.config import load_rig_config

    cfg = load_rig_config(ROOT / "configs" / "real-rig.toml")
    assert cfg.camera.backend == "gphoto2"
    assert all(p.startswith("/dev/serial/by-id/") for p in (cfg.gantry.port, cfg.servos.port, cfg.light_controller.port))
    rc = main(["devices", str(ROOT / "configs" / "real-rig.toml"), "--no-home"])
    cap = capsys.readouterr()
    said = " ".join((cap.out + cap.err).split())
    assert rc == 1
    assert "/dev/serial/by-id/usb-btfrig_light_controller-if00: cannot open port" in said
    assert "rig left safe" in said
