"""Rectifying a scan: every HDR image -> the sample plane -> ``btf.zarr``.

The unit of registration is the *joint state* (:mod:`btfrig.rectify.states`): the images taken with
the camera and the sample in one place. The board is detected in every image of a state and one
board-to-image mapping is fitted to the corners of all of them (grazing or dark lights that hide
some tags do not cost the state its registration). Each image's own corners are then checked
against the state's mapping: an image that disagrees (it moved, or its detection is wrong) is
flagged in the registration report, not silently used.

A state whose images show too few tags cannot be registered: its images are marked not measured
in ``btf.zarr`` and listed in the summary; the rest of the scan is rectified
(:attr:`RectifySummary.failed`; the command line exits 2, bad input).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from btfrig.calibration.camera import CameraModel
from btfrig.rectify.fiducials import BoardDetection, detect_board, view_direction_from_detection
from btfrig.rectify.states import JointState, joint_states
from btfrig.rectify.warp import rectify_image

from btfrig.core.board import FiducialBoard
from btfrig.core.errors import InputError
from btfrig.core.io import atomic_dir, read_exr
from btfrig.formats.btfzarr import create_btf, seal_btf
from btfrig.formats.scan import ScanFolder, record_sources

#: An image whose own corners miss its state's mapping by more than this (RMS, px) beyond the
#: state's own fit residual is flagged: it was not taken where the others were.
INCONSISTENT_PX = 0.5


class RectifyError(InputError):
    """A scan that cannot be rectified (images missing, no fiducials found)."""


@dataclass
class StateRegistration:
    """How one joint state was registered (one entry of the registration report)."""

    state: int
    view_index: int
    images: list[tuple[int, int]]
    n_tags: int = 0                     # most tags found in one image of the state
    n_images_detected: int = 0          # images whose own detection could be fitted
    rms_px: float = float("nan")        # corner RMS (per point) under the state's mapping
    measured_view: tuple[float, float] | None = None
    ok: bool = False
    reason: str = ""
    image_rms_px: dict[tuple[int, int], float] = field(default_factory=dict)
    flagged: dict[tuple[int, int], str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"state": self.state, "view_index": self.view_index, "images": [list(p) for p in self.images],
                "n_tags": self.n_tags, "n_images_detected": self.n_images_detected,
                "rms_px": None if not np.isfinite(self.rms_px) else float(self.rms_px),
                "measured_view": list(self.measured_view) if self.measured_view else None,
                "ok": self.ok, "reason": self.reason,
                "image_rms_px": [[v, l, (None if not np.isfinite(r) else float(r))]
                                 for (v, l), r in sorted(self.image_rms_px.items())],
                "flagged": [[v, l, why] for (v, l), why in sorted(self.flagged.items())]}


@dataclass
class RectifySummary:
    out: Path
    shape: tuple[int, ...]
    pitch_mm: float
    states: list[StateRegistration] = field(default_factory=list)
    valid_fraction: float = 0.0

    @property
    def failed(self) -> list[StateRegistration]:
        """States that could not be registered (their images are not measured)."""
        return [s for s in self.states if not s.ok]

    @property
    def flagged(self) -> list[tuple[int, int, str]]:
        """Images whose pose is uncertain: (view, light, why)."""
        return [(v, l, why) for s in self.states for (v, l), why in sorted(s.flagged.items())]


def _rms(H: np.ndarray, det: BoardDetection) -> float:
    proj = cv2.perspectiveTransform(det.board_mm.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((proj - det.image_px) ** 2, axis=1))))


def register_state(state: JointState, detections: dict[tuple[int, int], BoardDetection],
                   camera: CameraModel, min_tags: int = 2) -> tuple[StateRegistration, np.ndarray | None]:
    """Fit one board-to-image homography to the corners of every image of a state.

    Returns the registration record and the homography (board mm -> ideal pixel), None when no
    image of the state shows ``min_tags`` tags."""
    reg = StateRegistration(state.index, state.view_index, list(state.images))
    usable = {p: d for p, d in detections.items() if d.H is not None and d.n_tags >= min_tags}
    reg.n_tags = max((d.n_tags for d in detections.values()), default=0)
    reg.n_images_detected = len(usable)
    if not usable:
        reg.reason = (f"fewer than {min_tags} fiducial tags found in any of its {len(state.images)} images "
                      f"(most: {reg.n_tags})")
        return reg, None
    brd = np.concatenate([d.board_mm for d in usable.values()])
    img = np.concatenate([d.image_px for d in usable.values()])
    H, _ = cv2.findHomography(brd, img, 0)
    if H is None:
        reg.reason = "the homography fit failed (degenerate corner layout)"
        return reg, None
    proj = cv2.perspectiveTransform(brd.reshape(-1, 1, 2), H).reshape(-1, 2)
    reg.rms_px = float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=1))))
    for p, d in usable.items():
        r = _rms(H, d)
        reg.image_rms_px[p] = r
        if r > reg.rms_px + INCONSISTENT_PX and r > 2 * d.rms_px + INCONSISTENT_PX:
            reg.flagged[p] = (f"its own corners miss the joint state's pose by {r:.2f} px RMS "
                              f"(its own fit: {d.rms_px:.2f} px): the camera or sample moved")
    best = max(usable.values(), key=lambda d: (d.n_tags, -d.rms_px))
    merged = BoardDetection(best.tag_ids, img, brd, H, reg.rms_px)
    reg.measured_view = view_direction_from_detection(merged, camera)
    reg.ok = True
    return reg, H


def rectify_scan(folder: ScanFolder, camera: CameraModel, board: FiducialBoard,
                 sample_size_mm: tuple[float, float], resolution_px: int, dtype: str = "float16",
                 out: Path | None = None, oversample: int = 4, min_tags: int = 2,
                 on_image: Callable[[], None] | None = None) -> RectifySummary:
    man = folder.manifest()
    view_dirs = np.asarray(man["view_dirs"], dtype=np.float64)
    light_dirs = np.asarray(man["light_dirs"], dtype=np.float64)
    nv, nl = len(view_dirs), len(light_dirs)
    # every HDR image is checked against its journaled sha256 before it is used
    by_pair = folder.verified_records(("hdr",))
    wanted = [tuple(p) for p in man.get("pairs") or [(v, l) for v in range(nv) for l in range(nl)]]
    missing = [p for p in wanted if p not in by_pair]
    if missing:
        raise RectifyError(f"{folder.root}: {len(missing)} of {len(wanted)} images are not captured yet "
                           f"(first: view {missing[0][0]}, light {missing[0][1]}); resume the scan first")
    states = joint_states(man, [by_pair[p] for p in wanted])
    pitch = sample_size_mm[0] / resolution_px
    n_y = int(round(sample_size_mm[1] / pitch))
    out = Path(out) if out else folder.btf_path
    # written under a temporary name and renamed when complete: never a half-written btf.zarr
    with atomic_dir(out) as tmp:
        root = create_btf(tmp, nv, nl, n_y, resolution_px, view_dirs, light_dirs, pitch, dtype,
                          attrs={"source_scan": str(folder.root.resolve()), "camera_model": camera.as_dict(),
                                 "sources": record_sources([by_pair[p] for p in wanted])})
        summary = RectifySummary(out, (nv, nl, n_y, resolution_px, 3), pitch)
        measured = np.zeros((nv, nl), bool)
        state_of = np.full((nv, nl), -1, np.int32)
        homographies = np.full((len(states), 3, 3), np.nan)
        measured_dirs = np.full((nv, 2), np.nan)
        valid_sum, n_done = 0.0, 0
        for st in states:
            images = {p: read_exr(folder.hdr_path(*p)) for p in st.images}
            dets = {p: detect_board(rgb, board, camera) for p, (rgb, _) in images.items()}
            reg, H = register_state(st, dets, camera, min_tags)
            summary.states.append(reg)
            if H is None:
                for _ in st.images:
                    if on_image:
                        on_image()
                continue
            homographies[st.index] = H
            if reg.measured_view is not None and not np.isfinite(measured_dirs[st.view_index, 0]):
                measured_dirs[st.view_index] = reg.measured_view
            for (v, l), (rgb, valid) in images.items():
                rect, ok = rectify_image(rgb, valid, H, camera, sample_size_mm, resolution_px, oversample)
                root["btf"][v, l] = rect.astype(dtype)
                root["valid"][v, l] = ok
                measured[v, l] = True
                state_of[v, l] = st.index
                valid_sum += float(ok.mean())
                n_done += 1
                if on_image:
                    on_image()
        root.create_array("view_dirs_measured", data=measured_dirs)
        root.create_array("state", data=state_of)
        root.create_array("homography", data=homographies)
        # Per image, the directions the rig reported (kinematics at the measured joint positions, the
        # LED actually lit); NaN where the rig does not report them.
        act_v = np.full((nv, nl, 2), np.nan)
        act_l = np.full((nv, nl, 2), np.nan)
        for (v, l), rec in by_pair.items():
            if "view_actual" in rec and v < nv and l < nl:
                act_v[v, l] = rec["view_actual"]
                act_l[v, l] = rec["light_actual"]
        root.create_array("view_dirs_actual", data=act_v)
        root.create_array("light_dirs_actual", data=act_l)
        root.create_array("measured", data=measured)
        root.attrs["registration"] = [r.as_dict() for r in summary.states]
        root.attrs["joint_states"] = [s.as_dict() for s in states]
        summary.valid_fraction = valid_sum / n_done if n_done else 0.0
        seal_btf(tmp)
    return summary


def used_mapping(root, view_index: int, light_index: int, pts_mm: np.ndarray) -> np.ndarray:
    """The camera pixels (N, 2) that the rectifier read board points ``pts_mm`` (N, 2) from, for
    image (view, light) of an open ``btf.zarr`` group (its camera model and registration)."""
    camera = CameraModel.from_dict(dict(root.attrs["camera_model"]))
    s = int(root["state"][view_index, light_index])
    if s < 0:
        raise RectifyError(f"image view {view_index} light {light_index} was not registered")
    H = np.asarray(root["homography"][s], float)
    ideal = cv2.perspectiveTransform(np.asarray(pts_mm, float).reshape(-1, 1, 2), H).reshape(-1, 2)
    return camera.distort_pixels(ideal)
