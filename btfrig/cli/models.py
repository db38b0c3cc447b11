"""btfrig fit / render / synth / compare: the BTF models of ``models/`` on a measured btf.zarr.

This is the I/O layer: it reads btf.zarr (btfrig.formats.btfzarr), writes model folders, EXR, Zarr,
Markdown, JSON and PNG; all numerics live in ``models/``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from btfrig.cli import print_json
from btfrig.cli.args import bounded_int
from btfrig.core.errors import EXIT_FAILED, EXIT_OK, EXIT_USAGE


def _err(msg: str) -> None:
    print(f"btfrig: {msg}", file=sys.stderr)


def resolve_btf(src) -> Path:
    """SRC is a scan folder (holding btf.zarr) or a btf.zarr itself."""
    p = Path(src)
    if (p / "btf.zarr").exists():
        return p / "btf.zarr"
    return p


def _default_model_dir(src: Path, btf_path: Path, method: str) -> Path:
    from btfrig.formats.btfzarr import BTFFormatError, scales_of

    base = btf_path.parent if btf_path != src else src.parent
    try:
        in_scales = btf_path.parent.name == "btf.zarr" and scales_of(btf_path.parent) is not None
    except BTFFormatError:
        in_scales = False
    if in_scales:              # one scale's store (btf.zarr/s2): the scan's models/, by scale
        return btf_path.parent.parent / "models" / f"{method}-{btf_path.name}"
    return base / "models" / method


def _pair(text: str, what: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be THETA,PHI in degrees, e.g. 30,90; got {text!r}") from None
    if not (0.0 <= a <= 90.0) or not math.isfinite(b):
        raise argparse.ArgumentTypeError(f"{what} theta must lie in [0, 90] degrees; got {text!r}")
    return a, b


def _size(text: str) -> tuple[int, int]:
    """WxH -> (H, W)."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be WxH, e.g. 256x256; got {text!r}") from None
    if w < 1 or h < 1 or w * h > 64_000_000:
        raise argparse.ArgumentTypeError(f"--size {text!r} out of range")
    return h, w


def _load_btf(src, fingerprint: bool = False):
    from btfrig.formats.btfzarr import open_btf

    path = resolve_btf(src)
    return path, open_btf(path, fingerprint=fingerprint)


def _ranks(text: str) -> tuple[int, int, int]:
    """KT,KV,KL -> (k_texel, k_view, k_light)."""
    try:
        ranks = tuple(int(x) for x in text.split(","))
    except ValueError:
        ranks = ()
    if len(ranks) != 3 or min(ranks) < 1 or max(ranks) > 1_000_000:
        raise argparse.ArgumentTypeError(f"--ranks must be three positive integers TEXEL,VIEW,LIGHT, e.g. 60,20,20; "
                                         f"got {text!r}")
    return ranks


def _extra_options(args) -> dict:
    opts = {}
    for name in ("levels", "iterations", "solver", "mapping", "ranks"):
        v = getattr(args, name, None)
        if v is not None:
            opts[name] = v
    if getattr(args, "tile", None):
        opts["tile"] = args.tile
    return opts


def cmd_fit(args) -> int:
    from btfrig.formats.btfzarr import BTFFormatError
    from btfrig.models import registry
    from btfrig.models.base import ModelError

    if args.scheduler or args.workers or args.out_of_core:
        return _fit_out_of_core(args)
    try:
        path, data = _load_btf(args.src, fingerprint=True)   # the value digest from this one read
    except BTFFormatError as exc:
        _err(str(exc))
        return EXIT_USAGE
    _model_out(args, path)
    extra = _extra_options(args)
    t0 = time.perf_counter()
    try:
        model = registry.fit_method(args.method, data.btf, data.view_dirs, data.light_dirs, k=args.k,
                                    clusters=args.clusters, seed=args.seed, valid=data.valid, **extra)
    except ModelError as exc:
        _err(str(exc) if str(exc).startswith(f"{args.method}:") else f"{args.method}: {exc}")
        return EXIT_USAGE
    analysis = time.perf_counter() - t0
    model, qinfo = _quantised(args, model)
    if qinfo is not None and model.pixelwise and args.method != "tiling":
        from btfrig.models import metrics

        white = metrics.REFLECTANCE_WHITE if data.reflectance else metrics.default_white(data.btf, data.valid)
        qinfo["float_mae_lab"] = metrics.mae_lab(data.btf, qinfo.pop("_float").reconstruct(), white, data.valid)
    return _report_fit(args, path, model, analysis, data, quantised=qinfo)


