"""Planning and running a scan on a dome rig (fixed cameras and flashes, :mod:`rig.dome`).

Nothing moves, so the order of the steps does not cost motion; what it costs is the flashes and
the cameras' exposure setting. A *shot* fires one flash while every camera with a step for that
flash exposes (all at once): the images of one flash and one exposure time come from one shot.

Time model of a sequence of shots (flash f, exposure time t): before a shot whose t differs from
the cameras' setting, ``exposure_change_s``; a flash fires no earlier than ``flash_recycle_s``
after it last fired (the wait is counted as ``flash_wait_s``); the shot itself takes t, the
cameras' readout (``readout_s``, in parallel) and the host's fetching, decoding and writing of
every frame (``transfer_s + io_s`` each) plus the trigger (``light_s``).

Plan. The flashes are taken in groups of G: for each exposure t of the bracket, every flash of the
group fires once (so a flash fires again only after the G - 1 other shots of its group, which hides
its recycle time when the group is large enough); when the group's last exposure is done, its
images are merged and journaled. Small groups keep little work at risk (a fault or a power cut
loses at most the group in progress) but change the exposure more often and wait for recycling
flashes; large groups the opposite. The planner evaluates every G up to ``max_group_flashes``
with the time model and takes the smallest G within 1 % of the fastest. Naive order: one flash at
a time through its whole bracket (G = 1). Lower bound: every shot's own time plus one exposure
change per distinct exposure time (no waits), whatever the order.

Run (:func:`run_dome`): a flash group is one step of the capture engine's plan
(:func:`btfrig.acquisition.engine.run_plan`) that takes several images (:class:`DomeGroups`): its
shots in the planned order, raw frames written as they come (``raw/``), then per image the HDR
merge, the EXR and the journal record exactly as for any rig
(:func:`acquisition.executor.finish_step`). A fault makes the rig safe (flashes off), waits,
reconnects and repeats the group's pending images from the first shot; a resumed scan skips the
journaled ones (a group half journaled shoots only for the rest).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from btfrig.acquisition.engine import CapturePlan, PlanStep, StepContext, run_plan
from btfrig.acquisition.executor import ScanJournal, ScanLog, ScanSummary, describe, finish_step, frame_record
from btfrig.acquisition.hdr import Exposure, NoiseModel
from btfrig.acquisition.planner import CaptureTiming, Plan, PlannedStep, hms
from btfrig.acquisition.schedule import Step
from btfrig.rig.camera import decode_raw, demosaic_linear, saturated_mask

from btfrig.formats.scan import ScanFolder, ScanFolderError

WITHIN = 1.01      # the smallest group within 1 % of the fastest


@dataclass
class DomePlan(Plan):
    """What :func:`plan_dome` decides: a :class:`acquisition.planner.Plan` (``order`` is the order
    the steps complete in) plus the flash groups, the bracket and the time of every group size."""

    groups: list[list[int]] = field(default_factory=list)
    bracket_s: list[float] = field(default_factory=list)
    group_times: dict[int, float] = field(default_factory=dict)
    # raw images the shots take: one per physical camera per shot (a kaleidoscope's views share one)
    raw_images: int = 0

    @property
    def shots(self) -> int:
        return sum(len(g) for g in self.groups) * len(self.bracket_s)

    def __str__(self) -> str:
        d = self.summary()
        b = d["breakdown"]
        lines = [f"dome plan of {d['steps']} steps in {d['dome']['shots']} shots (flash groups of "
                 f"{d['dome']['group_flashes']}): {hms(d['estimated_s'])} estimated (exposure changes "
                 f"{hms(b.get('exposure_change_s', 0))}, flash waits {hms(b.get('flash_wait_s', 0))}, exposure "
                 f"{hms(b.get('exposure_s', 0))}, io {hms(b.get('io_s', 0))})",
                 f"  one flash at a time {hms(d['naive_estimated_s'])}, lower bound {hms(d['lower_bound_s'])}"]
        if d["unreachable"]:
            lines.append(f"  {len(d['unreachable'])} unreachable steps, e.g. step {d['unreachable'][0]['step']}: "
                         f"{d['unreachable'][0]['reason']}")
        return "\n".join(lines)

    def summary(self) -> dict:
        return {**super().summary(),
                "dome": {"shots": self.shots, "raw_images": self.raw_images,
                         "group_flashes": max((len(g) for g in self.groups), default=0),
                         "groups": self.groups, "bracket_s": self.bracket_s,
                         "estimated_s_by_group_size": {str(k): round(v, 1) for k, v in self.group_times.items()}}}


def shot_sequence(groups: list[list[int]], bracket_s: list[float]) -> list[tuple[int, float]]:
    """(flash, exposure) of every shot: group by group, for each exposure every flash of the group."""
    return [(f, t) for g in groups for t in bracket_s for f in g]


def sequence_time(shots: list[tuple[int, float]], cameras_per_flash: dict[int, int], timing: CaptureTiming,
                  recycle_s: float, change_s: float) -> dict:
    """The time model (module docstring) of a shot sequence: seconds by kind."""
    t = 0.0
    last: dict[int, float] = {}
    cur = None
    tot = {"exposure_change_s": 0.0, "flash_wait_s": 0.0, "exposure_s": 0.0, "io_s": 0.0}
    for f, e in shots:
        if e != cur:
            t += change_s
            tot["exposure_change_s"] += change_s
            cur = e
        start = max(t, last.get(f, -float("inf")) + recycle_s)
        tot["flash_wait_s"] += start - t
        last[f] = start
        io = timing.trigger_s + timing.readout_s + timing.light_s + (timing.transfer_s + timing.io_s) * cameras_per_flash[f]
        tot["exposure_s"] += e
        tot["io_s"] += io
        t = start + e + io
    return tot


def _groups(flashes: list[int], size: int) -> list[list[int]]:
    return [flashes[i:i + size] for i in range(0, len(flashes), size)]


def solve_steps(kin, steps: list[Step]) -> tuple[list[tuple[Step, object]], list[dict]]:
    """Each step's :class:`rig.dome.DomePose` and the unreachable steps with their reasons."""
    from btfrig.rig.errors import UnreachableError

    solved, bad = [], []
    for s in steps:
        try:
            solved.append((s, kin.inverse(s.view, s.light)))
        except UnreachableError as exc:
            bad.append({"step": s.index, "view_index": s.view_index, "light_index": s.light_index,
                        "view": [s.view.theta_deg, s.view.phi_deg], "light": [s.light.theta_deg, s.light.phi_deg],
                        "reason": exc.reason})
    return solved, bad


