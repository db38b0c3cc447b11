"""``btfrig demo`` end to end: with a fresh calibration and with the calibration reused, each in a
fresh process (wall time; in the extras the demo's own stage timings, wall and CPU, and the CPU
of the whole command, its start-up and every child process included).

The peer of the reused run is the fresh run measured in the same benchmark (what the reuse
saves); the issue's targets on an idle 2-core machine are 70 s fresh and 45 s reused. On a
loaded machine the wall times say little: compare the CPU times (user + system), stage by stage.

    uv run python -m benchmarks --only demo
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run_demo(out: Path, calib: Path) -> tuple[float, dict]:
    """(wall s, {"wall_s": the demo's stage timings, "cpu_s": its stages' CPU, "command_cpu_s": the
    CPU of the whole command})."""
    t0, c0 = time.perf_counter(), _children_cpu_s()
    res = subprocess.run([sys.executable, "-m", "btfrig.cli", "demo", "--out", str(out), "--calib-root", str(calib),
                          "--json", "--quiet"],
                         capture_output=True, text=True, timeout=3600, env=dict(os.environ))
    wall, cpu = time.perf_counter() - t0, _children_cpu_s() - c0
    if res.returncode != 0:
        raise RuntimeError(f"btfrig demo failed ({res.returncode}): {res.stderr[-2000:]}")
    try:
        doc = json.loads(res.stdout)
    except json.JSONDecodeError:
        doc = {}
    doc = doc if isinstance(doc, dict) else {}
    return wall, {"wall_s": doc.get("timings_s", {}), "cpu_s": doc.get("cpu_s", {}), "command_cpu_s": round(cpu, 2)}


def run(size: str, repeats: int) -> list:
    from benchmarks import Figure

    if size == "tiny":
        return []                     # the demo is the demo: minutes, not seconds
    with tempfile.TemporaryDirectory(prefix="bench-demo-") as tmp:
        base = Path(tmp)
        calib = base / "calib"
        load0 = list(os.getloadavg())
        fresh, t_fresh = _run_demo(base / "fresh", calib)
        reused = []
        for k in range(max(1, min(repeats, 2))):
            reused.append(_run_demo(base / f"reused{k}", calib))
        return [Figure("demo.reused_calibration", "btfrig demo (9 x 9 job on the device rig, PCA RF, report), "
                       "calibration reused, fresh process", [w for w, _ in reused],
                       "the same with a fresh calibration (the first run)", [fresh],
                       {"timings_fresh": t_fresh, "timings_reused": reused[-1][1], "target_s": {"fresh": 70, "reused": 45},
                        "load_average_start": load0, "load_average_end": list(os.getloadavg())})]
