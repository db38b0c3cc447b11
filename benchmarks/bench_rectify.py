"""Rectification benchmark: accuracy against the simulator's truth on the device rig, and cost.

Accuracy, image by image, on the path that runs at night: a scan on the device rig (the real
drivers talking to the device emulators on pseudo-terminals, the simulated camera rendering
from the emulated axis positions) of one of the shipped scenes, rectified as `btfrig rectify`
does, against the simulator's truth (``truth/truth.json``: the pose every image was taken with):

- registration error: the true and the used mapping of a 9 x 9 grid over the sample, in camera
  pixels (RMS and max per image; ``btfrig.processing.accuracy.registration_errors``);
- pose error: the stored camera centre against the true one (mm) and the rotation between the
  stored and the true camera (degrees);
- per-texel direction error: every texel's view direction from the stored pose (the reader
  ``texel_directions``) against the true camera centre seen from that texel (degrees, max);
- MAE (CIE Lab Delta E*ab, [FH09] Fig. 10) per view against the truth rendered at each texel's own
  directions (like with like) and against the truth at the nominal directions.

The views are at 0, 30, 60 and 75 degrees; an 80 degree view (the default rig's limit) is scanned
on its own, at the demo's binned 612 x 512 px and at 1224 x 1024 px (binning 2).

Cost: one image at 2.2 MP (1632 x 1365) resampled to 256 x 256 and 800 x 800 texels, btfrig's one
resampling (the map through the lens model built once per pose, then one ``cv2.remap`` of s x s
sub-samples per texel) against what a user of OpenCV would write: undistort the image
(``initUndistortRectifyMap`` once, ``remap`` per image), then ``warpPerspective`` with the
sample plane's homography (two resamplings). And ``rectify_scan`` of a device-rig scan in one
process and on two, each in a fresh interpreter (wall time, peak RSS of the parent and the
largest worker).

    uv run python -m benchmarks --only rectify [--size tiny|default|full]
    uv run python benchmarks/bench_rectify.py --scenes flat,fabric --demo     # tables
    uv run python benchmarks/bench_rectify.py --scenes '' --two-processes --repeats 2   # --workers 2 ratio
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("flat", "fabric", "lacquered-wood", "hard")
VIEWS = [[0.0, 0.0], [30.0, 90.0], [60.0, 200.0], [75.0, 30.0]]
LIGHTS = [[30.0, 45.0], [30.0, 135.0], [60.0, 225.0], [45.0, 315.0]]


def _schedule(views, lights, resolution_px: int):
    from btfrig.acquisition.schedule import Schedule

    return Schedule.model_validate({
        "name": "bench-rectify", "views": {"kind": "list", "directions": views},
        "lights": {"kind": "list", "directions": lights}, "exposure": {"bracket_s": [0.01, 0.04, 0.16]},
        "output": {"resolution_px": resolution_px, "dtype": "float32"}})


def _scene(name: str, binning: int | None = None):
    from btfrig.core.config import load_config
    from btfrig.sim.scene import Scene

    scene = load_config(ROOT / "configs" / "scenes" / f"{name}.toml", Scene)
    if binning is not None:
        scene = scene.model_copy(update={"camera": scene.camera.model_copy(update={"binning": binning})})
    return scene


def device_scan(out: Path, scene, views, lights, resolution_px: int):
    """A scan on the device rig (drivers + emulators) with its truth written."""
    from btfrig import demo
    from btfrig import scanning
    from btfrig.calibrating import CalibrationSource
    from btfrig.rig.config import load_rig_config

    spec = scanning.ScanSpec(schedule=_schedule(views, lights, resolution_px), scene=scene,
                             rig=load_rig_config(demo.DEMO_RIG))
    folder = scanning.create_scan(out, spec.with_calibration(CalibrationSource.oracle(scene)))
    scanning.scan(folder, progress=False)
    scanning.write_sim_truth(folder)
    return folder


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def accuracy(folder) -> dict:
    """Per image and per view: registration, pose, per-texel direction errors; MAE per view."""
    import zarr
    from btfrig.formats.btfzarr import open_btf, texel_directions, texel_grid
    from btfrig.models.metrics import REFLECTANCE_WHITE, default_white

    from btfrig.processing.accuracy import load_truth, mae_against_truth, registration_errors

    truth = load_truth(folder)
    root = zarr.open_group(str(folder.btf_path), mode="r")
    measured = np.asarray(root["measured"][...], bool)
    vd = np.asarray(root["view_dirs"][...], float)
    n_x = root["btf"].shape[3]
    size = tuple(root.attrs["sample_size_mm"])
    grid, _ = texel_grid(size, n_x, 1)
    X = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
    reg = {(e["view_index"], e["light_index"]): e for e in registration_errors(folder)}
    images = []
    for p in truth["image_poses"]:
        v, l = p["view_index"], p["light_index"]
        row = {"view": v, "light": l, "view_theta_deg": float(vd[v, 0]), "measured": bool(measured[v, l])}
        if measured[v, l]:
            rt = np.asarray(root["camera_pose_rt"][v, l], float)
            R = cv2.Rodrigues(rt[:3])[0]
            C = -R.T @ rt[3:]
            Rt = np.asarray(p["pose"]["R"], float)
            Ct = np.asarray(p["pose"]["center_mm"], float)
            view, _ = texel_directions(root, v, l, angles=False)
            tv = Ct - X
            tv /= np.linalg.norm(tv, axis=-1, keepdims=True)
            row.update({"rms_px": reg[(v, l)]["rms_px"], "max_px": reg[(v, l)]["max_px"],
                        "centre_err_mm": float(np.linalg.norm(C - Ct)),
                        "rotation_err_deg": float(np.degrees(np.arccos(np.clip((np.trace(Rt.T @ R) - 1) / 2, -1, 1)))),
                        "texel_view_dir_err_deg_max": float(_angle_deg(view, tv).max()),
                        "texel_view_dir_spread_deg": float(np.ptp(np.degrees(np.arccos(np.clip(view[..., 2], -1, 1)))))})
        images.append(row)
    data = open_btf(folder.btf_path, allow_sparse=True)
    white = REFLECTANCE_WHITE if data.reflectance else default_white(data.btf, data.valid)
    mae_texel = mae_against_truth(data, folder.root / "truth" / "btf_texel_dirs.zarr", white)
    mae_nominal = mae_against_truth(data, folder.root / "truth" / "btf.zarr", white)
    reasons = {int(s["view_index"]): s["reason"] for s in root.attrs["registration"] if not s["ok"]}
    views = []
    for v in range(len(vd)):
        rows = [r for r in images if r["view"] == v and r["measured"]]
        d = {"view": v, "theta_deg": float(vd[v, 0]), "phi_deg": float(vd[v, 1]), "images": len(rows),
             "mae_lab_vs_truth_texel_dirs": _num(mae_texel[v]), "mae_lab_vs_truth_nominal": _num(mae_nominal[v])}
        if rows:
            d.update({"rms_px": float(np.sqrt(np.mean([r["rms_px"] ** 2 for r in rows]))),
                      "max_px": max(r["max_px"] for r in rows),
                      "centre_err_mm_max": max(r["centre_err_mm"] for r in rows),
                      "rotation_err_deg_max": max(r["rotation_err_deg"] for r in rows),
                      "texel_view_dir_err_deg_max": max(r["texel_view_dir_err_deg_max"] for r in rows)})
        else:
            d["not_measured"] = reasons.get(v, "not registered")
        views.append(d)
    ok = [r for r in images if r["measured"]]
    return {"images": images, "views": views,
            "rms_px": float(np.sqrt(np.mean([r["rms_px"] ** 2 for r in ok]))) if ok else None,
            "max_px": max((r["max_px"] for r in ok), default=None),
            "mae_lab_vs_truth_texel_dirs": _num(np.nanmean(mae_texel)) if np.isfinite(mae_texel).any() else None,
            "mae_lab_vs_truth_nominal": _num(np.nanmean(mae_nominal)) if np.isfinite(mae_nominal).any() else None}


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def scene_accuracy(name: str, base: Path, resolution_px: int, views=VIEWS, lights=LIGHTS) -> dict:
    """Scan, truth, rectify (all cores) and accuracy of one scene; seconds of each stage."""
    from btfrig import processing
    t0 = time.perf_counter()
    folder = device_scan(base / name, _scene(name), views, lights, resolution_px)
    t1 = time.perf_counter()
    rect = processing.rectify(folder, progress=False)
    t2 = time.perf_counter()
    acc = accuracy(folder)
    acc.update({"scene": name, "scan_and_truth_s": t1 - t0, "rectify_s": t2 - t1, "folder": str(folder.root),
                "failed_states": [s.reason for s in rect.failed], "flagged": rect.flagged})
    return acc


def grazing(base: Path, resolution_px: int, binnings=(4, 2)) -> list[dict]:
    """The 80 degree view (the rig's limit) of the flat scene at each camera binning: registered
    (errors against truth) or not measured, the reason, and the exit code `btfrig rectify` gives."""
    import contextlib
    import io

    from btfrig.cli import main as btfrig_main

    out = []
    for b in binnings:
        scene = _scene("flat", b)
        folder = device_scan(base / f"grazing-bin{b}", scene, [[80.0, 0.0]], LIGHTS[:2], resolution_px)
        err, doc = io.StringIO(), io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(doc), contextlib.redirect_stderr(err):
            code = btfrig_main(["rectify", str(folder.root), "--json", "--quiet"])
        seconds = time.perf_counter() - t0
        reg = json.loads(doc.getvalue()) if doc.getvalue().strip() else {}
        failed = [ln for ln in err.getvalue().splitlines() if ln.strip()]
        acc = accuracy(folder)
        out.append({"binning": b, "resolution": list(scene.camera.image_size), "failed": failed, "exit_code": code, "seconds": seconds,
                    "json": {k: reg.get(k) for k in ("failed_states", "valid_fraction", "images_total")},
                    "rms_px": acc["rms_px"], "max_px": acc["max_px"], "views": acc["views"]})
    return out


def demo_accuracy(base: Path) -> dict:
    """`btfrig demo` (the 9 x 9 job on the device rig) image by image against truth, and its MAE:
    against the nominal-direction truth (unlike: every texel measured at its own directions),
    against the truth at each texel's directions, and after `--resample-directions` against the
    nominal truth."""
    from btfrig.formats.btfzarr import open_btf
    from btfrig.formats.scan import ScanFolder
    from btfrig.models.metrics import REFLECTANCE_WHITE, default_white

    from btfrig import demo
    from btfrig import processing
    from btfrig.processing.accuracy import mae_against_truth

    t0 = time.perf_counter()
    res = demo.demo(base / "demo", progress=False, oracle=True)      # the true camera (no calibration)
    seconds = time.perf_counter() - t0
    folder = ScanFolder(res["scan_folder"])
    acc = accuracy(folder)
    rep = processing.resample_directions(folder)
    nominal = open_btf(folder.root / "btf_nominal.zarr", allow_sparse=True)
    white = REFLECTANCE_WHITE if nominal.reflectance else default_white(nominal.btf, nominal.valid)
    pv = mae_against_truth(nominal, folder.root / "truth" / "btf.zarr", white)
    acc.update({"demo_s": seconds, "timings_s": res.get("timings_s"),
                "report_mae_lab_measured_vs_truth": res.get("mae_lab_measured_vs_truth"),
                "report_mae_lab_measured_vs_truth_texel_dirs": res.get("mae_lab_measured_vs_truth_texel_dirs"),
                "mae_lab_resampled_vs_truth_nominal": _num(np.nanmean(pv)),
                "mae_lab_resampled_vs_truth_nominal_per_view": [_num(x) for x in pv],
                "resample_report": getattr(rep, "as_dict", lambda: str(rep))()})
    return acc


def detectors(folder, repeats: int = 1) -> dict:
    """Both fiducial detectors on every HDR image of a device-rig scan, with and without the
    sub-pixel edge fit: tags used, corner error against the true corners (px, RMS and max over
    the scan) and seconds per image."""
    from btfrig.core.io import read_exr
    from btfrig.rectify.fiducials import detect_board

    from btfrig.processing.accuracy import load_truth, true_pixels
    from btfrig.calibration.camera import CameraModel

    truth = load_truth(folder)
    man = folder.manifest()
    camera = CameraModel.from_dict(man.camera_model.as_json())
    board = man.board
    images = [(p, *read_exr(folder.hdr_path(p["view_index"], p["light_index"]))) for p in truth["image_poses"]]
    out = {}
    for method in ("apriltag", "aruco"):
        for refine in (True, False):
            errs, tags, secs, by_theta = [], 0, [], {}
            for p, rgb, valid in images:
                for _ in range(max(1, repeats)):
                    t0 = time.perf_counter()
                    det = detect_board(rgb, board, camera, valid, method=method, refine=refine)
                    secs.append(time.perf_counter() - t0)
                tags += det.n_tags
                if det.n_tags:
                    d = det.corners_px - true_pixels(truth, p["pose"], det.board_mm)
                    errs.append(np.linalg.norm(d, axis=1))
                    theta = float(man.view_dirs[p["view_index"]][0])
                    by_theta.setdefault(theta, []).append(errs[-1])
            e = np.concatenate(errs) if errs else np.zeros(0)
            out[f"{method}{'' if refine else ' (detector corners)'}"] = {
                "tags_per_image": tags / len(images), "seconds": secs,
                "corner_rms_px": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
                "corner_max_px": float(e.max()) if e.size else None,
                "corner_rms_px_per_view_theta": {f"{t:g}": float(np.sqrt(np.mean(np.concatenate(v) ** 2)))
                                                 for t, v in sorted(by_theta.items())}}
    return out


# ------------------------------------------------------------------------------------- cost

W2, H2 = 1632, 1365     # the flat scene's 2448 x 2048 sensor read out at 2/3: 2.2 MP


def _camera_2mp():
    """The flat scene's lens at 1632 x 1365 px (2.2 MP) and the sample's true pose at 30 degrees
    and 300 mm (the sample about 640 px wide)."""
    from btfrig.calibration.camera import CameraModel
    from btfrig.sim.render import camera_pose

    from btfrig.core.directions import Direction

    cam = _scene("flat").camera
    s = W2 / cam.resolution[0]
    K = cam.K_sensor().astype(float)
    K[:2, :2] *= s
    K[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
    dist = np.asarray(cam.distortion, float)
    pose = camera_pose(Direction(30.0, 0.0), cam.distance_mm)
    rt = np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t]
    return CameraModel.from_opencv(K, dist, (W2, H2)), K, dist, rt


def throughput(n_out: int, repeats: int, n_images: int = 4) -> dict:
    """Seconds per image: ours (map once per pose, shared by ``n_images`` images of a joint state)
    and OpenCV's undistort-then-warp (undistortion map once per camera), 2.2 MP float32 RGB in."""
    from btfrig.rectify.warp import apply_map, texel_map

    from benchmarks import timed

    cam, K, dist, rt = _camera_2mp()
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.random((H2, W2, 3), np.float32), (0, 0), 1.5)
    valid = np.ones(img.shape[:2], bool)
    size = (40.0, 40.0)
    tmap, t_map = timed(lambda: texel_map(cam, rt, size, n_out), repeats)
    _, t_apply = timed(lambda: apply_map(tmap, img, valid), repeats, warmup=True)
    # OpenCV: the undistorted image's homography from texel (i, j) to ideal pixels
    R = cv2.Rodrigues(rt[:3])[0]
    pitch = size[0] / n_out
    A = np.array([[pitch, 0, -size[0] / 2 + pitch / 2], [0, -pitch, size[1] / 2 - pitch / 2], [0, 0, 1]])
    H = K @ np.c_[R[:, :2], rt[3:]] @ A                # texel -> ideal pixel
    und_maps, t_und_map = timed(lambda: cv2.initUndistortRectifyMap(K, dist, None, K, (W2, H2), cv2.CV_32FC1), repeats)

    def peer():
        und = cv2.remap(img, und_maps[0], und_maps[1], cv2.INTER_LINEAR)
        return cv2.warpPerspective(und, H, (n_out, n_out), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)

    peer_out, t_peer = timed(peer, repeats, warmup=True)
    ours = apply_map(tmap, img, valid)[0]
    # the texels' true values: each texel's mean over its square, sampled twice as densely
    ref = apply_map(texel_map(cam, rt, size, n_out, max_step_px=0.25), img, valid)[0]
    inner = slice(2, n_out - 2)
    rms = lambda a: float(np.sqrt(np.mean((a[inner, inner] - ref[inner, inner]) ** 2)))
    diff = float(np.abs(ours[inner, inner] - peer_out[inner, inner]).mean())
    per_ours = [a + min(t_map) / n_images for a in t_apply]
    per_peer = [p + min(t_und_map) / n_images for p in t_peer]
    return {"ours_s": per_ours, "peer_s": per_peer, "map_s": t_map, "apply_s": t_apply, "peer_und_map_s": t_und_map,
            "peer_remap_warp_s": t_peer, "oversample": [tmap.s_x, tmap.s_y],
            "mean_abs_diff_vs_peer": diff, "rms_err_vs_area_mean": rms(ours), "peer_rms_err_vs_area_mean": rms(peer_out),
            "image_rms": float(np.sqrt(np.mean((img - img.mean()) ** 2)))}


