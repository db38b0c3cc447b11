"""The stages of a scan as plain functions, shared by the CLI, the tests and the demo.

scan folder -> (rig) capture -> hdr/ -> rectify -> btf.zarr -> model -> report/
"""

from __future__ import annotations

import os
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

from btfrig.acquisition.executor import ScanLog, ScanSummary, run_steps
from btfrig.acquisition.schedule import Schedule
from btfrig.calibration.camera import CameraModel
from btfrig.core.board import FiducialBoard
from btfrig.core.config import validate_config
from btfrig.core.directions import direction_table
from btfrig.core.errors import InputError
from btfrig.core.resources import config_path
from btfrig.formats.btfzarr import open_btf
from btfrig.core.io import FileFormatError, open_regular, parse_json, read_regular_file
from btfrig.core.limits import MAX_JOURNAL_LINE_BYTES
from btfrig.formats.scan import ScanFolder, ScanFolderError, step_bytes_upper_bound, verify_scan
from btfrig.rectify.scan import RectifyOptions, RectifySummary, rectify_scan
from btfrig.runtime import device_rig, progress_bar  # noqa: F401 - part of this facade

if TYPE_CHECKING:
    from btfrig.acquisition.planner import Plan
    from btfrig.job import Job, TimingSpec
    from btfrig.rig.config import RigConfig
    from btfrig.sim.scene import Scene

DEMO_RIG = config_path("sim-rig.toml")
DEMO_JOB = config_path("demo-scan.toml")
# Emulated motion runs this many times faster than real time in the demo and the tests; the
# journal's step times are wall times, the emulators' clocks are scaled.
SIM_TIME_SCALE = 50.0



def create_scan(out: Path, schedule: Schedule, scene: Scene | None = None, schedule_path: str | None = None,
                scene_path: str | None = None, rig_config=None, rig_path: str | None = None,
                time_scale: float = SIM_TIME_SCALE, order: list[int] | None = None,
                executor: dict | None = None, plan: dict | None = None,
                step_joints: dict[int, dict[str, float]] | None = None,
                board: FiducialBoard | None = None, sample_size_mm: tuple[float, float] | None = None,
                camera_model: CameraModel | None = None, noise_model: dict | None = None,
                timing: dict | None = None, calibration: dict | None = None) -> ScanFolder:
    """A new scan folder, its manifest holding every resolved config.

    Without ``rig_config`` the scan runs on the in-process simulated rig (directions set
    directly, ``scene`` required). With a :class:`rig.config.RigConfig` it runs through the real
    drivers; its ``"sim"`` ports are served by the device emulators on pseudo-terminals and a
    ``"sim"`` camera renders ``scene`` from the emulated axis positions. A real camera needs no
    scene: the fiducial ``board`` and the ``sample_size_mm`` then say what to rectify, and
    ``camera_model`` / ``noise_model`` come from a calibration (optional here: `btfrig rectify
    --camera` takes one later).
    """
    views, lights = schedule.tables()
    folder = ScanFolder(out)
    if scene is not None:
        if camera_model is None:
            # no calibration given: the simulator's truth, recorded as such (an oracle scan)
            from btfrig.calibrate import oracle_camera

            camera_model = oracle_camera(scene)
            calibration = calibration or {"oracle": True, "source": "the scene's true camera, poses and lights"}
        # the HDR merge's noise-aware weights (a real camera's come from its calibration)
        # (electrons at full scale: the full well divided by the analogue gain)
        noise_model = noise_model or {"full_well_e": scene.sensor.full_well_e / scene.sensor.gain,
                                      "read_noise_e": scene.sensor.read_noise_e}
        board = board or scene.board
        sample_size_mm = sample_size_mm or tuple(scene.sample.size_mm)
    if board is None or sample_size_mm is None:
        raise InputError(f"{out}: a scan needs the fiducial board and the sample size (from the scene or the job)")
    if rig_config is None:
        if scene is None:
            raise InputError(f"{out}: the in-process simulated rig needs a scene")
        rig = {"backend": "simulated", "description": "in-process simulated rig (sim.rig.SimulatedRig)"}
    else:
        from btfrig.rig.config import simulated_camera_problem

        problem = simulated_camera_problem(rig_config)
        if problem:
            raise InputError(f"{rig_path or 'rig config'}: {problem}")
        rig = {"backend": "devices", "config": rig_config.model_dump(mode="json"), "config_path": rig_path,
               "time_scale": float(time_scale)}
    folder.create({
        "rig": rig,
        "scene": scene.model_dump(mode="json") if scene is not None else None,
        "scene_path": scene_path,
        "schedule": schedule.model_dump(mode="json"),
        "schedule_path": schedule_path,
        "order": "planned" if order is not None else "view-major",
        "step_order": order if order is not None else list(range(len(schedule.steps()))),
        "plan": plan,
        "step_joints": {str(k): v for k, v in step_joints.items()} if step_joints else None,
        "executor": executor or {},
        "timing": timing,
        "n_steps": len(schedule.steps()),
        "pairs": [[s.view_index, s.light_index] for s in schedule.steps()],
        "view_dirs": direction_table(views).tolist(),
        "light_dirs": direction_table(lights).tolist(),
        "exposure_bracket_s": schedule.exposure.bracket_s and list(schedule.exposure.bracket_s),
        "exposure_mode": schedule.exposure.mode,
        "camera_model": camera_model.as_dict() if camera_model is not None else None,
        "calibration": calibration,
        "noise_model": noise_model,
        "board": board.model_dump(mode="json"),
        "sample_size_mm": list(sample_size_mm),
    })
    return folder


