"""Measuring a trade-off study's configurations: each configuration's night planned and the images
it needs listed (:class:`Prepared`), the calibration board photographed and the camera solved at
each pose count, the images the cache lacks measured once each on the in-process simulated rig
(one task per view: :func:`btfrig.study.measure.measure_view`), the adaptive scans pass by pass,
and the settle rows checked on the emulated devices. Everything measured goes to the study's cache
(``OUT/cache``) and is reused by a later study.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from btfrig.core.directions import direction_table
from btfrig.core.io import read_json_object
from btfrig.core.limits import MAX_DOCUMENT_BYTES
from btfrig.study.grid import StudyError, StudyGrid
from btfrig.study.knobs import Config
from btfrig.study.measure import ImageCache, digest, dir_key, since_key


def note(msg: str, quiet: bool = False) -> None:
    """A line of the study's progress on stderr (``quiet``: none)."""
    import sys

    if not quiet:
        print(f"btfrig tradeoff: {msg}", file=sys.stderr)


@dataclass
class Prepared:
    """What one configuration needs measured, and its plan."""

    knob: str
    cfg: Config
    label: str
    schedule: object
    plan: dict
    vd: np.ndarray
    ld: np.ndarray
    cap_key: str
    rect_key: str
    exposure: dict
    pairs: list = field(default_factory=list)        # [v, l, wait s, since key] to measure
    camera: dict | None = None                        # the camera to rectify with (None: the true one)
    refused: str | None = None                        # why the configuration cannot be measured
    views_present: list = field(default_factory=list)
    adaptive: bool = False
    passes: list = field(default_factory=list)
    result: dict = field(default_factory=dict)


def _bracket_max(exposure) -> float:
    return float(exposure.max_s if exposure.mode == "auto" else max(exposure.bracket_s))