def _quantised(args, model):
    """``--quantise``: the quantised model and what the float model was (its size, its time)."""
    if not getattr(args, "quantise", None):
        return model, None
    from btfrig.models import quantise

    t0 = time.perf_counter()
    q = quantise.quantise(model, args.quantise, seed=args.seed)
    info = {"scheme": q.meta["quantisation"]["scheme"], "seconds": time.perf_counter() - t0,
            "float_stored_bytes": model.stored_bytes, "stored_bytes": q.stored_bytes,
            "ratio": model.stored_bytes / max(q.stored_bytes, 1), "_float": model}
    return q, info


def _quantise_scheme(text: str) -> str:
    from btfrig.models.base import ModelError
    from btfrig.models.quantise import parse_scheme

    try:
        parse_scheme(text)
    except ModelError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _fit_out_of_core(args) -> int:
    """``btfrig fit`` on Dask: the store is read texel block by texel block (btfrig.scale.fit)."""
    from btfrig.formats.btfzarr import chunk_layout, open_btf
    from btfrig.scale import fit as scale_fit
    from btfrig.scale.cluster import dask_session
    from btfrig.scale.rechunk import rechunk_btf

    path = resolve_btf(args.src)
    if args.method not in scale_fit.METHODS:
        _err(f"{args.method}: no out-of-core fit (methods with one: {', '.join(scale_fit.METHODS)}); "
             "run without --scheduler/--workers/--out-of-core")
        return EXIT_USAGE
    quiet = bool(args.json or args.quiet)
    _model_out(args, path)
    if chunk_layout(open_btf(path, load=False).attrs) != "pixelwise":
        if not quiet:
            _err(f"{path} is chunked per image: rechunking it to texel blocks first "
                 "(once; `btfrig rechunk SRC --for pixelwise` does this explicitly)")
        rechunk_btf(path, "pixelwise", workers=args.workers or 2)
    extra = _extra_options(args)
    with dask_session(args.scheduler, args.workers, quiet=quiet) as session:
        t0 = time.perf_counter()
        model = scale_fit.fit(args.method, path, session, k=args.k, clusters=args.clusters, seed=args.seed,
                              quiet=quiet, **extra)
        analysis = time.perf_counter() - t0
        inv = model.meta.get("invalid")
        if inv and not quiet:
            _err(f"note: {inv['texels']} texels marked invalid in {path} left out of the fit "
                 f"({inv['em_iterations']} EM fits, last change {inv['last_change']:.2g})")
        model, qinfo = _quantised(args, model)
        # the in-memory fit's error figures, streamed block by block (the BTF is never loaded)
        errs = scale_fit.errors(path, model.dequantised() if qinfo else model, session, quiet=quiet)
        if qinfo is not None:
            qinfo["float_mae_lab"] = scale_fit.errors(path, qinfo.pop("_float"), session, quiet=quiet)["mae_lab"]
        described = session.describe()
    return _report_fit(args, path, model, analysis, None, described, errs, quantised=qinfo)


def _model_out(args, path: Path) -> Path:
    """The model folder a fit writes, claimed before the fit (core's output rule: a refit replaces
    a model folder, never the btf.zarr it reads, a folder holding it, a link or another folder)."""
    from btfrig.core.outputs import claim_output
    from btfrig.models.base import MODEL_OUTPUT

    out = Path(args.out) if args.out else _default_model_dir(Path(args.src), path, args.method)
    return claim_output(out, MODEL_OUTPUT, replace=True, inputs=[path])


