"""Measuring images for a trade-off study on the simulated rig, with a cache.

Every image a configuration needs is measured on the path a night takes: the in-process
simulated rig (render, sensor, DNG, rawpy decode), the executor's own step
(:func:`btfrig.acquisition.executor.capture_step`: light, bracket, HDR merge, EXR) into a scan
folder, and rectification of that folder (:func:`btfrig.rectify.scan.rectify_scan`: AprilTag
registration per joint state, warp to the texel grid). What repeats is done once:

* one task per view: the view's geometry is rendered once, each light's radiance once, and every
  bracket (and every settle variant) a configuration needs is exposed from it into a scan folder
  of its own;
* the captures are one plan for the capture engine (:func:`btfrig.acquisition.engine.run_plan`,
  :class:`ViewSteps`) in the light-major order, through the rig session;
* the rectified images are cached on disk per (scene, bracket, rectification, view, light, time
  since the move), so a configuration that needs an image another one measured reads it.

The time from a move's end to the exposure (``vibration_blur``) is what the rig would have waited:
the planned settle of the step (the planner's, on the job's rig with its settle times scaled)
plus the scene's ``capture_delay_s`` (:meth:`btfrig.sim.rig.SimulatedRig.wait_after_move`).
Images exposed when the camera has settled share one cache entry whatever the wait.

Tasks are plain dicts in, small dicts out (they run in worker processes); the images go through
the cache directory.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from btfrig.core.checked import read_npz
from btfrig.core.io import atomic_path, open_regular, read_json_object, write_json_atomic
from btfrig.core.lock import pid_alive
from btfrig.core.limits import MAX_DOCUMENT_BYTES

#: Bytes of one cached array of the study (a batch of rendered or rectified images, a truth image).
MAX_STUDY_ARRAY_BYTES = 4 << 30

SETTLED = "settled"

# One simulated rig (its renderer, rasteriser and GL worker) and one truth renderer per scene
# and worker process, reused by every task of the study that runs there.
_RIGS: dict[str, object] = {}
_TRUTH: dict[str, tuple] = {}


def digest(doc) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def dir_key(d) -> str:
    return f"{float(d[0]):.6f}_{float(d[1]) % 360.0:.6f}"


def since_key(scene, since: float | None, bracket_max_s: float) -> str:
    """Cache key of the wait before an exposure: ``settled`` when no exposure of the bracket can
    be blurred (no ``vibration_blur``, or the camera has stopped ringing), else the wait in ms."""
    if since is None or not scene.has("vibration_blur"):
        return SETTLED
    from btfrig.sim.effects import vibration_kernel

    if vibration_kernel(scene.vibration, since, max(bracket_max_s, 1e-4)) is None and since >= 0:
        # the kernel decays with time: settled at the start means settled for every exposure
        return SETTLED
    return f"{1000.0 * since:.0f}ms"


def scratch_root() -> Path:
    """Where scan folders live while they are measured: RAM (/dev/shm) when it has room (their
    raw frames are deleted once rectified), else the system's temporary directory."""
    shm = Path("/dev/shm")
    try:
        if shm.is_dir() and shutil.disk_usage(shm).free > 2e9 and os.access(shm, os.W_OK):
            return shm
    except OSError:
        pass
    return Path(tempfile.gettempdir())


#: Scratch scan folders of a measuring task: ``<scratch_root>/btfrig-tradeoff-<pid>-<random>``; a task
#: removes its own when it ends, however it ends short of a kill, and :func:`sweep_scratch` removes
#: what a killed process left (raw frames in RAM, when the scratch root is /dev/shm).
SCRATCH_PREFIX = "btfrig-tradeoff-"

#: A temporary cache file (``.<name>.tmp-<pid>``, :func:`btfrig.core.io.atomic_path`) older than this
#: was left by a killed writer (a batch is written in seconds): :func:`sweep_cache` removes it.
STALE_TMP_S = 3600.0


