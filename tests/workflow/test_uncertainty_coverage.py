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
    # share is coarse; the light calibration's sd is conservative, docs/formats.md)
    for k in ("view_theta", "view_azimuth", "light_theta", "light_azimuth"):
        assert cov[k]["n"] > 100_000 and cov[k]["coverage_2sd"] >= 0.85, (k, json.dumps(cov))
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
