"""``btfrig demo``: the main job on the embedded simulated rig, end to end (calibrate or reuse,
plan, scan through the real drivers and the device emulators, truth, rectify, PCA RF, report)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from btfrig.core.resources import config_path
from btfrig.processing.fit import fit_pca_rf
from btfrig.processing.rectify import rectify
from btfrig.processing.report import report
from btfrig.runtime import device_rig, progress_bar  # noqa: F401 - part of this facade
from btfrig.scanning.create import create_scan_from_job
from btfrig.scanning.run import scan
from btfrig.scanning.truth import write_sim_truth

if TYPE_CHECKING:
    pass


DEMO_RIG = config_path("sim-rig.toml")


DEMO_JOB = config_path("demo-scan.toml")


def with_pylon_camera(job):
    """The job on its rig with an emulated machine-vision camera on pylon in place of the simulated
    camera: ``[drivers.camera.pylon] serial = "sim"``, the scene camera's image size and Bayer pattern in
    a 12-bit Bayer format (black level 64 DN), software-triggered. The frames are the same renders,
    handed to pylon's camera emulation and grabbed through pylon (:mod:`sim.pylon`)."""
    import dataclasses

    from btfrig.rig.config import CameraConfig, PylonCameraConfig

    w, h = job.scene.camera.image_size
    pair = {"RGGB": "RG", "BGGR": "BG", "GBRG": "GB", "GRBG": "GR"}[job.scene.sensor.bayer]
    b = job.scene.camera.binning
    cam = CameraConfig(backend="pylon", pylon=PylonCameraConfig(
        serial="sim", pixel_format=f"Bayer{pair}12", width=w, height=h, binning=(min(b, 4), min(b, 4)),
        black_level=64, exposure_range_s=(1e-5, 10.0)))
    return dataclasses.replace(job, rig=job.rig.model_copy(update={"camera": cam}))


def process_cpu_s() -> float:
    """CPU seconds (user + system) of this process and its descendants so far: this process's
    threads, its waited-for children and the live ones (the GL worker runs for the whole demo),
    so that a stage's difference counts the CPU the stage cost wherever it ran."""
    import psutil

    me = psutil.Process()
    t = me.cpu_times()
    total = t.user + t.system + t.children_user + t.children_system
    for child in me.children(recursive=True):
        try:
            c = child.cpu_times()
        except psutil.Error:           # ended in between: counted once it is waited for
            continue
        total += c.user + c.system
    return total


def demo(out: Path, progress: bool = True, n_components: int = 4, job_path: Path = DEMO_JOB,
         calib_root: Path | None = None, oracle: bool = False, camera: str = "sim") -> dict:
    """The main job on the simulated rig: calibrate (or reuse the calibration of the unchanged rig
    under ``calib_root``, default ``btfrig-calib`` beside ``out``) -> plan -> scan (real drivers,
    emulated devices) -> HDR -> rectify with the calibration -> btf.zarr -> PCA RF -> report.
    The result's ``timings_s`` are each stage's wall time, ``cpu_s`` its CPU time (user + system,
    :func:`process_cpu_s`: the emulator processes and the rectification's worker included).
    ``oracle``: rectify with the scene's truth instead (no calibration). ``camera = "pylon"``: the
    frames go through pylon's camera emulation (:func:`with_pylon_camera`)."""
    from btfrig.job import load_job

    timings, cpu = {}, {}
    job = load_job(job_path)
    if camera == "pylon":
        job = with_pylon_camera(job)
    elif camera != "sim":
        raise ValueError(f"demo camera {camera!r}: 'sim' or 'pylon'")
    calib, reused = None, None
    if not oracle:
        from btfrig.calibrating.rig import ensure_calibration

        t, c = time.perf_counter(), process_cpu_s()
        calib, reused = ensure_calibration(job, Path(calib_root) if calib_root else Path(out).parent / "btfrig-calib",
                                           progress=progress)
        timings["calibrate_s"] = time.perf_counter() - t
        cpu["calibrate_s"] = process_cpu_s() - c
    t, c = time.perf_counter(), process_cpu_s()
    folder = create_scan_from_job(Path(out), job, calib=calib, oracle=oracle)
    timings["plan_s"] = time.perf_counter() - t
    cpu["plan_s"] = process_cpu_s() - c
    t, c = time.perf_counter(), process_cpu_s()
    summary = scan(folder, progress)
    timings["scan_s"] = time.perf_counter() - t
    cpu["scan_s"] = process_cpu_s() - c
    t, c = time.perf_counter(), process_cpu_s()
    write_sim_truth(folder)
    timings["truth_s"] = time.perf_counter() - t
    cpu["truth_s"] = process_cpu_s() - c
    t, c = time.perf_counter(), process_cpu_s()
    rect = rectify(folder, progress=progress)
    timings["rectify_s"] = time.perf_counter() - t
    cpu["rectify_s"] = process_cpu_s() - c
    t, c = time.perf_counter(), process_cpu_s()
    model, info = fit_pca_rf(folder, n_components)
    timings["fit_s"] = time.perf_counter() - t
    cpu["fit_s"] = process_cpu_s() - c
    t, c = time.perf_counter(), process_cpu_s()
    reg = [s for s in rect.states if s.ok]
    extra = {
        "steps": summary.steps_total, "frames": summary.frames,
        "registration_rms_px_max": max(s.rms_px for s in reg),
        "registration_tags_min": min(s.n_tag_ids for s in reg),
        "joint_states": len(rect.states),
        "rectified_valid_fraction": rect.valid_fraction,
        "pixel_pitch_mm": rect.pitch_mm,
    }
    result = report(folder, model, info, extra)
    timings["report_s"] = time.perf_counter() - t
    cpu["report_s"] = process_cpu_s() - c
    result["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    result["cpu_s"] = {k: round(v, 3) for k, v in cpu.items()}
    result["calibration"] = {"oracle": True} if oracle else {"path": str(Path(calib).resolve()), "reused": reused}
    man = folder.manifest()
    result["rig"] = man.rig.backend
    result["camera"] = camera
    result["plan"] = man.plan.model_dump(mode="json") if man.plan is not None else None
    root = folder.root.resolve()
    result["scan_folder"] = str(root)
    result["btf"] = str(root / "btf.zarr")
    result["truth"] = str(root / "truth")
    return result