def manifest_scene(folder: ScanFolder) -> "Scene | None":
    """The simulated scene a scan folder was made with (None for a real camera); the simulator is
    imported only when there is one."""
    doc = folder.manifest().get("scene")
    if not doc:
        return None
    from btfrig.sim.scene import Scene

    return validate_config(doc, Scene, folder.manifest_path)


@contextmanager
def open_rig(folder: ScanFolder) -> Iterator:
    """The rig backend a scan folder was made for (emulators started and stopped around it)."""
    man = folder.manifest()
    backend = man["rig"]["backend"]
    scene = manifest_scene(folder)
    if backend == "simulated":
        from btfrig.sim.rig import SimulatedRig

        yield SimulatedRig(scene)
        return
    if backend != "devices":
        raise ScanFolderError(f"{folder.manifest_path}: rig backend {backend!r} is not supported by this btfrig")
    from btfrig.rig.config import rig_config_from_dict

    cfg = rig_config_from_dict(man["rig"]["config"], str(folder.manifest_path))
    if cfg.kinematics.topology == "dome":
        with _open_dome(folder, cfg, scene) as rig:
            yield rig
        return
    with device_rig(cfg, scene, float(man["rig"].get("time_scale", 1.0)), str(folder.manifest_path),
                    timing=man.get("timing") or {}) as rig:
        yield rig


@contextmanager
def _open_dome(folder: ScanFolder, cfg, scene) -> Iterator:
    """A dome's backend: the flashes on the (emulated) light controller, the camera array."""
    from btfrig.rig.dome import DomeKinematics, DomeRig

    man = folder.manifest()
    with ExitStack() as stack:
        emulated, scale = None, 1.0
        if cfg.light_controller.port == "sim":
            from btfrig.sim.emulators import start_emulators

            scale = float(man["rig"].get("time_scale", 1.0))
            emulated = stack.enter_context(start_emulators(cfg, time_scale=scale, seed=scene.seed if scene else 0))
            cfg = emulated.config
        if cfg.camera.backend != "sim":
            raise ScanFolderError(f"{folder.manifest_path}: a dome of {cfg.camera.backend} cameras is not supported: "
                                  "btfrig drives the simulated dome camera array only")
        if emulated is None or scene is None:
            raise ScanFolderError(f"{folder.manifest_path}: a simulated dome needs a scene and an emulated light controller")
        from btfrig.sim.dome import SimDomeCameras

        yield DomeRig(cfg, SimDomeCameras(scene, emulated, DomeKinematics(cfg)), time_scale=scale)


def steps_of(folder: ScanFolder):
    """The folder's steps in the order they are to be captured, and its schedule."""
    man = folder.manifest()
    sch = validate_config(man["schedule"], Schedule, folder.manifest_path)
    steps = sch.steps()
    order = man.get("step_order") or list(range(len(steps)))
    if sorted(order) != list(range(len(steps))):
        raise ScanFolderError(f"{folder.manifest_path}: step_order is not a permutation of the {len(steps)} steps")
    return [steps[i] for i in order], sch


