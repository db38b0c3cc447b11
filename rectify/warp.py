"""One resampling: texel grid -> sample plane -> pose -> lens model -> camera pixels, one remap.

Texel (row i, column j) of an n_y x n_x grid covers the sample square
x in [-w/2 + j p, -w/2 + (j+1) p], y in [h/2 - (i+1) p, h/2 - i p] (row 0 at +y, seen from above,
pitch p = w / n_x). Its value is the mean of the image over that square's footprint: the square is
sampled at s_x x s_y points (the centres of equal sub-squares), each mapped through the pose and
the camera model (``CameraModel.project``: any mrcal lens model) straight to the distorted camera
pixel it was seen at, and read bilinearly from the HDR image; no intermediate undistorted or warped
image exists, so the data are resampled once. The sub-sampling follows the footprint: s is chosen
per axis so the sample points are at most ``max_step_px`` apart in the image, which makes the mean
an area sample when the output is coarser than the camera (downsampling) and a plain bilinear read
when it is finer. Float in, float out.

Validity, per texel: every one of its sample points falls inside the image on valid HDR pixels
(the validity mask is remapped with the same map), and the texel is not within ``border_px``
camera pixels of the sample's edge, where a camera pixel mixes sample and board.

:class:`TexelMap` is built once per pose (per joint state) and applied to every image taken with
it; a per-image sub-pixel shift (the image-based refinement) is added to the map, not resampled.
Every sub-sample is projected exactly (mrcal's projection costs ~0.15 us a point: 0.3 s for the
2.3 M points of an 800 x 800 grid at 1.5 px per texel), in bands of rows so memory stays bounded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from btfrig.calibration.camera import CameraModel
from btfrig.rectify.pose import project_board



@dataclass
class TexelMap:
    """Where every sub-sample of every texel is read from in the camera image."""

    mx: np.ndarray            # (n_y * s_y, n_x * s_x) float32, distorted pixel x
    my: np.ndarray            # same, pixel y
    s_x: int
    s_y: int
    n_x: int
    n_y: int
    border: np.ndarray        # (n_y, n_x) bool: texels that mix sample and board
    footprint_px: tuple[float, float]   # largest texel extent in the image along texel x and y

    @property
    def shape(self) -> tuple[int, int]:
        return self.n_y, self.n_x


def _texel_corners(sample_size_mm: tuple[float, float], n_x: int) -> tuple[np.ndarray, float, int]:
    """(n_y + 1, n_x + 1, 2) board coordinates of the texel corners, the pitch, n_y."""
    w, h = sample_size_mm
    pitch = w / n_x
    n_y = int(round(h / pitch))
    xs = -w / 2 + np.arange(n_x + 1) * pitch
    ys = h / 2 - np.arange(n_y + 1) * pitch
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X, Y], axis=-1), pitch, n_y


def _project_grid(camera: CameraModel, rt: np.ndarray, grid_mm: np.ndarray, band: int = 256) -> np.ndarray:
    """Pixels (H, W, 2) of a board grid (H, W, 2), projected in bands of rows (bounded memory)."""
    out = np.empty(grid_mm.shape[:2] + (2,), np.float64)
    for r0 in range(0, grid_mm.shape[0], band):
        out[r0:r0 + band] = project_board(camera, rt, grid_mm[r0:r0 + band])
    return out


def texel_map(camera: CameraModel, rt: np.ndarray, sample_size_mm: tuple[float, float], n_x: int, *,
              max_step_px: float = 0.5, max_oversample: int = 16, border_px: float = 1.0) -> TexelMap:
    """The resampling map of a pose ``rt`` (x_cam = R x_sample + t) for an n_x-wide texel grid."""
    corners, pitch, n_y = _texel_corners(sample_size_mm, n_x)
    qc = project_board(camera, rt, corners)                        # (n_y+1, n_x+1, 2)
    fx = np.linalg.norm(np.diff(qc, axis=1), axis=-1)              # (n_y+1, n_x) along texel x
    fy = np.linalg.norm(np.diff(qc, axis=0), axis=-1)              # (n_y, n_x+1) along texel y
    fpx, fpy = float(fx.max()), float(fy.max())
    s_x = int(np.clip(np.ceil(fpx / max_step_px), 1, max_oversample))
    s_y = int(np.clip(np.ceil(fpy / max_step_px), 1, max_oversample))
    w, h = sample_size_mm
    xs = -w / 2 + (np.arange(n_x * s_x) + 0.5) * pitch / s_x
    ys = h / 2 - (np.arange(n_y * s_y) + 0.5) * pitch / s_y
    X, Y = np.meshgrid(xs, ys)
    q = _project_grid(camera, rt, np.stack([X, Y], axis=-1))
    # texels within border_px of the sample's edge (in image pixels, along each texel axis)
    tx = 0.5 * (fx[:-1] + fx[1:])                                   # (n_y, n_x) texel extent along x
    ty = 0.5 * (fy[:, :-1] + fy[:, 1:])
    j = np.arange(n_x)[None, :]
    i = np.arange(n_y)[:, None]
    dist = np.minimum.reduce([j * tx, (n_x - 1 - j) * tx, i * ty, (n_y - 1 - i) * ty])
    border = dist < border_px
    return TexelMap(q[..., 0].astype(np.float32), q[..., 1].astype(np.float32), s_x, s_y, n_x, n_y,
                    border, (fpx, fpy))


def apply_map(tmap: TexelMap, rgb: np.ndarray, valid: np.ndarray | None = None,
              shift_px: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Rectified texels (n_y, n_x, 3) float32 and their validity (n_y, n_x) bool; ``shift_px`` is
    added to the map (the image's own sub-pixel shift against its joint state)."""
    mx, my = tmap.mx, tmap.my
    if shift_px[0] or shift_px[1]:
        mx = mx + np.float32(shift_px[0])
        my = my + np.float32(shift_px[1])
    img = np.ascontiguousarray(rgb, dtype=np.float32)
    out = np.empty(mx.shape + (img.shape[2],), np.float32)
    # cv2.remap takes maps of at most 32767 columns/rows: go in bands
    band = 4096
    h_img, w_img = img.shape[:2]
    inside = (mx >= 0) & (my >= 0) & (mx <= w_img - 1) & (my <= h_img - 1)
    vm = None if valid is None or valid.all() else np.ascontiguousarray(valid, dtype=np.float32)
    for r0 in range(0, mx.shape[0], band):
        sl = slice(r0, r0 + band)
        out[sl] = cv2.remap(img, mx[sl], my[sl], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=(0, 0, 0)).reshape(out[sl].shape)
        if vm is not None:
            inside[sl] &= cv2.remap(vm, mx[sl], my[sl], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                    borderValue=0) > 0.999
    ny, nx, sy, sx = tmap.n_y, tmap.n_x, tmap.s_y, tmap.s_x
    if sx == sy == 1:
        rect, ok = out, inside
    else:
        # the mean of each texel's s_y x s_x block: INTER_AREA at an integer factor is exactly
        # that box mean (and many times faster than a reshaped numpy mean); a texel is valid when
        # all its sub-samples are
        rect = cv2.resize(out, (nx, ny), interpolation=cv2.INTER_AREA).reshape(ny, nx, -1)
        frac = cv2.resize(inside.astype(np.float32), (nx, ny), interpolation=cv2.INTER_AREA)
        ok = frac > 1.0 - 0.5 / (sx * sy)
    ok = ok & ~tmap.border
    return rect.astype(np.float32), ok


def rectify_image(rgb: np.ndarray, valid: np.ndarray | None, rt: np.ndarray, camera: CameraModel,
                  sample_size_mm: tuple[float, float], n_x: int, **kw) -> tuple[np.ndarray, np.ndarray]:
    """One image with its pose: :func:`texel_map` then :func:`apply_map`."""
    return apply_map(texel_map(camera, rt, sample_size_mm, n_x, **kw), rgb, valid)


__all__ = ["TexelMap", "texel_map", "apply_map", "rectify_image"]
