"""btf.zarr I/O: open, value digest, write, and ``btfrig fit`` on a store btfrig did not write.

The input is what another tool writes: a Zarr v3 group of 81 x 81 x 25 x 25 float32 texels with
one chunk per image (``btf`` and ``valid``: 13 122 chunk files, 49 MB of values), not sealed (no
recorded digest), so the fit has to digest it itself.

- ``btfzarr.open``: :func:`btfrig.formats.btfzarr.open_btf` (the cube and its validity read into
  memory) against zarr's own read of the same two arrays (``root["btf"][...]``).
- ``btfzarr.values_digest``: :func:`values_digest` of the store from disk (MB/s in the extras)
  against zarr's read of the arrays followed by one SHA-256 over their bytes (what a user would
  write to checksum the values; not independent of the chunking, as the value digest is).
- ``btfzarr.values_digest_lights``: the same from disk for the cube written by
  :func:`write_btf` in the ``lights`` layout (one chunk per view, every light: 81 + 81 chunk
  files), the layout of a whole-cube write or an import, against zarr's read of it and one
  SHA-256: the digest where a chunk file's fixed cost does not dominate.
- ``btfzarr.fingerprint``: the value digest of the cube already in memory (what ``btfrig fit``
  computes from its one read: :func:`array_fingerprint` of ``btf`` and ``valid``, MB per CPU
  second in the extras) against one SHA-256 over the same bytes (the hash alone, no canonical
  units: the floor of any digest).
- ``btfzarr.write``: :func:`write_btf` of the cube (chunks written, then sealed: both digests)
  against zarr's write of the same arrays (no digest).
- ``btfzarr.cli_fit``: ``btfrig fit A.zarr --method pca-rf --k 6`` in a fresh process (wall
  time: start-up, open, fit, digest, model written) against the fit's own time, the
  ``analysis`` it reports (the issue's target: the command within 1.5x of it); the extras
  hold the command's CPU time, that of the same command with one BLAS thread and the same
  fit's CPU time in this process with one BLAS thread (``fit_cpu_1thread_s``: the fit's work
  without the spinning of waiting BLAS threads, which on a loaded machine is most of a
  two-thread fit's wall time) and their ratio.
- ``btfzarr.demo_store``: a store like the demo's (9 x 9 x 64 x 64 float16, one chunk per
  image, sealed by :func:`write_btf`): :func:`open_btf` and then :func:`values_digest` from
  disk (what ``btfrig verify`` computes) against zarr's read of the arrays and one SHA-256.

    uv run python -m benchmarks --only btfzarr [--size tiny]
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SIZE = {"tiny": (9, 25), "quick": (81, 25), "default": (81, 25), "full": (81, 25)}


def _dirs(n: int) -> np.ndarray:
    side = int(round(np.sqrt(n)))
    th = np.linspace(0.0, 75.0, side)
    ph = np.linspace(0.0, 320.0, n // side)
    return np.array([[t, p] for t in th for p in ph])[:n]


def foreign_store(path: Path, n: int, px: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """Write the unsealed one-chunk-per-image store through zarr; returns the cube, validity and
    zarr's write time."""
    import zarr

    from btfrig.formats.btfzarr import create_btf

    rng = np.random.default_rng(seed)
    # a low-rank cube plus noise (a fit has something to find)
    base = rng.random((6, px * px * 3))
    w = rng.random((n * n, 6))
    x = (0.05 + 0.1 * (w @ base) / 6 + 0.01 * rng.random((n * n, px * px * 3))).astype(np.float32)
    x = x.reshape(n, n, px, px, 3)
    valid = np.ones(x.shape[:4], bool)
    shutil.rmtree(path, ignore_errors=True)
    d = _dirs(n)
    root = create_btf(path, n, n, px, px, d, d, 0.1, dtype="float32")
    t0 = time.perf_counter()
    root["btf"][...] = x
    root["valid"][...] = valid
    t = time.perf_counter() - t0
    return x, valid, t


def _timed(fn, repeats: int):
    """(last result, wall seconds, CPU seconds of the process, every thread counted) per repeat:
    the CPU time is the figure to compare when other jobs share the machine."""
    out, walls, cpus = None, [], []
    for _ in range(max(1, repeats)):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, walls, cpus


def _cpu_extra(cpu: list, peer_cpu: list, mb: float) -> dict:
    c, pc = float(np.median(cpu)), float(np.median(peer_cpu))
    return {"cpu_s": c, "peer_cpu_s": pc, "cpu_ratio": pc / c if c > 0 else None,
            "mb_per_cpu_s": mb / c if c > 0 else None, "load_1m": os.getloadavg()[0]}


