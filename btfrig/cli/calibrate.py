"""btfrig calibrate camera / rig: calibrate a rig as a lab does (see btfrig.calibrating).

``btfrig calibrate camera JOB.toml --out DIR``   capture a ChArUco board on the job's rig and solve
                                                the camera with mrcal into DIR
``btfrig calibrate camera --images DIR --out DIR`` solve from a folder of images (DNG, raw, PNG, TIFF)
``btfrig calibrate geometry JOB.toml --out DIR`` the rig's geometry (rail, turntable axis, zeros) from
                                                the board poses of ``calibrate camera JOB --out DIR``
``btfrig calibrate rig JOB.toml --out ROOT``     a full calibration into a new ROOT/<date>/ (resumes one of
                                                this rig whose capture was interrupted)

Exit codes: 0 done, 1 a device fault (rig safe), 2 bad input or observations that cannot determine
the calibration (the message names the cause), 130 interrupted.
"""

from __future__ import annotations

from pathlib import Path

from btfrig.cli import print_json
from btfrig.cli.args import positive_float
from btfrig.core.errors import EXIT_OK


def _target(args):
    from btfrig.core.targets import CharucoTarget

    if not args.target:
        return CharucoTarget()
    from btfrig.core.config import load_config

    return load_config(Path(args.target), CharucoTarget)


def _print_camera(s: dict) -> None:
    u = s["uncertainty_px"]
    print(f"camera: {s['lensmodel']} from {s['n_frames']} images, {s['n_points']} corners "
          f"({s['n_outliers']} outliers)")
    print(f"  residuals       RMS {s['rms_px']:.3f} px per axis ({s['rms_point_px']:.3f} px per point), "
          f"worst {s['worst_px']:.3f} px")
    if s.get("calobject_warp") is not None:
        print(f"  board warp      {s['calobject_warp'][0]:+.3f}, {s['calobject_warp'][1]:+.3f} mm")
    print(f"  uncertainty     over the sample region: mean {u['mean']:.4f} px, max {u['max']:.4f} px (1 sigma)")
    print(f"  model           {s['cameramodel']}")
    print(f"  figure          {s['figure']}")
    for n in s.get("notes", []):
        print(f"  note            {n}")


def cmd_camera(args) -> int:
    from btfrig import calibrating
    target = _target(args)
    out = Path(args.out)
    if args.images:
        images = calibrating.read_images(Path(args.images))
        size = tuple(args.sample_mm) if args.sample_mm else None
        s = calibrating.solve_camera(images, target, out, lensmodel=args.lensmodel, focal_px=args.focal_px,
                                   sample_size_mm=size)
    else:
        if not args.job:
            from btfrig.core.errors import InputError

            raise InputError("calibrate camera needs a JOB file (capture on its rig) or --images DIR")
        from btfrig.job import load_job

        s = calibrating.calibrate_camera(load_job(args.job), out, target=target, lensmodel=args.lensmodel,
                                       focal_px=args.focal_px, progress=not (args.quiet or args.json))
    if args.json:
        print_json(s)
    else:
        _print_camera(s)
    return EXIT_OK


def _print_chain_geometry(doc: dict) -> None:
    v, sd, units = doc["values"], doc["stdev"], doc.get("units", {})
    sv = doc["singular_values"]
    print(f"chain geometry from {doc['n_views']} board poses: {len(sd)} parameters fitted, "
          f"{len(doc['not_fitted'])} held (condition {doc['condition']:.3g}, singular values "
          f"{sv[0]:.3g} .. {sv[-1]:.3g})")
    for name, s in sd.items():
        print(f"  {name:<28} {v[name]:+.4f} +- {s:.4g} {units.get(name, '')}")
    per = doc["residual_per_joint"]
    print("  residual about each joint's axis (RMS, before -> after): "
          + ", ".join(f"{j} {per['before'][j]:.4f} -> {per['after'][j]:.4f}" for j in per["before"]))
    e = doc["view_error_deg"]
    print(f"  view error RMS {e['before']['rms']:.4f} -> {e['after']['rms']:.4f} deg "
          f"(max {e['before']['max']:.4f} -> {e['after']['max']:.4f})")
    for a in doc.get("correlated", []):
        print(f"  correlated          {a['a']} / {a['b']}: {a['correlation']:+.4f}")
    for note in doc.get("notes", []):
        print(f"  note                {note}")
    for name, why in doc["not_fitted"].items():
        print(f"  not fitted          {name}: {why}")


def _print_geometry(doc: dict) -> None:
    if doc.get("kind") == "chain":
        return _print_chain_geometry(doc)
    v, sd = doc["values"], doc["stdev"]
    print(f"rig geometry from {doc['n_views']} board poses (condition {doc['condition']:.3g})")
    for name in ("rail_radius_mm", "camera_zero_mm", "turntable_zero_deg", "tilt_x_deg"):
        s = f"+- {sd[name]:.4g}" if name in sd else "(not fitted)"
        if name in sd and doc.get("stdev_camera"):
            s += f" (fit {doc['stdev_fit'][name]:.3g}, camera {doc['stdev_camera'][name]:.3g})"
        print(f"  {name:<20} {v[name]:+.4f} {s}   (config {doc['nominal'][name]:+.4f})")
    for key in ("before", "after"):
        e = doc[key]
        joints = ", ".join(f"{j} {x['rms']:.4f}" for j, x in e["per_joint"].items())
        print(f"  view error {key:<7} RMS {e['view_deg']['rms']:.4f} deg, max {e['view_deg']['max']:.4f} ({joints})")
    for name, why in doc["not_fitted"].items():
        print(f"  not fitted          {name}: {why}")


