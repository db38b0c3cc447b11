"""The sample-plane pose of one joint state, from the fiducials of all its images.

Every image of a joint state sees the board from the same place, so their tag corners are pooled
into one pose fit through the calibrated camera model (:func:`btfrig.calibration.pose.solve_pose`:
PnP seed on the model's normalised coordinates, then Levenberg-Marquardt on the pixel
reprojection error through ``CameraModel.project``), board corners at z = 0 of the sample frame.

Outliers are rejected by their fit residual: a tag whose corners miss the pooled pose by more
than ``max(4 sigma, 0.3 px)`` RMS (sigma the robust scatter of all tags' residuals) is dropped and
the pose refitted. Before that, each image with enough tags gets its own pose: an image whose own
pose maps the sample more than ``max(0.1 px, 5 sigma)`` from the median of all images' is not part
of the state (the camera or the sample moved while the joints did not say so); it keeps its own
pose and is flagged.

Uncertainty: the pose covariance (``sigma^2 (J^T J)^-1``) is propagated to the mapping of a grid
over the sample: ``mapping_sigma_px`` is the largest 1-sigma displacement (worst direction) of a
sample point in the image. A pose whose mapping sigma exceeds ``max_sigma_px`` (too few tags, all
on one side, tags a few pixels high) is flagged as uncertain. The covariance accounts for the
corner noise the residuals show, not for a biased model (a wrong calibration): that shows in the
residuals instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from btfrig.calibration.camera import CameraModel
from btfrig.calibration.pose import PoseError, PoseFit, solve_pose
from btfrig.rectify.fiducials import BoardDetection

Image = tuple[int, int]

#: A pose whose mapping of the sample is uncertain by more than this (1 sigma, px) is flagged.
MAX_SIGMA_PX = 0.1
#: Absolute floor of the tag-residual rejection threshold (px RMS over the tag's corners).
MIN_REJECT_PX = 0.3
#: An image whose own pose maps the sample more than this (or 5 sigma) away from the others' moved.
MOVED_PX = 0.1


@dataclass
class StatePose:
    """A fitted pose (x_cam = R x_sample + t) and how well it is determined."""

    fit: PoseFit
    images: list[Image]                       # the images whose corners it was fitted to
    n_tags: int                               # tag observations used (over all images)
    n_tag_ids: int                            # distinct tags used
    mapping_sigma_px: float
    image_rms_px: dict[Image, float] = field(default_factory=dict)
    rejected: list[tuple[Image, int, str]] = field(default_factory=list)   # (image, tag, why)
    corners_mm: np.ndarray | None = None      # (N, 3) the board points the pose was fitted to

    @property
    def rt(self) -> np.ndarray:
        return self.fit.rt

    @property
    def rms_px(self) -> float:
        return self.fit.rms_px


def board_points(board_mm: np.ndarray) -> np.ndarray:
    return np.concatenate([board_mm, np.zeros((len(board_mm), 1))], axis=1)


def project_board(camera: CameraModel, rt: np.ndarray, pts_mm: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of board points (..., 2) under pose ``rt``."""
    R = cv2.Rodrigues(np.asarray(rt[:3], float))[0]
    p = np.asarray(pts_mm, float)
    p3 = p[..., 0, None] * R[:, 0] + p[..., 1, None] * R[:, 1] + np.asarray(rt[3:], float)
    return camera.project(p3)


def mapping_sigma(camera: CameraModel, fit: PoseFit, grid_mm: np.ndarray, eps: float = 1e-6) -> float:
    """Largest 1-sigma image displacement (px, worst direction) of the ``grid_mm`` points under
    the pose covariance."""
    J = np.zeros((len(grid_mm), 2, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, :, k] = (project_board(camera, fit.rt + d, grid_mm) - project_board(camera, fit.rt - d, grid_mm)) / (2 * eps)
    cov = np.einsum("nik,kl,njl->nij", J, fit.cov_rt, J)
    ev = np.linalg.eigvalsh(cov)
    return float(np.sqrt(max(float(ev.max()), 0.0)))


def _tag_rms(camera: CameraModel, rt: np.ndarray, corners_px: np.ndarray, board_mm: np.ndarray) -> float:
    d = project_board(camera, rt, board_mm) - corners_px
    return float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))


