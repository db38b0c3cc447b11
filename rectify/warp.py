"""Warping an image of the board to the sample plane: the rectified texel grid.

Texel (row i, column j) of an n_y x n_x grid covers the board square
x in [-w/2 + j p, -w/2 + (j+1) p], y in [h/2 - (i+1) p, h/2 - i p] (row 0 at +y, seen from above,
pitch p = w / n_x). Its value is the mean of the image over that square: the square is sampled at
``oversample`` x ``oversample`` points, each mapped through the homography (board mm -> ideal
pixel), then through the lens distortion, and read bilinearly from the image. A texel is valid
when every one of its sample points falls on a valid image pixel.
"""

from __future__ import annotations

import cv2
import numpy as np
from btfrig.calibration.camera import CameraModel

from btfrig.formats.btfzarr import texel_grid


def rectify_image(rgb: np.ndarray, valid: np.ndarray | None, H: np.ndarray, camera: CameraModel,
                  sample_size_mm: tuple[float, float], n_x: int, oversample: int = 4
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Rectified texels (n_y, n_x, 3) float32 and their validity (n_y, n_x) bool."""
    grid, _ = texel_grid(sample_size_mm, n_x, oversample)
    pts = cv2.perspectiveTransform(grid.reshape(-1, 1, 2).astype(np.float64), H).reshape(grid.shape)
    pts = camera.distort_pixels(pts)
    mx = pts[..., 0].astype(np.float32)
    my = pts[..., 1].astype(np.float32)
    out = cv2.remap(rgb.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(0, 0, 0))
    h_img, w_img = rgb.shape[:2]
    inside = (mx >= 0) & (my >= 0) & (mx <= w_img - 1) & (my <= h_img - 1)
    if valid is not None:
        vmap = cv2.remap(valid.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)
        inside &= vmap > 0.999
    s = oversample
    ny, nx = grid.shape[0] // s, grid.shape[1] // s
    rect = out.reshape(ny, s, nx, s, 3).mean(axis=(1, 3))
    ok = inside.reshape(ny, s, nx, s).all(axis=(1, 3))
    return rect.astype(np.float32), ok
