"""A trade-off study: what accuracy costs in time, for one job on its simulated rig.

:func:`run_study` runs a :class:`Study`, whose parts each do one thing:

=============================  ================================================================
:mod:`btfrig.study.grid`       the options, the knobs and the configurations (:class:`StudyGrid`)
:mod:`btfrig.study.measuring`  plans, the board and the camera solves, the images measured once
                               each, the adaptive scans, the settle check (:class:`Measurement`)
:mod:`btfrig.study.cost`       how much work is left and how long it should take
                               (:func:`~btfrig.study.cost.estimate`)
:mod:`btfrig.study.evaluate`   every configuration scored against the truth
:mod:`btfrig.study.results`    the table, figures, report and recommendation
=============================  ================================================================

Before measuring the study says how much work there is and how long it should take; everything
measured is cached in ``OUT/cache`` and reused by a later run.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from btfrig.core.errors import InputError
from btfrig.study.grid import StudyError, StudyGrid, StudyOptions, calib_available, refine_available  # noqa: F401
from btfrig.study.measuring import Measurement, Prepared, _measure, _truth, note, split_tasks  # noqa: F401


class Study:
    """One job's trade-off study.

    Parameters
    ----------
    job : Job
        A job with a simulated scene.
    out : path
        The study's folder (its cache in ``out/cache``).
    opts : StudyOptions
    configs : list of (str, Config), optional
        The rows to measure (default: the grid's one-knob sweep and joint grid).
    grid : StudyGrid, optional
        The grid to measure (default: built from ``job`` and ``opts``).
    cache : path, optional
        The image, plan and truth cache (default ``out/cache``): studies of one scene on several
        rigs share it (``btfrig compare-rigs``; an image is keyed by its pair and its wait after
        the move, not by the rig; the plans are keyed by the rig).
    """

    def __init__(self, job, out: Path, opts: StudyOptions, configs=None, *, grid: StudyGrid | None = None,
                 cache: Path | None = None):
        self.grid = grid or StudyGrid.build(job, opts)
        if configs is not None:
            from dataclasses import replace

            self.grid = replace(self.grid, configs=list(configs))
        self.out = Path(out)
        self.measurement = Measurement(self.grid, Path(cache) if cache is not None else self.out / "cache")
        self.costs: dict = {}
        self.parallel: dict = {}
        self.phases: dict[str, float] = {}         # wall seconds of each phase of the run
        self.estimated: dict = {}

    def with_configs(self, configs) -> "Study":
        """The same study (grid, folder) measuring ``configs`` instead.

        Parameters
        ----------
        configs : list of (str, Config)

        Returns
        -------
        Study
        """
        return Study(self.job, self.out, self.opts, configs, grid=self.grid, cache=self.measurement.cache_dir)

    # what the grid says, read-only
    job = property(lambda self: self.grid.job)
    opts = property(lambda self: self.grid.opts)
    scene = property(lambda self: self.grid.scene)
    knobs = property(lambda self: self.grid.knobs)
    configs = property(lambda self: self.grid.configs)
    notes = property(lambda self: self.grid.notes)
    white = property(lambda self: self.grid.white)
    res_ref = property(lambda self: self.grid.res_ref)
    eval_views = property(lambda self: self.grid.eval_views)
    eval_lights = property(lambda self: self.grid.eval_lights)
    calib_total = property(lambda self: self.grid.calib_total)
    calib_job_poses = property(lambda self: self.grid.calib_job_poses)
    calib_job_source = property(lambda self: self.grid.calib_job_source)
    calib_why = property(lambda self: self.grid.calib_why)
    calib_label = property(lambda self: self.grid.calib_label)
    # what the measuring holds
    planner = property(lambda self: self.measurement.planner)
    calibration = property(lambda self: self.measurement.calibration)
    task_phases = property(lambda self: self.measurement.task_phases)
    workers = property(lambda self: self.measurement.workers)

    @property
    def max_view_theta(self) -> float:
        return max(d.theta_deg for d in self.job.schedule.tables()[0])

    @property
    def max_light_theta(self) -> float:
        return max(d.theta_deg for d in self.job.schedule.tables()[1])

    def _tasks(self, prepared: list[Prepared]):
        """(the adaptive configurations, the measuring tasks, the truth tasks) of ``prepared``."""
        m = self.measurement
        static = [p for p in prepared if not p.adaptive and p.refused is None]
        adaptive = [p for p in prepared if p.adaptive and p.refused is None]
        # the truth at the measured directions too (the adaptive scans' after their passes)
        return adaptive, split_tasks(m.missing_tasks(static), 4 * self.workers), \
            m.truth_tasks() + m.measured_truth_tasks(static) + m.pair_truth_tasks(static)

    def estimate(self, costs: dict | None = None) -> dict:
        """The work the study has left (what its cache lacks) and its time, measuring nothing.

        Parameters
        ----------
        costs : dict, optional
            Seconds per unit of work (a run's ``costs_s``); default: sampled here, which measures
            one scan folder of the work (into the cache).

        Returns
        -------
        dict
            As a run's ``estimate``: renders, frames, rectified, truth and adaptive images to
            measure, evaluations, ``phases_s``, ``wall_s``, ``total_s``, ``workers``.
        """
        from btfrig.study import cost

        self.measurement.prepare_calibration(None, cached_only=True)
        prepared = self.measurement.prepare_all()
        adaptive, tasks, truth = self._tasks(prepared)
        if costs is None:
            costs = cost.sample_costs(self.scene, self.grid.scene_key, tasks, truth)
        return cost.estimate(self.measurement, tasks, truth, costs, adaptive, len(prepared), self.workers)

    def run(self) -> dict:
        """Run the study (or, with ``opts.dry_run``, estimate it).

        Returns
        -------
        dict
            The summary written to ``OUT/tradeoff.json`` (rows, Pareto front, recommendation,
            settle check, costs, phases); a dry run: the ``estimate``.
        """
        from btfrig.study import cost
        from btfrig.study.evaluate import eval_task, evaluate
        from btfrig.study.parallel import task_runner
        from btfrig.study.results import table_row, write_results

        m = self.measurement
        t_start = time.perf_counter()
        quiet = not self.opts.progress
        if not self.opts.dry_run:
            # what a killed study (or its worker) left: scratch scan folders, half-written cache files
            from btfrig.study.measure import sweep_cache, sweep_scratch

            left = sweep_scratch() + (sweep_cache(m.cache_dir) if m.cache_dir.is_dir() else [])
            if left:
                note(f"removed {len(left)} leftover(s) of an earlier study that was killed", quiet)
        note(f"{len(self.configs)} configurations ({sum(1 for k, _ in self.configs if k != 'joint')} one knob at a "
             f"time, {sum(1 for k, _ in self.configs if k == 'joint')} joint) of {self.job.path.name} on scene "
             f"{self.scene.name!r}; planning their nights", quiet)
        marks = [time.perf_counter()]

        def lap(name: str) -> None:
            marks.append(time.perf_counter())
            self.phases[name] = self.phases.get(name, 0.0) + marks[-1] - marks[-2]

        with task_runner(self.opts.workers, self.opts.scheduler, quiet) as run:
            self.parallel = dict(run.describe)
            m.prepare_calibration(run, cached_only=self.opts.dry_run)
            lap("calibration")
            prepared = m.prepare_all()
            lap("planning")
            adaptive, tasks, truth = self._tasks(prepared)
            lap("tasks")
            costs = cost.sample_costs(self.scene, self.grid.scene_key, tasks, truth)
            self.costs = costs
            lap("cost sample")
            est = cost.estimate(m, tasks, truth, costs, adaptive, len(prepared),
                                self.parallel.get("workers") or self.workers, time.perf_counter() - t_start)
            self.estimated = est
            lap("estimate")
            note(f"to measure: {est['renders']} renders, {est['frames']} raw frames, {est['rectified']} rectified images, "
                 f"{est['truth_images']} truth images, adaptive scans of {est['adaptive_images']} images "
                 f"({est['adaptive_measured']} to measure), {est['evaluations']} evaluations; about "
                 f"{est['wall_s'] / 60:.1f} min more on {est['workers']} worker(s), {est['total_s'] / 60:.1f} min in all "
                 f"(measured here: view geometry {costs['geometry_s']:.2f} s, light {costs['radiance_s']:.2f} s, "
                 f"frame {costs['frame_s']:.3f} s, rectified image {costs['rectify_s']:.3f} s); cached work is skipped",
                 quiet)
            if self.opts.dry_run:
                return {"estimate": est, "configurations": len(prepared), "notes": self.notes}
            m.run_tasks(run, _truth, truth, "truth")
            lap("truth")
            m.run_tasks(run, _measure, tasks, "measure")
            lap("measure")
            for p in adaptive:
                m.run_adaptive(run, p)
            lap("adaptive")
            check = m.settle_check(run)
            lap("settle check")
            scored = [p for p in prepared if p.refused is None]
            m.run_tasks(run, _truth, m.measured_truth_tasks(scored) + m.pair_truth_tasks(scored),
                        "truth")     # the adaptive scans' pairs
            lap("truth")
            for p, res in zip(scored, m.run_tasks(run, evaluate, [eval_task(m, p) for p in scored], "evaluate")):
                p.result = res
            lap("evaluate")
        lap("workers exit")
        # rectifying with a solved camera is the same work as with the true one: a calibration row
        # takes its twin's measured time, so that the rows differ by the calibration alone (and
        # not by the machine's load while each was rectified)
        rect_s_true = {p.cfg.key(): p.result.get("rectify_s_mean") for p in prepared
                       if p.cfg.calib_poses == 0 and p.result.get("rectify_s_mean") is not None}
        rows = [table_row(m, p, rect_s_true) for p in prepared]
        import resource

        self.phases["main_cpu_s"] = time.process_time()
        self.phases["workers_cpu_s"] = sum(getattr(resource.getrusage(resource.RUSAGE_CHILDREN), k)
                                           for k in ("ru_utime", "ru_stime"))
        return write_results(self, rows, check, time.perf_counter() - t_start)


def parse_hours(text: str) -> float:
    """A duration as hours (``--budget``).

    Parameters
    ----------
    text : str
        ``6h``, ``90m``, ``1.5h``, ``3600s`` or a bare number of hours.

    Returns
    -------
    float
        Hours (positive, finite).

    Raises
    ------
    InputError
        Not a positive duration.
    """
    t = str(text).strip().lower()
    unit = 1.0
    for suffix, factor in (("h", 1.0), ("m", 1 / 60), ("s", 1 / 3600)):
        if t.endswith(suffix):
            t, unit = t[:-1], factor
            break
    try:
        x = float(t) * unit
    except ValueError:
        raise InputError(f"--budget {text!r}: expected a duration such as 6h, 90m or 3600s") from None
    if not (math.isfinite(x) and x > 0):
        raise InputError(f"--budget {text!r}: must be a positive duration")
    return x


def run_study(job_path: Path, out: Path, opts: StudyOptions) -> dict:
    """Run (or, with ``opts.dry_run``, estimate) the trade-off study of a job.

    Parameters
    ----------
    job_path : path
        The job file (a simulated scene).
    out : path
        The study's folder (created).
    opts : StudyOptions

    Returns
    -------
    dict
        The summary written to ``OUT/tradeoff.json`` (:meth:`Study.run`).
    """
    from btfrig.job import load_job

    job = load_job(job_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return Study(job, out, opts).run()
