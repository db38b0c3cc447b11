"""Scale benchmark: PCA BTF ([FH09] eq. 6, k = 41) out of core on a synthetic BTF written to disk
texel block by texel block (never whole in memory), against the same fit in memory.

    uv run python -m benchmarks.bench_scale                     # 81 x 81 x 400 x 400 float32: 12.6 GB on disk
    uv run python -m benchmarks.bench_scale --px 64             # 81 x 81 x 64 x 64 (322 MB): in-memory fit too
    uv run python -m benchmarks.bench_scale --workers 2 ...     # on a LocalCluster instead of threads

The out-of-core fit runs in a fresh process so its peak RSS (getrusage) is the fit's alone; a
sampler thread records the RSS over time as well. Errors: the relative squared reconstruction
error of the whole BTF (1 - captured energy), and on a texel subsample (every ``--stride``-th
texel in y and x): the out-of-core model's error there against an in-memory PCA BTF fitted to
the subsample alone (the best any rank-k model of the subsample can do). With ``--px`` small
enough the whole in-memory fit is run as well and the two models are compared directly.

Needs free disk space for the BTF (checked before writing) and writes it under ``--dir``
(default: a temporary folder removed at the end).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

K = 41
RELIEF = 3.0          # texels of height: cast shadows and parallax, as models.synthetic.make_btf


def generate(path: Path, n_views: int, n_lights: int, px: int, block: int, seed: int = 0, threads: int = 2) -> dict:
    """Write the synthetic BTF of :func:`btfrig.models.synthetic.make_btf` (Lambertian + Blinn-Phong
    over a bumpy coloured height field with cast shadows and parallax) texel block by block."""
    from btfrig.formats.btfzarr import create_btf
    from btfrig.models.synthetic import relief_maps, shade_texels

    maps = relief_maps(n_views, n_lights, px, px, seed, relief=RELIEF)
    vd, ld = maps["view_dirs"], maps["light_dirs"]
    root = create_btf(path, n_views, n_lights, px, px, vd, ld, 0.1, dtype="float32", with_valid=False,
                      layout="pixelwise", block=block, attrs={"source": "benchmarks/bench_scale.py"})
    arr = root["btf"]
    regions = [(slice(i, min(i + block, px)), slice(j, min(j + block, px)))
               for i in range(0, px, block) for j in range(0, px, block)]
    t0 = time.perf_counter()

    def one(rc):
        r, c = rc
        arr[:, :, r, c] = shade_texels(maps, r, c)

    with ThreadPoolExecutor(max_workers=threads) as pool:
        list(pool.map(one, regions))
    return {"generate_s": time.perf_counter() - t0, "blocks": len(regions),
            "bytes": n_views * n_lights * px * px * 3 * 4}


class RSSSampler:
    """Peak resident set size of this process, sampled every 50 ms."""

    def __init__(self):
        import psutil

        self._proc = psutil.Process()
        self.peak = self._proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, self._proc.memory_info().rss)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def fit_out_of_core(path: Path, workers: int | None, out: Path) -> dict:
    """The out-of-core fit (run in its own process by :func:`fit_in_subprocess`)."""
    from btfrig.scale import fit as scale_fit
    from btfrig.scale.cluster import dask_session

    import psutil

    baseline = psutil.Process().memory_info().rss          # interpreter, numpy, dask, zarr imported
    with RSSSampler() as rss:
        with dask_session(workers=workers, quiet=True) as session:
            t0 = time.perf_counter()
            model = scale_fit.fit("pca-btf", path, session, k=K, solver="randomized", quiet=True)
            wall = time.perf_counter() - t0
            info = session.describe()
    model.save(out)
    return {"wall_s": wall, "peak_rss_sampled": rss.peak, "baseline_rss": baseline,
            "peak_rss_getrusage": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "captured_energy": model.meta["report"]["captured_energy"], "dask": info}


def fit_in_subprocess(path: Path, workers: int | None, out: Path) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_scale", "--_fit", str(path), "--_out", str(out)]
    if workers:
        cmd += ["--workers", str(workers)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    if res.returncode != 0:
        raise RuntimeError(f"out-of-core fit failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def subsample_errors(path: Path, model_dir: Path, stride: int) -> dict:
    """Relative squared error on every ``stride``-th texel: the out-of-core model vs an in-memory
    PCA BTF of the subsample alone."""
    import zarr

    from btfrig.models import pca_btf

    arr = zarr.open_group(str(path), mode="r")["btf"]
    sub = np.asarray(arr[:, :, ::stride, ::stride], np.float32)
    nv, nl, hs, ws, _ = sub.shape
    h, w = arr.shape[2:4]
    model = pca_btf.load(model_dir)
    eig = model.arrays["eigenimages"].reshape(-1, h, w, 3)[:, ::stride, ::stride].reshape(K, -1)
    mean = model.arrays["mean"].reshape(h, w, 3)[::stride, ::stride].reshape(-1)
    a = sub.reshape(nv * nl, -1)
    x = a - a.mean(axis=0)
    tot = float(np.einsum("ij,ij->", x, x, dtype=np.float64))
    rec = model.arrays["weights"].reshape(nv * nl, K) @ eig + mean
    r = a - rec
    t0 = time.perf_counter()
    mem = pca_btf.fit(sub, K, solver="randomized")
    t_mem = time.perf_counter() - t0
    return {"stride": stride, "subsample_shape": list(sub.shape),
            "out_of_core_model_rel_err": float(np.einsum("ij,ij->", r, r, dtype=np.float64) / tot),
            "in_memory_subsample_fit_rel_err": 1.0 - mem.meta["report"]["captured_energy"],
            "in_memory_subsample_fit_s": t_mem}


def memory_model(shape, block: int, measured_peak: float | None = None, workers: int = 2,
                 baseline: float = 0.0) -> dict:
    from btfrig.scale.fit import memory_model as mm

    out = mm(shape, block, k=K)
    out["workers"] = workers
    out["baseline_rss"] = int(baseline)
    out["model_total_bytes"] = int(baseline + out["driver_bytes"] + workers * out["worker_bytes"])
    if measured_peak is not None:
        out["measured_peak_rss"] = int(measured_peak)
        out["measured_over_model"] = measured_peak / out["model_total_bytes"]
    return out


def scale_run(n_dirs: int, px: int, block: int, stride: int, workers: int | None, keep: Path | None,
              in_memory: bool) -> dict:
    base = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="btfrig-scale-"))
    base.mkdir(parents=True, exist_ok=True)
    path = base / "btf.zarr"
    need = n_dirs * n_dirs * px * px * 3 * 4
    free = shutil.disk_usage(base).free
    if free < 1.3 * need:
        raise SystemExit(f"{base}: {free / 1e9:.1f} GB free, the BTF needs {need / 1e9:.1f} GB")
    try:
        res = {"shape": [n_dirs, n_dirs, px, px, 3], "bytes_float32": need, "block": block, "k": K}
        if not (path / "zarr.json").exists():
            res.update(generate(path, n_dirs, n_dirs, px, block))
        res["out_of_core"] = fit_in_subprocess(path, workers, base / "model-ooc")
        res["subsample"] = subsample_errors(path, base / "model-ooc", stride)
        res["memory_model"] = memory_model((n_dirs, n_dirs, px, px), block, res["out_of_core"]["peak_rss_getrusage"],
                                           workers or os.cpu_count() or 1, res["out_of_core"]["baseline_rss"])
        if in_memory:
            import zarr

            from btfrig.models import pca_btf

            btf = np.asarray(zarr.open_group(str(path), mode="r")["btf"][...], np.float32)
            t0 = time.perf_counter()
            mem = pca_btf.fit(btf, K, solver="randomized")
            res["in_memory_s"] = time.perf_counter() - t0
            ooc = pca_btf.load(base / "model-ooc")
            res["max_abs_reconstruction_difference"] = float(np.max(np.abs(mem.reconstruct() - ooc.reconstruct())))
            res["in_memory_captured_energy"] = mem.meta["report"]["captured_energy"]
        return res
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)


def run(size: str, repeats: int) -> list:
    """Figures for the runner: the out-of-core PCA BTF fit (own process, threads) against the
    in-memory fit at equal settings (tiny: 9 x 9 directions, 32 x 32 texels; default: 81 x 81
    directions, 64 x 64 texels; full: 81 x 81 x 400 x 400, 12.6 GB on disk, without repeats)."""
    from benchmarks import Figure

    n_dirs, px, block = {"tiny": (9, 32, 8), "default": (81, 64, 16), "full": (81, 400, 16)}[size]
    runs = [scale_run(n_dirs, px, block, 8, None, None, in_memory=size != "full")
            for _ in range(1 if size == "full" else max(1, repeats))]
    last = runs[-1]
    extra = {"peak_rss_bytes": max(r["out_of_core"]["peak_rss_getrusage"] for r in runs),
             "captured_energy": last["out_of_core"]["captured_energy"], "subsample": last["subsample"],
             "memory_model": last["memory_model"]}
    if "max_abs_reconstruction_difference" in last:
        extra["max_abs_reconstruction_difference"] = last["max_abs_reconstruction_difference"]
    what = f"PCA BTF k = {K}, {n_dirs} x {n_dirs} x {px} x {px} float32 on disk, {block} x {block} texel blocks"
    peer_times = [r["in_memory_s"] for r in runs] if size != "full" else None
    return [Figure("scale.pca_btf_out_of_core", what, [r["out_of_core"]["wall_s"] for r in runs],
                   "in-memory pca_btf.fit (same solver and settings)" if peer_times else None, peer_times, extra)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dirs", type=int, default=81, help="views = lights (default 81)")
    ap.add_argument("--px", type=int, default=400, help="texels per side (default 400: 12.6 GB)")
    ap.add_argument("--block", type=int, default=16)
    ap.add_argument("--stride", type=int, default=8, help="texel subsample for the in-memory comparison")
    ap.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: threads)")
    ap.add_argument("--dir", type=Path, default=None, help="keep the BTF and models here (reused if present)")
    ap.add_argument("--in-memory", action="store_true", help="also fit the whole BTF in memory (small --px only)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--_fit", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--_out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._fit:
        print(json.dumps(fit_out_of_core(args._fit, args.workers, args._out)))
        return 0
    res = scale_run(args.dirs, args.px, args.block, args.stride, args.workers, args.dir, args.in_memory)
    o, s, mm = res["out_of_core"], res["subsample"], res["memory_model"]
    gb = 1e9
    print(f"PCA BTF k = {K} on {' x '.join(map(str, res['shape'][:4]))} float32 ({res['bytes_float32'] / gb:.2f} GB), "
          f"{args.block} x {args.block} texel blocks, {o['dask']['scheduler']} x {o['dask']['workers']}")
    if "generate_s" in res:
        print(f"  generated block by block in {res['generate_s']:.0f} s")
    print(f"  out-of-core fit    {o['wall_s']:.0f} s wall, peak RSS {o['peak_rss_getrusage'] / gb:.2f} GB "
          f"(sampled {o['peak_rss_sampled'] / gb:.2f} GB); whole-BTF relative error {1 - o['captured_energy']:.6f}")
    print(f"  subsample {s['subsample_shape']}: out-of-core model rel. error {s['out_of_core_model_rel_err']:.6f}, "
          f"in-memory fit of the subsample {s['in_memory_subsample_fit_rel_err']:.6f}")
    print(f"  memory model: worker {mm['worker_bytes'] / 2**20:.0f} MiB (block {mm['block_bytes_float32'] / 2**20:.0f} MiB), "
          f"driver {mm['driver_bytes'] / 2**20:.0f} MiB; measured / model {mm.get('measured_over_model', float('nan')):.2f}")
    if "in_memory_s" in res:
        print(f"  in-memory fit      {res['in_memory_s']:.1f} s; max |reconstruction difference| "
              f"{res['max_abs_reconstruction_difference']:.2e}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
