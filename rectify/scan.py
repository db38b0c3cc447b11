"""Rectifying a scan: every HDR image -> the sample plane -> ``btf.zarr``.

The unit of work is the *joint state* (:mod:`btfrig.rectify.states`): the images taken with the
camera and the sample in one place. For each state, :func:`process_state` (a plain function of a
picklable :class:`StateTask`, run by a process pool, or by anything that maps a function over
independent tasks)

1. detects and refines the board's tags in the state's brightest images (``probe_images``, two;
   every image of a state of three or fewer) (:mod:`btfrig.rectify.fiducials`),
2. fits one sample-plane pose to the corners of all of them through the camera model, rejecting
   tags by their residual and splitting off images that moved (:mod:`btfrig.rectify.pose`); when
   those images disagree, tags are detected in every image and the pose refitted,
3. checks every other image by its phase correlation against the best-textured of the images the
   tags put in place (the whole crop and each of its quarters, :func:`_in_place`,
   :func:`_parts_in_place`): an image not in place gets its own tags and the pose is refitted
   (an image that moved is split off); then measures each image's sub-pixel shift against the
   state's best-textured image (:mod:`btfrig.rectify.refine`; fiducials only where the sample
   is featureless, said so, and there every image's tags are detected),
4. builds one resampling map for the pose and applies it to every image, plus the image's shift
   (:mod:`btfrig.rectify.warp`: one resampling, area-sampled, validity and border warped too),
5. writes each image's chunk of ``btf.zarr`` (one chunk per image, so workers never share one).

Memory stays bounded by a few images per worker: the images of a state are read once to detect
and once to warp (kept in memory between the two only while they fit ``keep_bytes``).

Streaming: only images whose step is complete in the journal (its HDR checksum verified) are
rectified; a state is redone when its set of images (or one of their checksums) changed since
the last call, so ``btfrig rectify`` can run while the scan is still capturing and picks up the
rest on the next call. Each call writes a new ``btf.zarr`` under a temporary name (the unchanged
states' images copied from the previous one, which is trusted only if it still matches its seal
and was made with the same camera, grid and options) and renames it into place when complete:
a reader never sees a half-written cube, and an interrupted call leaves the previous one.
Incomplete and unregistrable images stay NaN with ``measured`` false.

A state whose images show too few usable tags is not registered: its images are marked not
measured and listed in :attr:`RectifySummary.failed` (the command line exits 2, bad input); the
rest of the scan is rectified.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import zarr
from btfrig.calibration.camera import CameraModel
from btfrig.rectify.fiducials import detect_board
from btfrig.rectify.pose import MAX_SIGMA_PX, StateFit, StatePose, fit_state, project_board
from btfrig.rectify.refine import (MAX_PART_SHIFT_PX, MIN_SHIFT_PX, Reference, Shift, crop_window, make_reference,
                                   measure_shift, noise_floor, part_shifts)
from btfrig.rectify.states import JointState, joint_states
from btfrig.rectify.uncertainty import (BAYER_SHARE, PoseUncertainty, divisor_rel_var, flat_rel_var, footprint_area_px,
                                        hdr_variance, mosaic_rel_var, pose_uncertainty, quantisation_var,
                                        registration_var, remosaic_images, texel_points)
from btfrig.rectify.warp import apply_map, texel_map

from btfrig.core.board import FiducialBoard
from btfrig.core.directions import Direction, dirs_to_vectors
from btfrig.core.errors import InputError
from btfrig.core.io import atomic_dir, read_exr
from btfrig.core.outputs import claim_output
from btfrig.formats.btfzarr import (
    BTF_OUTPUT,
    content_digest,
    create_btf,
    fingerprint_of_sums,
    seal_btf,
    units_sum,
)
from btfrig.formats.zarrchunks import write_region
from btfrig.formats.scan import ScanFolder, record_sources

Image = tuple[int, int]


class RectifyError(InputError):
    """A scan that cannot be rectified (no camera model, nothing captured, an unreadable image)."""


#: From this view elevation on, a state that finds no pose says the view is grazing: the board's
#: tags foreshortened by cos(theta) (0.17 at 80 deg, 0 at 90: edge-on) are not detected.
GRAZING_DEG = 80.0


@dataclass(frozen=True)
class RectifyOptions:
    """How images are registered and resampled (defaults: the accurate path)."""

    detector: str = "apriltag"          # "apriltag" (pupil-apriltags) or "aruco" (cv2.aruco)
    refine_edges: bool = True           # sub-pixel edge fitting of the tags on the HDR image
    refine_images: bool = True          # per-image shift against the state's reference image
    min_tags: int = 2
    max_sigma_px: float = MAX_SIGMA_PX  # a pose less certain than this (1 sigma, px) is flagged
    max_step_px: float = 1.0            # sub-sample spacing in the image (area sampling)
    border_px: float = 1.0              # texels this close to the sample's edge are invalid
    keep_bytes: int = 512 << 20         # keep a state's images in memory between the passes below this
    # tags detected (and edge-fitted) on this many of a state's images, the brightest; the others
    # are checked by their phase correlation against the state's reference image and get tags of
    # their own only when not in place (0: tags on every image)
    probe_images: int = 2


@dataclass
class StateTask:
    """Everything one worker needs to rectify one joint state (plain, picklable data)."""

    state: JointState
    hdr: dict[Image, str]
    sha256: dict[Image, str]
    camera: dict
    board: dict
    sample_size_mm: tuple[float, float]
    n_x: int
    dtype: str
    out: str
    options: RectifyOptions
    # the radiometric calibration (btfrig.calibration.radiometry.ImageRadiometry): flat field
    # before the warp, each image's LED scale after it; None leaves the HDR units
    radiometry: object | None = None
    # the state's nominal view elevation (the schedule's), for the reason of a state seen grazing
    view_theta_deg: float | None = None
    # the per-texel uncertainty's inputs (btfrig.rectify.uncertainty): the sensor's noise model
    # (full well e-, read noise e-), each image's exposure bracket, the camera model's intrinsics
    # covariance, and each image's LED: the covariance (3 x 3) of its unit direction and the
    # standard deviation of its distance (mm); None: that source taken as exact
    noise: tuple[float, float] | None = None
    exposures: dict[Image, list[float]] = field(default_factory=dict)
    intrinsics_cov: list | None = None
    light_cov: dict[Image, tuple[list, float]] | None = None
    # a pose known without fiducials (a kaleidoscope's view: its virtual camera, x_cam = R x + t as
    # Rodrigues r, t; ``camera`` is then that view's model): no tag is detected
    known_rt: list | None = None
    # each image's LED: its homogeneous position in the sample frame (what ``light_position``
    # stores) and that position's covariance (``light_position_cov``), for the texels' direction
    # standard deviations, which the state's process then writes with its images; None: the
    # caller writes them (:func:`_write_direction_sd`)
    light_position: dict[Image, tuple[list, list]] | None = None

    @property
    def signature(self) -> str:
        return state_signature(self.sha256) + ("" if self.known_rt is None else
                                               hashlib.sha256(json.dumps([self.known_rt, self.camera]).encode()).hexdigest()[:16])


@dataclass
class ImageResult:
    image: Image
    n_tags: int = 0                      # usable tags found in this image
    rejected_tags: list = field(default_factory=list)   # [tag, reason]
    rms_px: float = float("nan")         # this image's corners under the pose it was warped with
    rt: list | None = None               # the pose it was warped with
    pose: str = ""                       # "state", "own (moved)", or "state (no tags of its own)"
    sigma_px: float = float("nan")
    shift: list = field(default_factory=lambda: Shift().as_list())
    flagged: str = ""
    valid_fraction: float = 0.0


@dataclass
class StateResult:
    state: int
    view_index: int
    images: list[Image]
    signature: str
    ok: bool = False
    reason: str = ""
    rt: list | None = None
    rms_px: float = float("nan")
    n_tags: int = 0                      # tag observations in the pose fit (over all images)
    n_tag_ids: int = 0                   # distinct tags in the pose fit
    sigma_px: float = float("nan")
    reference: Image | None = None
    oversample: tuple[int, int] = (0, 0)
    seconds: float = 0.0
    per_image: list[ImageResult] = field(default_factory=list)
    #: what the images written cost the seal (:func:`_seal`): {"sums": {array: units sum},
    #: "files": {chunk file: SHA-256}, "images": [written images]}; not part of the record
    digests: dict | None = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("digests", None)
        d["images"] = [list(p) for p in self.images]
        d["per_image"] = [{**asdict(r), "image": list(r.image)} for r in self.per_image]
        return _finite(d)

    @property
    def flagged(self) -> list[tuple[int, int, str]]:
        return [(r.image[0], r.image[1], r.flagged) for r in self.per_image if r.flagged]


def _finite(x):
    """NaN/inf -> None, recursively (JSON attributes)."""
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def state_signature(sha256: dict[Image, str]) -> str:
    """What a state's registration depends on: its images and their checksums."""
    h = hashlib.sha256(json.dumps(sorted([list(k), v] for k, v in sha256.items())).encode())
    return h.hexdigest()[:16]