_CHILD = r"""
import json, os, resource, sys, time
from pathlib import Path
import btfrig.calibration.camera as camera
import btfrig.core.board as board
from btfrig import demo
from btfrig import processing
from btfrig import scanning
from btfrig.formats.scan import ScanFolder
import btfrig.rectify.scan as rs
folder, out, workers, log = ScanFolder(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
real = rs.process_state

def timed_state(task):                  # each state's CPU, in the process that ran it (a forked
    c = time.process_time()             # worker inherits this; a spawned one does not)
    r = real(task)
    with open(log, "a") as fh:
        fh.write(json.dumps({"pid": os.getpid(), "state": task.state.index, "images": len(task.state.images),
                             "cpu_s": time.process_time() - c}) + "\n")
    return r

rs.process_state = timed_state
man = folder.manifest()
t, c0 = time.perf_counter(), time.process_time()
from btfrig.rig.kinematics import Kinematics
from btfrig.runtime import scan_manifest
kin = Kinematics(scan_manifest(folder).rig.config)
s = rs.rectify_scan(folder, camera.CameraModel.from_dict(man.camera_model.as_json()), man.board,
                    tuple(man.sample_size_mm), man.schedule["output"]["resolution_px"], "float32", out=out,
                    workers=workers, kinematics=kin)
cpu_rectify = time.process_time() - c0
print(json.dumps({"seconds": time.perf_counter() - t, "workers": s.workers, "images": sum(len(x.images) for x in s.states),
                  "cpu_rectify_s": cpu_rectify, "pid": os.getpid(),
                  "states": [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else [],
                  "cpu_parent_s": sum(resource.getrusage(resource.RUSAGE_SELF)[:2]),
                  "cpu_workers_s": sum(resource.getrusage(resource.RUSAGE_CHILDREN)[:2]),
                  "start_method": __import__("btfrig.rectify.scan", fromlist=["x"])._pool_context().get_start_method(),
                  "peak_rss_parent": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                  "peak_rss_largest_worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024}))
"""