def sweep_scratch(root: Path | None = None) -> list[Path]:
    """Remove the scratch folders of measuring processes of this machine that no longer run (a
    study killed with SIGKILL, or its worker): their scan folders were only ever scratch. Folders of
    a live process, and anything not named as a scratch folder, are left. Returns what was removed."""
    root = scratch_root() if root is None else Path(root)
    removed = []
    try:
        names = os.listdir(root)
    except OSError:
        return removed
    for name in names:
        if not name.startswith(SCRATCH_PREFIX):
            continue
        pid = name[len(SCRATCH_PREFIX):].split("-", 1)[0]
        if not pid.isdigit() or pid_alive(int(pid)):
            continue
        p = root / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def sweep_cache(root: Path, now: float | None = None) -> list[Path]:
    """Remove the temporary files a killed writer left in a study cache (``.*.tmp-*`` older than
    :data:`STALE_TMP_S`; a writer of another machine sharing the folder is never that slow), without
    following links. Returns what was removed."""
    now = time.time() if now is None else now
    removed = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in filenames:
            if not (name.startswith(".") and ".tmp-" in name):
                continue
            p = Path(dirpath) / name
            try:
                st = p.lstat()
            except OSError:
                continue
            if now - st.st_mtime > STALE_TMP_S:
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed


class ImageCache:
    """Rectified images on disk: ``root/<scene>/<bracket>/<rectify>/<view>/<batch>.npz``.

    Each batch file holds the images of one measurement task for one view: ``lights`` (n, 2),
    ``since`` (n,) keys, ``images`` (n, H, W, 3) float32, ``valid`` (n, H, W), ``reg_px`` (n,)
    registration error against the truth (camera px, RMS over the sample), ``dir_err_deg``
    (n,) the registered view direction's error, ``blurred`` (n,) fraction of the bracket's frames
    blurred, ``exposure_sum_s`` and ``frames`` (n,) the bracket actually taken, and the
    measurement seconds per image (``capture_s``, ``rectify_s``).
    """

    FIELDS = ("images", "valid", "reg_px", "dir_err_deg", "blurred", "exposure_sum_s", "frames",
              "capture_s", "rectify_s")

    def __init__(self, root: Path):
        self.root = Path(root)
        self._mem: dict[Path, dict] = {}

    def folder(self, scene_key: str, cap_key: str, rect_key: str, view) -> Path:
        return self.root / scene_key / cap_key / rect_key / dir_key(view)

    def entries(self, scene_key: str, cap_key: str, rect_key: str, view) -> dict[tuple[str, str], tuple[Path, int]]:
        """{(light key, since key): (batch file, row)} of what is cached for one view."""
        d = self.folder(scene_key, cap_key, rect_key, view)
        out = {}
        if d.is_dir():
            for f in sorted(d.glob("*.npz")):
                meta = self._index(f)
                if meta is None:
                    continue
                for i, (lk, sk) in enumerate(meta):
                    out[(lk, sk)] = (f, i)
        return out

    def _index(self, f: Path):
        idx = f.with_suffix(".json")
        try:
            return [tuple(x) for x in read_json_object(idx, MAX_DOCUMENT_BYTES)["keys"]]
        except (OSError, ValueError, KeyError):
            return None                   # a batch whose index was not written: ignored (re-measured)

    def load(self, f: Path) -> dict:
        if f not in self._mem:
            # the cache lives in the study folder, which may come from elsewhere (--resume):
            # read as any outside .npz (no link followed, sizes checked before allocation)
            with open_regular(f) as fh:
                self._mem[f] = read_npz(fh, f, MAX_STUDY_ARRAY_BYTES)
            if len(self._mem) > 64:
                self._mem.pop(next(iter(self._mem)))
        return self._mem[f]

    @staticmethod
    def store(folder: Path, keys: list[tuple[str, str]], arrays: dict) -> Path:
        """Write one batch (the npz, then its index: a batch without an index does not exist)."""
        folder.mkdir(parents=True, exist_ok=True)
        name = digest([keys, time.time_ns(), os.getpid()])
        f = folder / f"{name}.npz"
        with atomic_path(f) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        write_json_atomic(f.with_suffix(".json"), {"keys": [list(k) for k in keys]}, indent=None)
        return f