def _report_fit(args, path, model, analysis, data, dask_info=None, streamed=None, quantised=None) -> int:
    from btfrig.models import metrics

    out = _model_out(args, path)
    model.save(out)
    from btfrig.processing.verify import record_model_source

    record_model_source(out, path, getattr(data, "fingerprints", None))
    res = {"method": args.method, "btf": str(path), "model": str(out), "params": model.params,
           "analysis_s": analysis, "stored_bytes": model.stored_bytes,
           "compression_ratio": model.compression_ratio}
    res["defaults"], res["notes"] = _fit_defaults(args, model, path, data)
    if dask_info is not None:
        res["dask"] = dask_info
    if quantised is not None:
        quantised.pop("_float", None)
        res["quantisation"] = quantised
    if streamed is not None:
        res.update(streamed)
        res["mae_lab_note"] = "computed out of core, texel block by texel block"
    elif model.pixelwise and args.method != "tiling":
        t0 = time.perf_counter()
        rec = model.reconstruct()
        res["synthesis_s"] = time.perf_counter() - t0
        white = metrics.REFLECTANCE_WHITE if data.reflectance else metrics.default_white(data.btf, data.valid)
        res["mae_lab"] = metrics.mae_lab(data.btf, rec, white, data.valid)
        res["mae_lab_white"] = white
    else:
        res["mae_lab"] = None
        res["mae_lab_note"] = "not pixelwise ([FH09] sec. 7.2): use btfrig synth and compare statistics"
    if args.json:
        print_json(res)
        return EXIT_OK
    p = model.params
    opts = {k: p[k] for k in ("n_components", "n_clusters", "n_subspace", "levels", "iterations", "solver", "ranks")
            if k in p}
    print(f"{args.method} ({model.equation}) on {path}")
    print(f"  parameters      {', '.join(f'{k}={v}' for k, v in opts.items()) or '-'}")
    for name, d in res["defaults"].items():
        print(f"  default         --{name} {d['value']} ({d['why']}; give --{name} to choose)")
    for n in res["notes"]:
        print(f"  note            {n}")
    print(f"  analysis        {analysis:.2f} s")
    print(f"  stored          {model.stored_bytes} bytes (Table 6: {p.get('table6_values', '-')} values), "
          f"compression 1:{model.compression_ratio:.1f}")
    mae = res["mae_lab"]
    print(f"  MAE CIE Lab     {mae:.3f}" if mae is not None else f"  MAE CIE Lab     n/a ({res['mae_lab_note']})")
    if quantised is not None:
        fm = quantised.get("float_mae_lab")
        print(f"  quantised       {quantised['scheme']}: {quantised['stored_bytes']} bytes, "
              f"{quantised['ratio']:.1f}x smaller than float32 ({quantised['float_stored_bytes']} bytes"
              + (f", MAE CIE Lab {fm:.3f}" if fm is not None else "") + ")")
    print(f"  model           {out}")
    return EXIT_OK


def _fit_defaults(args, model, path, data) -> tuple[dict, list[str]]:
    """The common options the fit took by default (``--k``, ``--clusters``), and notes when the
    result is not a compression (every component kept: the error then says little)."""
    from btfrig.models import registry

    m = registry.method(args.method)
    used: dict = {}
    if "k" in m.common and args.k is None and "k" in m.defaults:
        used["k"] = {"value": m.defaults["k"], "why": f"the method's default ([FH09] Table 3 average for {args.method})"}
    if "clusters" in m.common and args.clusters is None:
        p = model.params
        got = p.get("n_clusters", p.get("n_subspace"))
        if got is not None:
            used["clusters"] = {"value": got, "why": "the method's default for this cube"}
    notes = []
    if data is not None:
        shape = tuple(data.btf.shape)
    else:
        from btfrig.formats.btfzarr import open_btf

        shape = tuple(open_btf(path, load=False).shape)
    k = model.params.get("n_components", model.params.get("n_lobes"))
    if m.k_max is not None and k is not None:
        top = m.k_max(*shape[:4])
        if int(k) >= top:
            notes.append(f"k = {k} is every component this cube allows ({top}): the model re-expresses the data "
                         "rather than compressing it, and its error shows only the numerics; give a smaller --k")
    if model.compression_ratio <= 1.0:
        notes.append(f"the model is not smaller than the data (compression 1:{model.compression_ratio:.4f})")
    return used, notes