def plan_schedule(rig: "RigConfig", schedule: Schedule, timing: "TimingSpec | None" = None, *,
                  budget_s: float = 3.0, scene: "Scene | None" = None, seed: int = 0,
                  geometry=None, aim: dict | None = None) -> "Plan":
    """Plan a schedule's scan on a rig (kinematics + motion model) without touching any device:
    the time-optimal step order, the estimated night and the unreachable steps. With a scene the
    plan also estimates the bytes the scan writes. With a calibrated ``geometry``
    (:class:`~btfrig.rig.kinematics.RigGeometry`) the joint targets aim the rig as calibrated;
    ``aim`` (where the geometry came from: :func:`btfrig.calibrate_geometry.aim_geometry`) goes
    into the plan's ``kinematics`` record."""
    from btfrig.acquisition.planner import plan_scan
    from btfrig.job import TimingSpec
    from btfrig.rig.kinematics import Kinematics

    t = timing or TimingSpec()
    bracket = schedule.exposure.planning_bracket()
    capture = t.capture_timing()
    if rig.kinematics.topology == "dome":
        plan = _plan_dome(rig, schedule, capture)
    else:
        plan = plan_scan(Kinematics(rig, geometry), schedule.steps(), bracket, capture, budget_s, seed=seed)
    if aim:
        plan.kinematics.update(aim)
    if scene is not None:
        w, h = scene.camera.image_size
        plan.estimated_bytes = len(plan.order) * step_bytes_upper_bound(w, h, len(bracket))
    return plan


def _plan_dome(rig: "RigConfig", schedule: Schedule, capture):
    from btfrig.acquisition.dome import plan_dome
    from btfrig.rig.dome import DomeKinematics

    if schedule.exposure.mode != "fixed":
        raise InputError(f"schedule {schedule.name!r}: a dome's cameras share one exposure time per shot; "
                         "give a fixed bracket_s (automatic exposure meters each step on its own)")
    return plan_dome(DomeKinematics(rig), schedule.steps(), list(schedule.exposure.bracket_s), capture)


def plan_job(job: "Job", budget_s: float | None = None, calibration: dict | None = None) -> "Plan":
    """Plan a job's scan on its rig; ``budget_s`` overrides the job's ``executor.plan_budget_s``.
    With a ``calibration`` entry (:func:`btfrig.calibrate.scan_calibration`) whose folder holds a
    rig geometry (or the oracle's), the joint targets aim through the calibrated kinematics."""
    from btfrig.calibrate_geometry import aim_geometry

    budget = job.executor.plan_budget_s if budget_s is None else budget_s
    geometry, aim = aim_geometry(job.rig, calibration, job.scene)
    return plan_schedule(job.rig, job.schedule, job.timing, budget_s=budget, scene=job.scene,
                         seed=job.executor.plan_seed, geometry=geometry, aim=aim)


class UnreachableSteps(InputError):
    """Steps of a job the rig cannot reach (the scan is refused; nothing ran)."""


def create_planned_scan(out: Path, plan: "Plan", schedule: Schedule, rig: "RigConfig", *,
                        scene: "Scene | None" = None, skip_unreachable: bool = False,
                        what: str = "the schedule", executor: dict | None = None,
                        time_scale: float = SIM_TIME_SCALE, rig_path: str | None = None,
                        schedule_path: str | None = None, scene_path: str | None = None, **extra) -> ScanFolder:
    """A scan folder that captures ``plan``'s steps in its order at its joint targets.

    Unreachable steps refuse the scan (:class:`UnreachableSteps`, naming ``what``) unless
    ``skip_unreachable``: then the schedule becomes the sparse list of reachable (view, light)
    pairs and the manifest's plan lists what was left out. ``extra`` goes to :func:`create_scan`
    (board, sample_size_mm, camera_model, noise_model)."""
    order = [p.step.index for p in plan.order]
    step_joints = {p.step.index: p.joints for p in plan.order}
    if plan.unreachable and skip_unreachable:
        pairs = sorted((p.step.view_index, p.step.light_index) for p in plan.order)
        from btfrig.acquisition.schedule import DirectionSet

        views, lights = schedule.tables()     # explicit tables: densified lights keep their indices
        schedule = schedule.model_copy(update={
            "views": DirectionSet(kind="list", directions=[(d.theta_deg, d.phi_deg) for d in views]),
            "lights": DirectionSet(kind="list", directions=[(d.theta_deg, d.phi_deg) for d in lights]),
            "pairs": pairs, "specular": None})
        new = {vl: i for i, vl in enumerate(pairs)}
        order = [new[(p.step.view_index, p.step.light_index)] for p in plan.order]
        step_joints = {new[(p.step.view_index, p.step.light_index)]: p.joints for p in plan.order}
    elif plan.unreachable:
        u = plan.unreachable[0]
        raise UnreachableSteps(
            f"{what}: {len(plan.unreachable)} steps are unreachable on rig {rig.name!r}, e.g. step "
            f"{u['step']} (view {u['view']}, light {u['light']}): {u['reason']}; "
            "change the schedule (`btfrig plan` lists them all) or skip them (--skip-unreachable)")
    return create_scan(out, schedule, scene, schedule_path, scene_path, rig, rig_path, time_scale, order=order,
                       executor=executor, plan=plan.summary(), step_joints=step_joints, **extra)