def _registration(folder, btf_path: Path, scene) -> tuple[dict, float]:
    """Per image (view, light) the registration error against the truth (camera px) and the
    view direction error (deg) of the joint state's registration."""
    from btfrig.formats.btfzarr import open_store
    from btfrig.processing.accuracy import load_truth, registration_errors
    from btfrig.sim.truth import write_truth

    from btfrig.runtime import scan_manifest

    views, lights = scan_manifest(folder).schedule.tables()
    write_truth(folder.root, scene, views, lights, 4, with_btf=False)
    errs = {(e["view_index"], e["light_index"]): e["rms_px"] for e in registration_errors(folder, btf_path)}
    root = open_store(btf_path)
    measured_dir = np.asarray(root["view_dirs_measured"][...], float)
    true = load_truth(folder)["image_poses"]
    dir_err = float("nan")
    if true and np.all(np.isfinite(measured_dir[0])):
        from btfrig.core.directions import angle_between, dirs_to_vectors

        tv = np.asarray(true[0]["true_view"], float)
        dir_err = angle_between(dirs_to_vectors(measured_dir[0]), dirs_to_vectors(tv))
    return errs, dir_err


class ViewSteps:
    """The :class:`~btfrig.acquisition.engine.StepCapture` of a study task's captures: a step's
    ``what`` is (folder index, schedule step, wait after the move or None); ``folders`` are
    (scan folder, bracket, noise model) by index. The in-process rig is told how long the rig it
    stands for would have waited (:meth:`btfrig.sim.rig.SimulatedRig.wait_after_move`), then the
    executor's step runs into that folder; ``started`` has when each step began."""

    overlap = False

    def __init__(self, folders: list):
        self.folders = folders
        self.started: dict = {}

    def expose(self, rig, step, pending, ctx):
        from btfrig.acquisition.executor import expose_step

        fi, s, wait = step.what
        folder, bracket, _ = self.folders[fi]
        self.started[pending[0]] = time.perf_counter()
        rig.move_to(s.view, s.light)
        if wait is not None:
            rig.wait_after_move(float(wait))
        return fi, expose_step(rig, folder, s, bracket, None, ctx.wait_camera)

    def finish(self, front, camera_free) -> list[dict]:
        from btfrig.acquisition.executor import finish_step

        fi, one = front
        folder, _, noise = self.folders[fi]
        rec = finish_step(folder, one, noise, camera_free)
        return [{**rec, "step": (fi, rec["step"])}]