def write_exr(path: Path, img: np.ndarray) -> None:
    """A rendered or synthesised image as half-float EXR; values beyond the half-float range are
    clipped to it (a model evaluated far outside its data may overshoot)."""
    import numpy as np

    from btfrig.core.io import write_exr_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.clip(np.nan_to_num(np.asarray(img, np.float32), nan=0.0), -65504, 65504)
    write_exr_atomic(path, arr)


def cmd_render(args) -> int:
    import numpy as np

    from btfrig.models import registry
    from btfrig.models.base import ModelError

    try:
        model = registry.load(args.model)
        img = model.evaluate_dir(args.light, args.view)
    except ModelError as exc:
        _err(str(exc))
        return EXIT_USAGE
    if not np.all(np.isfinite(img)):
        _err("rendered image is not finite")
        return EXIT_FAILED
    out = Path(args.o)
    write_exr(out, img)
    res = {"model": str(args.model), "method": model.method, "light": list(args.light), "view": list(args.view),
           "output": str(out), "shape": list(img.shape), "mean_rgb": img.reshape(-1, 3).mean(0).tolist()}
    if args.json:
        print_json(res)
    else:
        print(f"wrote {out} ({img.shape[1]} x {img.shape[0]}, {model.method})")
    return EXIT_OK


def cmd_synth(args) -> int:
    import numpy as np

    from btfrig.formats.btfzarr import create_btf
    from btfrig.models import registry
    from btfrig.models.base import ModelError
    from btfrig.models.tiling import PixelwiseEnlarger

    try:
        model = registry.load(args.model)
    except ModelError as exc:
        _err(str(exc))
        return EXIT_USAGE
    if model.view_dirs is None or model.light_dirs is None:
        _err(f"{args.model}: the model has no direction tables")
        return EXIT_USAGE
    h, w = args.size
    t0 = time.perf_counter()
    try:
        syn = model.synthesizer((h, w), seed=args.seed) if hasattr(model, "synthesizer") \
            else PixelwiseEnlarger(model, (h, w), seed=args.seed)
    except ModelError as exc:
        _err(str(exc))
        return EXIT_FAILED
    out = Path(args.o)
    out.mkdir(parents=True, exist_ok=True)
    nv, nl = model.shape[:2]
    root = create_btf(out / "btf.zarr", nv, nl, h, w, model.view_dirs, model.light_dirs,
                      pixel_pitch_mm=float("nan"), dtype="float16",
                      attrs={"source": "btfrig synth", "model": str(args.model), "method": model.method,
                             "seed": args.seed}, with_valid=False)
    arr = root["btf"]
    for v in range(nv):
        imgs = syn.view(v)
        if not np.all(np.isfinite(imgs)):
            _err(f"synthesis produced non-finite values at view {v}")
            return EXIT_FAILED
        arr[v] = np.clip(imgs, -65504, 65504).astype(np.float16)
    seconds = time.perf_counter() - t0
    v0 = int(np.argmin(model.view_dirs[:, 0]))
    write_exr(out / "preview.exr", syn.image(v0, int(np.argmin(model.light_dirs[:, 0]))))
    res = {"model": str(args.model), "method": model.method, "size": [w, h], "seed": args.seed,
           "btf": str(out / "btf.zarr"), "preview": str(out / "preview.exr"), "synthesis_s": seconds,
           "enlarged_by": ("mrf synthesis" if model.method in ("gmrf", "car2d", "car3d") else
                           "periodic repetition of the toroidal tile" if model.method == "tiling" else
                           "quilting of the parametric planes")}
    if args.json:
        print_json(res)
    else:
        print(f"wrote {out / 'btf.zarr'} ({nv} x {nl} images of {w} x {h}) in {seconds:.1f} s ({res['enlarged_by']})")
    return EXIT_OK