def create_scan_from_job(out: Path, job: "Job", skip_unreachable: bool = False,
                         budget_s: float | None = None, *, calib: Path | None = None,
                         oracle: bool = False, nominal_aim: bool = False) -> ScanFolder:
    """Plan the job and create its scan folder (see :func:`create_planned_scan`); the job's
    ``executor.skip_unreachable`` counts as ``skip_unreachable``. A simulated job's scan is
    rectified with the calibration folder ``calib`` (or the job's ``calibration``), or, with
    ``oracle``, with the simulator's truth (comparisons); see :func:`btfrig.calibrate.scan_calibration`.
    Its joint targets aim through that calibration's rig geometry (the plan's ``kinematics``);
    ``nominal_aim`` plans them with the rig config's nominal model instead (comparisons: the
    directions are then only recorded, not aimed)."""
    from btfrig.calibrate import scan_calibration

    calibration, camera = scan_calibration(job, calib, oracle)
    return create_planned_scan(
        out, plan_job(job, budget_s, None if nominal_aim else calibration), job.schedule, job.rig, scene=job.scene,
        skip_unreachable=skip_unreachable or job.executor.skip_unreachable, what=str(job.path),
        executor=job.executor.model_dump(mode="json"), time_scale=job.executor.time_scale,
        rig_path=str(job.rig_path), schedule_path=str(job.schedule_path),
        scene_path=str(job.scene_path) if job.scene_path else None,
        board=job.board, sample_size_mm=job.sample_size_mm, camera_model=camera,
        noise_model=job.noise.model_dump() if job.noise else None, timing=job.timing.model_dump(mode="json"),
        calibration=calibration)


class CalibrationMismatch(InputError):
    """A scan resumed under another calibration than the one its joint targets aim through."""


def check_aim(folder: ScanFolder, calib: Path | None = None, notes: list[str] | None = None) -> dict:
    """The kinematics a scan's joint targets were planned through (the plan's ``kinematics``
    record), checked before a capture resumes: a calibration ``calib`` named for the resume must
    be that one (its ``calibration.json`` sha256), and the calibration folder the plan names must
    still be the one it was (a folder solved again in place is another calibration). A folder that
    is gone is noted (the planned joints are in the manifest; rectifying will need it) and the
    capture goes on. Raises :class:`CalibrationMismatch` otherwise."""
    from btfrig.core.io import sha256_file
    from btfrig.formats.calib import INDEX, reference

    man = folder.manifest()
    aim = (man.get("plan") or {}).get("kinematics") or {"model": "nominal"}
    want = aim.get("calibration_sha256")
    planned = (f"the calibration {aim.get('calibration')} (calibration.json sha256 {want[:12]}...)" if want
               else f"the {aim.get('model', 'nominal')} kinematics")
    recorded = (man.get("calibration") or {}).get("sha256")
    if want and recorded != want:
        raise CalibrationMismatch(f"{folder.manifest_path}: the plan's joint targets aim through {planned}, but the "
                                  f"manifest's calibration is another (sha256 {str(recorded)[:12]}...)")
    if calib is not None:
        ref = reference(calib)
        if ref["sha256"] != want:
            raise CalibrationMismatch(
                f"{folder.root}: the scan's joint targets were planned through {planned}; {ref['path']} is another "
                f"calibration (sha256 {ref['sha256'][:12]}...): resuming with it would mix two aims in one scan. "
                "Resume without --calib (the scan keeps its own), or start a new scan with --calib")
    if want:
        index = Path(aim.get("calibration", "")) / INDEX
        if not index.is_file():
            if notes is not None:
                notes.append(f"the calibration {aim.get('calibration')} the scan was planned through is gone; the "
                             "capture goes on at its planned joints (rectifying needs that calibration)")
        elif sha256_file(index) != want:
            raise CalibrationMismatch(
                f"{folder.root}: the scan's joint targets were planned through {planned}, but {index} has changed "
                f"since (sha256 {sha256_file(index)[:12]}...): the rig's calibration was solved again in place. "
                "Restore that calibration to resume, or start a new scan")
    return aim


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (systemd stop, kill) ends the scan like Ctrl-C: current step abandoned cleanly."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None):
        yield                    # the command line's handler already makes SIGTERM an interrupt
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def scan_locks(folder: ScanFolder) -> list:
    """The folder's writer lock, and the rig's lock when the rig has real device ports."""
    from btfrig.acquisition.lock import LockFile, rig_lock_path

    locks = [LockFile(folder.root / ".lock", f"scan folder {folder.root}")]
    rig = folder.manifest()["rig"]
    if rig["backend"] == "devices":
        cfg = rig["config"]
        ports = [cfg[k]["port"] for k in ("gantry", "servos", "light_controller") if cfg.get(k)]
        real = [p for p in ports if p != "sim"]
        if real:
            locks.append(LockFile(rig_lock_path(real), f"rig {cfg.get('name')!r} ({', '.join(real)})"))
    return locks