def measure_view(task: dict) -> dict:
    """One view's images for every bracket and wait a study needs (see the module docstring).

    ``task``: ``scene`` (dict), ``scene_key``, ``view`` [theta, phi], ``cache`` (root), ``folders``:
    list of {``cap_key``, ``exposure`` (ExposureSpec dict), ``items``: [[theta, phi, wait s or None,
    since key], ...] (distinct lights), ``rectify``: [{``rect_key``, ``resolution_px``, ``refine``,
    ``camera`` (CameraModel dict or None)}]}. Returns timings and counts."""
    from btfrig.acquisition.engine import CapturePlan, PlanStep, run_plan
    from btfrig.acquisition.executor import ScanFolderSet, n_frames
    from btfrig.acquisition.hdr import NoiseModel
    from btfrig.acquisition.schedule import DirectionSet, ExposureSpec, OutputSpec, Schedule
    from btfrig.calibrating.source import CalibrationSource
    from btfrig.calibration.camera import CameraModel
    from btfrig.core.config import validate_config
    from btfrig.core.directions import Direction
    from btfrig.rectify.scan import RectifyOptions, rectify_scan
    from btfrig.rig.session import opened, rig_session
    from btfrig.scanning.create import ScanSpec, create_scan
    from btfrig.sim.rig import SimulatedRig
    from btfrig.sim.scene import Scene

    t_all, cpu0 = time.perf_counter(), time.process_time()
    scene = Scene.model_validate(task["scene"])
    oracle = CalibrationSource.oracle(scene)       # the study measures against the simulator's truth
    view = Direction(float(task["view"][0]), float(task["view"][1]))
    cache = ImageCache(Path(task["cache"]))
    work = Path(tempfile.mkdtemp(prefix=f"{SCRATCH_PREFIX}{os.getpid()}-", dir=scratch_root()))
    out = {"images": 0, "frames": 0, "steps": 0, "capture_s": 0.0, "rectify_s": 0.0, "rectified": 0,
           "rectify_calls": 0, "renders": 0}
    try:
        rig = _RIGS.get(task["scene_key"])
        if rig is None:
            rig = _RIGS[task["scene_key"]] = SimulatedRig(scene)
        with rig_session(lambda: opened(rig)):       # connected, homed; made safe however it ends
            rendered = dict(rig.render_stats)
            folders = []
            for fi, f in enumerate(task["folders"]):
                exposure = validate_config(f["exposure"], ExposureSpec)
                sch = Schedule(name=f"tradeoff-{fi}", views=DirectionSet(kind="list", directions=[tuple(task["view"])]),
                               lights=DirectionSet(kind="list", directions=[(it[0], it[1]) for it in f["items"]]),
                               exposure=exposure, output=OutputSpec(resolution_px=16, dtype="float32"))
                folder = create_scan(work / f"f{fi}", ScanSpec(schedule=sch, scene=scene).with_calibration(oracle))
                man = folder.manifest()
                nm = man.noise_model
                noise = NoiseModel(nm.full_well_e, nm.read_noise_e) if nm is not None else None
                steps = sch.steps()
                folders.append((folder, f, steps, exposure.bracket(), noise, {}))
            # lights in one order for every folder: each light's radiance is rendered once
            by_light: dict[tuple, list] = {}
            for fi, (folder, f, steps, bracket, noise, times) in enumerate(folders):
                for si, it in enumerate(f["items"]):
                    by_light.setdefault((round(it[0], 9), round(it[1], 9)), []).append((fi, si))
            order = []
            for lk in sorted(by_light):
                out["renders"] += 1
                order += by_light[lk]
            capture = ViewSteps([(fo, br, no) for fo, _, _, br, no, _ in folders])
            plan = CapturePlan([PlanStep(((fi, si),), n_frames(folders[fi][3]), (fi, folders[fi][2][si],
                                          folders[fi][1]["items"][si][2]), f"folder {fi} step {si}")
                                for fi, si in order], capture)

            def journaled(key, rec) -> None:
                fi, si = key
                folders[fi][5][si] = time.perf_counter() - capture.started[key]
                out["frames"] += len(rec["exposures_s"])
                out["steps"] += 1

            run_plan(rig, ScanFolderSet([f[0] for f in folders], work), plan, on_record=journaled, overlap=False)
        out.update({k: v - rendered[k] for k, v in rig.render_stats.items()})

        for folder, f, steps, bracket, noise, times in folders:
            out["capture_s"] += sum(times.values())
            man = folder.manifest()
            recs = {r.light_index: r for r in folder.read_journal().records.values()}
            blurred = _blurred_fractions(folder)
            for r in f["rectify"]:
                camera = CameraModel.from_dict(r["camera"] or man.camera_model.as_json())
                btf_path = work / f"{folder.root.name}-{r['rect_key']}.zarr"
                t0 = time.perf_counter()
                refine = bool(r.get("refine", True))
                options = RectifyOptions(refine_edges=refine, refine_images=refine)
                # one process: the study runs one task per core already
                summary = rectify_scan(folder, camera, man.board, tuple(man.sample_size_mm), int(r["resolution_px"]),
                                       "float32", out=btf_path, options=options, workers=1,
                                       kinematics=None)      # the in-process rig: a state is a view
                t_rect = time.perf_counter() - t0
                out["rectify_s"] += t_rect
                out["rectified"] += len(f["items"])
                out["rectify_calls"] += 1
                from btfrig.formats.btfzarr import open_btf

                data = open_btf(btf_path, allow_sparse=True)
                measured = data.measured if data.measured is not None else np.ones(data.btf.shape[:2], bool)
                errs, dir_err = _registration(folder, btf_path, scene)
                keys, rows = [], []
                for si, it in enumerate(f["items"]):
                    if not measured[0, si]:
                        continue              # not registered: not measured
                    rec = recs[si]
                    keys.append((dir_key(it[:2]), it[3]))
                    rows.append({"images": np.asarray(data.btf[0, si], np.float32),
                                 "valid": (np.asarray(data.valid[0, si], bool) if data.valid is not None
                                           else np.ones(data.btf.shape[2:4], bool)),
                                 "reg_px": errs.get((0, si), np.nan), "dir_err_deg": dir_err,
                                 "blurred": blurred.get(si, 0.0),
                                 "exposure_sum_s": float(sum(rec.exposures_s)), "frames": len(rec.exposures_s),
                                 "capture_s": times.get(si, 0.0), "rectify_s": t_rect / max(len(f["items"]), 1)})
                del summary
                if rows:
                    arrays = {k: np.stack([np.asarray(row[k]) for row in rows]) for k in ImageCache.FIELDS}
                    arrays["lights"] = np.array([[float(it[0]), float(it[1])] for it in f["items"]
                                                 if (dir_key(it[:2]), it[3]) in set(keys)])
                    ImageCache.store(cache.folder(task["scene_key"], f["cap_key"], r["rect_key"], task["view"]),
                                     keys, arrays)
                    out["images"] += len(rows)
        out["seconds"] = time.perf_counter() - t_all
        out["cpu_s"] = time.process_time() - cpu0
        # the rest: scan folders made, registration scored against the truth, batches stored
        out["other_s"] = out["seconds"] - out["capture_s"] - out["rectify_s"]
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


