"""Run every btfrig benchmark and write one JSON document.

    uv run python -m benchmarks                         # every benchmark, default sizes
    uv run python -m benchmarks --size tiny             # seconds: the CI smoke run
    uv run python -m benchmarks --only models,hdr --repeats 5 -o bench.json
    uv run python -m benchmarks --compare old.json      # change per figure against an earlier run
    uv run python -m benchmarks --quick                 # the figures of the speed targets (issue 29), minutes

``--quick`` runs only the benchmarks with a speed target -- rectify (per-image resampling against
OpenCV's undistort + warpPerspective at 256 and 800 px output, tag detection per image, one
against two processes at 800 px), btfzarr (open, value digest from disk and in memory, write,
``btfrig fit`` on a foreign store against the fit's own time, a demo-like sealed store) and demo (fresh and reused calibration) -- each at its
``quick`` size, two repeats.

Each figure has its input, the repeat count, the median and spread (max - min) of the times, and
the ratio to the peer a user would pick instead, measured side by side in the same run. The JSON
holds the machine (CPU, cores, memory, load) and the versions of Python and the libraries.

Adding a benchmark: write ``benchmarks/bench_NAME.py`` with

    def run(size: str, repeats: int) -> list[benchmarks.Figure]

(``size`` is "tiny", "default" or "full"; "tiny" must finish in seconds) and add one line
``"NAME": "benchmarks.bench_NAME"`` to :data:`BENCHMARKS` below. A script may keep its own
``main()`` for options the runner does not have.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import subprocess
import sys
import traceback
from importlib import metadata
from pathlib import Path

from benchmarks import SIZES

#: name -> module exposing run(size, repeats)
BENCHMARKS = {
    "hdr": "benchmarks.bench_hdr",
    "sim": "benchmarks.bench_sim",
    "models": "benchmarks.bench_models",
    "scale": "benchmarks.bench_scale",
    "planner": "benchmarks.bench_planner",
    "calibration": "benchmarks.bench_calibration",
    "chain_geometry": "benchmarks.bench_chain_geometry",
    "rectify": "benchmarks.bench_rectify",
    "btfzarr": "benchmarks.bench_btfzarr",
    "demo": "benchmarks.bench_demo",
    "camera": "benchmarks.bench_camera",
    "systems": "benchmarks.bench_systems",
    "kaleidoscope": "benchmarks.bench_kaleidoscope",
}

#: the benchmarks with a speed target (``--quick``; each knows the size "quick")
QUICK = ("rectify", "btfzarr", "demo")

LIBRARIES = ("numpy", "scipy", "dask", "distributed", "zarr", "scikit-learn", "opencv-contrib-python-headless",
             "rawpy", "pyrender", "mrcal", "pupil-apriltags", "pypylon")


def machine() -> dict:
    import psutil

    try:
        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                    if ln.startswith("model name")), platform.processor())
    except OSError:
        cpu = platform.processor()
    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(),
            "memory_bytes": psutil.virtual_memory().total, "load_average": list(os.getloadavg()),
            "hostname": platform.node()}


def versions() -> dict:
    out = {"python": platform.python_version()}
    for lib in ("btfrig",) + LIBRARIES:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = None
    try:
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                           cwd=Path(__file__).parent, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def _fmt_s(x) -> str:
    return "-" if x is None else (f"{x:.4f}" if x < 1 else f"{x:.2f}")


def print_figures(figures: list[dict], file=sys.stdout) -> None:
    print(f"{'figure':44s} {'median s':>9s} {'spread s':>9s} {'n':>3s} {'peer median s':>13s} {'ratio':>8s}  peer",
          file=file)
    for f in figures:
        ratio = "-" if f["ratio"] is None else f"{f['ratio']:.2f}x"
        print(f"{f['name']:44s} {_fmt_s(f['median_s']):>9s} {_fmt_s(f['spread_s']):>9s} {f['repeats']:3d} "
              f"{_fmt_s(f['peer_median_s']):>13s} {ratio:>8s}  {f['peer'] or ''}", file=file)
        print(f"{'':44s} input: {f['input']}", file=file)
        x = f.get("extra") or {}
        if x.get("cpu_s") is not None:           # CPU time: the figure that holds when the machine is shared
            cr = x.get("cpu_ratio")
            print(f"{'':44s} cpu: {_fmt_s(x['cpu_s'])} s, peer {_fmt_s(x.get('peer_cpu_s'))} s"
                  f"{f' ({cr:.2f}x)' if cr else ''}, load average {x.get('load_1m', float('nan')):.1f}", file=file)


def compare(new: dict, old: dict, file=sys.stdout) -> list[dict]:
    """Change per figure (by name) between two runs."""
    before = {f["name"]: f for f in old.get("figures", [])}
    rows = []
    for f in new["figures"]:
        o = before.get(f["name"])
        row = {"name": f["name"], "new_median_s": f["median_s"], "old_median_s": o["median_s"] if o else None,
               "new_ratio": f["ratio"], "old_ratio": o["ratio"] if o else None}
        row["change"] = (f["median_s"] / o["median_s"] - 1.0) if o and o["median_s"] else None
        rows.append(row)
    print(f"\n{'figure':44s} {'old s':>9s} {'new s':>9s} {'change':>8s}", file=file)
    for r in rows:
        ch = "new" if r["change"] is None else f"{100 * r['change']:+.1f}%"
        print(f"{r['name']:44s} {_fmt_s(r['old_median_s']):>9s} {_fmt_s(r['new_median_s']):>9s} {ch:>8s}", file=file)
    gone = sorted(set(before) - {f["name"] for f in new["figures"]})
    if gone:
        print(f"not in this run: {', '.join(gone)}", file=file)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=SIZES + ("quick",), default="default")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", default=None, help=f"comma list of {', '.join(BENCHMARKS)}")
    ap.add_argument("-o", "--out", type=Path, default=None, help="JSON output (default: bench-<date>.json here)")
    ap.add_argument("--compare", type=Path, default=None, metavar="OLD.json")
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)} at their quick size, 2 repeats")
    args = ap.parse_args(argv)
    if args.quick:
        args.size, args.repeats = "quick", min(args.repeats, 2)
    names = args.only.split(",") if args.only else (list(QUICK) if args.quick else list(BENCHMARKS))
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        ap.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    old = None
    if args.compare:
        try:
            old = json.loads(args.compare.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            ap.error(f"--compare {args.compare}: {exc}")
    doc = {"format": "btfrig-bench", "version": 1,
           "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "size": args.size, "repeats": args.repeats, "machine": machine(), "versions": versions(),
           "figures": [], "failed": {}}
    for name in names:
        print(f"== {name} ({args.size})", file=sys.stderr, flush=True)
        try:
            figs = importlib.import_module(BENCHMARKS[name]).run(args.size, args.repeats)
        except Exception as exc:  # noqa: BLE001 - one failing benchmark must not lose the others
            traceback.print_exc(file=sys.stderr)
            doc["failed"][name] = f"{type(exc).__name__}: {exc}"
            continue
        doc["figures"] += [f.as_dict() for f in figs]
    doc["machine"]["load_average_end"] = list(os.getloadavg())
    out = args.out or Path(f"bench-{datetime.date.today().isoformat()}.json")
    out.write_text(json.dumps(doc, indent=2))
    print_figures(doc["figures"])
    if old is not None:
        compare(doc, old)
    print(f"\nwrote {out}" + (f"; failed: {', '.join(doc['failed'])}" if doc["failed"] else ""))
    return 1 if doc["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