def rectify_in_subprocess(folder: Path, out: Path, workers: int) -> dict:
    """``rectify_scan`` of ``folder`` into ``out`` with ``workers`` processes, in a fresh
    interpreter: wall seconds, CPU (the parent's, its workers', the call's own), each state's CPU
    in the process that ran it, peak RSS."""
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    log = out.with_name(out.name + ".states.jsonl")
    log.unlink(missing_ok=True)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", _CHILD, str(folder), str(out), str(workers), str(log)],
                         capture_output=True, text=True, cwd=ROOT, env=env, timeout=3600)
    if res.returncode != 0:
        raise RuntimeError(f"rectify with {workers} workers failed: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def parallel(folder: Path, base: Path, repeats: int) -> dict:
    one = [rectify_in_subprocess(folder, base / "one.zarr", 1) for _ in range(repeats)]
    two = [rectify_in_subprocess(folder, base / "two.zarr", 2) for _ in range(repeats)]
    return {"one": one, "two": two, "implied": [implied_speedup(x) for x in one]}


def implied_speedup(one: dict, processes: int = 2) -> dict:
    """What the CPU of a one-process run implies for ``processes`` on idle cores (CPU accounting
    holds on a loaded machine, where wall time does not): the serial part (the call's CPU outside
    the states: checksums, the store's creation, metadata, seal) plus the makespan of the states'
    CPU claimed in the pool's order (``_largest_first``: each process takes the next state when
    it is free), against the call's whole CPU."""
    from types import SimpleNamespace

    from btfrig.rectify.scan import _largest_first

    states = sorted(one["states"], key=lambda s: s["state"])
    cost = [s["cpu_s"] for s in states]
    order = _largest_first([SimpleNamespace(state=SimpleNamespace(images=[None] * s["images"])) for s in states])
    free = [0.0] * processes
    for i in order:
        k = free.index(min(free))
        free[k] += cost[i]
    serial = one["cpu_rectify_s"] - sum(cost)
    return {"serial_cpu_s": serial, "states_cpu_s": sum(cost), "makespan_cpu_s": max(free), "processes": processes,
            "speedup": one["cpu_rectify_s"] / (serial + max(free))}


def print_parallel(p: dict) -> None:
    """The one- and two-process walls and their ratio, the CPU split, the implied speed-up."""
    t1, t2 = min(x["seconds"] for x in p["one"]), min(x["seconds"] for x in p["two"])
    n = p["one"][0]["images"]
    print(f"\nrectify_scan, {n} images: 1 process {t1:.2f} s ({n / t1:.2f} images/s, peak RSS "
          f"{max(x['peak_rss_parent'] for x in p['one']) / 2**20:.0f} MiB), 2 processes {t2:.2f} s "
          f"({n / t2:.2f} images/s, parent {max(x['peak_rss_parent'] for x in p['two']) / 2**20:.0f} MiB, "
          f"largest worker {max(x['peak_rss_largest_worker'] for x in p['two']) / 2**20:.0f} MiB): "
          f"wall ratio {t1 / t2:.2f} (load average {os.getloadavg()[0]:.1f})")
    for x in p["two"]:
        here = sum(s["cpu_s"] for s in x["states"] if s["pid"] == x["pid"])
        there = sum(s["cpu_s"] for s in x["states"] if s["pid"] != x["pid"])
        print(f"  2 processes: CPU {x['cpu_rectify_s']:.2f} s in the parent (states {here:.2f} s), "
              f"{x['cpu_workers_s']:.2f} s in the worker (states {there:.2f} s)")
    for x, im in zip(p["one"], p["implied"]):
        print(f"  1 process: CPU {x['cpu_rectify_s']:.2f} s: serial {im['serial_cpu_s']:.2f} s, states "
              f"{im['states_cpu_s']:.2f} s, on 2 processes {im['makespan_cpu_s']:.2f} s: implied speed-up on 2 idle "
              f"cores {im['speedup']:.2f}")


def two_process_scan(base: Path, size: str = "quick"):
    """The flat scene's device-rig scan of the one- and two-process figure (``PARALLEL[size]``),
    scanned into ``base / "parallel"`` unless a finished one is there."""
    from btfrig.formats.scan import ScanFolder

    pv, pl, pb, pres = PARALLEL[size]
    folder = base / "parallel"
    if (folder / "truth").exists():
        return ScanFolder(folder)
    import shutil

    shutil.rmtree(folder, ignore_errors=True)
    return device_scan(folder, _scene("flat", pb), pv, pl, pres)


# --------------------------------------------------------------------------- runner and CLI

SIZE = {  # scenes, views and lights (first n), output texels, throughput sizes, grazing binnings
    "tiny": (("flat",), 2, 2, 16, (64,), ()),
    "quick": (("flat",), 2, 4, 64, (256, 800), ()),
    "default": (("flat", "fabric"), 4, 4, 64, (256, 800), (4, 2)),
    "full": (SCENES, 4, 4, 64, (256, 800), (4, 2)),
}
#: the one- and two-process scan: views, lights, camera binning, output texels
PARALLEL = {"tiny": (VIEWS[:2], LIGHTS[:2], 4, 64),
            "quick": (VIEWS, LIGHTS + [[45.0, 90.0], [60.0, 0.0], [30.0, 270.0], [50.0, 160.0]], 2, 800),
            "default": (VIEWS, LIGHTS + [[45.0, 90.0], [60.0, 0.0], [30.0, 270.0], [50.0, 160.0]], 2, 800),
            "full": (VIEWS, LIGHTS + [[45.0, 90.0], [60.0, 0.0], [30.0, 270.0], [50.0, 160.0]], 2, 800)}


def run(size: str, repeats: int) -> list:
    from benchmarks import Figure

    scenes, n_views, n_lights, res_px, outs, binnings = SIZE[size]
    figs = []
    for n_out in outs:
        r = throughput(n_out, repeats)
        figs.append(Figure(f"rectify.resample_{n_out}", f"one {W2}x{H2} px float32 RGB image -> {n_out}x{n_out} texels "
                           "(map through the lens model once per pose, shared by 4 images)", r["ours_s"],
                           "OpenCV undistort (initUndistortRectifyMap once, remap) then warpPerspective", r["peer_s"],
                           {"map_s": min(r["map_s"]), "apply_s": min(r["apply_s"]), "oversample": r["oversample"],
                            "images_per_s": 1.0 / min(r["ours_s"]), "peer_images_per_s": 1.0 / min(r["peer_s"]),
                            "rms_err_vs_area_mean": r["rms_err_vs_area_mean"],
                            "peer_rms_err_vs_area_mean": r["peer_rms_err_vs_area_mean"], "image_rms": r["image_rms"]}))
    from btfrig.formats.scan import ScanFolder

    with tempfile.TemporaryDirectory(prefix="bench-rectify-") as tmp:
        base = Path(tmp)
        accs = [scene_accuracy(s, base, res_px, VIEWS[:n_views], LIGHTS[:n_lights]) for s in scenes]
        for a in accs:
            figs.append(Figure(f"rectify.accuracy_{a['scene']}",
                               f"{a['scene']} scene on the device rig, views {[v[0] for v in VIEWS[:n_views]]} deg x "
                               f"{n_lights} lights, {res_px}x{res_px} texels (seconds: rectify on all cores)",
                               [a["rectify_s"]], None, None,
                               {k: a[k] for k in ("rms_px", "max_px", "mae_lab_vs_truth_texel_dirs",
                                                  "mae_lab_vs_truth_nominal", "views", "failed_states")}))
        det = detectors(ScanFolder(accs[0]["folder"]))
        n_img = len(accs[0]["images"])
        for refine, tag in ((True, ""), (False, "_detector_corners")):
            ours, peer = det["apriltag" + ("" if refine else " (detector corners)")], det["aruco" + ("" if refine else " (detector corners)")]
            figs.append(Figure(f"rectify.fiducials_apriltag{tag}", f"tag detection{' + HDR edge fit' if refine else ''} on the "
                               f"{n_img} HDR images of the {scenes[0]} device-rig scan (seconds per image)",
                               ours["seconds"], f"cv2.aruco AprilTag 36h11{' + the same edge fit' if refine else ''}",
                               peer["seconds"], {"apriltag": {k: v for k, v in ours.items() if k != "seconds"},
                                                 "aruco": {k: v for k, v in peer.items() if k != "seconds"}}))
        if binnings:
            g = grazing(base, res_px, binnings)
            figs.append(Figure("rectify.grazing_80", "flat scene, one 80 deg view x 2 lights on the device rig, "
                               f"camera binning {list(binnings)} (seconds: rectify)", [x["seconds"] for x in g],
                               None, None, {"per_binning": g}))
        pv, pl, pb, pres = PARALLEL[size]
        pfolder = two_process_scan(base, size)
        p = parallel(Path(pfolder.root), base, max(1, min(repeats, 2)))
        n_img = p["one"][0]["images"]
        w, h = _scene("flat", pb).camera.image_size
        figs.append(Figure("rectify.scan_two_processes", f"rectify_scan of a flat-scene device-rig scan "
                           f"({n_img} images of {w}x{h} px, {pres}x{pres} texels), --workers 2 (this process "
                           "and one forked, or spawned where a fork is not safe) on 2 cores",
                           [x["seconds"] for x in p["two"]], "the same in one process", [x["seconds"] for x in p["one"]],
                           {"peak_rss_parent_2": max(x["peak_rss_parent"] for x in p["two"]),
                            "peak_rss_largest_worker_2": max(x["peak_rss_largest_worker"] for x in p["two"]),
                            "peak_rss_1": max(x["peak_rss_parent"] for x in p["one"]),
                            "images_per_s_2": n_img / min(x["seconds"] for x in p["two"]),
                            "images_per_s_1": n_img / min(x["seconds"] for x in p["one"]),
                            "start_method": p["two"][0].get("start_method"),
                            # CPU: the parent's own and the worker's (spawned: its imports included)
                            "cpu_parent_2_s": [x["cpu_parent_s"] for x in p["two"]],
                            "cpu_worker_2_s": [x["cpu_workers_s"] for x in p["two"]],
                            "cpu_1_s": [x["cpu_parent_s"] for x in p["one"]],
                            # the call's own CPU, and what the one-process run's implies for two
                            # processes on idle cores (serial part + the states' makespan)
                            "cpu_rectify_1_s": [x["cpu_rectify_s"] for x in p["one"]],
                            "cpu_rectify_parent_2_s": [x["cpu_rectify_s"] for x in p["two"]],
                            "implied_speedup_2": [x["speedup"] for x in p["implied"]],
                            "serial_cpu_s": [x["serial_cpu_s"] for x in p["implied"]],
                            "load_average": list(os.getloadavg())}))
    return figs


def _print_scene(a: dict) -> None:
    print(f"\n{a['scene']}: registration RMS {a['rms_px']:.4f} px, max {a['max_px']:.4f} px; MAE vs truth at texel "
          f"directions {a['mae_lab_vs_truth_texel_dirs']:.3f}, vs nominal truth {a['mae_lab_vs_truth_nominal']:.3f}")
    print(f"{'view':>4s} {'theta':>6s} {'phi':>6s} {'img':>3s} {'rms px':>8s} {'max px':>8s} {'C err mm':>8s} "
          f"{'R err deg':>9s} {'dir err':>8s} {'MAE tex':>8s} {'MAE nom':>8s}")
    for v in a["views"]:
        if "rms_px" not in v:
            print(f"{v['view']:4d} {v['theta_deg']:6.1f} {v['phi_deg']:6.1f}   0 not measured: {v['not_measured']}")
            continue
        print(f"{v['view']:4d} {v['theta_deg']:6.1f} {v['phi_deg']:6.1f} {v['images']:3d} {v['rms_px']:8.4f} "
              f"{v['max_px']:8.4f} {v['centre_err_mm_max']:8.4f} {v['rotation_err_deg_max']:9.5f} "
              f"{v['texel_view_dir_err_deg_max']:8.5f} {v['mae_lab_vs_truth_texel_dirs'] or float('nan'):8.3f} "
              f"{v['mae_lab_vs_truth_nominal'] or float('nan'):8.3f}")
    print(f"{'':4s} {'per image: view light rms_px max_px':s}")
    for r in a["images"]:
        if r["measured"]:
            print(f"{'':4s} {r['view']:4d} {r['light']:5d} {r['rms_px']:8.4f} {r['max_px']:8.4f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="flat", help=f"comma list of {', '.join(SCENES)}")
    ap.add_argument("--resolution", type=int, default=64, help="output texels per side of the scenes' scans")
    ap.add_argument("--demo", action="store_true", help="also the demo job, image by image, and its MAE")
    ap.add_argument("--grazing", action="store_true", help="also the 80 degree view at binning 4 and 2")
    ap.add_argument("--throughput", default="", help="comma list of output sizes, e.g. 256,800")
    ap.add_argument("--parallel", action="store_true", help="rectify the first scene's scan in 1 and 2 processes")
    ap.add_argument("--two-processes", action="store_true",
                    help="the 32-image flat device-rig scan at 800 x 800 texels (the --quick figure) rectified in 1 "
                         "and 2 processes: wall ratio, CPU split, implied speed-up (with --keep DIR the scan is reused)")
    ap.add_argument("--detectors", action="store_true", help="both tag detectors on the first scene's images")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keep", type=Path, default=None, help="keep the scans here")
    ap.add_argument("-o", "--out", type=Path, default=None, help="JSON of everything measured")
    args = ap.parse_args(argv)
    doc: dict = {"load_average": list(os.getloadavg())}
    with tempfile.TemporaryDirectory(prefix="bench-rectify-") as tmp:
        base = args.keep or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for n_out in [int(x) for x in args.throughput.split(",") if x]:
            r = throughput(n_out, args.repeats)
            doc[f"throughput_{n_out}"] = r
            print(f"2 MP -> {n_out}x{n_out}: ours {min(r['ours_s']) * 1e3:.1f} ms/image (map {min(r['map_s']) * 1e3:.1f} ms "
                  f"per pose, apply {min(r['apply_s']) * 1e3:.1f} ms), OpenCV undistort+warp "
                  f"{min(r['peer_s']) * 1e3:.1f} ms/image: ratio {min(r['peer_s']) / min(r['ours_s']):.2f}; RMS error "
                  f"against the texels' area means {r['rms_err_vs_area_mean']:.4f} (OpenCV {r['peer_rms_err_vs_area_mean']:.4f}, "
                  f"image RMS {r['image_rms']:.4f}), sub-samples {r['oversample']}")
        scenes = [s for s in args.scenes.split(",") if s]
        accs = []
        for s in scenes:
            a = scene_accuracy(s, base, args.resolution)
            accs.append(a)
            _print_scene(a)
        doc["scenes"] = accs
        if args.grazing:
            doc["grazing"] = grazing(base, args.resolution)
            for g in doc["grazing"]:
                print(f"\n80 deg at binning {g['binning']} ({g['resolution'][0]}x{g['resolution'][1]} px): exit {g['exit_code']}, "
                      + (f"not measured: {g['failed']}" if g["failed"] else
                         f"registration RMS {g['rms_px']:.4f} px, max {g['max_px']:.4f} px"))
        if args.detectors and accs:
            from btfrig.formats.scan import ScanFolder

            doc["detectors"] = detectors(ScanFolder(accs[0]["folder"]))
            print(f"\n{'detector':36s} {'tags/img':>8s} {'corner RMS px':>13s} {'max px':>8s} {'ms/image':>9s}")
            for k, d in doc["detectors"].items():
                print(f"{k:36s} {d['tags_per_image']:8.2f} {d['corner_rms_px']:13.4f} {d['corner_max_px']:8.4f} "
                      f"{1e3 * np.median(d['seconds']):9.1f}  per view theta {d['corner_rms_px_per_view_theta']}")
        if args.parallel and accs:
            p = parallel(Path(accs[0]["folder"]), base, args.repeats)
            doc["parallel"] = p
            print_parallel(p)
        if args.two_processes:
            p = parallel(Path(two_process_scan(base).root), base, args.repeats)
            doc["two_processes"] = p
            print_parallel(p)
        if args.demo:
            d = demo_accuracy(base)
            doc["demo"] = d
            d["scene"] = "demo (flat, 9 x 9)"
            _print_scene(d)
            print(f"demo MAE: report vs nominal truth {d['report_mae_lab_measured_vs_truth']:.3f}, vs truth at texel "
                  f"directions {d['report_mae_lab_measured_vs_truth_texel_dirs']:.3f}, resampled to nominal vs "
                  f"nominal truth {d['mae_lab_resampled_vs_truth_nominal']:.3f}")
    doc["load_average_end"] = list(os.getloadavg())
    if args.out:
        args.out.write_text(json.dumps(doc, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