def plan_dome(kin, steps: list[Step], bracket_s: list[float], timing: CaptureTiming = CaptureTiming()) -> DomePlan:
    """Plan ``steps`` on a dome (:class:`rig.dome.DomeKinematics`) for a fixed exposure bracket."""
    t0 = time.perf_counter()
    dome = kin.dome
    solved, bad = solve_steps(kin, steps)
    by_flash: dict[int, list] = {}
    for s, pose in solved:
        by_flash.setdefault(pose.flash, []).append((s, pose))
    flashes = sorted(by_flash)                       # ring by ring, by azimuth: controller order
    # the images a shot takes: one per physical camera (a kaleidoscope's views share one image)
    phys = getattr(kin, "physical", None)
    cams = {f: len({p.camera if phys is None else phys[p.camera] for _, p in by_flash[f]}) for f in flashes}
    bracket = list(bracket_s)

    def cost(g: int) -> dict:
        return sequence_time(shot_sequence(_groups(flashes, g), bracket), cams, timing,
                             dome.flash_recycle_s, dome.exposure_change_s)

    times = {g: sum(cost(g).values()) for g in range(1, min(dome.max_group_flashes, max(len(flashes), 1)) + 1)}
    best = min(times.values()) if times else 0.0
    size = min((g for g, v in times.items() if v <= best * WITHIN), default=1)
    groups = _groups(flashes, size)
    tot = cost(size) if flashes else {}
    naive = cost(1) if flashes else {}
    order = [PlannedStep(s, {"camera": float(p.camera), "flash": float(p.flash)}, 0.0, 0.0)
             for g in groups for f in g for s, p in sorted(by_flash[f], key=lambda sp: sp[0].index)]
    n_shots = len(flashes) * len(bracket)
    own = sum(e + timing.trigger_s + timing.readout_s + timing.light_s + (timing.transfer_s + timing.io_s) * cams[f]
              for f in flashes for e in bracket)
    lower = own + len(set(bracket)) * dome.exposure_change_s if n_shots else 0.0
    plan = DomePlan(order=order, groups=groups, bracket_s=bracket, unreachable=bad, estimated_s=sum(tot.values()),
                    breakdown=tot, naive_estimated_s=sum(naive.values()), naive_breakdown=naive,
                    lower_bound_s=lower, group_times=times, raw_images=sum(cams.values()) * len(bracket))
    plan.planning_s = time.perf_counter() - t0
    return plan