def write_mae_png(path: Path, result: dict) -> None:
    from btfrig.processing.report import plot_mae_per_view

    series = {r["method"]: r["mae_lab_per_view"] for r in result["methods"] if r.get("mae_lab_per_view")}
    plot_mae_per_view(path, series, title="Per-view reconstruction error (cf. [FH09] Fig. 10)")


def cmd_compare(args) -> int:
    from btfrig.formats.btfzarr import BTFFormatError
    from btfrig.models import compare, metrics

    try:
        path, data = _load_btf(args.src)
    except BTFFormatError as exc:
        _err(str(exc))
        return EXIT_USAGE
    methods = tuple(args.methods.split(",")) if args.methods else compare.ALL
    bad = [m for m in methods if m not in compare.ALL]
    if bad:
        _err(f"unknown method(s) {', '.join(bad)}; known: {', '.join(compare.ALL)}")
        return EXIT_USAGE
    options = {}
    if args.k is not None:
        for m in ("pca-rf", "pca-btf", "lpca-btf", "nmode-svd"):
            options.setdefault(m, {})["k"] = args.k
    if args.clusters is not None:
        options.setdefault("lpca-btf", {})["clusters"] = args.clusters
    progress = None if (args.json or args.quiet) else (lambda name: print(f"  fitting {name} ...", file=sys.stderr))
    white = metrics.REFLECTANCE_WHITE if data.reflectance else None
    res = compare.run_comparison(data.btf, data.view_dirs, data.light_dirs, methods, options, args.seed,
                                 white=white, progress=progress, valid=data.valid)
    res["btf"] = str(path)
    out = Path(args.out) if args.out else path.parent / "compare"
    out.mkdir(parents=True, exist_ok=True)
    md = compare.markdown(res)
    (out / "compare.md").write_text(md)
    (out / "compare.json").write_text(json.dumps(res, indent=2))
    write_mae_png(out / "mae_per_view.png", res)
    res["outputs"] = {"markdown": str(out / "compare.md"), "json": str(out / "compare.json"),
                      "png": str(out / "mae_per_view.png")}
    if args.json:
        print_json(res)
    else:
        print(md)
        print(f"wrote {out / 'compare.md'}, {out / 'compare.json'}, {out / 'mae_per_view.png'}")
    failed = [r for r in res["methods"] if "error" in r]
    return EXIT_FAILED if failed else EXIT_OK


