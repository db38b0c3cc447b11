"""Planning a scan without touching a device: the time-optimal step order, the estimated night and
the unreachable steps of a schedule on a rig (aimed through a calibrated rig geometry when there
is one)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from btfrig.acquisition.schedule import Schedule
from btfrig.core.errors import InputError
from btfrig.formats.scan import TimingSpec, step_bytes_upper_bound
from btfrig.runtime import device_rig, progress_bar  # noqa: F401 - part of this facade

if TYPE_CHECKING:
    from btfrig.acquisition.planner import Plan
    from btfrig.calibrating.source import CalibrationSource
    from btfrig.job import Job
    from btfrig.rig.config import RigConfig
    from btfrig.sim.scene import Scene


def plan_schedule(rig: "RigConfig", schedule: Schedule, timing: "TimingSpec | None" = None, *,
                  budget_s: float = 3.0, scene: "Scene | None" = None, seed: int = 0,
                  geometry=None, aim: dict | None = None) -> "Plan":
    """Plan a schedule's scan on a rig (kinematics + motion model) without touching any device.

    Parameters
    ----------
    rig : RigConfig
    schedule : Schedule
    timing : TimingSpec, optional
        The capture times the plan adds to motion (default: :class:`~btfrig.formats.scan.TimingSpec`'s).
    budget_s : float
        The ordering search's budget (seconds of work; the same plan for the same ``seed``).
    scene : Scene, optional
        With a simulated scene the plan also estimates the bytes the scan writes.
    seed : int
        The ordering search's seed.
    geometry : RigGeometry, optional
        A calibrated rig geometry: the joint targets then aim the rig as calibrated.
    aim : dict, optional
        Where ``geometry`` came from (:func:`btfrig.calibrating.source.aim_geometry`), for the
        plan's ``kinematics`` record.

    Returns
    -------
    Plan
        The time-optimal step order with its joint targets, the estimated night with its
        breakdown and bounds, and the unreachable steps.
    """
    from btfrig.acquisition.planner import CaptureTiming, plan_scan
    from btfrig.rig.kinematics import Kinematics

    if schedule.scale is not None:
        from btfrig.acquisition.rig_schedule import RigScheduleError, resolve_scale

        try:
            schedule = resolve_scale(schedule, rig)
        except RigScheduleError as exc:
            raise InputError(f"schedule {schedule.name!r}: {exc}") from None
    bracket = schedule.exposure.planning_bracket()
    capture = CaptureTiming.from_spec(timing or TimingSpec())
    if rig.is_array:
        plan = _plan_dome(rig, schedule, capture)
    else:
        plan = plan_scan(Kinematics(rig, geometry), schedule.steps(), bracket, capture, budget_s, seed=seed)
    if aim:
        plan.kinematics.update(aim)
    if scene is not None:
        w, h = scene.camera.image_size
        plan.estimated_bytes = len(plan.order) * step_bytes_upper_bound(w, h, len(bracket))
        raw = getattr(plan, "raw_images", None)
        if raw is not None:      # a dome: the raw images its shots take (a kaleidoscope's: one per shot)
            frame = step_bytes_upper_bound(w, h, 1) - step_bytes_upper_bound(w, h, 0)
            plan.estimated_bytes = len(plan.order) * step_bytes_upper_bound(w, h, 0) + raw * frame
    return plan


def _plan_dome(rig: "RigConfig", schedule: Schedule, capture):
    from btfrig.acquisition.dome import plan_dome
    from btfrig.rig.dome import DomeKinematics

    if schedule.exposure.mode != "fixed":
        raise InputError(f"schedule {schedule.name!r}: a dome's cameras share one exposure time per shot; "
                         "give a fixed bracket_s (automatic exposure meters each step on its own)")
    return plan_dome(DomeKinematics(rig), schedule.steps(), list(schedule.exposure.bracket_s), capture)


def plan_job(job: "Job", budget_s: float | None = None, calibration: "CalibrationSource | None" = None) -> "Plan":
    """Plan a job's scan on its rig.

    Parameters
    ----------
    job : Job
    budget_s : float, optional
        The ordering's budget (default the job's ``executor.plan_budget_s``).
    calibration : CalibrationSource, optional
        With a rig geometry (a calibration folder's, or the oracle's) the joint targets aim through
        the calibrated kinematics; the plan's ``kinematics`` record says which.

    Returns
    -------
    Plan
    """
    budget = job.executor.plan_budget_s if budget_s is None else budget_s
    from btfrig.calibrating.source import aim_geometry

    geometry, aim = aim_geometry(job.rig, calibration)
    return plan_schedule(job.rig, job.schedule, job.timing, budget_s=budget, scene=job.scene,
                         seed=job.executor.plan_seed, geometry=geometry, aim=aim)
