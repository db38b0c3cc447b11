"""Adaptive scans: the ``[adaptive]`` schedule kind run pass by pass.

An adaptive schedule's view x light tables are a domain and ``adaptive.images`` a budget. Pass 0
measures the regular first pass (:meth:`Schedule.first_pass_pairs`); after every pass the images
measured so far are modelled per view and the reconstruction error is estimated at every pair of
the domain the rig can reach (:func:`btfrig.models.sampling.estimate_errors`); the next pass takes
the pairs that take over the most estimated error (:func:`btfrig.models.sampling.choose_pairs`),
so that one pass covers a region rather than its peak. The ``passes`` further passes share what is left of the
budget equally.

:func:`adaptive_passes` is the loop, independent of how images are obtained (the trade-off study
feeds it from its cache). :func:`run_adaptive` runs it on a rig: every pass is a scan folder of
its own (``DIR/pass-NN``: a sparse schedule over the domain, planned afresh for its steps,
captured, resumable and rectified like any scan), ``DIR/adaptive.json`` records the passes
(written before a pass's folder is created, so a resumed scan takes the same pairs) and at the end
``DIR/btf.zarr`` holds every measured image of the domain (sparse: ``measured`` says which) and,
for a simulated scan, ``DIR/truth/`` the true BTF of the whole domain.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from btfrig.acquisition.schedule import AdaptiveSpec, DirectionSet, Schedule
from btfrig.core.errors import InputError
from btfrig.core.io import write_json_atomic

STATE = "adaptive.json"


class AdaptiveError(InputError):
    """An adaptive scan folder that cannot be run or resumed as asked."""


@dataclass
class AdaptivePass:
    """One pass: the pairs it measured and what the estimate said when they were chosen."""

    index: int
    pairs: list[tuple[int, int]]
    estimate_max: float | None = None       # largest estimated error when the pass was chosen
    estimate_mean: float | None = None      # mean over the unmeasured reachable pairs
    seconds: dict = field(default_factory=dict)
    lobes: list[float] | None = None        # the basis-interp estimate's lobes when it was chosen ([]: none passed)

    def as_dict(self) -> dict:
        return {"index": self.index, "pairs": [list(p) for p in self.pairs], "estimate_max": self.estimate_max,
                "estimate_mean": self.estimate_mean, "seconds": self.seconds, "lobes": self.lobes}


def pass_sizes(spec: AdaptiveSpec, first: int) -> list[int]:
    """Images of each further pass: the rest of the budget shared equally (the earlier ones get
    the remainder)."""
    left = max(0, spec.images - first)
    if spec.passes == 0 or left == 0:
        return []
    base, extra = divmod(left, spec.passes)
    return [base + (1 if p < extra else 0) for p in range(spec.passes) if base + (1 if p < extra else 0) > 0]


def adaptive_passes(spec: AdaptiveSpec, view_dirs: np.ndarray, light_dirs: np.ndarray,
                    first_pairs: list[tuple[int, int]],
                    measure: Callable[[int, list[tuple[int, int]]], dict[tuple[int, int], np.ndarray]], *,
                    allowed: np.ndarray | None = None, done: list[AdaptivePass] | None = None,
                    on_pass: Callable[[list[AdaptivePass]], None] | None = None,
                    cosine: bool | Callable[[], bool] = True) -> tuple[np.ndarray, np.ndarray, list[AdaptivePass]]:
    """Run the passes of an adaptive scan.

    Parameters
    ----------
    spec : the schedule's ``[adaptive]`` settings.
    view_dirs, light_dirs : (theta, phi) degree tables of the domain.
    first_pairs : the first pass.
    measure : ``measure(pass_index, pairs) -> {(view, light): image (H, W, 3)}``, the images of
        one pass (it may return fewer pairs than asked: those could not be measured).
    allowed : (n_views, n_lights) bool, the pairs the rig can reach (default: all).
    done : passes already chosen (a resume): their pairs are measured again through ``measure``
        (which is expected to find them already captured) and not re-chosen.
    on_pass : called with the list of passes whenever a pass has been chosen, before it is
        measured (to record it).
    cosine : the images are radiance-like (True) or on the reflectance scale (False; see
        :func:`btfrig.models.sampling.estimate_errors`); a callable is asked after the first pass
        is measured (when the scan's units are known).

    Returns
    -------
    (btf, measured, passes): the sparse cube (n_views, n_lights, H, W, 3) float32 (NaN where not
    measured), its (n_views, n_lights) mask, and the passes.
    """
    from btfrig.models.sampling import choose_pairs, estimate_errors

    nv, nl = len(view_dirs), len(light_dirs)
    allowed = np.ones((nv, nl), bool) if allowed is None else np.asarray(allowed, bool)
    passes = list(done or [])
    first = [p for p in first_pairs if allowed[p]]
    if not passes:
        passes.append(AdaptivePass(0, first))
        if on_pass:
            on_pass(passes)
    sizes = pass_sizes(spec, len(first))
    measured = np.zeros((nv, nl), bool)
    btf = None
    p = 0
    while True:
        t0 = time.perf_counter()
        images = measure(p, passes[p].pairs)
        passes[p].seconds["measure"] = round(time.perf_counter() - t0, 3)
        for (v, l), img in images.items():
            if btf is None:
                btf = np.full((nv, nl) + np.shape(img), np.nan, np.float32)
            btf[v, l] = img
            measured[v, l] = True
        if btf is None:
            raise AdaptiveError("the first pass measured no image")
        if p >= len(sizes):
            break
        if p + 1 < len(passes):           # resumed: the next pass was chosen before the stop
            p += 1
            continue
        t0 = time.perf_counter()
        report: dict = {}
        est = estimate_errors(btf, measured, view_dirs, light_dirs, model=spec.model, k=spec.k,
                              estimate=spec.estimate, seed=spec.seed + p,
                              cosine=bool(cosine() if callable(cosine) else cosine), report=report)
        free = allowed & ~measured
        chosen = choose_pairs(est, measured, light_dirs, sizes[p], allowed=allowed)
        nxt = AdaptivePass(p + 1, sorted(chosen), float(est[free].max()) if free.any() else None,
                           float(est[free].mean()) if free.any() else None, lobes=report.get("lobes"))
        nxt.seconds["estimate"] = round(time.perf_counter() - t0, 3)
        passes.append(nxt)
        if on_pass:
            on_pass(passes)
        if not chosen:
            break
        p += 1
    return btf, measured, passes


def pass_schedule(schedule: Schedule, pairs: list[tuple[int, int]], index: int) -> Schedule:
    """The schedule of one pass: the domain's tables as lists, the pass's pairs, no [adaptive]."""
    views, lights = schedule.tables()
    return schedule.model_copy(update={
        "name": f"{schedule.name}-pass{index:02d}"[:200],
        "views": DirectionSet(kind="list", directions=[(d.theta_deg, d.phi_deg) for d in views]),
        "lights": DirectionSet(kind="list", directions=[(d.theta_deg, d.phi_deg) for d in lights]),
        "pairs": sorted(pairs), "specular": None, "adaptive": None})


def reachable_pairs(rig, schedule: Schedule, geometry=None) -> np.ndarray:
    """(n_views, n_lights) bool: the domain pairs the rig's kinematics (through a calibrated
    ``geometry``, when given) can reach."""
    from btfrig.acquisition.planner import solve_steps
    from btfrig.acquisition.schedule import full_product
    from btfrig.rig.kinematics import Kinematics

    views, lights = schedule.tables()
    steps = full_product(views, lights)
    cands, _, _ = solve_steps(Kinematics(rig, geometry), steps)
    mask = np.zeros((len(views), len(lights)), bool)
    for s in np.flatnonzero(cands.solved()):
        mask[steps[s].view_index, steps[s].light_index] = True
    return mask


def is_adaptive_folder(path: Path) -> bool:
    return (Path(path) / STATE).is_file()


def run_adaptive(out: Path, job=None, *, progress: bool = True, notes: list[str] | None = None,
                 calibration=None) -> dict:
    """Run (``job`` given: a new adaptive scan in ``out``) or resume (``job`` None) an adaptive
    scan on the job's rig; returns a summary (passes, images, seconds, paths).

    Parameters
    ----------
    out : path
        The adaptive scan's folder (its passes are scan folders inside).
    job : Job, optional
        A new scan's job; None resumes the one in ``out``.
    progress : bool
        Progress bars on stderr.
    notes : list of str, optional
        Collects what the passes' scans note (stale locks, a calibration gone).
    calibration : CalibrationSource, optional
        The calibration every pass is made and rectified with
        (:func:`btfrig.calibrating.scan_calibration`; a new simulated scan needs one).

    Returns
    -------
    dict
        ``folder``, ``passes``, ``images``, ``budget``, ``domain``, ``planned_total_s``,
        ``seconds``, ``btf``, ``truth``.
    """
    from btfrig import processing, scanning
    from btfrig.calibrating.source import CalibrationSource, aim_geometry
    from btfrig.core.config import validate_config
    from btfrig.core.io import FileFormatError, parse_json, read_regular_file
    from btfrig.core.limits import MAX_DOCUMENT_BYTES
    from btfrig.formats.btfzarr import REFLECTANCE_UNITS, open_btf
    from btfrig.formats.scan import ScanFolder
    from btfrig.scanning.create import ScanSpec

    out = Path(out)
    state_path = out / STATE
    if job is not None:
        if out.exists() and any(out.iterdir()):
            raise AdaptiveError(f"{out}: not empty; choose a new --out for an adaptive scan (or --resume it)")
        if job.schedule.adaptive is None:
            raise AdaptiveError(f"{job.path}: the schedule has no [adaptive] section")
        out.mkdir(parents=True, exist_ok=True)
        spec = ScanSpec.from_job(job, calibration)
        # the state holds the spec's fields (a job's resolved configs), and the passes so far
        state = {"format": "btfrig-adaptive", "version": 1, "job": str(job.path), **spec.model_dump(mode="json"),
                 "passes": []}
        write_json_atomic(state_path, state)
    else:
        if not state_path.is_file():
            raise AdaptiveError(f"{out}: no {STATE}: not an adaptive scan folder")
        try:
            state = parse_json(read_regular_file(state_path, MAX_DOCUMENT_BYTES), state_path)
        except (OSError, FileFormatError) as exc:
            raise AdaptiveError(f"{state_path}: unreadable ({exc})") from None
        if not isinstance(state, dict):
            raise AdaptiveError(f"{state_path}: must be a JSON object")
        spec = validate_config({k: state.get(k) for k in ScanSpec.model_fields}, ScanSpec, state_path)
    rig, schedule, scene = spec.rig, spec.schedule, spec.scene
    if rig is None:
        raise AdaptiveError(f"{state_path}: an adaptive scan needs a rig config")
    executor = spec.executor
    sspec = schedule.adaptive
    views, lights = schedule.tables()
    view_dirs = np.array([[d.theta_deg, d.phi_deg] for d in views])
    light_dirs = np.array([[d.theta_deg, d.phi_deg] for d in lights])
    source = calibration if calibration is not None else CalibrationSource.of_ref(
        spec.calibration, scene=scene, camera_model=spec.camera_model, where=str(state_path))
    geometry, aim = aim_geometry(rig, source)     # every pass aims the same way
    allowed = reachable_pairs(rig, schedule, geometry)
    done = [AdaptivePass(int(p["index"]), [tuple(x) for x in p["pairs"]], p.get("estimate_max"),
                         p.get("estimate_mean"), p.get("seconds", {}), p.get("lobes"))
            for p in state.get("passes", [])]
    planned_s: dict[int, float | None] = {}        # each pass's planned night
    pitch = [float("nan")]
    units: dict = {}                  # the passes' btf.zarr attributes that say what the values are

    def record(passes: list[AdaptivePass]) -> None:
        state["passes"] = [p.as_dict() for p in passes]
        write_json_atomic(state_path, state)

    def measure(index: int, pairs: list[tuple[int, int]]) -> dict:
        folder = ScanFolder(out / f"pass-{index:02d}")
        if not folder.manifest_path.exists():
            sch = pass_schedule(schedule, pairs, index)
            plan = scanning.plan_schedule(rig, sch, spec.timing, budget_s=executor.plan_budget_s, scene=scene,
                                          seed=executor.plan_seed, geometry=geometry, aim=aim)
            folder = scanning.create_scan(folder.root, spec.with_schedule(sch), plan, skip_unreachable=True,
                                          what=f"adaptive pass {index}")
        man = folder.manifest()
        planned_s[index] = man.plan.estimated_s if man.plan is not None else None
        scanning.scan(folder, progress=progress, notes=notes)
        if not folder.btf_path.exists():
            processing.rectify(folder, progress=progress)
        data = open_btf(folder.btf_path, allow_sparse=True)
        pitch[0] = data.pixel_pitch_mm
        here = {k: data.attrs[k] for k in ("units", "calibration") if data.attrs.get(k) is not None}
        if units and here.get("units") != units.get("units"):
            raise AdaptiveError(f"{folder.btf_path}: units {here.get('units')!r} differ from the first pass's "
                                f"{units.get('units')!r} (rectified with another calibration?)")
        units.update(here)
        got = {}
        for v, l in pairs:
            if data.measured is None or data.measured[v, l]:
                got[(v, l)] = np.asarray(data.btf[v, l], np.float32)
        return got

    t0 = time.perf_counter()
    btf, measured, passes = adaptive_passes(sspec, view_dirs, light_dirs, schedule.first_pass_pairs(), measure,
                                            allowed=allowed, done=done or None, on_pass=record,
                                            cosine=lambda: units.get("units") != REFLECTANCE_UNITS)
    record(passes)
    write_merged(out / "btf.zarr", btf, measured, view_dirs, light_dirs, schedule, passes, pitch[0], units)
    truth = None
    if scene is not None:
        from btfrig.sim.truth import write_truth

        truth = str(write_truth(out, scene, views, lights, schedule.output.resolution_px))
    return {"folder": str(out.resolve()), "passes": [{"index": p.index, "images": len(p.pairs),
                                                       "estimate_max": p.estimate_max,
                                                       "planned_s": planned_s.get(p.index)}
                                                      for p in passes if p.pairs],
            "images": int(measured.sum()), "budget": sspec.images, "domain": [len(views), len(lights)],
            "planned_total_s": round(sum(float(v or 0.0) for v in planned_s.values()), 3),
            "seconds": round(time.perf_counter() - t0, 3), "btf": str((out / "btf.zarr").resolve()),
            "truth": truth}


def write_merged(path: Path, btf: np.ndarray, measured: np.ndarray, view_dirs, light_dirs,
                 schedule: Schedule, passes: list[AdaptivePass], pitch_mm: float, attrs: dict | None = None) -> None:
    """The domain's sparse btf.zarr from every pass (written whole or not at all, and sealed);
    ``attrs``: the passes' ``units`` and ``calibration`` (a calibrated scan is on the reflectance
    scale, like its ``truth/btf.zarr``)."""
    from btfrig.core.io import atomic_dir
    from btfrig.formats.btfzarr import create_btf, seal_btf

    nv, nl = measured.shape
    h, w = btf.shape[2:4]
    with atomic_dir(Path(path)) as tmp:
        root = create_btf(tmp, nv, nl, h, w, view_dirs, light_dirs, pitch_mm,
                          schedule.output.dtype, attrs={**(attrs or {}), "adaptive": {
                              "images": int(measured.sum()), "passes": [len(p.pairs) for p in passes]}},
                          with_valid=False)
        for v, l in zip(*np.nonzero(measured)):
            root["btf"][v, l] = btf[v, l].astype(schedule.output.dtype)
        root.create_array("measured", data=measured)
        seal_btf(tmp)