def capture_records(folder) -> dict[tuple[int, int, int], dict]:
    """The simulator's record of every frame of a scan folder (``truth/captures.jsonl``), by
    (view, light, exposure index); a recaptured frame's last record."""
    import re

    p = folder.root / "truth" / "captures.jsonl"
    out: dict[tuple[int, int, int], dict] = {}
    if p.exists():
        for line in p.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue                 # a torn last line
            m = re.search(r"v(\d+)_l(\d+)_e(\d+)\.dng$", r.get("file", ""))
            if m:
                out[(int(m[1]), int(m[2]), int(m[3]))] = r
    return out


def _blurred_fractions_all(folder) -> dict[tuple[int, int], float]:
    """Per image (view, light) of a scan folder, the fraction of its frames the camera blurred
    (an image without records had none)."""
    out: dict[tuple[int, int], list[bool]] = {}
    for (v, l, _), r in capture_records(folder).items():
        out.setdefault((v, l), []).append(bool(r.get("vibration_blur")))
    return {k: float(np.mean(x)) for k, x in out.items()}


def _blurred_fractions(folder) -> dict[int, float]:
    """Per light index of a one-view folder, the fraction of its frames the camera blurred."""
    return {l: f for (_, l), f in _blurred_fractions_all(folder).items()}


def truth_view(task: dict) -> dict:
    """The true BTF images of one evaluation view at its lights: ``scene``, ``view``, ``lights``,
    ``resolution_px``, ``path`` (an .npy of the view's images written there) or ``paths`` (one
    .npy per image, in the lights' order)."""
    from btfrig.core.directions import Direction
    from btfrig.sim.scene import Scene
    from btfrig.sim.truth import truth_btf

    t0, cpu0 = time.perf_counter(), time.process_time()
    scene = Scene.model_validate(task["scene"])
    v = Direction(*task["view"])
    lights = [Direction(float(a), float(b)) for a, b in task["lights"]]
    if task["scene_key"] not in _TRUTH:
        from btfrig.sim.render import AlbedoMaps

        maps = AlbedoMaps(scene)
        raster = None
        if scene.geometric:
            from btfrig.sim.gl import Rasterizer

            raster = Rasterizer(scene, maps.height)
        _TRUTH[task["scene_key"]] = (maps, raster)
    maps, raster = _TRUTH[task["scene_key"]]
    img = truth_btf(scene, [v], lights, int(task["resolution_px"]), maps=maps, raster=raster)[0]
    # one file of the view's images (``path``) or one per image (``paths``, the decomposition's)
    out = [(Path(x), img[j]) for j, x in enumerate(task["paths"][:len(lights)])] if "paths" in task \
        else [(Path(task["path"]), img)]
    for p, a in out:
        p.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(p) as tmp, open(tmp, "wb") as fh:
            np.save(fh, a.astype(np.float32))
    return {"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu0, "images": len(lights)}