def scan(folder: ScanFolder, progress: bool = True, notes: list[str] | None = None) -> ScanSummary:
    """Capture every step of the folder's schedule that is not already complete (a resume first
    checks that the calibration its joint targets aim through is unchanged: :func:`check_aim`)."""
    steps, sch = steps_of(folder)
    man = folder.manifest()
    aim = check_aim(folder, notes=notes)
    from btfrig.job import ExecutorSpec

    # the manifest's executor section, checked like the job file it came from (older folders
    # and programmatic scans may leave settings out: no retries, no reserve)
    ex = validate_config({"retries": 0, "backoff_s": 1.0, "min_free_mb": 0.0, **man.executor}, ExecutorSpec,
                         f"{folder.manifest_path} (executor)")
    joints = {int(k): v for k, v in (man.step_joints or {}).items()}
    noise = None
    if man.get("noise_model"):
        from btfrig.acquisition.hdr import NoiseModel

        noise = NoiseModel(man.noise_model.full_well_e, man.noise_model.read_noise_e)
    with ExitStack() as stack:
        for lock in scan_locks(folder):
            stack.enter_context(lock)
            if lock.stale_report:
                ScanLog(folder.log_path)("stale_lock", report=lock.stale_report)
                if notes is not None:
                    notes.append(lock.stale_report)
        stack.enter_context(sigterm_as_interrupt())
        with open_rig(folder) as rig:
            try:
                rig.connect()
                rig.home()
                ScanLog(folder.log_path)("kinematics", model=aim.get("model", "nominal"),
                                         calibration_sha256=aim.get("calibration_sha256"))
                with progress_bar(len(steps), "scan", progress) as advance:
                    if _is_dome(man):
                        return _run_dome(rig, folder, steps, sch, man, ex, advance, noise)
                    return run_steps(rig, folder, steps, sch.exposure.bracket(),
                                     on_step=lambda s, r: advance(), retries=ex.retries,
                                     backoff_s=ex.backoff_s, min_free_mb=ex.min_free_mb, joints=joints or None,
                                     noise=noise, overlap=bool((man.get("timing") or {}).get("overlap", True)))
            finally:
                rig.make_safe()
                rig.close()


def _is_dome(man) -> bool:
    return man["rig"]["backend"] == "devices" and man["rig"]["config"]["kinematics"]["topology"] == "dome"


def _run_dome(rig, folder: ScanFolder, steps, sch: Schedule, man, ex, advance, noise) -> ScanSummary:
    """A dome scan: shots flash group by flash group, as planned (or planned now)."""
    from btfrig.acquisition.dome import plan_dome, run_dome

    bracket = list(sch.exposure.bracket_s)
    groups = ((man.get("plan") or {}).get("dome") or {}).get("groups")
    if groups is None:
        groups = plan_dome(rig.kin, steps, bracket).groups
    return run_dome(rig, folder, steps, groups, bracket, on_step=lambda s, r: advance(),
                    retries=ex.retries, backoff_s=ex.backoff_s, min_free_mb=ex.min_free_mb, noise=noise)


def _log_events(folder: ScanFolder, problems: list[str]) -> tuple[int, str | None, bool]:
    """(failed attempts, last error, interrupted) from scan.log, read line by line (bounded)."""
    failures, last_error, interrupted = 0, None, False
    try:
        f = open_regular(folder.log_path)
    except FileNotFoundError:
        return failures, last_error, interrupted
    except (OSError, FileFormatError) as exc:
        problems.append(f"{folder.log_path}: not read ({exc})")
        return failures, last_error, interrupted
    with f:
        while line := f.readline(MAX_JOURNAL_LINE_BYTES):
            try:
                ev = parse_json(line, folder.log_path)
            except FileFormatError:
                continue                  # the log is informative: a bad line is skipped
            if not isinstance(ev, dict):
                continue
            if ev.get("event") == "step_failed":
                failures += 1
                err = ev.get("error")
                last_error = err[:500] if isinstance(err, str) else None
            elif ev.get("event") == "interrupted":
                interrupted = True
            elif ev.get("event") == "scan_start":
                interrupted = False
    return failures, last_error, interrupted


