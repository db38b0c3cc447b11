"""Rectifying a scan: every HDR image -> the sample plane -> ``btf.zarr``.

The camera does not move between the lights of one view, so the board is detected in every image of
a view and the detection with the most tags (then the lowest corner RMS) gives that view's
homography; grazing or dark lights that hide some tags do not cost the view its registration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from btfrig.calibration.camera import CameraModel
from btfrig.rectify.fiducials import BoardDetection, detect_board, view_direction_from_detection
from btfrig.rectify.warp import rectify_image

from btfrig.core.board import FiducialBoard
from btfrig.core.errors import InputError
from btfrig.core.io import read_exr
from btfrig.formats.btfzarr import create_btf
from btfrig.formats.scan import ScanFolder


class RectifyError(InputError):
    """A scan that cannot be rectified (images missing, no fiducials found)."""


@dataclass
class ViewRegistration:
    view_index: int
    n_tags: int
    rms_px: float
    light_index: int
    measured_view: tuple[float, float] | None

    def as_dict(self) -> dict:
        return self.__dict__.copy()


@dataclass
class RectifySummary:
    out: Path
    shape: tuple[int, ...]
    pitch_mm: float
    views: list[ViewRegistration] = field(default_factory=list)
    valid_fraction: float = 0.0


def rectify_scan(folder: ScanFolder, camera: CameraModel, board: FiducialBoard,
                 sample_size_mm: tuple[float, float], resolution_px: int, dtype: str = "float16",
                 out: Path | None = None, oversample: int = 4, min_tags: int = 2,
                 on_image: Callable[[], None] | None = None) -> RectifySummary:
    man = folder.manifest()
    view_dirs = np.asarray(man["view_dirs"], dtype=np.float64)
    light_dirs = np.asarray(man["light_dirs"], dtype=np.float64)
    nv, nl = len(view_dirs), len(light_dirs)
    journal = folder.read_journal().records
    by_pair = {(r["view_index"], r["light_index"]): r for r in journal.values()}
    wanted = [tuple(p) for p in man.get("pairs") or [(v, l) for v in range(nv) for l in range(nl)]]
    missing = [p for p in wanted if p not in by_pair]
    if missing:
        raise RectifyError(f"{folder.root}: {len(missing)} of {len(wanted)} images are not captured yet "
                           f"(first: view {missing[0][0]}, light {missing[0][1]}); resume the scan first")
    measured = np.zeros((nv, nl), bool)
    for v, l in wanted:
        measured[v, l] = True
    pitch = sample_size_mm[0] / resolution_px
    n_y = int(round(sample_size_mm[1] / pitch))
    out = Path(out) if out else folder.btf_path
    root = create_btf(out, nv, nl, n_y, resolution_px, view_dirs, light_dirs, pitch, dtype,
                      attrs={"source_scan": str(folder.root.resolve()), "camera_model": camera.as_dict()})
    summary = RectifySummary(out, (nv, nl, n_y, resolution_px, 3), pitch)
    measured_dirs = np.full((nv, 2), np.nan)
    valid_sum = 0.0
    for v in range(nv):
        images = {l: read_exr(folder.hdr_path(v, l)) for l in range(nl) if measured[v, l]}
        best: tuple[BoardDetection, int] | None = None
        for l, (rgb, _) in images.items():
            det = detect_board(rgb, board, camera)
            if det.H is None:
                continue
            if best is None or (det.n_tags, -det.rms_px) > (best[0].n_tags, -best[0].rms_px):
                best = (det, l)
        if best is None or best[0].n_tags < min_tags:
            raise RectifyError(f"{folder.root}: view {v} (theta {view_dirs[v, 0]:g}, phi {view_dirs[v, 1]:g}): "
                               f"fewer than {min_tags} fiducial tags found in any of its {nl} images")
        det, l_best = best
        mv = view_direction_from_detection(det, camera)
        if mv is not None:
            measured_dirs[v] = mv
        summary.views.append(ViewRegistration(v, det.n_tags, det.rms_px, l_best, mv))
        for l, (rgb, valid) in images.items():
            rect, ok = rectify_image(rgb, valid, det.H, camera, sample_size_mm, resolution_px, oversample)
            root["btf"][v, l] = rect.astype(dtype)
            root["valid"][v, l] = ok
            valid_sum += float(ok.mean())
            if on_image:
                on_image()
    root.create_array("view_dirs_measured", data=measured_dirs)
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
    root.attrs["registration"] = [r.as_dict() for r in summary.views]
    summary.valid_fraction = valid_sum / len(wanted)
    return summary