def _sample_grid(sample_size_mm: tuple[float, float], n: int = 9) -> np.ndarray:
    w, h = sample_size_mm
    X, Y = np.meshgrid(np.linspace(-w / 2, w / 2, n), np.linspace(-h / 2, h / 2, n))
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def process_state(task: StateTask) -> StateResult:
    """Register and rectify one joint state; writes its images into ``task.out`` (module docstring)."""
    t0 = time.perf_counter()
    opt = task.options
    st = task.state
    camera = CameraModel.from_dict(task.camera)
    board = FiducialBoard.model_validate(task.board)
    res = StateResult(st.index, st.view_index, list(st.images), task.signature)
    # (an early return writes nothing: its images keep the fill value, as the seal counts them)
    res.digests = {"sums": dict.fromkeys(SEALED_BY_WRITER if task.light_position is not None else _CUBE_ARRAYS, 0),
                   "files": {}, "images": []}
    grid = _sample_grid(task.sample_size_mm)
    # pass 1: read every image once (kept while they fit the budget), ranked by brightness
    kept: dict[Image, tuple[np.ndarray, np.ndarray | None]] = {}
    bright: dict[Image, float] = {}
    budget = opt.keep_bytes
    for img in st.images:
        rgb, valid = _read(task.hdr[img])
        bright[img] = _brightness(rgb)
        if budget >= rgb.nbytes:
            kept[img] = (rgb, valid)
            budget -= rgb.nbytes
    dets: dict[Image, object] = {}

    def detect(images):
        for img in images:
            if img not in dets:
                rgb, valid = kept.get(img) or _read(task.hdr[img])
                dets[img] = detect_board(rgb, board, camera, valid, method=opt.detector, refine=opt.refine_edges)

    if task.known_rt is not None:
        # the view's own camera (a kaleidoscope's virtual camera): its pose is known, not fitted
        from btfrig.calibration.pose import PoseFit

        known = StatePose(PoseFit(np.asarray(task.known_rt, float), np.zeros((1, 2)), np.zeros((6, 6)), 0.0, 1.0),
                          list(st.images), 0, 0, 0.0)
        sf = StateFit(known)
    else:
        # tags on the brightest few images (they share the state's pose); every image when those do
        # not agree with each other, or when the others cannot be checked by their texture
        detect(_probes(st.images, bright, opt.probe_images if opt.refine_images else 0))
        sf = fit_state(camera, dets, grid, opt.min_tags)
    if task.known_rt is None and len(dets) < len(st.images) and not (sf.pose is not None and not sf.own
                                                                     and len(sf.checked) >= 2):
        detect(st.images)
        sf = fit_state(camera, dets, grid, opt.min_tags)
    refs_cache: dict = {}
    shifts: dict = {}
    by_texture: set[Image] = set()
    first_map = None
    if task.known_rt is None and len(dets) < len(st.images):
        # the others: each image's phase correlation against the state's reference image; one
        # that is not in place within the refinement's noise gets its own tags after all
        tmap0 = texel_map(camera, sf.pose.rt, task.sample_size_mm, task.n_x, max_step_px=opt.max_step_px,
                          border_px=opt.border_px)
        first_map = (sf.pose, tmap0)
        # the reference is one of the images the tags put in place
        ref0 = _reference(task, tmap0, [i for i in st.images if i in sf.checked], kept, refs_cache)
        unchecked = []
        for img in st.images:
            if img in dets:
                continue
            sh = _shift(ref0, img, task, kept, shifts) if ref0 is not None else None
            if sh is not None and _in_place(sh, ref0, img) and _parts_in_place(ref0, img, task, kept):
                by_texture.add(img)
            else:
                unchecked.append(img)
        if unchecked:
            detect(unchecked)
            sf = fit_state(camera, dets, grid, opt.min_tags)
            by_texture -= set(sf.own)
    per = {img: ImageResult(img, dets[img].n_tags, [[t.tag_id, t.reason] for t in dets[img].rejected])
           if img in dets else ImageResult(img) for img in st.images}
    if sf.pose is None and not sf.own:
        res.reason = sf.reason or "no pose"
        if task.view_theta_deg is not None and task.view_theta_deg >= GRAZING_DEG:
            res.reason += (f"; the view is at theta {task.view_theta_deg:g} deg (grazing, >= {GRAZING_DEG:g}): "
                           "the board around the sample is seen too obliquely for its tags to be found, so this "
                           "view cannot be registered and its images stay unmeasured")
        res.per_image = list(per.values())
        res.seconds = time.perf_counter() - t0
        return res
    poses: dict[Image, StatePose] = {}
    if sf.pose is not None:
        res.ok = True
        res.rt = sf.pose.rt.tolist()
        res.rms_px, res.n_tags, res.n_tag_ids = sf.pose.rms_px, sf.pose.n_tags, sf.pose.n_tag_ids
        res.sigma_px = sf.pose.mapping_sigma_px
        for img, tag, why in sf.pose.rejected:
            per[img].rejected_tags.append([tag, why])
        for img in st.images:
            if img not in sf.own:
                poses[img] = sf.pose
                per[img].pose = ("known (the view's virtual camera)" if task.known_rt is not None else
                                 "state (in place by its texture: tags not detected)" if img in by_texture else
                                 "state" if img in sf.pose.image_rms_px else "state (no tags of its own)")
                per[img].rms_px = sf.pose.image_rms_px.get(img, float("nan"))
    else:
        res.reason = sf.reason
    for img, own in sf.own.items():
        poses[img] = own
        per[img].pose = "own (moved)"
        per[img].rms_px = own.rms_px
        per[img].flagged = (f"its tags miss the joint state's pose: the camera or the sample moved while the "
                            f"joints did not; registered on its own ({own.n_tag_ids} tags, {own.rms_px:.3f} px)")
    for img in st.images:
        if img not in poses:
            per[img].flagged = "its tags miss the joint state's pose and give no pose of their own"
    # pass 2: one map per distinct pose; the reference for the image refinement per pose
    maps: dict[int, object] = {}
    premade = {id(sf.pose): first_map[1]} if first_map is not None and first_map[0] is sf.pose else {}
    refs: dict[int, Reference | None] = {}
    out = zarr.open_group(task.out, mode="r+")
    arrays = {name: out[name] for name in ("btf", "btf_sd", "valid", "camera_pose_cov", "view_dir_sd_deg",
                                           "light_dir_sd_deg")}                      # opened once
    points = texel_points(task.sample_size_mm, task.n_x)
    icov = None if task.intrinsics_cov is None else np.asarray(task.intrinsics_cov, float)
    uncert: dict[int, PoseUncertainty] = {}
    sums, files, written = res.digests["sums"], res.digests["files"], res.digests["images"]
    for img in st.images:
        if img not in poses:
            continue
        pose = poses[img]
        key = id(pose)
        if key not in uncert:
            uncert[key] = pose_uncertainty(camera.lensmodel, np.asarray(camera.intrinsics), pose.rt, pose.fit.cov_rt,
                                           pose.corners_mm, icov, points)
        if key not in maps:
            maps[key] = premade.pop(key, None) or texel_map(camera, pose.rt, task.sample_size_mm, task.n_x,
                                                            max_step_px=opt.max_step_px, border_px=opt.border_px)
            refs[key] = None
            if opt.refine_images:
                refs[key] = _reference(task, maps[key], [i for i in st.images if poses.get(i) is pose], kept,
                                       refs_cache)
                if refs[key] is not None and res.reference is None:
                    res.reference = refs[key].image
        tmap = maps[key]
        res.oversample = (tmap.s_x, tmap.s_y)
        rgb, valid = kept.pop(img, None) or _read(task.hdr[img])
        raw = rgb
        if task.radiometry is not None:
            rgb = task.radiometry.correct_image(rgb)
        shift = Shift(note="image refinement off")
        ref = refs[key]
        if opt.refine_images and ref is None:
            shift = Shift(note="no reference crop (sample too small in the image): fiducial registration only")
        elif ref is not None:
            shift = _shift(ref, img, task, kept, shifts, rgb)
        tol = sf.checked.get(img)
        if shift.used and tol is not None and float(np.hypot(shift.dx, shift.dy)) > tol:
            # its own tags put it in place to within tol: a larger shift is the texture's change
            # under the light (a shadow or a highlight moving across a relief), not a motion
            shift = replace(shift, used=False, note=f"not applied: its own tags agree with the joint state's "
                                                    f"pose within {tol:.2f} px")
        d = (shift.dx, shift.dy) if shift.used else (0.0, 0.0)
        rect, ok = apply_map(tmap, rgb, valid, d)
        if task.radiometry is not None:
            rect = task.radiometry.texels(img, rect)
        sd = _value_sd(task, img, tmap, raw, d, rect, uncert[key], ok)
        # each image's chunk files written directly, hashed as written, and its values' share
        # of the seal (btfzarr.units_sum): the parent seals the store without reading it again
        at = (slice(img[0], img[0] + 1), slice(img[1], img[1] + 1))
        for name, block in (("btf", rect.astype(task.dtype)[None, None]), ("btf_sd", sd.astype(task.dtype)[None, None]),
                            ("valid", ok[None, None])):
            write_region(arrays[name], block, at, threads=1, file_digests=files)
            sums[name] += units_sum(block, (img[0], img[1], 0, 0))
        arrays["camera_pose_cov"][img[0], img[1]] = uncert[key].cov_rt
        if task.light_position is not None:
            lp, cl = task.light_position[img]
            for name, block in _write_image_direction_sd(arrays, img, pose.rt, uncert[key].cov_rt,
                                                         np.asarray(lp, float), np.asarray(cl, float), points, files):
                sums[name] += units_sum(block, (img[0], img[1], 0, 0))
        written.append(img)
        r = per[img]
        r.rt = pose.rt.tolist()
        r.sigma_px = pose.mapping_sigma_px
        r.shift = shift.as_list()
        r.valid_fraction = float(ok.mean())
        if not r.flagged and pose.mapping_sigma_px > opt.max_sigma_px:
            r.flagged = (f"pose uncertain: 1-sigma mapping error {pose.mapping_sigma_px:.3f} px > "
                         f"{opt.max_sigma_px} px ({pose.n_tag_ids} tags)")
    res.per_image = [per[i] for i in st.images]
    res.seconds = time.perf_counter() - t0
    return res