def run(size: str, repeats: int) -> list:
    import zarr

    from benchmarks import Figure
    from btfrig.formats.btfzarr import open_btf, values_digest, write_btf

    n, px = SIZE[size]
    figs = []
    with tempfile.TemporaryDirectory(prefix="bench-btfzarr-") as tmp:
        a = Path(tmp) / "A.zarr"
        x, valid, _ = foreign_store(a, n, px)
        mb = (x.nbytes + valid.nbytes) / 1e6
        n_files = sum(len(f) for _, _, f in os.walk(a))
        what = (f"{n} x {n} x {px} x {px} float32, one chunk per image (btf + valid: {n_files} files, "
                f"{mb:.0f} MB of values), unsealed, written by zarr")

        def zarr_read():
            g = zarr.open_group(str(a), mode="r")
            return g["btf"][...], g["valid"][...]

        _, t_ours, c_ours = _timed(lambda: open_btf(a), repeats)
        _, t_zarr, c_zarr = _timed(zarr_read, repeats)
        figs.append(Figure("btfzarr.open", f"open_btf (cube and validity into memory): {what}", t_ours,
                           "zarr: root['btf'][...] and root['valid'][...]", t_zarr,
                           {"mb_per_s": mb / min(t_ours), "peer_mb_per_s": mb / min(t_zarr),
                            **_cpu_extra(c_ours, c_zarr, mb)}))

        def zarr_sha():
            b, v = zarr_read()
            h = hashlib.sha256(b.tobytes())
            h.update(v.tobytes())
            return h.hexdigest()

        _, t_dig, c_dig = _timed(lambda: values_digest(a), repeats)
        _, t_sha, c_sha = _timed(zarr_sha, repeats)
        figs.append(Figure("btfzarr.values_digest", f"values_digest from disk: {what}", t_dig,
                           "zarr read + one SHA-256 over the bytes", t_sha,
                           {"mb_per_s": mb / min(t_dig), "peer_mb_per_s": mb / min(t_sha),
                            **_cpu_extra(c_dig, c_sha, mb)}))

        from btfrig.formats.btfzarr import array_fingerprint

        x32 = np.ascontiguousarray(x)
        _, t_fp, c_fp = _timed(lambda: (array_fingerprint(x32), array_fingerprint(valid)), repeats)

        def sha_memory():
            h = hashlib.sha256(x32.data)
            h.update(valid.data)
            return h.hexdigest()

        _, t_sm, c_sm = _timed(sha_memory, repeats)
        figs.append(Figure("btfzarr.fingerprint", f"value digest of the cube in memory (btf + valid, {mb:.0f} MB; "
                           "what btfrig fit computes from its one read)", t_fp,
                           "one SHA-256 over the same bytes in memory", t_sm,
                           {"mb_per_s": mb / min(t_fp), "peer_mb_per_s": mb / min(t_sm),
                            **_cpu_extra(c_fp, c_sm, mb)}))

        d = _dirs(n)
        out = Path(tmp) / "W.zarr"

        def ours_write():
            shutil.rmtree(out, ignore_errors=True)
            write_btf(out, x, d, d, 0.1, dtype="float32", valid=valid)

        def zarr_write():
            from btfrig.formats.btfzarr import create_btf

            shutil.rmtree(out, ignore_errors=True)
            root = create_btf(out, n, n, px, px, d, d, 0.1, dtype="float32")
            root["btf"][...] = x
            root["valid"][...] = valid

        # the same cube in btfrig's layout of a whole-cube write with few files: one chunk per view
        # (every light: 81 chunk files of 607 KB for btf)
        lights = Path(tmp) / "L.zarr"
        write_btf(lights, x, d, d, 0.1, dtype="float32", valid=valid, layout="lights")
        n_lfiles = sum(len(f) for _, _, f in os.walk(lights))

        def zarr_sha_lights():
            g = zarr.open_group(str(lights), mode="r")
            h = hashlib.sha256(g["btf"][...].tobytes())
            h.update(g["valid"][...].tobytes())
            return h.hexdigest()

        got, t_ld, c_ld = _timed(lambda: values_digest(lights), repeats)
        if got != values_digest(a):
            raise RuntimeError("the value digest of the lights layout differs from the one of one chunk per image")
        _, t_lz, c_lz = _timed(zarr_sha_lights, repeats)
        figs.append(Figure("btfzarr.values_digest_lights",
                           f"values_digest from disk of the same cube written by write_btf(layout='lights') "
                           f"(one chunk per view: {n_lfiles} files, {mb:.0f} MB of values)", t_ld,
                           "zarr read + one SHA-256 over the bytes", t_lz,
                           {"mb_per_s": mb / min(t_ld), "peer_mb_per_s": mb / min(t_lz),
                            **_cpu_extra(c_ld, c_lz, mb)}))

        _, t_w, c_w = _timed(ours_write, repeats)
        _, t_zw, c_zw = _timed(zarr_write, max(1, min(repeats, 2)))
        figs.append(Figure("btfzarr.write", f"write_btf (chunks, then sealed: content and value digests): {what}",
                           t_w, "zarr: root['btf'][...] = cube, root['valid'][...] = valid (no digest)", t_zw,
                           {"mb_per_s": mb / min(t_w), "peer_mb_per_s": mb / min(t_zw),
                            **_cpu_extra(c_w, c_zw, mb)}))

        import resource

        walls, fits, cpus = [], [], []
        env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "2")}
        for _ in range(max(1, repeats)):
            shutil.rmtree(Path(tmp) / "models", ignore_errors=True)
            t0 = time.perf_counter()
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            res = subprocess.run([sys.executable, "-m", "btfrig.cli", "fit", str(a), "--method", "pca-rf", "--k", "6"],
                                 capture_output=True, text=True, env=env, timeout=1800)
            walls.append(time.perf_counter() - t0)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
            if res.returncode != 0:
                raise RuntimeError(f"btfrig fit failed: {res.stderr[-2000:]}")
            m = re.search(r"analysis\s+([0-9.]+) s", res.stdout)
            if not m:
                raise RuntimeError(f"no analysis time in: {res.stdout[-1000:]}")
            fits.append(float(m.group(1)))
        # the same command with one BLAS thread: its CPU time without the BLAS threads' spinning
        one = []
        for _ in range(max(1, repeats)):
            shutil.rmtree(Path(tmp) / "models", ignore_errors=True)
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            res = subprocess.run([sys.executable, "-m", "btfrig.cli", "fit", str(a), "--method", "pca-rf", "--k", "6"],
                                 capture_output=True, text=True, env={**env, "OPENBLAS_NUM_THREADS": "1"}, timeout=1800)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if res.returncode != 0:
                raise RuntimeError(f"btfrig fit failed: {res.stderr[-2000:]}")
            one.append((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
        fit_cpu = _fit_cpu_one_thread(x, valid, _dirs(n), repeats)
        figs.append(Figure("btfzarr.cli_fit", f"btfrig fit A.zarr --method pca-rf --k 6 (fresh process, wall): {what}",
                           walls, "the fit's own time (its reported analysis)", fits,
                           {"command_over_fit": float(np.median(walls) / np.median(fits)),
                            "command_cpu_s": float(np.median(cpus)), "fit_cpu_1thread_s": fit_cpu,
                            "command_cpu_1thread_s": float(np.median(one)),
                            "command_over_fit_cpu_1thread": float(np.median(one)) / fit_cpu,
                            "blas_threads": env["OPENBLAS_NUM_THREADS"], "load_1m": os.getloadavg()[0]}))

        figs.append(_demo_store(Path(tmp), repeats))
    return figs


def _fit_cpu_one_thread(x, valid, d, repeats: int) -> float:
    """CPU seconds of the command's fit (pca-rf, k = 6) in this process with one BLAS thread, its
    imports done before."""
    from threadpoolctl import threadpool_limits

    from btfrig.models import registry

    cpu = []
    # one run untimed, before the limit: the method's module and scipy's own OpenBLAS are loaded on
    # the first fit, and threadpoolctl limits only the libraries loaded when its limit is entered
    registry.fit_method("pca-rf", x[:2], d[:2], d, k=6, clusters=None, seed=0, valid=valid[:2])
    with threadpool_limits(1, user_api="blas"):
        for _ in range(max(1, repeats)):
            c = time.process_time()
            registry.fit_method("pca-rf", x, d, d, k=6, clusters=None, seed=0, valid=valid)
            cpu.append(time.process_time() - c)
    return float(np.median(cpu))


def _demo_store(tmp: Path, repeats: int):
    """``btfzarr.demo_store``: open and value digest of a sealed store shaped like the demo's."""
    import zarr

    from benchmarks import Figure
    from btfrig.formats.btfzarr import open_btf, values_digest, write_btf

    rng = np.random.default_rng(1)
    n, px = 9, 64
    x = (0.05 + 0.2 * rng.random((n, n, px, px, 3))).astype(np.float16)
    valid = rng.random((n, n, px, px)) > 0.02
    p = tmp / "demo.zarr"
    d = _dirs(n)
    write_btf(p, x, d, d, 0.1, dtype="float16", valid=valid)
    mb = (x.nbytes + valid.nbytes) / 1e6
    sealed = zarr.open_group(str(p), mode="r").attrs["values_sha256"]

    def ours():
        open_btf(p)
        return values_digest(p)

    def peer():
        g = zarr.open_group(str(p), mode="r")
        h = hashlib.sha256(g["btf"][...].tobytes())
        h.update(g["valid"][...].tobytes())
        return h.hexdigest()

    got, t, c = _timed(ours, repeats)
    if got != sealed:
        raise RuntimeError(f"the value digest of {p} is not the one it was sealed with")
    _, tp, cp = _timed(peer, repeats)
    return Figure("btfzarr.demo_store", f"open_btf + values_digest from disk of a sealed store like the demo's "
                  f"({n} x {n} x {px} x {px} float16, one chunk per image, {mb:.1f} MB)", t,
                  "zarr's read of btf and valid + one SHA-256", tp, _cpu_extra(c, cp, mb))


if __name__ == "__main__":
    from benchmarks.__main__ import print_figures

    figs = run(sys.argv[1] if len(sys.argv) > 1 else "default", 3)
    print_figures([f.as_dict() for f in figs])