def register(subparsers) -> None:
    from btfrig.models.registry import METHODS
    from btfrig.scale.cluster import add_arguments

    p = subparsers.add_parser("fit", help="fit a BTF model ([FH09] sec. 4-5) to a btf.zarr")
    p.add_argument("src", help="scan folder (holding btf.zarr) or a btf.zarr")
    p.add_argument("--method", required=True, choices=sorted(METHODS), help="the BTF model to fit ([FH09] sec. 4-5)")
    k_defaults = ", ".join(f"{n} {m.defaults['k']}" for n, m in METHODS.items() if "k" in m.defaults)
    p.add_argument("--k", type=bounded_int(1, 4096), default=None,
                   help="principal components (PCA methods); the PCA BTF size the ranks fit in (nmode-svd); "
                        f"lobes, 1 to 3 (lafortune-rf) (default: [FH09] Table 3 averages, {k_defaults}; the fit "
                        "says which it used)")
    p.add_argument("--clusters", type=bounded_int(1, 4096), default=None,
                   help="clusters c: LPCA BTF clusters, or subspace images for gmrf/car2d/car3d (default: the "
                        "method's, sized to the cube; the fit says which)")
    p.add_argument("--levels", type=bounded_int(1, 16), default=None, help="pyramid levels p (gmrf/car2d/car3d; default: the method's)")
    p.add_argument("--iterations", type=bounded_int(1, 100_000), default=None,
                   help="LM iterations (plm-rf) / clustering passes (lpca-btf) / HOOI sweeps (nmode-svd) (default: "
                        "the method's)")
    p.add_argument("--solver", choices=("auto", "exact", "randomized"), default=None,
                   help="SVD solver (pca-btf; nmode-svd's texel HOSVD) (default: auto, by the cube's size)")
    p.add_argument("--ranks", type=_ranks, default=None,
                   help="nmode-svd ranks TEXEL,VIEW,LIGHT (default: chosen within PCA BTF's size at --k)")
    p.add_argument("--mapping", choices=("bump", "displacement"), default=None, help="range-map combination (MRF; default: the method's)")
    p.add_argument("--tile", type=_size, default=None, help="tile size WxH (tiling; default: the whole sample)")
    p.add_argument("--seed", type=bounded_int(0, 2**63 - 1), default=0, help="seed of the random draws (default 0)")
    p.add_argument("--quantise", type=_quantise_scheme, default=None, metavar="SCHEME",
                   help="store the model quantised: kmeans[:N] (N codes per colour channel, default 256, "
                        "[FH09] Fig. 13), kmeans:N:view (per view and channel), uniform:B (B = 8, 12, 16 bits); default: not quantised")
    p.add_argument("-o", "--out", default=None, help="model folder (default: <scan>/models/<method>)")
    p.add_argument("--out-of-core", action="store_true",
                   help="read the BTF texel block by texel block on Dask (implied by --scheduler/--workers); "
                        "for ptm-rf, plm-rf, pca-rf, pca-btf, lpca-btf, nmode-svd, lafortune-rf")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_arguments(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_fit)

    p = subparsers.add_parser("render", help="render a model at an arbitrary (light, view) to EXR")
    p.add_argument("model", help="model folder written by btfrig fit")
    p.add_argument("--light", required=True, type=lambda s: _pair(s, "--light"), help="THETA,PHI degrees")
    p.add_argument("--view", required=True, type=lambda s: _pair(s, "--view"), help="THETA,PHI degrees")
    p.add_argument("-o", required=True, help="output .exr (half float, ZIP)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_render)

    p = subparsers.add_parser("synth", help="synthesise an enlarged BTF of any size from a model")
    p.add_argument("model", help="model folder written by btfrig fit")
    p.add_argument("--size", required=True, type=_size, help="WxH texels")
    p.add_argument("--seed", type=bounded_int(0, 2**63 - 1), default=0, help="seed of the synthesis (default 0)")
    p.add_argument("-o", required=True, help="output folder (btf.zarr and preview.exr)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_synth)

    p = subparsers.add_parser("compare", help="compare all methods: Tables 5-8 and Fig. 10 equivalents")
    p.add_argument("src", help="scan folder (holding btf.zarr) or a btf.zarr")
    p.add_argument("--methods", default=None, help="comma-separated subset (default: all)")
    p.add_argument("--k", type=bounded_int(1, 4096), default=None, help="components for all PCA methods, and the PCA BTF size nmode-svd is fitted within (default: [FH09] Table 3 averages)")
    p.add_argument("--clusters", type=bounded_int(1, 4096), default=None,
                   help="LPCA BTF clusters (default: sized to the cube)")
    p.add_argument("--seed", type=bounded_int(0, 2**63 - 1), default=0, help="seed of the random draws (default 0)")
    p.add_argument("-o", "--out", default=None, help="output folder (default: next to btf.zarr, compare/)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_compare)
