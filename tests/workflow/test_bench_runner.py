"""The benchmark runner at its tiny size: every registered module imports and exposes run(), and
the JSON it writes is well formed (figures with repeats, median, spread, peer ratio; machine and
versions); --compare reads an earlier run."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_every_registered_benchmark_has_run():
    sys.path.insert(0, str(ROOT))
    try:
        import importlib

        from benchmarks.__main__ import BENCHMARKS

        for name, mod in BENCHMARKS.items():
            assert callable(importlib.import_module(mod).run), name
    finally:
        sys.path.remove(str(ROOT))


@pytest.mark.slow
def test_runner_tiny_json_and_compare(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "benchmarks", "--size", "tiny", "--repeats", "1", "--only", "hdr,models", "-o", str(out)]
    # one BLAS thread: this checks the document, not the speed, and BLAS threads spin on a busy machine
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["format"] == "btfrig-bench" and doc["size"] == "tiny" and not doc["failed"]
    assert doc["machine"]["cores"] >= 1 and doc["machine"]["memory_bytes"] > 0
    assert doc["versions"]["numpy"] and doc["versions"]["python"]
    names = [f["name"] for f in doc["figures"]]
    assert len(names) == len(set(names)) and "hdr.merge_linear" in names and "models.pca_btf_svd" in names
    for f in doc["figures"]:
        assert f["repeats"] == len(f["times"]) >= 1 and f["input"]
        assert min(f["times"]) <= f["median_s"] <= max(f["times"])
        assert f["spread_s"] == pytest.approx(max(f["times"]) - min(f["times"]))
        if f["peer"] and f["peer_times"]:
            assert f["ratio"] == pytest.approx(f["peer_median_s"] / f["median_s"])
    svd = next(f for f in doc["figures"] if f["name"] == "models.pca_btf_svd")
    assert svd["extra"]["rel_err"] == pytest.approx(svd["extra"]["peer_rel_err"], rel=1e-3)
    sys.path.insert(0, str(ROOT))
    try:
        import io

        from benchmarks.__main__ import compare

        older = json.loads(out.read_text())
        older["figures"] = older["figures"][1:]
        for f in older["figures"]:
            f["median_s"] *= 2.0
        buf = io.StringIO()
        rows = {r["name"]: r for r in compare(doc, older, file=buf)}
    finally:
        sys.path.remove(str(ROOT))
    assert rows[names[0]]["change"] is None and "new" in buf.getvalue()
    assert rows[names[1]]["change"] == pytest.approx(-0.5)
