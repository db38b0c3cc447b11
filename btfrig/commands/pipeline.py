"""btfrig demo / scan / status / rectify / report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from acquisition.executor import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, ScanInterrupted, StepFailed
from acquisition.store import ScanFolder, ScanFolderError
from btfrig import pipeline
from btfrig.btfzarr import BTFFormatError
from btfrig.config import ConfigError


def _err(msg: str) -> None:
    print(f"btfrig: {msg}", file=sys.stderr)


def cmd_demo(args) -> int:
    out = Path(args.out)
    if (out / "manifest.json").exists():
        if not args.force:
            _err(f"{out} already holds a scan; pass --force to replace it or choose another --out")
            return EXIT_USAGE
        import shutil

        shutil.rmtree(out)
    res = pipeline.demo(out, progress=not args.quiet, n_components=args.k)
    if args.json:
        print(json.dumps(res, indent=2))
        return EXIT_OK
    t = res["timings_s"]
    print(f"\nbtfrig demo: simulated rig, {res['steps']} steps ({res['frames']} raw frames)")
    print(f"  scan folder     {res['scan_folder']}")
    print(f"  BTF             {res['btf']}  (pitch {res['pixel_pitch_mm']:.3f} mm)")
    print(f"  ground truth    {res['truth']}")
    print(f"  model           {res['model']['path']}  (PCA RF, k = {res['model']['n_components']}, "
          f"{res['model']['compression_ratio']:.2f}:1)")
    print(f"  registration    corner RMS <= {res['registration_rms_px_max']:.3f} px, "
          f">= {res['registration_tags_min']} tags per view")
    print(f"  MAE CIE Lab     model vs measured {res['mae_lab_model_vs_measured']:.3f}, "
          f"measured vs truth {res['mae_lab_measured_vs_truth']:.3f}")
    print(f"  time            scan {t['scan_s']:.1f} s, rectify {t['rectify_s']:.1f} s, fit {t['fit_s']:.2f} s, "
          f"report {t['report_s']:.1f} s")
    for f in res["figures"]:
        print(f"  figure          {f}")
    return EXIT_OK


def cmd_scan(args) -> int:
    if args.resume:
        folder = ScanFolder(Path(args.resume))
    else:
        if not (args.scene and args.schedule and args.out):
            _err("a new scan needs --scene, --schedule and --out (or --resume DIR)")
            return EXIT_USAGE
        scene = pipeline.load_scene(args.scene)
        schedule = pipeline.load_schedule(args.schedule)
        folder = pipeline.create_sim_scan(Path(args.out), scene, schedule, args.scene, args.schedule)
    try:
        summary = pipeline.scan(folder, progress=not args.quiet)
    except ScanInterrupted as exc:
        _err(str(exc))
        return EXIT_INTERRUPTED
    except StepFailed as exc:
        _err(f"{exc}\n  the rig was made safe; the scan folder is consistent: "
             f"resume with `btfrig scan --resume {folder.root}`")
        return EXIT_FAILED
    d = summary.as_dict()
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(f"scan {folder.root}: {d['steps_captured']} captured, {d['steps_recaptured']} recaptured, "
              f"{d['steps_done_before']} already done of {d['steps_total']} in {d['seconds']:.1f} s")
        for p in d["problems"]:
            print(f"  note: {p}")
    return EXIT_OK


def cmd_status(args) -> int:
    st = pipeline.status(ScanFolder(Path(args.dir)), verify=args.verify)
    if args.json:
        print(json.dumps(st, indent=2))
    else:
        eta = f"{st['eta_s']:.0f} s" if st["eta_s"] is not None else "unknown"
        print(f"{st['folder']}: {st['steps_done']}/{st['steps_total']} steps "
              f"({100 * st['fraction']:.1f} %), eta {eta}")
        for p in st["problems"]:
            print(f"  problem: {p}")
    return EXIT_OK if st["complete"] else 3


def cmd_rectify(args) -> int:
    folder = ScanFolder(Path(args.dir))
    camera = None
    if args.camera:
        from calibration.camera import CameraModel

        camera = CameraModel.from_dict(json.loads(Path(args.camera).read_text()))
    summ = pipeline.rectify(folder, camera, progress=not args.quiet)
    rows = [v.as_dict() for v in summ.views]
    if args.json:
        print(json.dumps({"out": str(summ.out), "shape": summ.shape, "pitch_mm": summ.pitch_mm,
                          "valid_fraction": summ.valid_fraction, "views": rows}, indent=2))
    else:
        print(f"rectified {summ.shape} -> {summ.out} (pitch {summ.pitch_mm:.4f} mm, "
              f"{100 * summ.valid_fraction:.1f} % valid texels)")
        for r in rows:
            print(f"  view {r['view_index']:3d}: {r['n_tags']} tags, corner RMS {r['rms_px']:.3f} px")
    return EXIT_OK


def cmd_report(args) -> int:
    folder = ScanFolder(Path(args.dir))
    from models import pca_rf

    model_dir = folder.root / "models" / "pca-rf"
    model = pca_rf.load(model_dir)
    info = {"method": "pca-rf", "path": str(model_dir), "stored_bytes": int(model.stored_bytes),
            "compression_ratio": float(model.compression_ratio)}
    res = pipeline.report(folder, model, info)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"report -> {folder.root / 'report'}: MAE CIE Lab {res['mae_lab_model_vs_measured']:.3f}")
        for f in res["figures"]:
            print(f"  figure {f}")
    return EXIT_OK


def _guard(fn):
    """Turn the errors an operator can cause into one clear line and a usage exit code."""
    def run(args):
        try:
            return fn(args)
        except (ConfigError, ScanFolderError, BTFFormatError, FileNotFoundError) as exc:
            _err(str(exc))
            return EXIT_USAGE
    return run


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="scan, rectify, fit and report on the embedded simulated rig")
    p.add_argument("--out", default="btfrig-demo", help="scan folder to create (default: ./btfrig-demo)")
    p.add_argument("--k", type=int, default=4, help="PCA RF components per view (default 4)")
    p.add_argument("--force", action="store_true", help="replace an existing demo folder")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=_guard(cmd_demo))

    p = sub.add_parser("scan", help="run (or resume) a scan")
    p.add_argument("--scene", help="scene TOML (simulated rig)")
    p.add_argument("--schedule", help="schedule TOML")
    p.add_argument("--out", help="new scan folder")
    p.add_argument("--resume", metavar="DIR", help="continue the scan in DIR")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=_guard(cmd_scan))

    p = sub.add_parser("status", help="progress of a scan folder (exit 0 complete, 3 incomplete)")
    p.add_argument("dir")
    p.add_argument("--verify", action="store_true", help="re-check every file's checksum")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_guard(cmd_status))

    p = sub.add_parser("rectify", help="detect fiducials and warp a scan's HDR images into btf.zarr")
    p.add_argument("dir")
    p.add_argument("--camera", help="camera model JSON (default: the manifest's)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=_guard(cmd_rectify))

    p = sub.add_parser("report", help="figures and numbers for a scan's fitted PCA RF model")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_guard(cmd_report))