class Measurement:
    """The measuring of a study's grid into its cache (see the module docstring).

    Parameters
    ----------
    grid : StudyGrid
        What is measured.
    cache_dir : path
        The study's cache (images, plans, truth, calibration, settle-check scans).
    """

    def __init__(self, grid: StudyGrid, cache_dir: Path):
        from btfrig.study.timing import Planner

        self.grid = grid
        self.cache_dir = Path(cache_dir)
        self.cache = ImageCache(self.cache_dir / "images")
        self.planner = Planner(grid.job.rig, grid.job.timing, self.cache_dir / "plans", grid.opts.plan_budget_s)
        self.calibration: dict = {}      # the board capture and one solve per pose count (prepare_calibration)
        self.task_phases: dict[str, dict] = {}     # wall and task seconds of each kind of task
        self._needed: dict[bytes, set[int]] = {}   # views the evaluation reads, per view table

    # ------------------------------------------------------------------ preparing
    def prepare_calibration(self, run, cached_only: bool = False) -> None:
        """Photograph the board at every pose of the plan (cached) and solve the camera at every
        pose count the configurations use (in the workers, cached): ``self.calibration``. With
        ``cached_only`` (a dry run) only what the cache holds: the capture and the solves already
        made, or nothing."""
        from btfrig.calibration.intrinsics import DEFAULT_LENSMODEL, CalibrationError
        from btfrig.study.calib import capture_poses, solve_subset, solve_tasks

        counts = sorted({c.calib_poses for _, c in self.grid.configs} - {0})
        if not counts:
            return
        root = self.cache_dir / "calibration"
        if cached_only:
            from btfrig.calibrating.rig import rig_fingerprint
            from btfrig.study.calib import RECIPE, _from_folder

            cap = _from_folder(root / f"{rig_fingerprint(self.grid.job)[:16]}-r{RECIPE}", "cached")
            if cap is None:
                return
            tasks = solve_tasks(cap, counts, self.grid.job, root, DEFAULT_LENSMODEL)
            solves = {}
            for n, t in tasks.items():
                try:
                    solves[n] = read_json_object(Path(t["out"]) / "solve.json", MAX_DOCUMENT_BYTES)
                except (OSError, ValueError):
                    continue
            self.calibration = {"solves": solves}
            return
        note(f"calibration effort: the board at every pose of the calibration plan ({self.grid.calib_total}) on the device "
             f"rig, then the camera solved from {', '.join(map(str, counts))} of them", not self.grid.opts.progress)
        t0 = time.perf_counter()
        try:
            cap = capture_poses(self.grid.job, root, self.grid.opts.calibration, progress=self.grid.opts.progress)
        except CalibrationError as exc:
            self.calibration = {"capture": {"refused": str(exc)}, "solves": {
                n: {"poses": n, "solved": False, "refused": f"no board capture: {exc}"} for n in counts}}
            return
        capture = {"poses": cap.n, "source": cap.source, "folder": str(cap.folder), "exposure_s": cap.exposure_s,
                   "capture_s": cap.capture_s, "seconds_here": time.perf_counter() - t0, "notes": cap.notes}
        tasks = solve_tasks(cap, counts, self.grid.job, root, DEFAULT_LENSMODEL)
        order = list(tasks)
        solves = {}
        for n, res in zip(order, self.run_tasks(run, solve_subset, [tasks[n] for n in order], "calibration solves")):
            planned = self.planner.plan(self.calib_schedule(cap, tasks[n]["index"]), 1.0)
            solves[n] = {**res, "index": tasks[n]["index"], "capture_planned_s": planned["estimated_s"]}
        self.calibration = {"capture": capture, "solves": solves, "lensmodel": DEFAULT_LENSMODEL,
                            "job_poses": self.grid.calib_job_poses, "job_source": self.grid.calib_job_source}

    def calib_schedule(self, cap, index):
        from btfrig.study.calib import capture_schedule

        return capture_schedule(cap, index, self.grid.job.schedule)


    def prepare_all(self) -> list[Prepared]:
        """Every configuration of the grid, prepared (:meth:`prepare`), in the grid's order."""
        return [self.prepare(k, c) for k, c in self.grid.configs]

    def prepare(self, knob: str, cfg: Config) -> Prepared:
        from btfrig.study.evaluate import needed_views

        sch = self.grid.knobs.schedule_of(cfg)
        samp = self.grid.knobs.samplings[cfg.sampling]
        exposure = sch.exposure
        camera, refused = None, None
        if cfg.calib_poses:
            solve = self.calibration.get("solves", {}).get(cfg.calib_poses)
            if solve is not None and solve.get("solved"):
                camera = solve["camera"]
            elif solve is not None:
                refused = f"calibration from {cfg.calib_poses} board poses refused: {solve['refused']}"
            elif not self.grid.opts.dry_run:
                refused = f"calibration from {cfg.calib_poses} board poses: not solved"
        p = Prepared(knob, cfg, self.grid.label(knob, cfg), sch, {}, np.zeros((0, 2)), np.zeros((0, 2)),
                     digest(exposure.model_dump(mode="json")),
                     digest({"res": cfg.resolution_px, "refine": cfg.refine, "calib": cfg.calib_poses,
                             **({"camera": camera["intrinsics"]} if camera else {})}),
                     exposure.model_dump(mode="json"), adaptive=samp.adaptive, camera=camera, refused=refused)
        views, lights = sch.tables()
        p.vd, p.ld = direction_table(views), direction_table(lights)
        p.views_present = list(range(len(views)))
        if refused is not None:
            p.plan = self.planner.plan(sch, cfg.settle) if not samp.adaptive else {}
            return p                           # not measured: the row says why
        if samp.adaptive:
            return p                           # measured pass by pass
        p.plan = self.planner.plan(sch, cfg.settle)
        if not p.plan["steps"]:
            raise StudyError(f"{self.grid.job.path}: sampling {samp.label!r}: no step is reachable on the rig")
        # the views the evaluation interpolates from: among the views the rig reaches (the
        # evaluation's view weights are over those alone; a view table's other triangles would
        # leave a reached view it needs unmeasured)
        present = sorted({int(v) for v, _, _ in p.plan["steps"]})
        key = p.vd.tobytes() + np.asarray(present, np.int64).tobytes()
        if key not in self._needed:              # the same view table in many configurations
            self._needed[key] = {present[int(i)] for i in needed_views(p.vd[present], self.grid.eval_views)}
        need = self._needed[key]
        bmax = _bracket_max(exposure)
        delay = self.grid.scene.vibration.capture_delay_s
        for v, l, wait in p.plan["steps"]:
            if int(v) in need:
                p.pairs.append([int(v), int(l), float(wait), since_key(self.grid.scene, wait + delay, bmax)])
        p.views_present = present
        return p


    def missing_tasks(self, items: list[Prepared], skip: set | None = None) -> list[dict]:
        """Measurement tasks (one per view) for what ``items`` need and the cache lacks. Within a
        view, the lights of one bracket that need the same rectifications (and one wait each)
        share a scan folder; every bracket of a light is exposed from one render."""
        per_view: dict[str, dict] = {}
        for p in items:
            rect = {"rect_key": p.rect_key, "resolution_px": p.cfg.resolution_px, "refine": p.cfg.refine,
                    "camera": p.camera}
            for v, l, wait, sk in p.pairs:
                view, light = p.vd[v], p.ld[l]
                pv = per_view.setdefault(dir_key(view), {"view": [float(view[0]), float(view[1])], "caps": {}})
                cap = pv["caps"].setdefault(p.cap_key, {"exposure": p.exposure, "rects": {}, "need": {}})
                cap["rects"][p.rect_key] = rect
                lk = dir_key(light)
                n = cap["need"].setdefault((lk, sk), {"light": [float(light[0]), float(light[1])],
                                                      "wait": float(wait), "rects": set()})
                n["rects"].add(p.rect_key)
        tasks = []
        for vk, pv in sorted(per_view.items()):
            folders = []
            for cap_key, cap in sorted(pv["caps"].items()):
                have = {rk: set(self.cache.entries(self.grid.scene_key, cap_key, rk, pv["view"])) for rk in cap["rects"]}
                groups: dict[tuple, dict[str, list]] = {}
                for (lk, sk), n in sorted(cap["need"].items()):
                    todo = tuple(sorted(rk for rk in n["rects"] if (lk, sk) not in have[rk]
                                        and (skip is None or (vk, cap_key, rk, lk, sk) not in skip)))
                    if todo:
                        groups.setdefault(todo, {}).setdefault(lk, []).append(
                            [n["light"][0], n["light"][1], n["wait"], sk])
                for rks, by_light in sorted(groups.items()):
                    depth = max(len(x) for x in by_light.values())
                    for j in range(depth):          # one folder per wait variant of a light
                        its = [x[j] for _, x in sorted(by_light.items()) if len(x) > j]
                        folders.append({"cap_key": cap_key, "exposure": cap["exposure"], "items": its,
                                        "rectify": [cap["rects"][rk] for rk in rks]})
            if folders:
                tasks.append({"scene": self.grid.scene_doc, "scene_key": self.grid.scene_key, "view": pv["view"],
                              "cache": str(self.cache.root), "folders": folders})
        return tasks

    def run_tasks(self, run, fn, tasks: list[dict], what: str) -> list[dict]:
        from btfrig.runtime import progress_bar

        results: list[dict | None] = [None] * len(tasks)
        if not tasks:
            return []
        t0 = time.perf_counter()
        with progress_bar(len(tasks), what, self.grid.opts.progress) as advance:
            for i, res in run(fn, tasks):
                results[i] = res
                advance()
        ph = self.task_phases.setdefault(what.split(" ")[0], {"wall_s": 0.0, "task_s": 0.0, "tasks": 0})
        ph["wall_s"] += time.perf_counter() - t0
        ph["tasks"] += len(tasks)
        ph["task_s"] += sum(float(r.get("seconds", r.get("eval_s", 0.0)) or 0.0) for r in results if r)
        for k in ("renders", "frames", "steps", "capture_s", "rectify_s", "images", "rectified", "rectify_calls",
                  "geometries", "geometry_s", "radiances", "radiance_s", "other_s", "cpu_s"):
            if any(k in r for r in results if r):
                ph[k] = ph.get(k, 0) + sum(r.get(k, 0) for r in results if r)
        return results  # type: ignore[return-value]

    def truth_tasks(self) -> list[dict]:
        out = []
        for e, (v, ls) in enumerate(zip(self.grid.eval_views, self.grid.eval_lights)):
            path = self.truth_path(e)
            if not path.exists():
                out.append({"scene": self.grid.scene_doc, "scene_key": self.grid.scene_key, "view": v.tolist(),
                            "lights": ls.tolist(), "resolution_px": self.grid.res_ref, "path": str(path)})
        return out

    def measured_eval(self, p: Prepared) -> list[list]:
        """[[view, [lights], truth path]]: the measured pairs configuration ``p``'s accuracy at the
        measured directions is scored at (:func:`btfrig.study.evaluate.measured_design`)."""
        from btfrig.study.evaluate import measured_design

        design = measured_design(p.vd, p.ld, p.pairs, len(self.grid.eval_views), self.grid.eval_lights.shape[1])
        return [[v, ls, str(self.measured_truth_path(p.vd[v], p.ld[ls]))] for v, ls in design]

    def measured_truth_path(self, view, lights) -> Path:
        key = digest([self.grid.scene_key, "measured", np.round(np.asarray(view, float), 9).tolist(),
                      np.round(np.asarray(lights, float), 9).tolist(), self.grid.res_ref])
        return self.cache_dir / "truth" / f"m-{key}.npy"

    def measured_truth_tasks(self, prepared: list[Prepared]) -> list[dict]:
        """The truth tasks of the measured directions of ``prepared`` (those with pairs; each
        view's images once, only what the cache lacks)."""
        out, seen = [], set()
        for p in prepared:
            if p.refused is not None or not p.pairs:
                continue
            for v, ls, path in self.measured_eval(p):
                if path in seen or Path(path).exists():
                    continue
                seen.add(path)
                out.append({"scene": self.grid.scene_doc, "scene_key": self.grid.scene_key, "view": p.vd[v].tolist(),
                            "lights": p.ld[ls].tolist(), "resolution_px": self.grid.res_ref, "path": path})
        return out

    def pair_truth_path(self, view, light) -> Path:
        """The true image of one measured pair (the error decomposition's), at the reference
        resolution."""
        key = digest([self.grid.scene_key, "pair", np.round(np.asarray(view, float), 9).tolist(),
                      np.round(np.asarray(light, float), 9).tolist(), self.grid.res_ref])
        return self.cache_dir / "truth" / "pairs" / f"{key}.npy"

    def pair_truth(self, p: Prepared) -> list[str]:
        """The true image of every pair configuration ``p`` measures (``p.pairs``' order)."""
        return [str(self.pair_truth_path(p.vd[v], p.ld[l])) for v, l, _, _ in p.pairs]

    def pair_truth_tasks(self, prepared: list[Prepared]) -> list[dict]:
        """The truth tasks of the error decomposition: the true image of every pair the
        configurations of ``prepared`` measure (each view's missing lights once, one file per
        image, so that rows measuring some of the same pairs share them)."""
        if not self.grid.opts.decompose:
            return []
        per_view: dict[str, dict] = {}
        seen = set()
        for p in prepared:
            if p.refused is not None or not p.pairs:
                continue
            for (v, l, _, _), path in zip(p.pairs, self.pair_truth(p)):
                if path in seen or Path(path).exists():
                    continue
                seen.add(path)
                t = per_view.setdefault(dir_key(p.vd[v]), {
                    "scene": self.grid.scene_doc, "scene_key": self.grid.scene_key, "view": p.vd[v].tolist(),
                    "lights": [], "paths": [], "resolution_px": self.grid.res_ref})
                t["lights"].append(p.ld[l].tolist())
                t["paths"].append(path)
        return [per_view[k] for k in sorted(per_view)]

    def truth_path(self, e: int) -> Path:
        key = digest([self.grid.scene_key, self.grid.eval_views[e].tolist(), self.grid.eval_lights[e].tolist(), self.grid.res_ref])
        return self.cache_dir / "truth" / f"{key}.npy"


    def adaptive_plan(self, p: Prepared, plan: bool = True) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """(reachable pairs of the domain, the first pass's pairs) of an adaptive configuration.
        Without ``plan`` (an estimate in a dry run) the domain is planned only if its plan is in the
        cache, else every pair counts as reachable."""
        sch = p.schedule
        full = sch.model_copy(update={"adaptive": None})
        doc = self.planner.plan(full, p.cfg.settle) if plan else self.planner.cached(full, p.cfg.settle)
        if doc is None:
            allowed = np.ones((len(p.vd), len(p.ld)), bool)
        else:
            allowed = np.zeros((len(p.vd), len(p.ld)), bool)
            for v, l, _ in doc["steps"]:
                allowed[int(v), int(l)] = True
        return allowed, [x for x in sch.first_pass_pairs() if allowed[x]]

    def adaptive_record(self, p: Prepared) -> Path:
        """Where the study records the pairs an adaptive configuration measured (the passes are
        chosen from the images, so a later study with the same cache chooses them again)."""
        key = digest([self.grid.scene_key, p.cap_key, p.rect_key, p.schedule.model_dump(mode="json"),
                      round(float(p.cfg.settle), 6)])
        return self.cache_dir / "adaptive" / f"{key}.json"


    def pass_prepared(self, p: Prepared, ps, index: int) -> Prepared:
        """The measurement of one adaptive pass ``ps`` (its schedule keeps the domain's tables, so
        its indices are the domain's)."""
        plan = self.planner.plan(ps, p.cfg.settle)
        pp = Prepared(p.knob, p.cfg, p.label, ps, plan, p.vd, p.ld, p.cap_key, p.rect_key, p.exposure)
        bmax = _bracket_max(p.schedule.exposure)
        delay = self.grid.scene.vibration.capture_delay_s
        pp.pairs = [[int(v), int(l), float(w), since_key(self.grid.scene, w + delay, bmax)] for v, l, w in plan["steps"]]
        return pp


    @property
    def workers(self) -> int:
        import os

        return 1 if self.grid.opts.scheduler is None and (self.grid.opts.workers or os.cpu_count() or 1) <= 1 else \
            (self.grid.opts.workers or os.cpu_count() or 1)


    def run_adaptive(self, run, p: Prepared) -> None:
        from btfrig.scanning.adaptive import AdaptivePass, adaptive_passes, pass_schedule

        sch = p.schedule
        spec = sch.adaptive
        nv = len(p.vd)
        allowed, _ = self.adaptive_plan(p)
        plans: list[dict] = []

        def measure(index: int, pairs):
            pp = self.pass_prepared(p, pass_schedule(sch, pairs, index), index)
            plans.append(pp.plan)
            p.pairs.extend(pp.pairs)
            self.run_tasks(run, _measure, self.missing_tasks([pp]), f"adaptive pass {index}")
            got = {}
            for v, l, _, sk in pp.pairs:
                hit = self.cache.entries(self.grid.scene_key, p.cap_key, p.rect_key, p.vd[v]).get((dir_key(p.ld[l]), sk))
                if hit is not None:
                    got[(v, l)] = self.cache.load(hit[0])["images"][hit[1]]
            return got

        first = sch.first_pass_pairs()
        _, measured, passes = adaptive_passes(spec, p.vd, p.ld, first, measure, allowed=allowed)
        from btfrig.core.io import write_json_atomic

        rec = self.adaptive_record(p)
        rec.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(rec, {"passes": [[list(map(int, x)) for x in a.pairs] for a in passes if a.pairs]})
        p.passes = [{"images": len(a.pairs), "planned_s": pl["estimated_s"], "estimate_max": a.estimate_max,
                     "estimate_s": a.seconds.get("estimate", 0.0)} for a, pl in zip(passes, plans)]
        p.plan = {"estimated_s": sum(pl["estimated_s"] for pl in plans),
                  "steps": [s for pl in plans for s in pl["steps"]], "bracket": plans[0]["bracket"],
                  "unreachable": 0}
        p.views_present = list(range(nv))
        del AdaptivePass, measured


    # ------------------------------------------------------------------ settle on the devices
    def settle_setup(self, factor: float):
        """(plan, its first steps, their pairs, the emulated scan's folder, the same steps on the
        in-process rig) of the settle check at ``factor``."""
        from btfrig.acquisition.schedule import DirectionSet
        from btfrig.study.timing import scaled_settle

        base = self.grid.knobs.schedule_of(self.grid.knobs.base)
        views, lights = base.tables()
        vd, ld = direction_table(views), direction_table(lights)
        plan = self.planner.plan(base, factor)
        steps = plan["steps"][:self.grid.opts.settle_check_steps]
        pairs = sorted({(int(v), int(l)) for v, l, _ in steps})
        sch = base.model_copy(update={
            "name": f"{base.name}-settle-check"[:200],
            "views": DirectionSet(kind="list", directions=[tuple(x) for x in vd.tolist()]),
            "lights": DirectionSet(kind="list", directions=[tuple(x) for x in ld.tolist()]),
            "pairs": pairs, "specular": None, "adaptive": None})
        rig = scaled_settle(self.grid.job.rig, factor)
        folder_path = (self.cache_dir / "settle-check" /
                       f"settle-{factor:g}-{digest([self.grid.scene_key, pairs, rig.model_dump(mode='json')])}")
        bmax = _bracket_max(base.exposure)
        delay = self.grid.scene.vibration.capture_delay_s
        pp = Prepared("settle", Config(settle=factor, resolution_px=self.grid.knobs.base.resolution_px), "", sch,
                      plan, vd, ld, digest(base.exposure.model_dump(mode="json")),
                      digest({"res": self.grid.knobs.base.resolution_px, "refine": self.grid.knobs.base.refine, "calib": 0}),
                      base.exposure.model_dump(mode="json"))
        pp.pairs = [[int(v), int(l), float(w), since_key(self.grid.scene, w + delay, bmax)] for v, l, w in steps]
        return plan, steps, pairs, folder_path, pp

    def settle_check(self, run) -> list[dict]:
        """The settle rows on the emulated devices: the first steps of the job's planned night at
        every settle factor, captured through the drivers and emulators (time scale of the job),
        against the same steps on the in-process rig with the planned waits."""
        n = self.grid.opts.settle_check_steps
        if not n:
            return []
        from btfrig import processing
        from btfrig import scanning
        from btfrig.formats.btfzarr import open_btf
        from btfrig.sim.truth import truth_btf
        from btfrig.study.timing import scaled_settle

        base = self.grid.knobs.schedule_of(self.grid.knobs.base)
        views, lights = base.tables()
        vd, ld = direction_table(views), direction_table(lights)
        out = []
        delay = self.grid.scene.vibration.capture_delay_s
        for factor in self.grid.knobs.settles:
            plan, steps, pairs, folder_path, pp = self.settle_setup(factor)
            sch = pp.schedule
            rig = scaled_settle(self.grid.job.rig, factor)
            t0 = time.perf_counter()
            if not (folder_path / "btf.zarr").exists():
                import shutil

                shutil.rmtree(folder_path, ignore_errors=True)
                from btfrig.calibrating.source import CalibrationSource
                from btfrig.formats.scan import EXECUTOR_UNSET, ExecutorSpec

                splan = scanning.plan_schedule(rig, sch, self.grid.job.timing, budget_s=self.grid.opts.plan_budget_s)
                executor = ExecutorSpec(**{**EXECUTOR_UNSET, "retries": 2, "backoff_s": 0.2},
                                        time_scale=self.grid.job.executor.time_scale)
                # against the simulator's truth: the study compares what the settle time costs
                spec = scanning.ScanSpec(schedule=sch, rig=rig, scene=self.grid.scene, executor=executor)
                folder = scanning.create_scan(folder_path, spec.with_calibration(CalibrationSource.oracle(self.grid.scene)),
                                              splan, what="settle check")
                scanning.scan(folder, progress=self.grid.opts.progress)
                processing.rectify(folder, progress=False)
                for sub in ("raw", "hdr"):
                    shutil.rmtree(folder_path / sub, ignore_errors=True)
            from btfrig.formats.scan import ScanFolder

            folder = ScanFolder(folder_path)
            emu = open_btf(folder.btf_path, allow_sparse=True)
            to_hdr = emulated_to_hdr(emu.reflectance, self.grid.scene, ld)
            from btfrig.study.measure import _blurred_fractions_all

            blurred_emu = _blurred_fractions_all(folder)
            from btfrig.study.measure import capture_records

            planned_wait = {(int(v), int(l)): float(w) for v, l, w in steps}
            first = [(k, r) for k, r in capture_records(folder).items() if k[2] == 0 and r.get("since_move_s") is not None]
            overhead = [float(r["since_move_s"]) - planned_wait.get(k[:2], 0.0) for k, r in first]
            self.run_tasks(run, _measure, self.missing_tasks([pp]), f"settle x {factor:g} in-process")
            errs_emu, errs_inp, blur_inp = [], [], []
            by_view: dict[int, list] = {}
            for v, l, _, sk in pp.pairs:
                by_view.setdefault(v, []).append((l, sk))
            for v, items in by_view.items():
                ls = [l for l, _ in items]
                truth = truth_btf(self.grid.scene, [views[v]], [lights[l] for l in ls], self.grid.knobs.base.resolution_px)[0]
                entries = self.cache.entries(self.grid.scene_key, pp.cap_key, pp.rect_key, vd[v])
                for j, (l, sk) in enumerate(items):
                    if emu.measured is None or emu.measured[v, l]:
                        errs_emu.append(mae(truth[j], np.asarray(emu.btf[v, l], np.float32) * to_hdr[l],
                                            self.grid.white))
                    hit = entries.get((dir_key(ld[l]), sk))
                    if hit is not None:
                        arr = self.cache.load(hit[0])
                        errs_inp.append(mae(truth[j], arr["images"][hit[1]], self.grid.white))
                        blur_inp.append(float(arr["blurred"][hit[1]]))
            out.append({"settle": factor, "steps": len(steps), "seconds": round(time.perf_counter() - t0, 2),
                        "emulated": {"mae": float(np.mean(errs_emu)) if errs_emu else None,
                                     "blurred": float(np.mean(list(blurred_emu.values()))) if blurred_emu else 0.0,
                                     "images": len(errs_emu),
                                     "overhead_s": float(np.median(overhead)) if overhead else None},
                        "capture_delay_s": delay,
                        "in_process": {"mae": float(np.mean(errs_inp)) if errs_inp else None,
                                       "blurred": float(np.mean(blur_inp)) if blur_inp else 0.0,
                                       "images": len(errs_inp)}})
        return out




