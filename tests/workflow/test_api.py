"""The library facade (`import btfrig`): objects built in memory, no job file; the README's script
runs as printed; importing a subpackage loads nothing else."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from btfrig.acquisition.schedule import Schedule
from btfrig.models.errors import ModelError

import btfrig
from btfrig.core.errors import InputError

ROOT = Path(__file__).resolve().parents[2]


def test_in_memory_scan_on_the_in_process_rig(tmp_path, small_scene, small_schedule):
    with pytest.raises(InputError, match="needs a calibration"):           # as `btfrig scan` without --calib
        btfrig.create_scan(tmp_path / "s", small_schedule, scene=small_scene)
    assert not (tmp_path / "s").exists()
    scan = btfrig.create_scan(tmp_path / "s", small_schedule, scene=small_scene, oracle=True)
    assert scan.manifest().calibration.oracle
    summary = btfrig.run(scan)
    assert summary.steps_captured == 9 and summary.frames == 27
    rect = btfrig.rectify(scan)
    assert rect.shape == (3, 3, 16, 16, 3)
    data = btfrig.open_btf(scan.root)            # a scan folder or its btf.zarr
    assert data.btf.shape == rect.shape and np.isfinite(data.btf).all()
    model = btfrig.fit(data, "pca-rf", k=2)
    rec = model.reconstruct()
    assert rec.shape == data.btf.shape
    ok = data.valid                              # the sample's texels (the border ring mixes in the board)
    assert ok.mean() > 0.7 and np.abs(rec - data.btf)[ok].mean() < 0.1 * np.abs(data.btf[ok]).mean()
    with pytest.raises(ModelError, match="not applicable"):
        btfrig.fit(data, "pca-rf", k=2, levels=3)
    rep = btfrig.report(scan, model)             # btfrig report: the figures and the numbers
    assert rep["model"]["method"] == "pca-rf" and rep["mae_lab_model_vs_measured"] > 0
    assert all(Path(f).is_file() and Path(f).parent == scan.root / "report" for f in rep["figures"])
    with pytest.raises(InputError, match="fiducial board and the sample size"):
        btfrig.create_scan(tmp_path / "t", small_schedule)


def test_the_facade_compares_methods_on_a_btf():
    """btfrig.compare: the survey's comparison of the registry's methods on a BTF in memory."""
    from btfrig.formats.btfzarr import BTFData
    from btfrig.models.registry import default_options
    from btfrig.models.synthetic import make_btf

    btf, vd, ld = make_btf(n_views=4, n_lights=5, h=6, w=6, seed=2)
    res = btfrig.compare(BTFData(btf, vd, ld, 1.0), ["ptm-rf", "pca-rf"])
    rows = {r["method"]: r for r in res["methods"]}
    assert set(rows) == {"ptm-rf", "pca-rf"} and res["btf_shape"] == [4, 5, 6, 6]
    assert rows["pca-rf"]["options"] == default_options("pca-rf", btf.shape)
    assert all(r["mae_lab"] > 0 and r["compression_ratio"] > 0 for r in rows.values())


@pytest.mark.slow
def test_the_facade_calibrates_once_for_an_unchanged_rig(demo_calibration):
    job, root, folder, _ = demo_calibration
    assert btfrig.calibrate(job, root) == folder          # the rig is unchanged: the calibration is reused


def test_plan_of_objects_built_in_memory_is_printable():
    rig = btfrig.load_rig(btfrig.config_path("sim-rig.toml"))
    schedule = Schedule.model_validate({
        "name": "two views", "views": {"kind": "rings", "theta_deg": [0.0, 45.0], "n_phi": [1, 4]},
        "lights": {"kind": "rings", "theta_deg": [30.0], "n_phi": [3]},
        "exposure": {"bracket_s": [0.01, 0.04]}, "output": {"resolution_px": 8}})
    plan = btfrig.plan(rig, schedule, budget_s=0.5)
    assert len(plan.order) == 15 and not plan.unreachable
    text = str(plan)
    assert "15 steps" in text and f"{plan.estimated_s // 60:.0f}:" in text.split("estimated")[0]
    assert plan.lower_bound_s <= plan.estimated_s <= plan.naive_estimated_s


def test_rectify_is_both_the_facade_function_and_the_subpackage():
    from btfrig.rectify.scan import rectify_scan

    from btfrig import api          # not loaded yet when this test runs first in its worker

    assert callable(btfrig.rectify) and btfrig.rectify.scan.rectify_scan is rectify_scan
    assert set(api.__all__) <= set(btfrig.__all__)
    for name in btfrig.__all__:
        assert getattr(btfrig, name) is not None


def test_importing_a_subpackage_loads_neither_the_facade_nor_the_simulator():
    code = ("import sys\nimport btfrig.rig.config, btfrig.formats.scan\n"
            "print(sorted(m for m in sys.modules if m.startswith(('btfrig.sim', 'btfrig.api', 'btfrig.scanning'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


#: The README script's schedule made small: 3 views x 3 lights (27 frames, not the demo's 243) on
#: the same rig and scene; `btfrig demo` (tests/workflow/test_pipeline.py) runs the 9 x 9 demo.
SMALL_DEMO_SCHEDULE = """name = "demo-3x3"
[views]
kind = "rings"
theta_deg = [0.0, 30.0]
n_phi = [1, 2]
[lights]
kind = "rings"
theta_deg = [7.5, 30.0]
n_phi = [1, 2]
phi0_deg = 45.0
[exposure]
bracket_s = [0.01, 0.04, 0.16]
[output]
resolution_px = 32
dtype = "float16"
"""


@pytest.mark.slow
def test_the_readme_script_runs_as_printed(tmp_path):
    """The README's library example, its text as printed, with the shipped 9 x 9 demo schedule it
    names swapped for a 3 x 3 one (btfrig.config_path answers with that file): every call of the
    script runs, on the demo's rig and scene, at a ninth of the frames."""
    readme = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- library-example -->\s*```python\n(.*?)```", readme, re.S)
    assert m, "README has no library example block"
    script = m.group(1)
    assert len(script.strip().splitlines()) <= 12
    assert script.count('btfrig.config_path("schedules/demo-9x9.toml")') == 1
    small = tmp_path / "demo-3x3.toml"
    small.write_text(SMALL_DEMO_SCHEDULE)
    prelude = ("import pathlib, btfrig\n_shipped = btfrig.config_path\n"
               f"btfrig.config_path = lambda name: pathlib.Path({str(small)!r}) if name == "
               "'schedules/demo-9x9.toml' else _shipped(name)\n")
    out = subprocess.run([sys.executable, "-c", prelude + script], capture_output=True, text=True, cwd=tmp_path,
                         timeout=400)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "plan of 9 steps" in out.stdout and "estimated" in out.stdout
    assert (tmp_path / "my-scan" / "btf.zarr").is_dir()
    data = btfrig.open_btf(tmp_path / "my-scan")
    assert data.btf.shape == (3, 3, 32, 32, 3) and np.isfinite(data.btf).all()
