"""Creating a scan folder: a job (rig, schedule, scene, calibration) as one typed
:class:`ScanSpec`, planned, and written into the folder's manifest, so the scan can run, resume and
be rectified from the folder alone."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import Field

from btfrig.acquisition.schedule import DirectionSet, Schedule
from btfrig.core.board import FiducialBoard
from btfrig.core.config import StrictModel
from btfrig.core.directions import direction_table
from btfrig.core.errors import InputError
from btfrig.formats.calib import CalibrationRef
from btfrig.formats.scan import (
    EXECUTOR_UNSET,
    CameraModelRecord,
    ExecutorSpec,
    NoiseModelSpec,
    PlanRecord,
    RigSection,
    ScalesRecord,
    ScanFolder,
    TimingSpec,
    manifest_header,
)
from btfrig.rig.config import RigConfig
from btfrig.runtime import device_rig, progress_bar, scan_manifest_model  # noqa: F401 - part of this facade
from btfrig.scanning.plan import plan_job
from btfrig.sim.scene import Scene

if TYPE_CHECKING:
    from btfrig.acquisition.planner import Plan
    from btfrig.calibrating.source import CalibrationSource
    from btfrig.job import Job


# Emulated motion runs this many times faster than real time in the demo and the tests; the
# journal's step times are wall times, the emulators' clocks are scaled.
SIM_TIME_SCALE = 50.0


class ScanSpec(StrictModel):
    """Everything a scan folder is made from, typed: what its manifest records besides the plan.

    Built from a job (:meth:`from_job`) or in code; an adaptive scan keeps one as its state (its
    fields are the state file's keys). ``rig`` None: the in-process simulated rig (directions set
    directly; ``scene`` required). A ``scene`` (a simulated camera) needs a ``calibration``: a
    calibration folder's reference or, explicitly, the oracle (:meth:`with_calibration`). A real
    camera needs the fiducial ``board`` and the ``sample_size_mm`` to rectify; its
    ``camera_model`` may come later (``btfrig rectify --camera``).

    The executor settings default to those of a folder made in code: no retries, no disk reserve.

    Parameters
    ----------
    schedule : Schedule
    schedule_path, rig_path, scene_path : str, optional
        Where the configs came from (recorded, never read back).
    rig : RigConfig, optional
        The rig (None: the in-process simulated rig).
    scene : Scene, optional
        The simulated scene (None: a real camera).
    calibration : CalibrationRef, optional
        The calibration the scan is aimed and rectified with.
    camera_model : CameraModelRecord, optional
        The camera model the manifest records (the calibration's).
    board : FiducialBoard, optional
        A real camera's fiducial board (a scene has its own).
    sample_size_mm : (float, float), optional
        A real camera's sample region.
    noise : NoiseModelSpec, optional
        The HDR merge's noise model (a scene's sensor gives one).
    timing : TimingSpec, optional
        The capture timing the plan assumed.
    executor : ExecutorSpec
        Retries, back-off, the disk reserve, the emulators' time scale.
    """

    schedule: Schedule
    schedule_path: str | None = Field(None, max_length=4096)
    rig: RigConfig | None = None
    rig_path: str | None = Field(None, max_length=4096)
    scene: Scene | None = None
    scene_path: str | None = Field(None, max_length=4096)
    calibration: CalibrationRef | None = None
    camera_model: CameraModelRecord | None = None
    board: FiducialBoard | None = None
    sample_size_mm: tuple[float, float] | None = None
    noise: NoiseModelSpec | None = None
    timing: TimingSpec | None = None
    executor: ExecutorSpec = ExecutorSpec(**EXECUTOR_UNSET, time_scale=SIM_TIME_SCALE)

    @classmethod
    def from_job(cls, job: "Job", calibration: "CalibrationSource | None" = None) -> "ScanSpec":
        """The spec of a job's scan, with ``calibration`` (:func:`btfrig.calibrating.scan_calibration`).

        Parameters
        ----------
        job : Job
        calibration : CalibrationSource, optional

        Returns
        -------
        ScanSpec
        """
        spec = cls(schedule=job.schedule, schedule_path=str(job.schedule_path), rig=job.rig, rig_path=str(job.rig_path),
                   scene=job.scene, scene_path=str(job.scene_path) if job.scene_path else None, board=job.board,
                   sample_size_mm=job.sample_size_mm,
                   noise=NoiseModelSpec(**job.noise.model_dump()) if job.noise else None,
                   timing=job.timing, executor=job.executor)
        return spec.with_calibration(calibration) if calibration is not None else spec

    def with_calibration(self, calibration: "CalibrationSource") -> "ScanSpec":
        """This spec rectified with ``calibration``: its reference and its camera model.

        Parameters
        ----------
        calibration : CalibrationSource

        Returns
        -------
        ScanSpec
        """
        return self.model_copy(update={"calibration": calibration.ref,
                                       "camera_model": CameraModelRecord(**calibration.camera.as_dict())})

    def with_schedule(self, schedule: Schedule) -> "ScanSpec":
        """This spec with another schedule (an adaptive pass, the reachable steps of a plan)."""
        return self.model_copy(update={"schedule": schedule})

    def problem(self) -> str | None:
        """Why no scan can be made from this spec (None when one can)."""
        if self.scene is not None and self.calibration is None:
            return ("a simulated scan needs a calibration of its rig (a calibration folder), or the simulator's "
                    "truth asked for explicitly (an oracle calibration)")
        if self.scene is None and (self.board is None or self.sample_size_mm is None):
            return "a scan needs the fiducial board and the sample size (from the scene or the job)"
        if self.rig is None and self.scene is None:
            return "the in-process simulated rig needs a scene"
        if self.rig is not None:
            from btfrig.rig.config import simulated_camera_problem

            problem = simulated_camera_problem(self.rig)
            if problem:
                return f"{self.rig_path or 'rig config'}: {problem}"
        return None

    def manifest(self, plan: "Plan | None" = None):
        """The manifest of a scan of this spec (``plan``: its order and joint targets; without one
        the schedule's view-major order).

        Parameters
        ----------
        plan : Plan, optional

        Returns
        -------
        Manifest[RigConfig, Schedule, Scene]
        """
        schedule, scene = self.schedule, self.scene
        views, lights = schedule.tables()
        steps = schedule.steps()
        noise = self.noise
        if noise is None and scene is not None:
            # the HDR merge's noise-aware weights (electrons at full scale: the full well over the gain)
            noise = NoiseModelSpec(full_well_e=scene.sensor.full_well_e / scene.sensor.gain,
                                   read_noise_e=scene.sensor.read_noise_e)
        if self.rig is None:
            rig = RigSection[RigConfig](backend="simulated",
                                        description="in-process simulated rig (sim.rig.SimulatedRig)")
        else:
            rig = RigSection[RigConfig](backend="devices", config=self.rig, config_path=self.rig_path,
                                        time_scale=float(self.executor.time_scale))
        return scan_manifest_model()(
            **manifest_header(), rig=rig, scene=scene, scene_path=self.scene_path, schedule=schedule,
            schedule_path=self.schedule_path,
            order="planned" if plan is not None else "view-major",
            step_order=[p.step.index for p in plan.order] if plan is not None else list(range(len(steps))),
            plan=PlanRecord.model_validate(plan.summary()) if plan is not None else None,
            step_joints={str(p.step.index): p.joints for p in plan.order} if plan is not None else None,
            executor=self.executor, timing=self.timing, n_steps=len(steps),
            pairs=[(s.view_index, s.light_index) for s in steps],
            **scale_fields(schedule, self.rig, steps),
            view_dirs=[tuple(d) for d in direction_table(views).tolist()],
            light_dirs=[tuple(d) for d in direction_table(lights).tolist()],
            exposure_bracket_s=list(schedule.exposure.bracket_s) if schedule.exposure.bracket_s else None,
            exposure_mode=schedule.exposure.mode, camera_model=self.camera_model, calibration=self.calibration,
            noise_model=noise, board=self.board or scene.board,
            sample_size_mm=tuple(self.sample_size_mm or scene.sample.size_mm))


def scale_fields(schedule: Schedule, rig: RigConfig | None, steps) -> dict:
    """The manifest's ``scales`` and ``step_scales`` of a schedule with a ``[scale]`` (its joint
    in ``rig``'s chain, in that joint's units); empty without one."""
    if schedule.scale is None:
        return {}
    joint = next((j for j in rig.chain.joints if j.name == schedule.scale.joint), None) if rig is not None else None
    if joint is None:
        raise InputError(f"schedule {schedule.name!r}: scale.joint {schedule.scale.joint!r} is not a joint of "
                         f"{'rig ' + repr(rig.name) if rig is not None else 'the in-process simulated rig'}")
    return {"scales": ScalesRecord(joint=joint.name, units=joint.unit, settings=schedule.scale.values()),
            "step_scales": [s.scale_index for s in steps]}


class UnreachableSteps(InputError):
    """Steps of a job the rig cannot reach (the scan is refused; nothing ran)."""


def create_scan(out: Path, spec: ScanSpec, plan: "Plan | None" = None, *, skip_unreachable: bool = False,
                what: str = "the schedule") -> ScanFolder:
    """A new scan folder of ``spec``, captured in ``plan``'s order at its joint targets.

    Parameters
    ----------
    out : path
        The new folder (an existing scan there is refused).
    spec : ScanSpec
        The schedule, rig, scene, calibration and settings.
    plan : Plan, optional
        The order and joint targets (:func:`~btfrig.scanning.plan.plan_schedule`); without one the
        steps run in the schedule's view-major order (the in-process simulated rig).
    skip_unreachable : bool
        With a plan that leaves steps unreachable: the schedule becomes the sparse list of the
        reachable (view, light) pairs (the manifest's plan lists what was left out) instead of the
        scan being refused.
    what : str
        What the schedule is called in the refusal.

    Returns
    -------
    ScanFolder

    Raises
    ------
    InputError
        The spec cannot make a scan (:meth:`ScanSpec.problem`: a simulated scan without a
        calibration or an explicit oracle, ...); :class:`UnreachableSteps` for unreachable steps.
    """
    problem = spec.problem()
    if problem:
        raise InputError(f"{out}: {problem}")
    if plan is not None and plan.unreachable:
        if not skip_unreachable:
            u = plan.unreachable[0]
            raise UnreachableSteps(
                f"{what}: {len(plan.unreachable)} steps are unreachable on rig {spec.rig.name!r}, e.g. step "
                f"{u['step']} (view {u['view']}, light {u['light']}): {u['reason']}; "
                "change the schedule (`btfrig plan` lists them all) or skip them (--skip-unreachable)")
        spec, plan = _reachable(spec, plan)
    folder = ScanFolder(out)
    folder.create(spec.manifest(plan))
    return folder


def _reachable(spec: ScanSpec, plan: "Plan") -> tuple[ScanSpec, "Plan"]:
    """The spec whose schedule is the plan's reachable (view, light) pairs, and the plan with its
    steps renumbered to them (explicit tables: densified lights keep their indices)."""
    from dataclasses import replace

    pairs = sorted({(p.step.view_index, p.step.light_index) for p in plan.order})
    n_scales = spec.schedule.n_scales if spec.schedule.scale is not None else 1
    if spec.schedule.scale is not None:
        # the schedule's pairs are every scale's: a pair must be reachable at all of them or none
        at = {k: {(p.step.view_index, p.step.light_index) for p in plan.order if p.step.scale_index == k}
              for k in range(n_scales)}
        partial = sorted(set(pairs) - set.intersection(*at.values()))
        if partial:
            v, l = partial[0]
            missing = [k for k in range(n_scales) if (v, l) not in at[k]]
            raise InputError(f"schedule {spec.schedule.name!r}: (view {v}, light {l}) is reachable at some scales "
                             f"but not at scale {missing[0]} ({len(partial)} such pairs); a [scale] schedule's pairs "
                             "are taken at every scale: remove them from the schedule")
    views, lights = spec.schedule.tables()
    schedule = spec.schedule.model_copy(update={
        "views": DirectionSet(kind="list", directions=[(d.theta_deg, d.phi_deg) for d in views]),
        "lights": DirectionSet(kind="list", directions=[(d.theta_deg, d.phi_deg) for d in lights]),
        "pairs": pairs, "specular": None})
    new = {vl: i for i, vl in enumerate(pairs)}
    order = [replace(p, step=replace(p.step, index=new[(p.step.view_index, p.step.light_index)]
                                     + (p.step.scale_index or 0) * len(pairs))) for p in plan.order]
    return spec.with_schedule(schedule), replace(plan, order=order)


def create_scan_from_job(out: Path, job: "Job", skip_unreachable: bool = False,
                         budget_s: float | None = None, *, calib: Path | None = None,
                         oracle: bool = False, nominal_aim: bool = False) -> ScanFolder:
    """Plan a job and create its scan folder.

    Parameters
    ----------
    out : path
        The new folder.
    job : Job
    skip_unreachable : bool
        Capture only the reachable steps (as the job's ``executor.skip_unreachable``).
    budget_s : float, optional
        The ordering's budget (default the job's ``executor.plan_budget_s``).
    calib : path, optional
        The calibration folder a simulated job's scan is rectified with (default the job's
        ``calibration``; :func:`btfrig.calibrating.scan_calibration`).
    oracle : bool
        Rectify with the simulator's truth instead (comparisons).
    nominal_aim : bool
        Plan the joint targets with the rig config's nominal model, not through the calibration's
        rig geometry (comparisons: the directions are then only recorded, not aimed).

    Returns
    -------
    ScanFolder
    """
    from btfrig.calibrating.source import scan_calibration

    calibration = scan_calibration(job, calib, oracle)
    return create_scan(out, ScanSpec.from_job(job, calibration),
                       plan_job(job, budget_s, None if nominal_aim else calibration),
                       skip_unreachable=skip_unreachable or job.executor.skip_unreachable, what=str(job.path))