def _lock_owner(folder: ScanFolder) -> dict | None:
    """The scan folder's lock holder (pid, host, started) or None; {} when unreadable."""
    lock = folder.root / ".lock"
    if not os.path.lexists(lock):
        return None
    try:
        doc = parse_json(read_regular_file(lock, 64 * 1024), lock)
    except (OSError, FileFormatError):
        return {}
    if not isinstance(doc, dict):
        return {}
    return {k: doc[k] for k in ("pid", "host", "started", "what") if isinstance(doc.get(k), (int, str))
            and not isinstance(doc.get(k), bool)}


def status(folder: ScanFolder, verify: bool = False) -> dict:
    """Progress, ETA, failures and whether a process is running the scan now. Reads only."""
    from btfrig.acquisition.lock import _alive

    man = folder.manifest()
    total = man.n_steps
    st = folder.read_journal(man)
    recs = sorted(st.records.values(), key=lambda r: r.t_end)
    done = len(st.records)
    problems = [str(p) for p in st.problems]
    if st.n_problems > len(st.problems):
        problems.append(f"{folder.journal_path}: {st.n_problems - len(st.problems)} more bad lines")
    if verify:
        ver = verify_scan(folder)
        done = ver.steps_intact
        problems = [str(p) for p in ver.problems]
        if ver.n_problems > len(ver.problems):
            problems.append(f"{ver.n_problems - len(ver.problems)} more problems")
    # records that share their times were captured together (a dome's flash group): split the time
    spans: dict[tuple[float, float], int] = {}
    for r in recs:
        spans[(r.t_start, r.t_end)] = spans.get((r.t_start, r.t_end), 0) + 1
    durations = [(r.t_end - r.t_start) / spans[(r.t_start, r.t_end)] for r in recs]
    mean_step = float(np.mean(durations)) if durations else None
    failures, last_error, interrupted = _log_events(folder, problems)
    complete = done >= total and not (verify and problems)
    state = "complete" if complete else "stopped"
    owner = _lock_owner(folder)
    if owner is not None and not complete:
        pid = owner.get("pid", -1)
        alive = isinstance(pid, int) and pid > 0 and _alive(pid)
        state = "running" if alive else "stopped (stale lock: its process is gone)"
    plan = man.plan or {}
    planned = plan.get("estimated_s")
    registration = rectify_status(folder)
    if registration and registration.get("problem"):
        problems.append(registration["problem"])
    for v, l, why in registration["flagged_images"] if registration else []:
        problems.append(f"rectified image view {v} light {l}: {why}")
    for rs in registration["unregistered_states"] if registration else []:
        problems.append(f"view {rs['view_index']} ({len(rs['images'])} images) not registered: {rs['reason']}")
    return {
        "folder": str(folder.root), "state": state, "steps_total": total, "steps_done": done,
        "registration": registration,
        "fraction": done / total, "complete": complete,
        "mean_step_s": mean_step,
        "eta_s": (total - done) * mean_step if mean_step is not None else None,
        "planned_total_s": planned if isinstance(planned, (int, float)) and not isinstance(planned, bool) else None,
        "last_step_end": recs[-1].t_end if recs else None,
        "failures": failures, "last_error": last_error, "interrupted": interrupted,
        "lock_owner": owner,
        "journal_torn_tail": st.torn_tail, "journal_bad_lines": st.bad_lines, "problems": problems,
    }


def rectify_status(folder: ScanFolder) -> dict | None:
    """What ``btf.zarr`` says about the registration (None before the first ``btfrig rectify``):
    images rectified, images whose pose is flagged (uncertain, or moved), states not registered.
    Reads the store's ``zarr.json`` as untrusted input; an unreadable one gives a ``problem``."""
    path = folder.btf_path / "zarr.json"
    if not os.path.lexists(path):
        return None
    try:
        doc = parse_json(read_regular_file(path, 256 << 20), path)
        reg = doc["attributes"]["registration"]
        flagged = [[int(r["image"][0]), int(r["image"][1]), str(r["flagged"])] for s in reg
                   for r in s.get("per_image", []) if r.get("flagged")]
        unregistered = [{"state": int(s["state"]), "view_index": int(s["view_index"]),
                         "images": [[int(v), int(l)] for v, l in s["images"]], "reason": str(s["reason"])}
                        for s in reg if not s.get("ok")]
        n = sum(1 for s in reg for r in s.get("per_image", []) if r.get("rt"))
    except (OSError, FileFormatError) as exc:
        return {"problem": f"{path}: {exc}", "images_rectified": 0, "flagged_images": [], "unregistered_states": []}
    except (KeyError, TypeError, ValueError, AttributeError):
        return {"problem": f"{path}: no registration report (rectified by an older btfrig?)",
                "images_rectified": 0, "flagged_images": [], "unregistered_states": []}
    return {"images_rectified": n, "flagged_images": flagged, "unregistered_states": unregistered}