def _map_window(tmap, shift_px, shape: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """The rows and columns ((y0, y1), (x0, x1)) of an image of ``shape`` that ``apply_map(tmap,
    ..., shift_px)`` reads: every sub-sample position with its bilinear neighbours, clipped to
    the image (the whole image when no position is finite)."""
    h, w = shape
    xs = tmap.mx[np.isfinite(tmap.mx)]
    ys = tmap.my[np.isfinite(tmap.my)]
    if not xs.size or not ys.size:
        return (0, h), (0, w)
    x0 = int(np.clip(np.floor(float(xs.min()) + shift_px[0]) - 1, 0, w))
    x1 = int(np.clip(np.ceil(float(xs.max()) + shift_px[0]) + 2, x0, w))
    y0 = int(np.clip(np.floor(float(ys.min()) + shift_px[1]) - 1, 0, h))
    y1 = int(np.clip(np.ceil(float(ys.max()) + shift_px[1]) + 2, y0, h))
    if x1 - x0 < 2 or y1 - y0 < 2:                   # the map reads (almost) nothing of the image
        return (0, h), (0, w)
    return (y0, y1), (x0, x1)


def _value_sd(task: StateTask, img: Image, tmap, raw: np.ndarray, shift_px, rect: np.ndarray,
              pu: PoseUncertainty, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) standard deviation of the rectified texels ``rect`` of ``img``: the HDR merge's
    noise through the flat field, the warp's area average and the LED's scale; the colour
    mosaic's sampling of the detail inside the texel; the flat field's,
    the LED intensity's, direction's and distance's relative errors; the registration's; the
    storage's rounding (:mod:`btfrig.rectify.uncertainty`)."""
    var = np.zeros(rect.shape, np.float64)
    rel = np.zeros(rect.shape[:2], np.float64)
    rad = task.radiometry
    if task.noise is not None and task.exposures.get(img):
        # the variance is needed only where the map reads: the camera pixels under the sample
        # (with the bilinear neighbours), a crop of the frame; the map is moved onto the crop by
        # the shift apply_map adds anyway
        (y0, y1), (x0, x1) = _map_window(tmap, shift_px, raw.shape[:2])
        crop = np.asarray(raw[y0:y1, x0:x1], np.float32)
        pix = hdr_variance(crop, task.exposures[img], task.noise[0], task.noise[1]).astype(np.float32)
        if rad is not None and rad.radiometry.flat is not None:
            v = rad.radiometry.flat.map
            if v.shape != raw.shape[:2]:
                rad.correct_image(raw)                                # the readout mismatch, named
            v = v[y0:y1, x0:x1, None]
            pix = (pix / (v * v)).astype(np.float32)                  # / V^2
            crop = (crop / v).astype(np.float32)                      # / V
        at = (shift_px[0] - x0, shift_px[1] - y0)
        mean_var, _ = apply_map(tmap, pix, None, at)
        n = footprint_area_px(tmap.mx, tmap.my, tmap.s_x, tmap.s_y)
        noise = mean_var / np.maximum(n[..., None] * BAYER_SHARE, 1.0)
        if rad is not None:
            noise = rad.texels(img, rad.texels(img, noise.astype(np.float32)))   # / divisor^2
        var += noise
        # the colour mosaic's sampling of the detail inside the texel (relative, beyond the noise)
        phases = remosaic_images(crop[..., 1])
        p3, _ = apply_map(tmap, phases[..., :3], None, at)
        p1, _ = apply_map(tmap, np.dstack([phases[..., 3], crop[..., 1], crop[..., 1]]), None, at)
        rel_mosaic = mosaic_rel_var(np.concatenate([p3, p1[..., :1]], axis=-1), p1[..., 1], mean_var[..., 1], n,
                                    valid)
        var += np.nan_to_num(rect.astype(np.float64)) ** 2 * rel_mosaic
    if rad is not None:
        led, u = rad.lights[tuple(img)]
        lr = rad.radiometry.led(led)
        flat = rad.radiometry.flat
        if flat is not None and np.isfinite(flat.residual_rms):
            rel += flat_rel_var(flat)
        k = np.asarray(lr.intensity, float)
        ksd = np.asarray(lr.intensity_stdev, float) if lr.intensity_stdev else np.zeros(3)
        rel_k = (ksd / np.where(k > 0, k, np.inf)) ** 2
        cov_u, d_sd = (task.light_cov or {}).get(tuple(img), (None, float("nan")))
        if cov_u is not None:
            rel = rel + divisor_rel_var(lr, rad.points, np.asarray(u, float), np.asarray(cov_u, float), d_sd)
        var += np.nan_to_num(rect.astype(np.float64)) ** 2 * (rel[..., None] + rel_k[None, None, :])
    var += registration_var(rect, pu.cov_x_mm, task.sample_size_mm[0] / task.n_x)
    var += quantisation_var(rect, task.dtype)
    sd = np.sqrt(var)
    sd[~np.isfinite(rect)] = np.nan
    return sd


def _read(path: str) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        return read_exr(Path(path))
    except FileNotFoundError:
        raise RectifyError(f"{path}: HDR image missing (journaled but deleted? `btfrig scan --resume` "
                           "recaptures it)") from None


def _brightness(rgb: np.ndarray) -> float:
    """Median luminance of a decimated copy (ranks a state's images for the tag detection)."""
    g = _luminance(rgb[::8, ::8])
    g = g[np.isfinite(g)]
    return float(np.median(g)) if g.size else 0.0


def _probes(images: list[Image], bright: dict[Image, float], n: int) -> list[Image]:
    """The ``n`` brightest images of a state (all of them for ``n`` <= 0 or a state of at most
    ``n + 1`` images), in capture order."""
    if n <= 0 or len(images) <= n + 1:
        return list(images)
    best = set(sorted(images, key=lambda i: -bright[i])[:n])
    return [i for i in images if i in best]


def _in_place(shift: Shift, ref: Reference, img: Image) -> bool:
    """Whether the phase correlation puts an image where its state's reference is, within the
    refinement's own scatter between differently lit images (a strong correlation, a shift below
    :data:`btfrig.rectify.refine.MIN_SHIFT_PX`)."""
    if img == ref.image:
        return True
    return (bool(np.isfinite(shift.error)) and shift.error <= 0.9
            and float(np.hypot(shift.dx, shift.dy)) < MIN_SHIFT_PX)


def _parts_in_place(ref: Reference, img: Image, task: StateTask, kept: dict) -> bool:
    """Whether every quarter of the image's crop is where the reference's is (a rotation or a
    scale change moves the quarters apart while the whole crop's shift stays near zero)."""
    if img == ref.image:
        return True
    rgb, _ = kept.get(img) or _read(task.hdr[img])
    x0, y0, x1, y1 = ref.crop
    local = Reference(ref.image, (0, 0, x1 - x0, y1 - y0), ref.band, ref.snr)
    d = part_shifts(local, _luminance(rgb[y0:y1, x0:x1]))
    return bool(np.all(np.isfinite(d)) and float(np.hypot(d[:, 0], d[:, 1]).max()) <= MAX_PART_SHIFT_PX)


def _shift(ref: Reference, img: Image, task: StateTask, kept: dict, cache: dict, rgb: np.ndarray | None = None
           ) -> Shift:
    """The image's shift against ``ref`` (measured once per reference and crop)."""
    key = (img, ref.image, ref.crop)
    if key not in cache:
        if img == ref.image:
            cache[key] = Shift(note="reference")
        else:
            if rgb is None:
                rgb, _ = kept.get(img) or _read(task.hdr[img])
            x0, y0, x1, y1 = ref.crop            # only the crop's luminance is needed
            local = Reference(ref.image, (0, 0, x1 - x0, y1 - y0), ref.band, ref.snr)
            cache[key] = measure_shift(local, _luminance(rgb[y0:y1, x0:x1]))
    return cache[key]


def _reference(task: StateTask, tmap, images: list[Image], kept: dict, cache: dict | None = None
               ) -> Reference | None:
    """The best-textured image of a pose as the refinement's reference (its band-pass crop);
    each image's band-pass crop made once per crop window (``cache``)."""
    cache = {} if cache is None else cache
    crop = None
    best: Reference | None = None
    for img in images:
        if crop is None:
            rgb, _ = kept.get(img) or _read(task.hdr[img])
            crop = crop_window(tmap.mx, tmap.my, rgb.shape[:2])
            if crop is None:
                return None
        key = (img, crop)
        if key not in cache:
            rgb, _ = kept.get(img) or _read(task.hdr[img])
            x0, y0, x1, y1 = crop
            sub = _luminance(rgb[y0:y1, x0:x1])
            cache[key] = None if not np.all(np.isfinite(sub)) or noise_floor(sub) <= 0 else \
                make_reference(img, sub, (0, 0, x1 - x0, y1 - y0))
        ref = cache[key]
        if ref is not None and (best is None or ref.snr > best.snr):
            best = ref
    return None if best is None else Reference(best.image, crop, best.band, best.snr)


# ------------------------------------------------------------------------------------ the scan


@dataclass
class RectifySummary:
    out: Path
    shape: tuple[int, ...]
    pitch_mm: float
    states: list[StateResult] = field(default_factory=list)
    images_total: int = 0                # images the schedule asks for
    images_pending: int = 0              # not captured yet (a scan still running)
    states_processed: int = 0            # states (re)done by this call
    states_reused: int = 0               # states already rectified with the same images
    valid_fraction: float = 0.0
    seconds: float = 0.0
    workers: int = 1
    scales: list["RectifySummary"] | None = None     # a scan with a scale dimension: each scale's
    scale_index: int | None = None                   # the scale of one scale's summary

    @property
    def failed(self) -> list[StateResult]:
        """States that could not be registered (their images are not measured)."""
        return [s for s in self.states if not s.ok]

    @property
    def flagged(self) -> list[tuple[int, int, str]]:
        """Images whose pose is uncertain or that moved: (view, light, why)."""
        return [f for s in self.states for f in s.flagged]

    @property
    def complete(self) -> bool:
        return self.images_pending == 0


def _previous(out: Path, shape: tuple, camera: CameraModel, source: str, opt: RectifyOptions,
              attrs: dict | None = None) -> zarr.Group | None:
    """An earlier call's ``btf.zarr`` whose images can be kept: for the same scan, grid, camera
    and options, sealed, and with its content still matching its seal (an edited or half-written
    store is not trusted: everything is redone)."""
    if not (out / "zarr.json").exists():
        return None
    try:
        root = zarr.open_group(str(out), mode="r")
        a = dict(root.attrs)
        if not (tuple(root["btf"].shape) == shape and a.get("source_scan") == source
                and a.get("camera_model") == camera.as_dict() and a.get("options") == _options_dict(opt)
                and "rectified" in a and "camera_pose_rt" in root and "btf_sd" in root and "camera_pose_cov" in root
                and a.get("content_sha256")
                and all(a.get(k) == v for k, v in (attrs or {}).items())):
            return None
    except (KeyError, ValueError, OSError, TypeError):
        return None
    return root if content_digest(out) == a["content_sha256"] else None


def _options_dict(opt: RectifyOptions) -> dict:
    d = asdict(opt)
    d.pop("keep_bytes")              # memory, not results
    return d


def _light_positions(man, by_pair: dict, nv: int, nl: int, led_distance_mm: float | None,
                     light_actual: dict | None = None) -> np.ndarray:
    """(nv, nl, 4) homogeneous LED positions in the sample frame (mm): w = 0 for a distant light
    (x, y, z its direction), w = 1 for a point at ``led_distance_mm`` from the sample centre. The
    direction is the calibrated one (``light_actual``, by image), else the one the rig reported
    for the image (kinematics at the measured joints, the LED lit), else the schedule's."""
    ld = np.asarray(man.light_dirs, float)
    out = np.full((nv, nl, 4), np.nan)
    for (v, l), rec in by_pair.items():
        d = (light_actual or {}).get((v, l)) or rec.light_actual or ld[l].tolist()
        u = dirs_to_vectors(np.asarray(d, float))
        out[v, l] = np.r_[u * led_distance_mm, 1.0] if led_distance_mm else np.r_[u, 0.0]
    return out


def _create(path: Path, nv: int, nl: int, n_y: int, n_x: int, view_dirs, light_dirs, pitch: float, dtype: str,
            attrs: dict) -> zarr.Group:
    """A new, empty ``btf.zarr`` with the rectifier's per-image arrays."""
    root = create_btf(path, nv, nl, n_y, n_x, view_dirs, light_dirs, pitch, dtype, attrs=attrs)
    for name, arr in (("state", np.full((nv, nl), -1, np.int32)),
                      ("camera_pose_rt", np.full((nv, nl, 6), np.nan)),
                      ("image_shift_px", np.zeros((nv, nl, 2))),
                      ("pose_sigma_px", np.full((nv, nl), np.nan)),
                      ("pose_flagged", np.zeros((nv, nl), bool)),
                      ("light_position", np.full((nv, nl, 4), np.nan)),
                      ("measured", np.zeros((nv, nl), bool)),
                      ("view_dirs_measured", np.full((nv, 2), np.nan)),
                      ("view_dirs_actual", np.full((nv, nl, 2), np.nan)),
                      ("light_dirs_actual", np.full((nv, nl, 2), np.nan))):
        root.create_array(name, data=arr)
    # the per-texel uncertainty (btfrig.rectify.uncertainty): one chunk per image, as the cube
    root.create_array("btf_sd", shape=(nv, nl, n_y, n_x, 3), dtype=dtype, chunks=(1, 1, n_y, n_x, 3),
                      fill_value=np.nan)
    for name in ("view_dir_sd_deg", "light_dir_sd_deg"):
        root.create_array(name, shape=(nv, nl, n_y, n_x, 2), dtype="float32", chunks=(1, 1, n_y, n_x, 2),
                          fill_value=np.nan)
    root.create_array("camera_pose_cov", shape=(nv, nl, 6, 6), dtype="float64", chunks=(1, 1, 6, 6),
                      fill_value=np.nan)
    root.create_array("light_position_cov", data=np.full((nv, nl, 3, 3), np.nan))
    root.attrs.update({"rectified": {}, "registration": []})
    return root


def rectify_scan(folder: ScanFolder, camera: CameraModel, board: FiducialBoard,
                 sample_size_mm: tuple[float, float], resolution_px: int, dtype: str = "float16",
                 out: Path | None = None, options: RectifyOptions | None = None, workers: int | None = None,
                 led_distance_mm: float | None = None, on_images: Callable[[int], None] | None = None,
                 mapper: Callable | None = None, attrs: dict | None = None,
                 radiometry=None, light_dirs_actual: dict | None = None,
                 directions: Callable | None = None, *, kinematics,
                 uncertainty: "UncertaintyInputs | None" = None, known_views: dict | None = None,
                 scale_index: int | None = None) -> RectifySummary:
    """Rectify every complete image of ``folder`` not already rectified (module docstring).

    ``attrs``: added to the store's attributes (the calibration it was rectified with; an earlier
    store made with other values is not reused). ``radiometry`` (a
    :class:`btfrig.calibration.radiometry.ImageRadiometry`): every HDR image divided by the flat
    field before the warp and every texel by its LED's intensity, falloff and incidence cosine
    after it -- the BTF is then on the reflectance scale (``units = "reflectance"``).
    ``light_dirs_actual``: {(view, light): (theta, phi)} the calibrated light direction of each
    image (``light_dirs_actual``, ``light_position``), in place of the one the rig reported.
    ``directions``: maps each journal record to one whose ``view_actual`` / ``light_actual`` are
    the calibrated rig's at its measured joints (:func:`btfrig.calibrating.source.calibrated_directions`);
    the per-image directions and LED positions are then those. ``kinematics``: the rig's (nominal)
    kinematics, which group the images into joint states by their measured joints
    (:func:`~btfrig.rectify.states.joint_states`; None: a rig without joints, or a dome).

    ``known_views``: view index -> (camera model dict, rt) of views whose camera and pose are known
    without fiducials (a kaleidoscope's virtual cameras, :func:`btfrig.rectify.kaleidoscope.known_views`).

    ``uncertainty``: what the per-texel standard deviations take as the calibration's and the
    sensor's covariances (:class:`UncertaintyInputs`; None: the pose fits' and the rectified
    values' own only, the sensor noise model from the manifest).

    ``workers``: processes (default: one per core, one process when there is one state);
    ``mapper``: instead of the process pool, a callable ``mapper(process_state, tasks)`` yielding
    results (e.g. a Dask client's ``map`` + ``as_completed``); ``on_images(n)`` after each state.

    ``scale_index``: in a scan with a scale dimension, the scale whose images are rectified (into
    ``out``, that scale's store: the cube of that scale's steps, on the same sample-frame texel
    grid at every scale); None for a scan without one.
    """
    t_start = time.perf_counter()
    opt = options or RectifyOptions()
    man = folder.manifest()
    view_dirs = np.asarray(man.view_dirs, dtype=np.float64)
    light_dirs = np.asarray(man.light_dirs, dtype=np.float64)
    nv, nl = len(view_dirs), len(light_dirs)
    # every HDR image is checked against its journaled sha256 before it is used
    by_pair = folder.verified_records(("hdr",), scale_index)
    if directions is not None:
        by_pair = {p: directions(r) for p, r in by_pair.items()}
    wanted = [tuple(p) for k, p in enumerate(man.pairs)
              if man.step_scales is None or man.step_scales[k] == scale_index]
    done = [p for p in wanted if p in by_pair]
    pitch = sample_size_mm[0] / resolution_px
    n_y = int(round(sample_size_mm[1] / pitch))
    shape = (nv, nl, n_y, resolution_px, 3)
    out = Path(out) if out else folder.btf_path
    # a re-rectification replaces a btf.zarr (never a link, another kind of folder, or one in use)
    claim_output(out, BTF_OUTPUT, replace=True)
    source = str(folder.root.resolve())
    extra = dict(attrs or {})
    if radiometry is not None:
        from btfrig.formats.btfzarr import REFLECTANCE_UNITS

        extra.update(units=REFLECTANCE_UNITS, radiometry=radiometry.source)
    unc = uncertainty or UncertaintyInputs()
    noise = unc.noise
    if noise is None and man.noise_model is not None:
        noise = (float(man.noise_model.full_well_e), float(man.noise_model.read_noise_e))
    extra["uncertainty"] = unc.describe(noise)
    old = _previous(out, shape, camera, source, opt, extra)
    summary = RectifySummary(out, shape, pitch, images_total=len(wanted), images_pending=len(wanted) - len(done))
    states = joint_states(kinematics, [by_pair[p] for p in done])
    sha = {p: by_pair[p].hdr.sha256 for p in done}
    prev_done: dict = dict(old.attrs.get("rectified") or {}) if old is not None else {}
    prev_reg = {r["signature"]: r for r in old.attrs.get("registration") or []} if old is not None else {}
    cam_d = camera.as_dict()
    # the new store is written under a temporary name and replaces the old one when complete: a
    # reader never sees a half-written btf.zarr, an interrupted call leaves the old one as it was
    with atomic_dir(out) as tmp:
        root = _create(tmp, nv, nl, n_y, resolution_px, view_dirs, light_dirs, pitch, dtype,
                       {"source_scan": source, "camera_model": cam_d, "sample_size_mm": list(sample_size_mm),
                        "options": _options_dict(opt),
                        "directions": "measured: each texel at its own view and light directions "
                                      "(btfrig.formats.btfzarr.texel_directions); view_dirs / light_dirs "
                                      "are the nominal ones", **extra})
        tasks, reused = [], []
        lpos = _light_positions(man, by_pair, nv, nl, led_distance_mm, light_dirs_actual)
        copied, copied_images = dict.fromkeys(SEALED_BY_WRITER, 0), set()
        handles: dict = {}
        for st in states:
            task = StateTask(st, {p: str(folder.hdr_path(*p, scale_index)) for p in st.images}, {p: sha[p] for p in st.images},
                             cam_d, board.model_dump(mode="json"), tuple(sample_size_mm), resolution_px, dtype,
                             str(tmp), opt, radiometry, float(view_dirs[st.view_index][0]), noise,
                             {p: list(by_pair[p].exposures_s) for p in st.images},
                             unc.intrinsics_cov, {p: unc.light_cov[p] for p in st.images if p in unc.light_cov},
                             light_position={p: (lpos[p].tolist(), _led_cov(lpos[p], unc.light_cov.get(p)).tolist())
                                             for p in st.images})
            if known_views and st.view_index in known_views:
                cam_v, rt_v = known_views[st.view_index]
                task = replace(task, camera=cam_v, known_rt=list(rt_v))
            sig = task.signature
            if sig in prev_reg and all(prev_done.get(f"{v},{l}") == sig for v, l in st.images):
                reused.append(_result_from_dict(prev_reg[sig], st.index))
                if not handles:                   # each store's arrays opened once
                    handles.update({(k, name): g[name] for k, g in (("old", old), ("new", root))
                                    for name in ("btf", "valid", "btf_sd", "camera_pose_cov")})
                for v, l in st.images:            # its images as they were
                    for name in ("btf", "valid", "btf_sd"):
                        block = np.asarray(handles["old", name][v, l])
                        handles["new", name][v, l] = block
                        copied[name] += units_sum(block[None, None], (v, l, 0, 0))
                    handles["new", "camera_pose_cov"][v, l] = handles["old", "camera_pose_cov"][v, l]
                    copied_images.add((v, l))
            else:
                tasks.append(task)
        results: list[StateResult] = list(reused)
        summary.states_reused = len(reused)
        if on_images and reused:
            on_images(sum(len(r.images) for r in reused))
        summary.workers = _n_workers(workers, tasks) if mapper is None else 0
        for r in _run(tasks, summary.workers, mapper):
            results.append(r)
            if on_images:
                on_images(len(r.images))
        summary.states_processed = len(tasks)
        results.sort(key=lambda r: r.state)
        summary.states = results
        _write_metadata(root, results, man, by_pair, nv, nl, led_distance_mm, light_dirs_actual, lpos)
        for name, v in _write_direction_sd(root, tuple(sample_size_mm), resolution_px, unc.light_cov, {
                tuple(i) for r in results if r.digests is not None for i in r.digests["images"]}).items():
            copied[name] += v
        root.attrs["sources"] = record_sources([by_pair[p] for p in done])
        _seal(tmp, root, results, copied, copied_images)
    valid = [r.valid_fraction for s in results if s.ok for r in s.per_image if r.rt is not None]
    summary.valid_fraction = float(np.mean(valid)) if valid else 0.0
    summary.seconds = time.perf_counter() - t_start
    summary.scale_index = scale_index
    return summary


def scales_summary(out: Path, per_scale: list[RectifySummary]) -> RectifySummary:
    """One summary of a scan's rectification scale by scale (``scales``: each scale's, in order):
    the counts summed, the states of every scale, ``shape`` (n_scales,) + one scale's."""
    first = per_scale[0]
    states = [s for r in per_scale for s in r.states]
    valid = [r.valid_fraction for r in per_scale if r.states]
    return RectifySummary(out, (len(per_scale),) + tuple(first.shape), first.pitch_mm, states,
                          sum(r.images_total for r in per_scale), sum(r.images_pending for r in per_scale),
                          sum(r.states_processed for r in per_scale), sum(r.states_reused for r in per_scale),
                          float(np.mean(valid)) if valid else 0.0, sum(r.seconds for r in per_scale),
                          max(r.workers for r in per_scale), scales=per_scale)


#: the per-image arrays whose values' digest the writers compute as they write (:func:`_seal`):
#: the cube's, and the texels' direction sds (written by a state's process when its task carries
#: the LED positions, else by :func:`_write_direction_sd`)
_CUBE_ARRAYS = ("btf", "btf_sd", "valid")
SEALED_BY_WRITER = _CUBE_ARRAYS + ("view_dir_sd_deg", "light_dir_sd_deg")


def _seal(path: Path, root: zarr.Group, results: list[StateResult], copied: dict, copied_images: set) -> None:
    """Seal the new store (:func:`btfrig.formats.btfzarr.seal_btf`) from what was written: the
    chunk files' SHA-256 and the units sums of the values that each state's process computed as
    it wrote them, the images copied from the previous store, and the fill value of the images
    never written, so the cube is not read back (it was, twice: the values and the files, in this
    process alone, while the workers were done). A store too small for the units scheme, or a
    state without digests (another mapper's), is digested from disk as before."""
    sums = dict(copied)
    covered = set(copied_images)
    files: dict[str, str] = {}
    unsummed: set[str] = set()                       # arrays some writer did not sum: read from disk
    for r in results:
        if r.digests is None:
            if r.images and not set(r.images) <= covered:
                seal_btf(path)                       # (no digests for its images: read them)
                return
            continue
        for name in SEALED_BY_WRITER:
            if name in r.digests["sums"]:
                sums[name] += r.digests["sums"][name]
            elif r.digests["images"]:
                unsummed.add(name)
        files.update(r.digests["files"])
        covered.update(tuple(i) for i in r.digests["images"])
    fps = {}
    for name in SEALED_BY_WRITER:
        if name in unsummed:
            continue
        arr = root[name]
        shape = tuple(arr.shape)
        total = sums[name]
        # the images never written hold the fill value, as a read gives it: their units summed a
        # run of up to 64 MiB of images of one view at a time (as the digest from disk did)
        per_image = max(1, math.prod(shape[2:]) * arr.dtype.itemsize)
        k = max(1, min(shape[1], (64 << 20) // per_image))
        fill = None
        for v in range(shape[0]):
            l = 0
            while l < shape[1]:
                if (v, l) in covered:
                    l += 1
                    continue
                end = l
                while end < shape[1] and end - l < k and (v, end) not in covered:
                    end += 1
                if fill is None:
                    fill = np.full((1, k) + shape[2:], arr.fill_value, arr.dtype)
                total += units_sum(fill[:, :end - l], (v, l, 0, 0))
                l = end
        fp = fingerprint_of_sums(arr.dtype, shape, total)
        if fp is not None:
            fps[name] = fp
    seal_btf(path, fps, files)


#: Below this many images the work stays in this process (starting worker processes costs more).
MIN_IMAGES_FOR_POOL = 16


def _n_workers(workers: int | None, tasks: list[StateTask]) -> int:
    n_images = sum(len(t.state.images) for t in tasks)
    if len(tasks) <= 1 or (workers is None and n_images < MIN_IMAGES_FOR_POOL):
        return 1
    n = workers if workers else (os.cpu_count() or 1)
    return max(1, min(int(n), len(tasks)))


def _run(tasks: list[StateTask], workers: int, mapper: Callable | None):
    """Results of :func:`process_state` over ``tasks`` as they complete."""
    if not tasks:
        return
    if mapper is not None:
        yield from mapper(process_state, tasks)
        return
    if workers <= 1:
        for t in tasks:
            yield process_state(t)
        return
    # ``workers`` processes in all: this one and workers - 1 others (forked where that is safe,
    # :func:`_pool_context`, else spawned). Every state is offered to all, in one order, the
    # largest first (:func:`_largest_first`), and whoever claims a state first (a shared flag per
    # state) rectifies it. So this process works while the others start (a spawned one imports
    # for about 2 s of CPU; a forked one starts at once), a state never waits for a worker still
    # starting while this one is idle, and the last states to go are the smallest: the processes
    # finish within about one small state of each other (list scheduling, longest first).
    ctx = _pool_context()
    claims = ctx.Array("b", len(tasks))
    order = _largest_first(tasks)
    # the radiometry (a flat field of the camera's size) goes to each worker once, not with every state
    shared = tasks[0].radiometry if all(t.radiometry is tasks[0].radiometry for t in tasks) else None
    sent = [replace(t, radiometry=_SHARED) if shared is not None else t for t in tasks]
    with ProcessPoolExecutor(max_workers=workers - 1, mp_context=ctx, initializer=_init_worker,
                             initargs=(claims, shared, ctx.get_start_method() == "fork")) as pool:
        futures = {pool.submit(_claimed_state, sent[i], i): i for i in order}
        mine = set()
        for i in order:
            if _claim(claims, i):
                mine.add(i)
                yield process_state(tasks[i])
        for f, i in futures.items():
            if i in mine:
                f.cancel()                   # not sent yet: never sent (else it returns None at once)
        for f in as_completed([f for f, i in futures.items() if i not in mine]):
            yield f.result()


def _largest_first(tasks: list[StateTask]) -> list[int]:
    """The order the processes claim the states in: by their number of images, the largest first
    (a state's work grows with its images: on the 32-image flat scan at 800 x 800 texels about
    1.9 s of CPU for a state of one image, whose tags are detected, and 6 s for one of eight),
    in capture order among equals."""
    return sorted(range(len(tasks)), key=lambda i: -len(tasks[i].state.images))


_CLAIMS = None
_RADIOMETRY = None
_SHARED = "radiometry: the worker's (sent once)"

#: modules whose presence means a GL context may be live in this process (a fork would copy it)
_GL_MODULES = ("OpenGL", "pyrender", "OpenGL.EGL")


def _fork_safe() -> bool:
    """Whether worker processes may be forked from this one rather than spawned: a fork copies
    the parent as it is, so only where nothing that does not survive a fork is live:

    - no GL context (pyrender / PyOpenGL never imported: an EGL or OSMesa context, its driver
      threads and its device files do not survive a fork);
    - no other Python thread than zarr's (its I/O loop and the loop's executor, which zarr resets
      in a forked child: ``zarr.core.sync.reset_resources_after_fork``) and a rich progress bar's
      refresh thread (it only draws, in the parent; a lock it might hold at the fork is that of
      stderr, which the child replaces, :func:`_init_worker`). Another thread (a device session,
      a Dask client, a user's) may hold a lock the child would wait on forever: spawn then.

    OpenBLAS and OpenCV restart their thread pools in a forked child (both install fork handlers;
    tests/rectify/test_parallel.py rectifies in forked workers after this process used them)."""
    import multiprocessing as mp
    import sys
    import threading

    if "fork" not in mp.get_all_start_methods() or sys.platform != "linux":
        return False
    if any(m in sys.modules for m in _GL_MODULES):
        return False
    for t in threading.enumerate():
        if t is threading.main_thread():
            continue
        name = t.name or ""
        if name == "zarr_io" or name.startswith(("zarr_pool", "asyncio_")):
            continue
        if type(t).__name__ == "_RefreshThread" and type(t).__module__ == "rich.live":
            continue
        return False
    return True


def _pool_context():
    """The multiprocessing context of the worker pool: ``fork`` where :func:`_fork_safe`, else
    ``spawn``."""
    import multiprocessing as mp

    return mp.get_context("fork" if _fork_safe() else "spawn")


def _init_worker(claims, radiometry, forked: bool = False) -> None:
    global _CLAIMS, _RADIOMETRY
    import signal
    import sys

    if forked:
        # a forked worker: the signal handlers a spawned worker has (the parent's, which turn
        # SIGTERM into KeyboardInterrupt for its own clean stop, were copied), and stdout and
        # stderr anew (their buffers' locks were copied as they were, possibly held by the
        # parent's progress-bar thread at the fork)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        for name, fd in (("stdout", 1), ("stderr", 2)):
            try:
                setattr(sys, name, open(fd, "w", buffering=1, closefd=False,
                                        encoding=getattr(getattr(sys, name), "encoding", None) or "utf-8",
                                        errors="backslashreplace"))
            except (OSError, ValueError):
                pass
    _CLAIMS, _RADIOMETRY = claims, radiometry


def _claim(claims, i: int) -> bool:
    """Claim state ``i`` (True once, for the first process that asks)."""
    with claims.get_lock():
        if claims[i]:
            return False
        claims[i] = 1
        return True


def _claimed_state(task: StateTask, i: int) -> StateResult | None:
    """:func:`process_state` in a worker, unless another process claimed the state first."""
    if not _claim(_CLAIMS, i):
        return None
    if isinstance(task.radiometry, str) and task.radiometry == _SHARED:
        task = replace(task, radiometry=_RADIOMETRY)
    return process_state(task)


def _result_from_dict(d: dict, index: int) -> StateResult:
    nan = float("nan")
    per = []
    for r in d.get("per_image", []):
        r = dict(r)
        r["image"] = tuple(r["image"])
        for k in ("rms_px", "sigma_px"):
            r[k] = nan if r.get(k) is None else r[k]
        per.append(ImageResult(**r))
    kw = {k: d[k] for k in ("view_index", "signature", "ok", "reason", "rt", "n_tags", "n_tag_ids", "seconds")}
    return StateResult(index, images=[tuple(p) for p in d["images"]], per_image=per,
                       rms_px=nan if d.get("rms_px") is None else d["rms_px"],
                       sigma_px=nan if d.get("sigma_px") is None else d["sigma_px"],
                       reference=tuple(d["reference"]) if d.get("reference") else None,
                       oversample=tuple(d.get("oversample") or (0, 0)), **kw)


def _write_metadata(root: zarr.Group, results: list[StateResult], man, by_pair: dict, nv: int, nl: int,
                    led_distance_mm: float | None, light_actual: dict | None = None,
                    light_position: np.ndarray | None = None) -> None:
    """The per-image registration arrays and the report, rewritten whole (they are small)."""
    state = np.full((nv, nl), -1, np.int32)
    rt = np.full((nv, nl, 6), np.nan)
    shift = np.zeros((nv, nl, 2))
    sigma = np.full((nv, nl), np.nan)
    flagged = np.zeros((nv, nl), bool)
    measured = np.zeros((nv, nl), bool)
    vdm = np.full((nv, 2), np.nan)
    rectified = {}
    for s in results:
        for r in s.per_image:
            v, l = r.image
            rectified[f"{v},{l}"] = s.signature
            if r.rt is None:
                continue
            state[v, l] = s.state
            rt[v, l] = r.rt
            sh = r.shift
            if sh[3]:
                shift[v, l] = sh[:2]
            sigma[v, l] = r.sigma_px
            flagged[v, l] = bool(r.flagged)
            measured[v, l] = True
        if s.ok and s.rt is not None and not np.isfinite(vdm[s.view_index, 0]):
            R = cv2.Rodrigues(np.asarray(s.rt[:3]))[0]
            C = -R.T @ np.asarray(s.rt[3:])
            d = Direction.from_unit(C)
            vdm[s.view_index] = (d.theta_deg, d.phi_deg)
    act_v = np.full((nv, nl, 2), np.nan)
    act_l = np.full((nv, nl, 2), np.nan)
    for (v, l), rec in by_pair.items():
        if rec.view_actual is not None and v < nv and l < nl:
            act_v[v, l] = rec.view_actual
            act_l[v, l] = (light_actual or {}).get((v, l)) or rec.light_actual
    for name, arr in (("state", state), ("camera_pose_rt", rt), ("image_shift_px", shift), ("pose_sigma_px", sigma),
                      ("pose_flagged", flagged), ("measured", measured), ("view_dirs_measured", vdm),
                      ("view_dirs_actual", act_v), ("light_dirs_actual", act_l),
                      ("light_position", light_position if light_position is not None else
                       _light_positions(man, by_pair, nv, nl, led_distance_mm, light_actual))):
        root[name][...] = arr
    root.attrs.update({"registration": [s.as_dict() for s in results], "rectified": rectified,
                       "led_distance_mm": led_distance_mm,
                       "pose_convention": "x_cam = R(r) x_sample + t (mm), camera_pose_rt = (r, t)",
                       "light_position_convention": "homogeneous (x, y, z, w) in the sample frame, mm: "
                                                    "w = 0 a distant light's direction, w = 1 a point"})


@dataclass
class UncertaintyInputs:
    """The covariances the per-texel uncertainty starts from (beside each pose fit's own): the
    sensor's noise model ``(full well e-, read noise e-)`` (None: the manifest's), the camera model's
    intrinsics covariance (mrcal's layout; None: the model taken as exact) and, per image (view,
    light), its LED's ``(3 x 3 covariance of the unit direction, distance standard deviation mm)``
    (an image without one: its light direction taken as exact). Plain, picklable data."""

    noise: tuple[float, float] | None = None
    intrinsics_cov: list | None = None
    light_cov: dict = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)     # what the covariances came from, in words

    def describe(self, noise) -> dict:
        """The store's ``uncertainty`` attribute: which sources the standard deviations include."""
        digest = hashlib.sha256(json.dumps(
            [self.intrinsics_cov, sorted((f"{k[0]},{k[1]}", v) for k, v in self.light_cov.items())],
            default=float).encode()).hexdigest()
        from btfrig.rectify.uncertainty import MODEL_VERSION

        return {"method": "linearised propagation (btfrig.rectify.uncertainty)", "model_version": MODEL_VERSION,
                "noise_model": None if noise is None else {"full_well_e": noise[0], "read_noise_e": noise[1]},
                "camera_intrinsics": self.intrinsics_cov is not None,
                "light_directions": len(self.light_cov), "sources": list(self.sources), "inputs_sha256": digest}


def _led_cov(light_position: np.ndarray, light_cov: tuple | None) -> np.ndarray:
    """(3, 3) covariance of an image's LED position (``light_position`` homogeneous, w = 0 a
    distant light: that of its unit direction) from its ``(unit direction covariance, distance
    sd)`` (None: exact)."""
    from btfrig.rectify.uncertainty import led_position_cov

    cu, d_sd = light_cov if light_cov is not None else (np.zeros((3, 3)), 0.0)
    lp = np.asarray(light_position, float)
    if lp[3] == 0:
        return led_position_cov(lp[:3] / np.linalg.norm(lp[:3]), float("inf"), 0.0, 0.0, np.asarray(cu, float))
    L = lp[:3] / lp[3]
    dist = float(np.linalg.norm(L))
    return led_position_cov(L / dist, dist, 0.0, float(d_sd), np.asarray(cu, float))


def _write_image_direction_sd(arrays: dict, img: Image, rt, cov_rt, light_position: np.ndarray, cov_light: np.ndarray,
                              points: np.ndarray, file_digests: dict | None = None) -> list[tuple[str, np.ndarray]]:
    """One image's texel view and light direction standard deviations into ``arrays``
    (``view_dir_sd_deg``, ``light_dir_sd_deg``; nothing for a pose or a covariance not finite).
    Returns (array name, the image's block as the array now holds it: the fill value where
    nothing was written) for the seal's units sums."""
    from btfrig.rectify.uncertainty import direction_sds

    rt, cov_rt = np.asarray(rt, float), np.asarray(cov_rt, float)
    names = ("view_dir_sd_deg", "light_dir_sd_deg")
    if not (np.all(np.isfinite(rt)) and np.all(np.isfinite(cov_rt))):
        return [(name, np.full((1, 1) + tuple(arrays[name].shape[2:]), arrays[name].fill_value, arrays[name].dtype))
                for name in names]
    at = (slice(img[0], img[0] + 1), slice(img[1], img[1] + 1))
    out = []
    for name, sd in zip(names, direction_sds(rt, cov_rt, light_position, cov_light, points)):
        block = sd.astype(arrays[name].dtype)[None, None]
        write_region(arrays[name], block, at, threads=1, file_digests=file_digests)
        out.append((name, block))
    return out


def _write_direction_sd(root: zarr.Group, sample_size_mm: tuple[float, float], n_x: int, light_cov: dict,
                        written: set = frozenset()) -> dict[str, int]:
    """The LED position's covariance of every measured image (``light_position_cov``) and, of the
    measured images not in ``written`` (those a state's process wrote them for,
    :func:`process_state`: the images copied from the previous store, another mapper's), the
    texels' view and light direction standard deviations from the stored pose covariance and LED
    position (:func:`_write_image_direction_sd`). Returns the units sums of what it wrote
    (:func:`_seal`)."""
    points = texel_points(sample_size_mm, n_x)
    measured = np.asarray(root["measured"][...], bool)
    lpos = np.asarray(root["light_position"][...], float)
    lcov = np.full(lpos.shape[:2] + (3, 3), np.nan)
    # the small per-image arrays read whole, the outputs' handles opened once (each root[name]
    # reads the array's metadata again)
    rts = np.asarray(root["camera_pose_rt"][...], float)
    covs = np.asarray(root["camera_pose_cov"][...], float)
    arrays = {name: root[name] for name in ("view_dir_sd_deg", "light_dir_sd_deg")}
    sums = dict.fromkeys(arrays, 0)
    for v, l in zip(*np.nonzero(measured)):
        img = (int(v), int(l))
        lcov[v, l] = _led_cov(lpos[v, l], light_cov.get(img))
        if img not in written:
            for name, block in _write_image_direction_sd(arrays, img, rts[v, l], covs[v, l], lpos[v, l], lcov[v, l],
                                                         points):
                sums[name] += units_sum(block, img + (0, 0))
    root["light_position_cov"][...] = lcov
    return sums


def used_mapping(root, view_index: int, light_index: int, pts_mm: np.ndarray) -> np.ndarray:
    """The camera pixels (N, 2) that the rectifier read board points ``pts_mm`` (N, 2) from, for
    image (view, light) of an open ``btf.zarr`` group: its camera model, the image's pose and its
    refinement shift."""
    camera = CameraModel.from_dict(dict(root.attrs["camera_model"]))
    rt = np.asarray(root["camera_pose_rt"][view_index, light_index], float)
    if not np.all(np.isfinite(rt)):
        raise RectifyError(f"image view {view_index} light {light_index} was not registered")
    return project_board(camera, rt, np.asarray(pts_mm, float)) + np.asarray(root["image_shift_px"][view_index, light_index])