def fit_pose(camera: CameraModel, detections: dict[Image, BoardDetection], grid_mm: np.ndarray,
             min_tags: int = 2) -> StatePose:
    """One pose from the used tags of every image in ``detections`` (module docstring).

    Raises :class:`PoseError` when fewer than ``min_tags`` tags remain or the fit is degenerate."""
    obs = [(img, t) for img, det in detections.items() for t in det.used]
    rejected: list[tuple[Image, int, str]] = []
    for _ in range(3):
        if len({t.tag_id for _, t in obs}) < min_tags:
            raise PoseError(f"{len({t.tag_id for _, t in obs})} usable tags; at least {min_tags} are needed")
        pts = board_points(np.concatenate([t.board_mm for _, t in obs]))
        px = np.concatenate([t.corners_px for _, t in obs])
        fit = solve_pose(camera, pts, px)
        res = np.array([_tag_rms(camera, fit.rt, t.corners_px, t.board_mm) for _, t in obs])
        sig = 1.4826 * float(np.median(res)) + 1e-4
        limit = max(4.0 * sig, MIN_REJECT_PX)
        bad = res > limit
        if not bad.any():
            break
        for (img, t), r in zip(obs, res):
            if r > limit:
                rejected.append((img, t.tag_id, f"reprojection residual {r:.2f} px under the joint state's pose "
                                                f"(limit {limit:.2f} px)"))
        obs = [o for o, b in zip(obs, bad) if not b]
    images = sorted({img for img, _ in obs})
    per_image = {}
    for img in images:
        own = [t for i, t in obs if i == img]
        per_image[img] = float(np.sqrt(np.mean([_tag_rms(camera, fit.rt, t.corners_px, t.board_mm) ** 2 for t in own])))
    return StatePose(fit, images, len(obs), len({t.tag_id for _, t in obs}), mapping_sigma(camera, fit, grid_mm),
                     per_image, rejected, pts)


@dataclass
class StateFit:
    """The poses of one joint state: the shared one and those of images that moved."""

    pose: StatePose | None
    own: dict[Image, StatePose] = field(default_factory=dict)     # images that moved: their own pose
    reason: str = ""                                              # why there is no shared pose
    # images whose own pose agrees with the others': how closely that was checked (px)
    checked: dict[Image, float] = field(default_factory=dict)


def _moved_images(camera: CameraModel, usable: dict[Image, BoardDetection], grid_mm: np.ndarray,
                  min_tags: int) -> tuple[list[Image], dict[Image, float]]:
    """Images whose own pose maps the sample elsewhere than the others' (beyond
    ``max(MOVED_PX, 5 sigma)``, against the median mapping of all images with a pose of their own);
    with no majority that agrees, every image with a pose of its own. Also the images found in
    place, with the tolerance they were checked to."""
    own: dict[Image, StatePose] = {}
    for img, d in usable.items():
        try:
            own[img] = fit_pose(camera, {img: d}, grid_mm, min_tags)
        except PoseError:
            continue
    if len(own) < 2:
        return [], {}
    maps = {img: project_board(camera, f.rt, grid_mm) for img, f in own.items()}
    tol = {img: max(MOVED_PX, 5.0 * f.mapping_sigma_px) for img, f in own.items()}
    med = np.median(np.stack(list(maps.values())), axis=0)
    moved = [img for img in own if float(np.abs(maps[img] - med).max()) > tol[img]]
    if 2 * len(moved) >= len(own):
        # no majority agrees (e.g. two images a pixel apart): none is trusted for the others,
        # each image with tags keeps its own pose
        return list(own), {}
    return moved, {img: tol[img] for img in own if img not in moved}


def fit_state(camera: CameraModel, detections: dict[Image, BoardDetection], grid_mm: np.ndarray,
              min_tags: int = 2) -> StateFit:
    """The shared pose of a joint state; images whose own pose disagrees with the others' are
    split off and get their own pose (module docstring)."""
    usable = {img: d for img, d in detections.items() if d.n_tags > 0}
    if not usable:
        most = max((len(d.tags) for d in detections.values()), default=0)
        return StateFit(None, reason=f"no usable fiducial tags in any of its {len(detections)} images "
                                     f"(most detected in one image: {most})")
    moved, checked = _moved_images(camera, usable, grid_mm, min_tags) if len(usable) > 1 else ([], {})
    keep = {img: d for img, d in usable.items() if img not in moved}
    out = StateFit(None, checked=checked)
    try:
        out.pose = fit_pose(camera, keep, grid_mm, min_tags)
    except PoseError as exc:
        out.reason = f"no pose: {exc}"
    for img in moved:
        out.own[img] = fit_pose(camera, {img: usable[img]}, grid_mm, min_tags)
    return out