def rectify(folder: ScanFolder, camera: CameraModel | None = None, progress: bool = True,
            options: RectifyOptions | None = None, workers: int | None = None, mapper=None) -> RectifySummary:
    """Rectify the scan's complete images into ``btf.zarr`` (see :mod:`btfrig.rectify.scan`); an
    earlier call's results are kept where the images did not change. ``mapper``: run the joint
    states through it instead of the process pool (``btfrig rectify --scheduler``: a Dask cluster)."""
    folder.check_layout()                # writes go into the folder itself, never through a link
    man = folder.manifest()
    sch = validate_config(man["schedule"], Schedule, folder.manifest_path)
    calib = man.get("calibration") or None
    radiometry, led_mm, directions = None, led_distance(folder), None
    if calib and (calib.get("path") or calib.get("oracle")):
        from btfrig.calibrate import image_radiometry, scan_directions

        cam, radiometry, led_mm = image_radiometry(folder, calib, sch.output.resolution_px)
        camera = camera or cam
        directions = scan_directions(folder, calib)
    if camera is None:
        if not man.get("camera_model"):
            raise ScanFolderError(f"{folder.manifest_path}: no camera model recorded; pass one (btfrig rectify --camera)")
        camera = CameraModel.from_dict(man["camera_model"])
    board = validate_config(man["board"], FiducialBoard, folder.manifest_path)
    n = len(man.get("pairs") or []) or int(man["n_steps"])
    from btfrig.calibrate_lights import scan_light_directions

    light_dirs = scan_light_directions(folder, calib)       # the calibrated LED directions, image by image
    with progress_bar(n, "rectify", progress) as advance:
        return rectify_scan(folder, camera, board, tuple(man["sample_size_mm"]), sch.output.resolution_px,
                            sch.output.dtype, options=options, workers=workers, mapper=mapper,
                            led_distance_mm=led_mm, on_images=lambda k: advance(advance=k),
                            attrs={"calibration": calib, "light_directions": "calibrated" if light_dirs else
                                   "as the rig reported"}, radiometry=radiometry,
                            light_dirs_actual=light_dirs or None, directions=directions)


def resample_directions(folder: ScanFolder):
    """``DIR/btf_nominal.zarr``: the rectified cube interpolated texel by texel from the directions
    each texel was measured at to the nominal table (:mod:`btfrig.rectify.directions`)."""
    from btfrig.rectify.directions import resample_to_nominal

    return resample_to_nominal(folder.btf_path, folder.root / "btf_nominal.zarr")


def led_distance(folder: ScanFolder) -> float | None:
    """The LEDs' distance from the sample centre (mm) when the lights are points, else None
    (distant lights): a simulated scene's ``lights.distance_mm`` with ``light_falloff`` (the
    truth: a scan with a calibration takes the calibrated distances instead)."""
    scene = manifest_scene(folder)
    if scene is not None and scene.has("light_falloff"):
        return float(scene.lights.distance_mm)
    return None


def write_sim_truth(folder: ScanFolder) -> Path:
    from btfrig.sim.truth import write_truth

    folder.check_layout()                # writes go into the folder itself, never through a link
    man = folder.manifest()
    scene = manifest_scene(folder)
    if scene is None:
        raise ScanFolderError(f"{folder.manifest_path}: no scene (truth exists only for a simulated scan)")
    sch = validate_config(man["schedule"], Schedule, folder.manifest_path)
    views, lights = sch.tables()
    return write_truth(folder.root, scene, views, lights, sch.output.resolution_px)


