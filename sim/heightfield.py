"""The sample's relief: a height map z(x, y) over the sample (mm), its normals, its horizon-based
sky visibility (for the interreflection approximation) and a triangle mesh for rasterising.

Grid convention (as the albedo maps): row 0 at the sample's +y edge, column 0 at its -x edge,
sample centres at ``-w/2 + (j + 0.5) p`` (x) and ``h/2 - (i + 0.5) p`` (y).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from btfrig.sim.scene import HeightField, Scene
from scipy import ndimage


@dataclass
class HeightMap:
    z: np.ndarray           # (ny, nx) float32, mm above the board
    normals: np.ndarray     # (ny, nx, 3) float32 unit normals (sample frame)
    pitch_mm: float
    size_mm: tuple[float, float]

    @property
    def flat(self) -> bool:
        return not np.any(self.z)

    def grid_xy(self) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.z.shape
        w, h = self.size_mm
        xs = -w / 2 + (np.arange(nx) + 0.5) * self.pitch_mm
        ys = h / 2 - (np.arange(ny) + 0.5) * self.pitch_mm
        return xs, ys

    def _map_coords(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size_mm
        mx = ((pts[..., 0] + w / 2) / self.pitch_mm - 0.5).astype(np.float32)
        my = ((h / 2 - pts[..., 1]) / self.pitch_mm - 0.5).astype(np.float32)
        bad = ~np.isfinite(mx) | ~np.isfinite(my)
        mx[bad] = -1e6
        my[bad] = -1e6
        return mx, my

    def height_at(self, pts: np.ndarray) -> np.ndarray:
        """Bilinear height at sample-frame points (..., 2); 0 off the sample."""
        mx, my = self._map_coords(pts)
        return cv2.remap(self.z, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def normal_at(self, pts: np.ndarray) -> np.ndarray:
        mx, my = self._map_coords(pts)
        n = cv2.remap(self.normals, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=(0.0, 0.0, 1.0))
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)

    def field_at(self, field: np.ndarray, pts: np.ndarray, border: float = 0.0) -> np.ndarray:
        mx, my = self._map_coords(pts)
        return cv2.remap(np.ascontiguousarray(field, np.float32), mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def _smooth_noise(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    f = ndimage.gaussian_filter(rng.standard_normal(shape), max(sigma_px, 0.5), mode="wrap")
    return (f - f.min()) / max(np.ptp(f), 1e-12)


def height_map(spec: HeightField, size_mm: tuple[float, float], seed: int) -> HeightMap:
    """The relief of a sample as a :class:`HeightMap` (deterministic in ``seed``)."""
    w, h = size_mm
    p = spec.pitch_mm
    nx, ny = max(int(round(w / p)), 2), max(int(round(h / p)), 2)
    xs = -w / 2 + (np.arange(nx) + 0.5) * p
    ys = h / 2 - (np.arange(ny) + 0.5) * p
    X, Y = np.meshgrid(xs, ys)
    rng = np.random.default_rng([seed, 3])
    if spec.kind == "flat" or spec.amplitude_mm == 0:
        t = np.zeros((ny, nx))
    elif spec.kind == "image":
        from btfrig.sim.texture import read_image_map

        t = read_image_map(spec.image, nx, ny, linear=True).mean(axis=2).astype(np.float64)
    elif spec.pattern == "noise":
        t = _smooth_noise(rng, (ny, nx), spec.scale_mm / p / 3.0)
    elif spec.pattern == "ridges":
        t = 0.5 + 0.5 * np.cos(2 * np.pi * X / spec.scale_mm)
    else:  # weave: warp threads along y, weft along x, over-under in a plain weave
        s = spec.scale_mm
        u, v = X / s, Y / s
        warp = np.abs(np.cos(np.pi * u)) ** 0.6 * (0.55 + 0.45 * np.sin(np.pi * v + np.pi * np.floor(u)))
        weft = np.abs(np.cos(np.pi * v)) ** 0.6 * (0.55 - 0.45 * np.sin(np.pi * u + np.pi * np.floor(v)))
        t = np.maximum(warp, weft)
        t = (t - t.min()) / max(np.ptp(t), 1e-12)
    if spec.kind == "procedural" and spec.noise > 0:
        t = (1 - spec.noise) * t + spec.noise * _smooth_noise(rng, (ny, nx), 1.0)
    z = spec.amplitude_mm * t
    if spec.border_mm > 0 and np.any(z):
        d = np.minimum(np.minimum(X + w / 2, w / 2 - X), np.minimum(Y + h / 2, h / 2 - Y))
        z = z * np.clip(d / spec.border_mm, 0, 1) ** 2
    z = z.astype(np.float32)
    gy, gx = np.gradient(z.astype(np.float64), p)    # d/drow, d/dcol
    dzdx, dzdy = gx, -gy                               # rows run towards -y
    n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return HeightMap(z, n.astype(np.float32), p, (w, h))


def sky_visibility(hm: HeightMap, n_azimuth: int = 12, max_mm: float | None = None) -> np.ndarray:
    """Cosine-weighted fraction of the hemisphere above each height sample not blocked by the
    relief (horizon-based, ``n_azimuth`` directions, marching up to ``max_mm``). 1 on a plane."""
    z = hm.z.astype(np.float64)
    if not np.any(z):
        return np.ones_like(hm.z)
    p = hm.pitch_mm
    amp = float(z.max())
    max_mm = max_mm or max(8 * amp, 4 * p)
    steps = np.unique(np.geomspace(1, max(max_mm / p, 1.5), 16).astype(int))
    vis = np.zeros_like(z)
    for k in range(n_azimuth):
        a = 2 * np.pi * k / n_azimuth
        dx, dy = np.cos(a), -np.sin(a)
        tan_h = np.zeros_like(z)
        for s in steps:
            sh = ndimage.shift(z, (-dy * s, -dx * s), order=1, mode="nearest", prefilter=False)
            tan_h = np.maximum(tan_h, (sh - z) / (s * p))
        sin_h = tan_h / np.sqrt(1 + tan_h ** 2)
        vis += 1 - sin_h ** 2           # cosine-weighted sky above a horizon at elevation h
    return (vis / n_azimuth).astype(np.float32)


PLANE_SCALE = 200.0


def board_mesh(scene: Scene, hm: HeightMap | None):
    """Vertices (N, 3) and triangles (M, 3) of the board plane plus the sample's relief.

    The board is one quad slightly below z = 0 (so the relief, which meets the board at z = 0,
    always wins the depth test without cracks), as wide as the analytic path's infinite plane
    needs for any view the camera takes (``PLANE_SCALE`` board widths); the relief is a regular
    grid of ``hm``'s samples.
    """
    b = scene.board.size_mm / 2 * PLANE_SCALE
    zb = -2e-4
    verts = [np.array([[-b, -b, zb], [b, -b, zb], [b, b, zb], [-b, b, zb]])]
    faces = [np.array([[0, 1, 2], [0, 2, 3]])]
    if hm is not None and not hm.flat:
        xs, ys = hm.grid_xy()
        w, h = hm.size_mm
        # grid of the samples plus the sample's outline (z = 0 there)
        gx = np.concatenate([[-w / 2], xs, [w / 2]])
        gy = np.concatenate([[h / 2], ys, [-h / 2]])
        Z = np.pad(hm.z.astype(np.float64), 1, mode="constant")
        X, Y = np.meshgrid(gx, gy)
        v = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
        ny, nx = Z.shape
        idx = np.arange(ny * nx).reshape(ny, nx) + 4
        a, bb, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        # counter-clockwise seen from +z (rows run towards -y)
        f = np.concatenate([np.stack([a, c, d], 1), np.stack([a, d, bb], 1)])
        verts.append(v)
        faces.append(f)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int64)