def emulated_to_hdr(reflectance: bool, scene, light_dirs: np.ndarray) -> np.ndarray:
    """Per light (float32) the factor that takes the settle check's emulated cube to the study's
    scale, the simulator's HDR units in which the truth and the in-process images are: a scan
    rectified with the oracle calibration's radiometry holds reflectance, the HDR value divided by
    the perfect diffuse white lit from the zenith and by cos theta_i (the scale of
    ``truth/btf.zarr``), so it is multiplied back; a cube in HDR units is kept (factor 1). Compared
    on different scales, the two columns of the settle check differed by a factor of the white
    (Delta E 30 against 2.5 on the demo job)."""
    ld = np.asarray(light_dirs, float)
    if not reflectance:
        return np.ones(len(ld), np.float32)
    from btfrig.study.evaluate import perfect_white

    return (perfect_white(scene) * np.cos(np.radians(ld[:, 0]))).astype(np.float32)


def split_tasks(tasks: list[dict], n: int) -> list[dict]:
    """The measurement tasks cut into about ``n`` (where they hold enough scan folders), so that the
    workers stay busy to the end. A scan folder stays whole: its images are registered together,
    joint state by joint state, as in a scan (a dark image is registered with its state's
    others); a light in two parts of a view is rendered in each."""
    if len(tasks) >= n or not tasks:
        return tasks
    per_view = -(-n // len(tasks))
    out = []
    for t in tasks:
        k = min(per_view, len(t["folders"]))
        out += [{**t, "folders": t["folders"][j::k]} for j in range(k)]
    return out


def mae(truth: np.ndarray, est: np.ndarray, white: float) -> float:
    from btfrig.models.metrics import linear_rgb_to_lab

    d = linear_rgb_to_lab(truth, white) - linear_rgb_to_lab(est, white)
    return float(np.sqrt(np.sum(d * d, axis=-1)).mean())


def _measure(task: dict) -> dict:
    from btfrig.study.measure import measure_view

    return measure_view(task)


def _truth(task: dict) -> dict:
    from btfrig.study.measure import truth_view

    return truth_view(task)