def fit_pca_rf(folder: ScanFolder, n_components: int) -> tuple[object, dict]:
    from btfrig.models import pca_rf

    folder.check_layout()                # writes go into the folder itself, never through a link
    data = open_btf(folder.btf_path)
    t0 = time.perf_counter()
    if data.valid is not None and not data.valid.all():
        from btfrig.models.missing import fit_with_missing

        model = fit_with_missing(lambda cube: pca_rf.fit(cube, n_components, data.view_dirs, data.light_dirs),
                                 data.btf, data.valid)
    else:
        model = pca_rf.fit(data.btf, n_components, data.view_dirs, data.light_dirs)
    seconds = time.perf_counter() - t0
    out = folder.root / "models" / "pca-rf"
    model.save(out)
    from btfrig.verify import record_model_source

    record_model_source(out, folder.btf_path)
    info = {"method": "pca-rf", "n_components": n_components, "analysis_s": round(seconds, 4),
            "stored_bytes": int(model.stored_bytes), "compression_ratio": float(model.compression_ratio),
            "path": str(out)}
    return model, info


def report(folder: ScanFolder, model, model_info: dict, extra: dict | None = None) -> dict:
    from btfrig.report import write_report

    folder.check_layout()                # writes go into the folder itself, never through a link
    data = open_btf(folder.btf_path)
    truth_path = folder.root / "truth" / "btf.zarr"
    truth = None
    extra = dict(extra or {})
    if truth_path.exists():
        ref = open_btf(truth_path)
        if ref.reflectance == data.reflectance:
            truth = ref.btf
        else:
            # the truth is on the reflectance scale; a BTF rectified without a radiometric
            # calibration is in the camera's units, and comparing the two would be meaningless
            extra["truth_not_compared"] = "the BTF is not on the truth's reflectance scale (no radiometric calibration)"
    extra["directions"] = data.attrs.get("directions", "nominal")
    texel_path = folder.root / "truth" / "btf_texel_dirs.zarr"
    if truth is not None and texel_path.exists():
        from btfrig.accuracy import mae_against_truth
        from btfrig.models.metrics import REFLECTANCE_WHITE, default_white

        white = REFLECTANCE_WHITE if data.reflectance else default_white(data.btf, data.valid)
        pv = mae_against_truth(data, texel_path, white)
        # like with like: the truth at the directions each texel was measured at
        extra.update({"mae_lab_measured_vs_truth_texel_dirs": float(np.nanmean(pv)),
                      "truth_texel_dirs": str(texel_path),
                      "mae_lab_measured_vs_truth_texel_dirs_per_view": pv.tolist()})
    return write_report(folder.root / "report", data.btf, model.reconstruct(), data.view_dirs,
                        data.light_dirs, model_info, truth, extra, valid=data.valid,
                        reflectance=data.reflectance)


def demo(out: Path, progress: bool = True, n_components: int = 4, job_path: Path = DEMO_JOB,
         calib_root: Path | None = None, oracle: bool = False) -> dict:
    """The main job on the simulated rig: calibrate (or reuse the calibration of the unchanged rig
    under ``calib_root``, default ``btfrig-calib`` beside ``out``) -> plan -> scan (real drivers,
    emulated devices) -> HDR -> rectify with the calibration -> btf.zarr -> PCA RF -> report.
    ``oracle``: rectify with the scene's truth instead (no calibration)."""
    from btfrig.job import load_job

    timings = {}
    job = load_job(job_path)
    calib, reused = None, None
    if not oracle:
        from btfrig.calibrate import ensure_calibration

        t = time.perf_counter()
        calib, reused = ensure_calibration(job, Path(calib_root) if calib_root else Path(out).parent / "btfrig-calib",
                                           progress=progress)
        timings["calibrate_s"] = time.perf_counter() - t
    t = time.perf_counter()
    folder = create_scan_from_job(Path(out), job, calib=calib, oracle=oracle)
    timings["plan_s"] = time.perf_counter() - t
    t = time.perf_counter()
    summary = scan(folder, progress)
    timings["scan_s"] = time.perf_counter() - t
    t = time.perf_counter()
    write_sim_truth(folder)
    timings["truth_s"] = time.perf_counter() - t
    t = time.perf_counter()
    rect = rectify(folder, progress=progress)
    timings["rectify_s"] = time.perf_counter() - t
    t = time.perf_counter()
    model, info = fit_pca_rf(folder, n_components)
    timings["fit_s"] = time.perf_counter() - t
    t = time.perf_counter()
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
    result["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    result["calibration"] = {"oracle": True} if oracle else {"path": str(Path(calib).resolve()), "reused": reused}
    man = folder.manifest()
    result["rig"] = man["rig"]["backend"]
    result["plan"] = man.plan
    root = folder.root.resolve()
    result["scan_folder"] = str(root)
    result["btf"] = str(root / "btf.zarr")
    result["truth"] = str(root / "truth")
    return result