def cmd_geometry(args) -> int:
    from btfrig import calibrating
    from btfrig.core.errors import InputError
    from btfrig.formats.calib import INDEX, read_part
    from btfrig.job import load_job

    out = Path(args.out)
    if (out / INDEX).is_file():
        raise InputError(f"{out}: a versioned calibration folder (its files are sealed by {INDEX}); "
                         "btfrig calibrate rig solves its geometry")
    calibrating.calibrate_geometry(load_job(args.job), out)
    doc = read_part(out, "geometry")
    if args.json:
        print_json({k: v for k, v in doc.items() if k != "views"})
    else:
        _print_geometry(doc)
    return EXIT_OK


def cmd_rig(args) -> int:
    from btfrig import calibrating
    from btfrig.formats.calib import read_index
    from btfrig.job import load_job

    from btfrig.calibrating.captures import capture_state
    from btfrig.core.errors import EXIT_INTERRUPTED, Interrupted
    from btfrig.cli import err

    job = load_job(args.job)
    try:
        reused = None
        if args.reuse:
            from btfrig.calibrating.captures import rig_fingerprint
            from btfrig.formats.calib import latest

            reused = latest(Path(args.out), rig_fingerprint(job))
        folder = reused or calibrating.calibrate_rig(job, Path(args.out), lensmodel=args.lensmodel,
                                                     focal_px=args.focal_px, progress=not (args.quiet or args.json))
    except (Interrupted, KeyboardInterrupt):
        err("calibration interrupted; the rig was made safe. " + capture_state(job, Path(args.out)))
        return EXIT_INTERRUPTED
    doc = read_index(folder)
    doc["folder"] = str(folder.resolve())
    doc["reused"] = reused is not None
    if args.json:
        print_json(doc)
    else:
        print(f"calibration folder {doc['folder']}" + (" (reused: the newest calibration of this unchanged rig)"
                                                       if reused is not None else ""))
        for name, part in doc["parts"].items():
            print(f"  {name:<12} {', '.join(f'{k} {v}' for k, v in part.items() if not isinstance(v, (dict, list)))}")
    return EXIT_OK


def _rig_interrupted(args) -> str:
    """What a Ctrl-C outside the capture (loading, a solve) left of ``calibrate rig``."""
    try:
        from btfrig.calibrating.captures import capture_state
        from btfrig.job import load_job

        return "interrupted; the rig was made safe. " + capture_state(load_job(args.job), Path(args.out))
    except Exception:  # noqa: BLE001 - the note must not fail the interrupt
        return ("interrupted; the rig was made safe; the frames captured so far are kept: the same command again "
                "resumes the calibration")


def register(subparsers) -> None:
    from btfrig.calibration import DEFAULT_LENSMODEL

    p = subparsers.add_parser("calibrate", help="calibrate the camera or the whole rig (mrcal, geometry, lights)")
    sub = p.add_subparsers(dest="calibrate_cmd", required=True)

    def common(q):
        q.add_argument("--lensmodel", default=DEFAULT_LENSMODEL,
                       help=f"mrcal lens model (default {DEFAULT_LENSMODEL}; e.g. "
                            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=40)")
        q.add_argument("--focal-px", type=positive_float(1e6), help="focal length guess in pixels for the seed "
                       "(lens focal length / pixel pitch; default 1.5 x the image width)")
        q.add_argument("--target", help="ChArUco board TOML (squares, square_mm, marker_mm, dictionary); default "
                       "15 x 15 squares of 10 mm, 7 mm DICT_5X5_250 markers")
        q.add_argument("--json", action="store_true")
        q.add_argument("--quiet", action="store_true")

    c = sub.add_parser("camera", help="camera intrinsics from a ChArUco board (captured on a rig, or --images)")
    c.add_argument("job", nargs="?", help="scan job TOML whose rig captures the board")
    c.add_argument("--images", metavar="DIR", help="solve from the images in DIR instead of capturing (default: capture on the job's rig)")
    c.add_argument("--out", required=True, help="folder for camera.cameramodel, camera.json and the figure")
    c.add_argument("--sample-mm", type=positive_float(1e4), nargs=2, metavar=("W", "H"),
                   help="with --images: the sample's size, for the uncertainty over the sample region (default: the "
                        "board's inner area)")
    common(c)
    c.set_defaults(handler=cmd_camera, on_interrupt="interrupted; the rig was made safe; the frames captured so far are "
                                                    "kept in OUT/raw/: the same command again resumes the capture")

    g = sub.add_parser("geometry", help="rig geometry (every joint's zero and axis, the links the poses see; a camera rail's radius) from the board "
                       "poses of a camera calibration on the rig (btfrig calibrate camera JOB --out DIR)")
    g.add_argument("job", help="scan job TOML whose rig took the board images")
    g.add_argument("--out", required=True, help="the camera calibration's folder; geometry.json is written there")
    g.add_argument("--json", action="store_true")
    g.add_argument("--quiet", action="store_true")
    g.set_defaults(handler=cmd_geometry)

    r = sub.add_parser("rig", help="the whole rig into a new versioned folder OUT/<date>/ (or resume the one whose "
                                   "capture did not finish)")
    r.add_argument("job", help="scan job TOML (rig, schedule, scene)")
    r.add_argument("--out", required=True, help="calibration root (a new <date> folder is made in it; a folder of "
                                                "this rig whose capture was interrupted is resumed instead)")
    r.add_argument("--reuse", action="store_true",
                   help="use the newest intact calibration of this rig in OUT when the rig is unchanged (its "
                        "fingerprint: the rig config and, simulated, what a calibration measures of the scene); "
                        "default: calibrate anew")
    common(r)
    r.set_defaults(handler=cmd_rig, on_interrupt=_rig_interrupted)
