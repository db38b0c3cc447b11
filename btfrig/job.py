"""A scan job file: which rig, which schedule, (for a simulated camera) which scene, and the
executor's timing, retry and disk-space settings. Paths are relative to the job file.

    rig = "sim-rig.toml"
    schedule = "schedules/demo-9x9.toml"
    scene = "scenes/flat.toml"          # only for a rig whose camera is "sim"
    sample_size_mm = [40.0, 40.0]       # a real camera: the sample region and the board
    camera_model = "calib/camera.json"  # optional: a calibrated camera model (JSON or .cameramodel)
    calibration = "calib/2025-06-01T221503"  # optional: a calibration folder (btfrig calibrate rig)
    [board]                             # a real camera: the fiducial board (core/board.py)
    tag_size_mm = 10.0

    [timing]                            # capture times the planner adds to motion
    readout_s = 0.05                    # sensor readout per frame (before the next exposure)
    transfer_s = 0.0                    # camera -> host per frame (overlaps the next move)
    io_s = 0.02                         # decode, merge, write, checksum per frame (in a worker)
    trigger_s = 0.0                     # trigger to exposure start per frame (camera latency, wired output)
    overlap = true                      # capture overlapped with the next move

    [executor]
    retries = 2                         # per step, after the first try
    backoff_s = 1.0                     # doubled after every failed try
    min_free_mb = 200                   # stop (resumable) when free space falls below
    time_scale = 50.0                   # simulated rigs only: emulated seconds per wall second
    pause_limit_s = 14400               # a pause (btfrig pause DIR) longer than this ends the scan (exit 6)
    prompt_wait_s = 0                   # no terminal: wait this long for `btfrig confirm DIR` (then exit 7)
    [executor.sentinel]                 # optional: the drift sentinel (btfrig.scanning.sentinel)
    every_steps = 50                    # re-measure the reference step every 50 steps ...
    every_min = 30                      # ... or 30 minutes
    max_change = 0.02                   # a channel's mean may change by 2 % ...
    max_shift_texels = 0.25             # ... and the sample move by a quarter texel
    action = "pause"                    # or "mark": flag the images since the last good check
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

from pydantic import Field

from btfrig.core.board import FiducialBoard
from btfrig.formats.scan import ExecutorSpec, TimingSpec

if TYPE_CHECKING:
    from btfrig.acquisition.schedule import Schedule
    from btfrig.rig.config import RigConfig
    from btfrig.sim.scene import Scene
from btfrig.core.config import ConfigError, PathText, StrictModel, load_config


class NoiseSpec(StrictModel):
    full_well_e: float = Field(gt=0, le=1e7, description="electrons at full scale")
    read_noise_e: float = Field(ge=0, le=1e4, description="read noise RMS (electrons)")


SampleMm = Annotated[float, Field(gt=0, le=1000.0)]


class JobFile(StrictModel):
    rig: PathText
    schedule: PathText
    scene: PathText | None = None
    # A real camera: what the rig looks at, and (optionally) its calibration.
    board: FiducialBoard | None = None
    sample_size_mm: tuple[SampleMm, SampleMm] | None = None
    camera_model: PathText | None = None
    calibration: PathText | None = None
    noise: NoiseSpec | None = None
    timing: TimingSpec = TimingSpec()
    executor: ExecutorSpec = ExecutorSpec()


@dataclass
class Job:
    path: Path
    rig_path: Path
    schedule_path: Path
    scene_path: Path | None
    rig: RigConfig
    schedule: Schedule
    scene: Scene | None   # only for a simulated camera
    timing: TimingSpec
    executor: ExecutorSpec
    board: FiducialBoard | None = None
    sample_size_mm: tuple[float, float] | None = None
    camera_model_path: Path | None = None
    noise: NoiseSpec | None = None
    calibration_path: Path | None = None


def load_job(path: Path | str) -> Job:
    """Load a job file and every file it names (each validated; errors name that file)."""
    path = Path(path)
    return assemble_job(path, load_config(path, JobFile))


def job_from_files(rig: Path | str, schedule: Path | str, scene: Path | str | None = None) -> Job:
    """A job of the default timing and executor settings from its rig, schedule and scene files
    (``btfrig compare-rigs``: one schedule and scene on each of several rigs). Errors name the
    file at fault, a job-level one (a simulated camera without a scene) the rig file."""
    rig = Path(rig).absolute()
    jf = JobFile(rig=str(rig), schedule=str(Path(schedule).absolute()),
                 scene=str(Path(scene).absolute()) if scene is not None else None)
    return assemble_job(rig, jf)


def assemble_job(path: Path, jf: JobFile) -> Job:
    """The :class:`Job` of a validated job document ``jf`` read from ``path`` (its relative paths
    are relative to ``path``'s folder): every file it names loaded and validated."""
    from btfrig.acquisition.schedule import load_schedule
    from btfrig.rig.config import load_rig_config, simulated_camera_problem

    base = path.parent

    def resolve(p: str, field: str) -> Path:
        q = (base / p).resolve()
        if not q.exists():
            raise ConfigError(path, [f"{field}: file {p!r} not found (looked for {q})"])
        return q

    rig_path = resolve(jf.rig, "rig")
    sched_path = resolve(jf.schedule, "schedule")
    rig = load_rig_config(rig_path)
    problem = simulated_camera_problem(rig)
    if problem:
        raise ConfigError(path, [f"rig ({rig_path.name}): {problem}"])
    schedule = load_schedule(sched_path)
    if schedule.lights.kind == "rig":
        schedule = _rig_lights(path, rig, rig_path, schedule)
    if schedule.scale is not None:
        schedule = _scale(sched_path, rig, rig_path, schedule)
    scene = scene_path = None
    if jf.scene is not None:
        from btfrig.sim.scene import load_scene

        scene_path = resolve(jf.scene, "scene")
        scene = load_scene(scene_path)
    if rig.camera.backend == "sim" and scene is None:
        raise ConfigError(path, ["scene: required when the rig's camera backend is 'sim' "
                                 f"({rig_path.name} [camera] backend = \"sim\")"])
    if rig.camera.backend == "pylon" and rig.camera.pylon.emulated:
        if scene is None:
            raise ConfigError(path, ["scene: required for an emulated pylon camera "
                                     f"({rig_path.name} [drivers.camera.pylon] serial = \"sim\"): the simulator renders its frames"])
        w, h = scene.camera.image_size
        pc = rig.camera.pylon
        if (w, h) != (pc.width, pc.height) or scene.sensor.bayer != pc.pattern:
            raise ConfigError(path, [f"scene ({scene_path.name}): its camera renders {w} x {h} px, {scene.sensor.bayer}; "
                                     f"the rig's pylon camera ({rig_path.name} [drivers.camera.pylon]) delivers {pc.width} x "
                                     f"{pc.height} px, {pc.pixel_format} ({pc.pattern}): make them agree"])
    if scene is None and (jf.board is None or jf.sample_size_mm is None):
        raise ConfigError(path, ["board, sample_size_mm: required for a real camera (no scene): the fiducial "
                                 "board and the sample region to rectify"])
    cam = resolve(jf.camera_model, "camera_model") if jf.camera_model else None
    calib = resolve(jf.calibration, "calibration") if jf.calibration else None
    check_memory(path, scene, schedule)
    return Job(path, rig_path, sched_path, scene_path, rig, schedule, scene, jf.timing, jf.executor,
               jf.board, jf.sample_size_mm, cam, jf.noise, calib)


def _rig_lights(path: Path, rig, rig_path: Path, schedule):
    """The schedule with its ``kind = "rig"`` lights written out for the job's rig (errors name
    the job and the rig)."""
    from btfrig.acquisition.rig_schedule import RigScheduleError, expand_rig_lights
    from btfrig.rig.kinematics import Kinematics

    if rig.is_array:
        raise ConfigError(path, [f"schedule: lights kind 'rig' is for a rig that moves ({rig_path.name} is a "
                                 "camera array: its schedule is its cameras x its flashes)"])
    try:
        return expand_rig_lights(schedule, Kinematics(rig))
    except RigScheduleError as exc:
        raise ConfigError(path, [f"schedule ({rig_path.name}): {exc}"]) from None


def _scale(path: Path, rig, rig_path: Path, schedule):
    """The schedule with its ``[scale]`` checked against the job's rig and its settings resolved
    (errors name the schedule file and the rig)."""
    from btfrig.acquisition.rig_schedule import RigScheduleError, resolve_scale

    try:
        return resolve_scale(schedule, rig)
    except RigScheduleError as exc:
        raise ConfigError(path, [f"{exc} ({rig_path.name})"]) from None


#: Bytes the executor holds per image pixel and per frame of a step's bracket (decoded mosaic,
#: demosaiced float32 RGB and its saturation mask) plus the merge's buffers per pixel.
STEP_BYTES_PER_PIXEL_FRAME = 20
STEP_BYTES_PER_PIXEL = 48


def memory_estimate_bytes(scene, schedule) -> int:
    """Upper estimate of the memory one step takes: the exposure bracket held for the HDR merge
    and, for a simulated camera, the render (0 when the image size is not known from the job)."""
    if scene is None:
        return 0
    from btfrig.sim.scene import render_memory_bytes

    w, h = scene.camera.image_size
    ex = schedule.exposure
    frames = len(ex.bracket_s) if ex.mode == "fixed" else ex.max_frames
    return render_memory_bytes(scene) + (STEP_BYTES_PER_PIXEL_FRAME * frames + STEP_BYTES_PER_PIXEL) * w * h


def check_memory(path: Path, scene, schedule) -> None:
    """Refuse a job whose steps need more memory than the machine has available now."""
    from btfrig.core.resources import available_memory_bytes

    need = memory_estimate_bytes(scene, schedule)
    have = available_memory_bytes()
    if need > have:
        w, h = scene.camera.image_size
        raise ConfigError(path, [f"scene camera.resolution / binning / roi: a {w} x {h} image with its render and "
                                 f"exposure bracket needs about {need / 2**30:.1f} GiB, more than the "
                                 f"{have / 2**30:.1f} GiB available; use a smaller image (binning, roi) or fewer frames"])