@dataclass
class DomeGroups:
    """The :class:`~btfrig.acquisition.engine.StepCapture` of a dome scan: a plan step is a flash
    group, its keys the step indices of its images (``steps``: index -> schedule step, ``pose``:
    index -> :class:`rig.dome.DomePose`). A group's merges follow its shots (no overlap: the next
    group's first shot would wait for them anyway on the host's one camera link)."""

    folder: ScanFolder
    steps: dict[int, Step]
    pose: dict
    bracket_s: list[float]
    noise: NoiseModel | None = None
    overlap: bool = False
    # camera index -> the physical camera that takes its image (a kaleidoscope's views: the leaf's
    # real camera); None: every camera its own
    physical: list[int] | None = None
    # camera index -> (regions of the physical camera's one image, the view's index in them): a
    # kaleidoscope's view, cut out of the one image after the HDR merge
    views: dict = field(default_factory=dict)

    def _phys(self, camera: int) -> int:
        return camera if self.physical is None else self.physical[camera]

    def expose(self, rig, step: PlanStep, pending: tuple, ctx: StepContext) -> dict:
        """The shots of one flash group (for each exposure, each flash once, every camera with a
        pending image for it); the raw frames are on disk when it returns."""
        todo = [self.steps[k] for k in pending]
        t_start = time.time()
        flashes: dict[int, list[Step]] = {}
        for s in todo:
            flashes.setdefault(self.pose[s.index].flash, []).append(s)
        paths: dict[int, list[Path]] = {s.index: [] for s in todo}
        records: dict[int, list] = {s.index: [] for s in todo}     # what each camera said of each frame
        ctx.wait_camera()
        for k, t in enumerate(self.bracket_s):
            rig.set_exposure(t)
            for f, group in flashes.items():
                # one raw file per physical camera: a kaleidoscope's one image, named after the
                # first of its pending views (a resumed group's is another name: a journaled
                # image's file is never written again)
                shot: dict[int, Path] = {}
                for s in sorted(group, key=lambda s: s.index):
                    shot.setdefault(self._phys(self.pose[s.index].camera),
                                    self.folder.raw_path(s.view_index, s.light_index, k))
                frames = rig.fire(f, shot)
                for s in group:
                    cam = self._phys(self.pose[s.index].camera)
                    paths[s.index].append(shot[cam])
                    records[s.index].append(frame_record(frames[cam]) if cam in frames else None)
        actual = {}
        for s in todo:
            p = self.pose[s.index]
            v_act, l_act = rig.directions(p.camera, p.flash)
            actual[s.index] = {"view_actual": [v_act.theta_deg, v_act.phi_deg],
                               "light_actual": [l_act.theta_deg, l_act.phi_deg], "led": [int(p.led.arc), int(p.led.index)]}
        return {"steps": todo, "paths": paths, "actual": actual, "records": records, "t_start": t_start,
                "t_exposed": time.time()}

    def finish(self, front: dict, camera_free) -> list[dict]:
        """Every pending image's merge and journal record, in key order."""
        if camera_free is not None:
            camera_free.set()
        out = []
        decoded: dict[tuple, list] = {}         # the frames of a shot's one image, decoded once for its views
        for s in front["steps"]:
            p = self.pose[s.index]
            recs = front.get("records", {}).get(s.index) or [None] * len(self.bracket_s)
            key = tuple(front["paths"][s.index])
            if key not in decoded:
                exposures = []
                for path, t, rec in zip(front["paths"][s.index], self.bracket_s, recs):
                    t = rec["exposure_s"] if rec else t          # the camera's own exposure where it reports one
                    fr = decode_raw(path, t)
                    exposures.append(Exposure(demosaic_linear(fr), saturated_mask(fr), t))
                decoded[key] = exposures
            # what executor.expose_step hands over for one step; the journal's axes: the camera is the
            # only "joint" (it fixes the pose), the flash is the LED
            one = {"step": s, "axes": {"camera": float(p.camera)}, "actual": front["actual"][s.index],
                   "files": front["paths"][s.index], "pending": [], "notes": [], "exposures": decoded[key],
                   "frame_records": recs, "t_start": front["t_start"], "t_exposed": front["t_exposed"]}
            if p.camera in self.views:
                kimage, k = self.views[p.camera]
                one["extract"] = lambda rad, valid, kimage=kimage, k=k: _proper(kimage.proper_view(k, rad, valid))
            out.append(finish_step(self.folder, one, self.noise))
        return out


def _proper(pv) -> tuple:
    return pv.image, pv.valid


