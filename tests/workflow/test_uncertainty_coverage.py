"""The per-texel uncertainty against the simulator's truth, through the device rig (the drivers
talking to the emulated devices, the path a night runs on): the flat demo sample scanned with the
rig's calibration (the session's demo run), rectified into btf.zarr with its standard deviations,
and the share of texels whose error is within one standard deviation checked."""

import json

import numpy as np
import pytest
from btfrig.formats.btfzarr import open_store, values_digest
from btfrig.formats.scan import ScanFolder
from btfrig.processing.accuracy import COVERAGE_RANGE


@pytest.mark.slow
def test_reflectance_sd_covers_the_error_through_the_device_rig(demo_run):
    out, res = demo_run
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
    # share is coarse)
    # (the view azimuth's share was 0.59 while the corners' pixel locking put the principal point
    # 2-5 sd off in every calibration of this rig; with the edges' crossing it is 1.0,
    # docs/formats.md)
    floors = {"view_theta": 0.85, "view_azimuth": 0.85, "light_theta": 0.85, "light_azimuth": 0.85}
    for k, floor in floors.items():
        assert cov[k]["n"] > 100_000 and cov[k]["coverage_2sd"] >= floor, (k, json.dumps(cov))
    # per joint state (one pose error each, a dozen of them): most within one sd
    vs = cov["view_states"]
    assert vs["n"] >= 9 and vs["coverage"] >= 0.4, json.dumps(vs)
    # stored beside the values, sealed with them, and shown by the report
    store = open_store(out / "btf.zarr")
    assert store["btf_sd"].shape == store["btf"].shape
    sd = np.asarray(store["btf_sd"][...], np.float64)
    ok = np.asarray(store["valid"][...], bool)
    assert np.isfinite(sd[ok]).all() and (sd[ok] > 0).all()
    assert store.attrs["values_sha256"] == values_digest(out / "btf.zarr")
    assert store.attrs["uncertainty"]["camera_intrinsics"] is True
    assert (out / "report" / "uncertainty.png").stat().st_size > 10_000
    assert "within 1 sd" in (out / "report" / "report.md").read_text()
    assert ScanFolder(out).btf_path.exists()


@pytest.mark.soak
def test_fabric_reflectance_sd_covers_the_measurement_error_through_the_device_rig(tmp_path, demo_calibration):
    """The woven fabric (a long run: --soak): against the camera's own target (each image rendered
    again at its true pose with nothing of the measurement in it) the sd covers the errors as a
    normal one would; against the truth less (its relief definition differs, docs/formats.md)."""
    from pathlib import Path

    from btfrig.demo import demo
    from btfrig.processing.accuracy import camera_target_split

    cfg = Path(__file__).resolve().parents[2] / "configs"
    job = tmp_path / "fabric-job.toml"
    job.write_text((cfg / "demo-scan.toml").read_text()
                   .replace('rig = "sim-rig.toml"', f'rig = "{cfg / "sim-rig.toml"}"')
                   .replace('schedule = "schedules/demo-9x9.toml"', f'schedule = "{cfg / "schedules" / "demo-9x9.toml"}"')
                   .replace('scene = "scenes/flat.toml"', f'scene = "{cfg / "scenes" / "fabric.toml"}"'))
    _, root, _, _ = demo_calibration
    res = demo(tmp_path / "scan", progress=False, job_path=job, calib_root=root)
    split = camera_target_split(ScanFolder(tmp_path / "scan"), [(0, 0), (0, 7), (1, 2), (5, 6), (3, 0), (8, 7)])
    cov = split["coverage"]
    lo, hi = COVERAGE_RANGE
    assert lo <= cov["target"] <= hi and cov["target_2sd"] > 0.85, json.dumps(split)
    # the mosaic is the measurement's largest error on a relief, the rest is within a few percent
    assert max(r["demosaic"] for r in split["images"]) > 0.1 > max(r["rest"] for r in split["images"])
    assert res["uncertainty_coverage"]["reflectance"]["coverage"] < cov["target"]
