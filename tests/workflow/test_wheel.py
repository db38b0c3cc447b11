"""An installed wheel: one top-level name (btfrig), the configs shipped inside it, and the demo's
plan running from a fresh virtual environment outside the source tree."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(args, **kw):
    out = subprocess.run(args, capture_output=True, text=True, timeout=600, **kw)
    assert out.returncode == 0, f"{args}: {out.stderr[-3000:]}"
    return out


@pytest.mark.slow
def test_wheel_installs_one_namespace_and_runs_the_demo_plan(tmp_path):
    uv = shutil.which("uv")
    assert uv, "uv is how btfrig is built and installed (README); it must be on PATH"
    _run([uv, "build", "--wheel", "--out-dir", str(tmp_path / "dist"), str(ROOT)], cwd=ROOT)
    wheel = next((tmp_path / "dist").glob("btfrig-*.whl"))
    import zipfile

    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert tops == {"btfrig", wheel.name.split("-py3")[0] + ".dist-info"}, tops
    # the locked dependencies (overrides applied), then the wheel itself
    reqs = _run([uv, "export", "--frozen", "--no-dev", "--no-emit-project", "--no-hashes"], cwd=ROOT).stdout
    (tmp_path / "req.txt").write_text(reqs)
    venv = tmp_path / "venv"
    _run([uv, "venv", "--python", sys.executable, str(venv)])
    py = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    # --no-compile-bytecode: run from the checkout, uv pip takes pyproject.toml's compile-bytecode
    # and byte-compiled all 10 000 files of the dependencies (about 50 s of CPU, nine tenths of
    # this test) for the two commands below, which compile what they import themselves
    _run([uv, "pip", "install", "--no-compile-bytecode", "--python", str(py), "-r", str(tmp_path / "req.txt")],
         env=env)
    _run([uv, "pip", "install", "--no-compile-bytecode", "--python", str(py), "--no-deps", str(wheel)], env=env)
    work = tmp_path / "elsewhere"
    work.mkdir()
    probe = ("import importlib.util, json, btfrig, btfrig.rig.config\n"
             "from btfrig.core.resources import config_path\n"
             "print(json.dumps({'pkg': btfrig.__file__, 'rig': btfrig.rig.config.__file__,\n"
             "  'job': str(config_path('demo-scan.toml')),\n"
             "  'top': [m for m in ('rig', 'sim', 'models', 'acquisition', 'rectify', 'calibration')\n"
             "          if importlib.util.find_spec(m)]}))")
    info = json.loads(_run([str(py), "-c", probe], cwd=work, env=env).stdout)
    site = str(venv)
    assert info["pkg"].startswith(site) and info["rig"].startswith(site) and info["job"].startswith(site)
    assert info["top"] == []                      # nothing generic at the top level
    plan = json.loads(_run([str(venv / "bin" / "btfrig"), "plan", info["job"], "--json"], cwd=work, env=env).stdout)
    assert plan["steps"] == 81 and plan["estimated_s"] > plan["lower_bound_s"] > 0
