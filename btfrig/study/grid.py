"""What a trade-off study sweeps: its options, the job's knobs and their values
(:mod:`btfrig.study.knobs`), the configurations (each knob alone around the job's settings, then a
sampled joint grid), the evaluation design and the scene the study measures on.

A :class:`StudyGrid` is built from the job and the options alone and changes nothing; the
measuring (:mod:`btfrig.study.measuring`), the cost estimate (:mod:`btfrig.study.cost`) and the
results (:mod:`btfrig.study.results`) read it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

from btfrig.core.errors import InputError
from btfrig.study.knobs import Config, Knobs, build_knobs, joint_configs, one_knob_configs, only_knobs, skip_knobs
from btfrig.study.measure import digest


class StudyError(InputError):
    """A job a trade-off study cannot run on (no simulated scene, nothing reachable)."""


@dataclass
class StudyOptions:
    """How a study runs.

    Parameters
    ----------
    quick : bool
        A few values per knob and a small evaluation (minutes, not hours).
    budget_h, target_mae : float, optional
        The recommendation: the lowest error within ``budget_h`` hours, or the cheapest night
        within ``target_mae``.
    target_at : str
        Which accuracy the budget and the target are about: ``"hemisphere"`` (default: the
        evaluation pairs over the hemisphere, the BTF a user gets) or ``"measured"`` (the
        measured directions: what the rig and processing get right).
    workers : int, optional
        Processes (default one per core).
    scheduler : str, optional
        A Dask scheduler's address instead of the process pool.
    joint : int, optional
        Configurations of the joint grid (default 5 quick, 24).
    eval_views, eval_lights : int, optional
        Evaluation views and lights per view (default 4 x 24 quick, 8 x 48).
    settle_check_steps : int, optional
        Emulated steps per settle value (default 12 quick, 36; 0: no check).
    plan_budget_s : float
        Each night's ordering budget.
    calibration : path, optional
        A calibration folder of the rig whose board images to reuse.
    seed : int
        The joint grid's and the evaluation design's seed.
    dry_run : bool
        Estimate the work and its time, measure nothing.
    progress : bool
        Progress bars and notes on stderr.
    skip : tuple of str
        Knobs held at the job's setting (:data:`btfrig.study.knobs.SKIPPABLE`).
    only : dict, optional
        Knob -> the values to sweep of it (:func:`btfrig.study.knobs.only_knobs`; the job's own
        stays): a smaller study of the same job.
    decompose : bool
        Split every row's error over the hemisphere into sampling, reconstruction and measurement
        (:func:`btfrig.study.evaluate._decompose`): the truth rendered at every measured pair and
        two more reconstructions per row from it (default on).
    """

    quick: bool = False
    budget_h: float | None = None
    target_mae: float | None = None
    target_at: str = "hemisphere"
    workers: int | None = None
    scheduler: str | None = None
    joint: int | None = None
    eval_views: int | None = None
    eval_lights: int | None = None
    settle_check_steps: int | None = None
    plan_budget_s: float = 0.5
    calibration: Path | None = None
    seed: int = 0
    dry_run: bool = False
    progress: bool = True
    skip: tuple[str, ...] = ()
    only: dict | None = None
    decompose: bool = True

    def resolved(self) -> "StudyOptions":
        """The options with every default filled in."""
        q = self.quick
        return StudyOptions(**{**asdict(self),
                               "joint": self.joint if self.joint is not None else (5 if q else 24),
                               "eval_views": self.eval_views or (4 if q else 8),
                               "eval_lights": self.eval_lights or (24 if q else 48),
                               "settle_check_steps": (self.settle_check_steps if self.settle_check_steps is not None
                                                      else (12 if q else 36))})


def refine_available() -> bool:
    """Whether rectification can turn registration refinement off (``RectifyOptions``
    ``refine_edges`` / ``refine_images``): the refinement knob."""
    from dataclasses import fields as dc_fields

    from btfrig.rectify.scan import RectifyOptions

    names = {f.name for f in dc_fields(RectifyOptions)}
    return {"refine_edges", "refine_images"} <= names


def calib_available(job) -> tuple[int, str]:
    """(poses the calibration plan offers, why not) for the calibration effort knob: it photographs
    the board on the device rig, so every device must be emulated and the rig must pose the board
    (not a dome)."""
    from btfrig.study.calib import plan_pose_count, simulated_devices

    if not simulated_devices(job.rig):
        return 0, "the job's rig has real devices; the study photographs the board on emulated ones only"
    n = plan_pose_count(job)
    if n < 2:
        return n, (f"the rig reaches {n} calibration pose(s)" if not job.rig.is_array else
                   "a dome has no moving parts to pose the board with")
    return n, ""


@dataclass
class StudyGrid:
    """The configurations a study measures, and what it measures them against.

    Parameters
    ----------
    job : Job
        A job with a simulated scene.
    opts : StudyOptions
        Resolved (:meth:`StudyOptions.resolved`).
    scene : Scene
        The job's scene, with ``vibration_blur`` (settle time then costs accuracy).
    knobs : Knobs
        The values swept.
    configs : list of (str, Config)
        (knob, configuration) of every row: the one-knob sweep, then the joint grid.
    """

    job: object
    opts: StudyOptions
    scene: object
    knobs: Knobs
    configs: list[tuple[str, Config]]
    notes: list[str] = field(default_factory=list)
    calib_total: int = 0
    calib_job_poses: int = 0
    calib_job_source: str = ""
    calib_why: str = ""
    eval_views: object = None
    eval_lights: object = None
    white: float = 1.0

    @classmethod
    def build(cls, job, opts: StudyOptions) -> "StudyGrid":
        """The grid of ``job`` (see the module docstring).

        Parameters
        ----------
        job : Job
        opts : StudyOptions

        Returns
        -------
        StudyGrid

        Raises
        ------
        StudyError
            No simulated scene, or a ``skip`` / ``only`` naming what the study does not have.
        """
        from btfrig.study.evaluate import eval_design, perfect_white

        opts = opts.resolved()
        if job.scene is None:
            raise StudyError(f"{job.path}: a trade-off study needs a simulated scene (the job's `scene`): it "
                             "measures every configuration against the simulator's truth")
        notes = []
        scene = job.scene
        if not scene.has("vibration_blur"):
            scene = scene.with_effects(list(scene.effects) + ["vibration_blur"])
            v = scene.vibration
            notes.append(f"the scene lists no vibration_blur; the study simulates it (amplitude "
                         f"{v.amplitude_px:g} px at {v.frequency_hz:g} Hz, 1 % after {v.settle_s:g} s) so that "
                         "settle time costs accuracy as on a real rig")
        calib_total, why = calib_available(job)
        job_poses, job_source, counts = 0, "", None
        if not why:
            from btfrig.study.calib import job_pose_count, pose_counts

            job_poses, job_source = job_pose_count(job)
            counts = pose_counts(calib_total, opts.quick, job_poses)
        if "calib" in opts.skip:
            counts, why = None, "held at the true camera (--skip calib)"
        knobs = build_knobs(job.schedule, opts.quick, refine_available(), counts, why)
        if opts.skip:
            try:
                knobs = skip_knobs(knobs, opts.skip)
            except ValueError as exc:
                raise StudyError(f"--skip: {exc}") from None
            knobs.notes.append(f"held at the job's setting (--skip): {', '.join(knobs.skipped)}")
        if opts.only:
            try:
                knobs = only_knobs(knobs, opts.only)
            except ValueError as exc:
                raise StudyError(f"only: {exc}") from None
        views, lights = job.schedule.tables()
        ev, el = eval_design(max(d.theta_deg for d in views), max(d.theta_deg for d in lights),
                             opts.eval_views, opts.eval_lights, opts.seed)
        configs = one_knob_configs(knobs) + [
            ("joint", c) for c in joint_configs(knobs, opts.joint, opts.seed,
                                                hold=("bracket", "calib") if opts.quick else ())]
        return cls(job, opts, scene, knobs, configs, notes + knobs.notes, calib_total, job_poses, job_source, why,
                   ev, el, perfect_white(scene))

    @cached_property
    def scene_doc(self) -> dict:
        """The scene as JSON (what the measuring tasks carry)."""
        return self.scene.model_dump(mode="json")

    @cached_property
    def scene_key(self) -> str:
        """What identifies the scene in the caches: its document, and for a measured material the
        btf.zarr's content (:func:`btfrig.formats.btfzarr.content_digest`), so that a store
        replaced at the same path is measured again rather than read from the cache."""
        btf = self.scene.sample.material.btf
        if btf is None:
            return digest(self.scene_doc)
        from btfrig.formats.btfzarr import content_digest

        return digest([self.scene_doc, content_digest(Path(btf))])

    @property
    def res_ref(self) -> int:
        """The resolution the truth is computed at (the finest the study rectifies at)."""
        return max(self.knobs.resolutions)

    def label(self, knob: str, cfg: Config) -> str:
        """A configuration's row label: the knob value it changes (``joint``: all of them)."""
        k = self.knobs
        if knob == "job":
            return "job's settings"
        parts = {"sampling": k.samplings[cfg.sampling].label, "bracket": cfg.bracket,
                 "settle": f"settle x {cfg.settle:g}", "resolution": f"{cfg.resolution_px} px",
                 "refine": f"refine {'on' if cfg.refine else 'off'}", "calib": self.calib_label(cfg.calib_poses),
                 "model": cfg.model_label}
        if knob != "joint":
            return parts[knob]
        base = k.base
        diff = [parts[n] for n, a, b in (("sampling", cfg.sampling, base.sampling), ("bracket", cfg.bracket, base.bracket),
                                         ("settle", cfg.settle, base.settle),
                                         ("resolution", cfg.resolution_px, base.resolution_px),
                                         ("refine", cfg.refine, base.refine), ("calib", cfg.calib_poses, base.calib_poses),
                                         ("model", cfg.model_label, base.model_label)) if a != b]
        return ", ".join(diff) or "job's settings"

    def calib_label(self, n: int) -> str:
        """The label of a calibration from ``n`` board poses (0: the true camera)."""
        if n == 0:
            return "true camera"
        return f"{n} board poses" + (" (job's calibration)" if n == self.calib_job_poses else "")
