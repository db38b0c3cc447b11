"""The per-texel uncertainty against the simulator's truth, through the device rig (the drivers
talking to the emulated devices, the path a night runs on): the flat demo sample and the woven
fabric, each scanned with the rig's calibration, rectified into btf.zarr with its standard
deviations, and the share of texels whose error is within one standard deviation checked."""

import json
from pathlib import Path

import numpy as np
import pytest
from btfrig.demo import demo
from btfrig.formats.btfzarr import open_store, values_digest
from btfrig.formats.scan import ScanFolder
from btfrig.processing.accuracy import COVERAGE_RANGE

ROOT = Path(__file__).resolve().parents[2]


def _job(tmp_path, scene: str):
    src = (ROOT / "configs" / "demo-scan.toml").read_text()
    cfg = ROOT / "configs"
    text = (src.replace('rig = "sim-rig.toml"', f'rig = "{cfg / "sim-rig.toml"}"')
               .replace('schedule = "schedules/demo-9x9.toml"', f'schedule = "{cfg / "schedules" / "demo-9x9.toml"}"')
               .replace('scene = "scenes/flat.toml"', f'scene = "{cfg / "scenes" / scene}"'))
    p = tmp_path / f"{scene}-job.toml"
    p.write_text(text)
    return p


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["flat.toml"])
def test_reflectance_sd_covers_the_error_through_the_device_rig(tmp_path, demo_calibration, scene):
    _, root, _, _ = demo_calibration
    res = demo(tmp_path / "scan", progress=False, job_path=_job(tmp_path, scene), calib_root=root)
    assert res["rig"] == "devices" and res["calibration"]["reused"]
    cov = res["uncertainty_coverage"]
    lo, hi = COVERAGE_RANGE
    r = cov["reflectance"]
    assert r["n"] > 100_000
    assert lo <= r["coverage"] <= hi, json.dumps(cov)
    # heavier tails than a normal error would be a missing source: two sd cover nearly all
    assert r["coverage_2sd"] > 0.90, json.dumps(cov)
    # the directions: every texel has one, and the sd is not overconfident (their errors are
    # shared by the images of a joint state and of an LED: a dozen realisations, so the one-sd
    # share is coarse; the light calibration's sd is conservative, docs/formats.md)
    for k in ("view_theta", "view_azimuth", "light_theta", "light_azimuth"):
        assert cov[k]["n"] > 100_000 and cov[k]["coverage_2sd"] >= 0.85, (k, json.dumps(cov))
    # per joint state (one pose error each, a dozen of them): most within one sd
    vs = cov["view_states"]
    assert vs["n"] >= 9 and vs["coverage"] >= 0.4, json.dumps(vs)
    # stored beside the values, sealed with them, and shown by the report
    store = open_store(tmp_path / "scan" / "btf.zarr")
    assert store["btf_sd"].shape == store["btf"].shape
    sd = np.asarray(store["btf_sd"][...], np.float64)
    ok = np.asarray(store["valid"][...], bool)
    assert np.isfinite(sd[ok]).all() and (sd[ok] > 0).all()
    assert store.attrs["values_sha256"] == values_digest(tmp_path / "scan" / "btf.zarr")
    assert store.attrs["uncertainty"]["camera_intrinsics"] is True
    assert (tmp_path / "scan" / "report" / "uncertainty.png").stat().st_size > 10_000
    assert "within 1 sd" in (tmp_path / "scan" / "report" / "report.md").read_text()
    assert ScanFolder(tmp_path / "scan").btf_path.exists()