def kaleidoscope_views(kin, folder: ScanFolder) -> dict:
    """Camera index -> (regions of its kaleidoscope's one image, the view's index in them) for every
    camera of a kaleidoscope leaf of the dome ``kin``, the regions for the scan's camera model (its
    pixels' rays through the lens, its resolution: the image the HDR merge gives); {} without a
    kaleidoscope."""
    if not getattr(kin, "kaleidoscopes", None):
        return {}
    man = folder.manifest()
    if man.camera_model is None:
        raise ScanFolderError(f"{folder.manifest_path}: the rig's views are a kaleidoscope's, cut out of one image by "
                              "regions that need the camera model: the scan has none (calibrate the camera)")
    from btfrig.calibration.camera import CameraModel
    from btfrig.rig.kaleidoscope import leaf_regions

    import numpy as np

    model = CameraModel.from_dict(man.camera_model.as_json())
    W, H = model.resolution
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = model.unproject(np.stack([u, v], axis=-1), normalize=False)         # through the lens
    regions = {name: leaf_regions(d, model.K, (W, H), rays) for name, d in kin.kaleidoscopes.items()}
    return {c: (regions[leaf], k) for c, (leaf, k) in enumerate(kin.camera_leaf) if leaf in regions}


def dome_plan(rig, folder: ScanFolder, steps: list[Step], groups: list[list[int]], bracket_s: list[float],
              noise: NoiseModel | None = None) -> CapturePlan:
    """The capture plan of a dome scan: one step per flash group of ``groups`` (flash indices),
    its images the ``steps`` those flashes light (:class:`~btfrig.formats.scan.ScanFolderError`
    when a step has no camera or flash, or the groups leave a step out)."""
    solved, bad = solve_steps(rig.kin, steps)
    if bad:
        raise ScanFolderError(f"{folder.manifest_path}: {len(bad)} steps have no camera or flash on this dome, "
                              f"e.g. step {bad[0]['step']}: {bad[0]['reason']}")
    pose = {s.index: p for s, p in solved}
    by_flash: dict[int, list[Step]] = {}
    for s, p in solved:
        by_flash.setdefault(p.flash, []).append(s)
    batches = [[s for f in g for s in by_flash.get(f, [])] for g in groups]
    missing = {s.index for s in steps} - {s.index for b in batches for s in b}
    if missing:
        raise ScanFolderError(f"{folder.manifest_path}: the plan's flash groups leave out {len(missing)} steps "
                              f"(e.g. step {min(missing)})")
    n = len(bracket_s)
    plan_steps = [PlanStep(tuple(s.index for s in b), n * len(b), list(g),
                           f"flash group {list(g)} ({describe(b[0])} and {len(b) - 1} more)" if len(b) > 1 else describe(b[0]))
                  for g, b in zip(groups, batches) if b]
    views = kaleidoscope_views(rig.kin, folder)
    return CapturePlan(plan_steps, DomeGroups(folder, {s.index: s for s in steps}, pose, list(bracket_s), noise,
                                              physical=getattr(rig.kin, "physical", None), views=views))


def run_dome(rig, folder: ScanFolder, steps: list[Step], groups: list[list[int]], bracket_s: list[float],
             on_step: Callable[[Step, dict | None], None] | None = None, retries: int = 0,
             backoff_s: float = 1.0, min_free_mb: float = 0.0, sleep: Callable[[float], None] = time.sleep,
             noise: NoiseModel | None = None) -> ScanSummary:
    """Capture every step of ``folder`` not already complete on a :class:`rig.dome.DomeRig`,
    flash group by flash group (see the module docstring), on the capture engine (retries, disk
    checks, Ctrl-C, resume: :func:`btfrig.acquisition.engine.run_plan`)."""
    plan = dome_plan(rig, folder, steps, groups, bracket_s, noise)
    by_index = {s.index: s for s in steps}
    on_record = (lambda key, rec: on_step(by_index[key], rec)) if on_step else None
    summary = run_plan(rig, ScanJournal(folder, len(bracket_s)), plan, on_record=on_record, retries=retries,
                       backoff_s=backoff_s, min_free_mb=min_free_mb, sleep=sleep)
    log_dome_end(rig, ScanLog(folder.log_path))
    return summary


def log_dome_end(rig, log: ScanLog) -> None:
    """The dome's counts at the end of a run (shots, frames, exposure changes, recycle waits)."""
    log("dome_end", shots=rig.stats["shots"], frames=rig.stats["frames"],
        exposure_changes=rig.stats["exposure_changes"], recycle_wait_s=round(rig.stats["recycle_wait_s"], 3))
