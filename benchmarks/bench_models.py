"""Benchmarks for models/: the PCA BTF factorisation ([FH09] eq. 6) solved three ways on the same
matrix -- numpy's full thin SVD (LAPACK gesdd), scikit-learn's randomized_svd and btfrig's own
randomized range finder (models.linalg) -- and every method's analysis / synthesis time, MAE and
compression on one synthetic BTF (the Table 5 / 7 / 8 equivalents).

    uv run python benchmarks/bench_models.py                      # 81 x 81 directions, 32 x 32 px
    uv run python benchmarks/bench_models.py --px 64 --methods all  # the issue's 81 x 81 at 64 x 64

All figures are measured in the same run; ratios are time(numpy full) / time(method).
scikit-learn is used here only (never in models/).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def bench_svd(a: np.ndarray, k: int, seed: int = 0) -> dict:
    from btfrig.models.linalg import randomized_svd
    from sklearn.utils.extmath import randomized_svd as sk_rsvd

    x = a - a.mean(axis=0)
    total = float(np.sum(x.astype(np.float64) ** 2))
    out = {"matrix": list(x.shape), "dtype": str(x.dtype), "k": k}

    def rel_err(u, s, vt):
        # relative squared reconstruction error || X - U S V^T ||^2 / ||X||^2 = 1 - sum s^2 / ||X||^2
        # (exact for orthonormal factors; the reconstruction itself is also checked below)
        r = x - (u * s) @ vt
        return float(np.sum(r.astype(np.float64) ** 2) / total)

    t = time.perf_counter()
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    out["numpy_full_s"] = time.perf_counter() - t
    s_ref = s[:k].astype(np.float64)
    out["numpy_full_rel_err"] = rel_err(u[:, :k], s[:k], vt[:k])
    del u, vt
    t = time.perf_counter()
    u, s, vt = sk_rsvd(x, k, random_state=seed)              # scikit-learn's defaults
    out["sklearn_default_s"] = time.perf_counter() - t
    out["sklearn_default_rel_err"] = rel_err(u, s, vt)
    out["sklearn_default_sv_max_rel_dev"] = float(np.max(np.abs(s - s_ref) / s_ref))
    t = time.perf_counter()
    u, s, vt = sk_rsvd(x, k, n_oversamples=30, n_iter=8, random_state=seed)   # btfrig's settings
    out["sklearn_randomized_s"] = time.perf_counter() - t
    out["sklearn_randomized_rel_err"] = rel_err(u, s, vt)
    out["sklearn_sv_max_rel_dev"] = float(np.max(np.abs(s - s_ref) / s_ref))
    t = time.perf_counter()
    u, s, vt = randomized_svd(x, k, oversample=30, n_iter=8, seed=seed)
    out["btfrig_randomized_s"] = time.perf_counter() - t
    out["btfrig_randomized_rel_err"] = rel_err(u, s, vt)
    out["btfrig_sv_max_rel_dev"] = float(np.max(np.abs(s - s_ref) / s_ref))
    out["ratio_numpy_over_sklearn_default"] = out["numpy_full_s"] / out["sklearn_default_s"]
    out["ratio_numpy_over_sklearn"] = out["numpy_full_s"] / out["sklearn_randomized_s"]
    out["ratio_numpy_over_btfrig"] = out["numpy_full_s"] / out["btfrig_randomized_s"]
    out["ratio_sklearn_over_btfrig"] = out["sklearn_randomized_s"] / out["btfrig_randomized_s"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=81)
    ap.add_argument("--lights", type=int, default=81)
    ap.add_argument("--px", type=int, default=32, help="texels per side")
    ap.add_argument("--k", type=int, default=41, help="components ([FH09] Table 3 PCA BTF average)")
    ap.add_argument("--relief", type=float, default=3.0)
    ap.add_argument("--methods", default="none", help="'all', 'none' or a comma list for the method table")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from btfrig.models import compare
    from btfrig.models.synthetic import make_btf

    btf, vd, ld = make_btf(args.views, args.lights, args.px, args.px, seed=0, relief=args.relief)
    a = btf.reshape(args.views * args.lights, -1)
    res = {"btf_shape": list(btf.shape), "svd": bench_svd(a, args.k)}
    s = res["svd"]
    if not args.json:
        print(f"PCA BTF matrix {s['matrix'][0]} x {s['matrix'][1]} {s['dtype']}, k = {s['k']}")
        print(f"  numpy full SVD        {s['numpy_full_s']:8.2f} s   rel. error {s['numpy_full_rel_err']:.6f}")
        print(f"  sklearn rsvd default  {s['sklearn_default_s']:8.2f} s   rel. error {s['sklearn_default_rel_err']:.6f}"
              f"   max singular-value deviation {s['sklearn_default_sv_max_rel_dev']:.2e}")
        print(f"  sklearn rsvd (30, 8)  {s['sklearn_randomized_s']:8.2f} s   rel. error {s['sklearn_randomized_rel_err']:.6f}"
              f"   max singular-value deviation {s['sklearn_sv_max_rel_dev']:.2e}")
        print(f"  btfrig rsvd (30, 8)   {s['btfrig_randomized_s']:8.2f} s   rel. error {s['btfrig_randomized_rel_err']:.6f}"
              f"   max singular-value deviation {s['btfrig_sv_max_rel_dev']:.2e}")
        print(f"  speed-up vs numpy full: sklearn default {s['ratio_numpy_over_sklearn_default']:.1f}x, "
              f"sklearn (30, 8) {s['ratio_numpy_over_sklearn']:.1f}x, btfrig (30, 8) {s['ratio_numpy_over_btfrig']:.1f}x;"
              f" time sklearn / btfrig at equal settings {s['ratio_sklearn_over_btfrig']:.2f}")
    methods = () if args.methods == "none" else (compare.ALL if args.methods == "all" else tuple(args.methods.split(",")))
    if methods:
        cmp = compare.run_comparison(btf, vd, ld, methods)
        res["methods"] = [{k: r.get(k) for k in ("method", "analysis_s", "synthesis_s", "mae_lab", "stored_bytes",
                                                  "compression_ratio", "error")} for r in cmp["methods"]]
        if not args.json:
            print(f"\nmethods on the synthetic BTF {btf.shape} (relief {args.relief})")
            print(f"  {'method':9s} {'analysis s':>10s} {'synth s':>8s} {'MAE Lab':>8s} {'stored B':>10s} {'1:x':>9s}")
            for r in res["methods"]:
                if r.get("error"):
                    print(f"  {r['method']:9s} ERROR {r['error']}")
                    continue
                mae = "-" if r["mae_lab"] is None else f"{r['mae_lab']:.3f}"
                print(f"  {r['method']:9s} {r['analysis_s']:10.2f} {r['synthesis_s']:8.2f} {mae:>8s} "
                      f"{r['stored_bytes']:10d} {r['compression_ratio']:9.1f}")
    if args.json:
        print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
