"""Analytic renderer of a flat sample on its fiducial board (numpy only, no OpenGL).

Geometry: a pinhole camera at distance D from the sample centre along the view direction, aimed at
the centre; every pixel's ray is intersected with the board plane z = 0. Shading of a surface point
with albedo rho_d, lit from unit direction l with radiance scale I and seen from unit direction v:

    L = I * cos(theta_i) * (rho_d + k_s * (n + 2) / 2 * cos(theta_h)^n)     (normalised Blinn-Phong)

with h = (l + v) / |l + v|, n = 2 / r^2 - 2 from the material roughness r; the Blinn-Phong lobe
only with the ``specular`` effect. Light is distant (a direction) unless ``light_falloff`` asks for
a point source (issue-level effects live in sim/effects.py as they are added).

Rendering is split in two so that a pose's geometry is computed once and shaded for every light:
:func:`view_geometry` (per view) and :func:`shade` (per light).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rectify.board import board_albedo_map
from rig.base import Direction
from sim.scene import Scene
from sim.texture import sample_albedo_map

ALBEDO_MM_PER_PX = 0.05
BACKGROUND_ALBEDO = 0.02


@dataclass
class CameraPose:
    """World-to-camera transform (OpenCV convention: x right, y down, z forward)."""

    R: np.ndarray        # 3x3, rows are the camera axes in world coordinates
    C: np.ndarray        # camera centre in world (sample-frame) mm

    @property
    def t(self) -> np.ndarray:
        return -self.R @ self.C

    def as_dict(self) -> dict:
        return {"R": self.R.tolist(), "t_mm": self.t.tolist(), "center_mm": self.C.tolist()}


def camera_pose(view: Direction, distance_mm: float) -> CameraPose:
    """Camera on the view direction at ``distance_mm``, aimed at the sample centre, with its image
    x axis horizontal, perpendicular to the view's azimuth plane (continuous through the pole)."""
    v = view.unit()
    C = distance_mm * v
    z_c = -v
    phi = np.radians(view.phi_deg)
    x_c = np.array([-np.sin(phi), np.cos(phi), 0.0])
    y_c = np.cross(z_c, x_c)
    return CameraPose(R=np.stack([x_c, y_c, z_c]), C=C)


def project(pose: CameraPose, K: np.ndarray, pts_mm: np.ndarray) -> np.ndarray:
    """Project world points (N, 3) to pixel coordinates (N, 2), pixel centres at integers."""
    pc = (pose.R @ (np.asarray(pts_mm, float) - pose.C).T).T
    uv = (K @ (pc / pc[:, 2:3]).T).T
    return uv[:, :2]


@dataclass
class ViewGeometry:
    """Everything about one camera pose that does not depend on the light."""

    pose: CameraPose
    points_mm: np.ndarray     # (H*s, W*s, 2) board-plane hit points (x, y); nan where missed
    albedo: np.ndarray        # (H*s, W*s, 3) diffuse albedo at the hit points
    specular_mask: np.ndarray # (H*s, W*s) 1 on the sample, 0 on the board and background
    view_vec: np.ndarray      # (H*s, W*s, 3) unit vectors from the surface point to the camera
    hit: np.ndarray           # (H*s, W*s) bool
    supersample: int


class AlbedoMaps:
    """The board (with tags) and the sample's albedo, rasterised once per scene."""

    def __init__(self, scene: Scene):
        b = scene.board
        grey = board_albedo_map(b, ALBEDO_MM_PER_PX)
        rgb = np.repeat(grey[:, :, None], 3, axis=2)
        n = rgb.shape[0]
        sx, sy = scene.sample.size_mm
        sample = sample_albedo_map(scene.sample.material.diffuse, sx, sy, ALBEDO_MM_PER_PX, scene.seed)
        mask = np.zeros((n, n), np.float32)
        # Sample rectangle in map pixels (row 0 at +y).
        c0 = int(round((b.size_mm / 2 - sx / 2) / ALBEDO_MM_PER_PX))
        r0 = int(round((b.size_mm / 2 - sy / 2) / ALBEDO_MM_PER_PX))
        rgb[r0:r0 + sample.shape[0], c0:c0 + sample.shape[1]] = sample
        mask[r0:r0 + sample.shape[0], c0:c0 + sample.shape[1]] = 1.0
        self.rgb = np.ascontiguousarray(rgb, dtype=np.float32)
        self.mask = mask
        self.size_mm = b.size_mm
        self.sample_rgb = sample

    def lookup(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear lookup at board points (..., 2) in mm; outside the board: background."""
        map_x = ((pts[..., 0] + self.size_mm / 2) / ALBEDO_MM_PER_PX - 0.5).astype(np.float32)
        map_y = ((self.size_mm / 2 - pts[..., 1]) / ALBEDO_MM_PER_PX - 0.5).astype(np.float32)
        bad = ~np.isfinite(map_x) | ~np.isfinite(map_y)
        map_x[bad] = -1e6
        map_y[bad] = -1e6
        rgb = cv2.remap(self.rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=(BACKGROUND_ALBEDO,) * 3)
        mask = cv2.remap(self.mask, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return rgb, mask


def view_geometry(scene: Scene, maps: AlbedoMaps, pose: CameraPose, supersample: int = 2) -> ViewGeometry:
    w, h = scene.camera.resolution
    s = supersample
    K = scene.camera.K()
    # Sub-pixel sample positions, pixel centres at integers.
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(w)[:, None] + offs[None, :]).ravel()
    vs = (np.arange(h)[:, None] + offs[None, :]).ravel()
    U, V = np.meshgrid(us, vs)
    rays_c = np.stack([(U - K[0, 2]) / K[0, 0], (V - K[1, 2]) / K[1, 1], np.ones_like(U)], axis=-1)
    rays_w = rays_c @ pose.R          # R^T applied to row vectors
    dz = rays_w[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tpar = -pose.C[2] / dz
    hit = (dz < -1e-9) & (tpar > 0)
    pts = pose.C[:2] + tpar[..., None] * rays_w[..., :2]
    pts[~hit] = np.nan
    albedo, mask = maps.lookup(pts)
    albedo[~hit] = BACKGROUND_ALBEDO
    mask[~hit] = 0.0
    p3 = np.concatenate([pts, np.zeros_like(pts[..., :1])], axis=-1)
    vv = pose.C - p3
    vv /= np.linalg.norm(vv, axis=-1, keepdims=True)
    vv[~hit] = (0.0, 0.0, 1.0)
    return ViewGeometry(pose, pts, albedo.astype(np.float32), mask.astype(np.float32),
                        vv.astype(np.float32), hit, s)


def blinn_phong_exponent(roughness: float) -> float:
    return max(2.0 / roughness ** 2 - 2.0, 0.0)


def brdf_cos(scene: Scene, albedo: np.ndarray, spec_mask: np.ndarray, l: np.ndarray, v: np.ndarray) -> np.ndarray:
    """cos(theta_i) * (rho_d + specular lobe) for unit light ``l`` (... ,3) and view ``v`` (..., 3)."""
    cos_i = np.clip(l[..., 2], 0.0, None)
    out = albedo * cos_i[..., None]
    mat = scene.sample.material
    if scene.has("specular") and mat.specular > 0:
        n = blinn_phong_exponent(mat.roughness)
        hv = l + v
        hv = hv / np.maximum(np.linalg.norm(hv, axis=-1, keepdims=True), 1e-12)
        cos_h = np.clip(hv[..., 2], 0.0, 1.0)
        lobe = mat.specular * (n + 2.0) / 2.0 * cos_h ** n
        front = (v[..., 2] > 0).astype(np.float32)
        out = out + (spec_mask * lobe * cos_i * front)[..., None]
    return out


def shade(scene: Scene, geom: ViewGeometry, light: Direction, level: float = 1.0) -> np.ndarray:
    """Scene radiance (H, W, 3) float32 seen by the camera for one light (box-filtered over the
    supersamples)."""
    l = light.unit().astype(np.float32)
    L = brdf_cos(scene, geom.albedo, geom.specular_mask, np.broadcast_to(l, geom.view_vec.shape), geom.view_vec)
    L *= np.float32(scene.lights.intensity * level)
    L[~geom.hit] = 0.0
    s = geom.supersample
    if s > 1:
        hs, ws = L.shape[:2]
        L = L.reshape(hs // s, s, ws // s, s, 3).mean(axis=(1, 3))
    return L.astype(np.float32)


def camera_pose_from_axes(center_dir: np.ndarray, x_axis: np.ndarray, distance_mm: float) -> CameraPose:
    """Camera at ``distance_mm`` along unit ``center_dir`` (sample frame), aimed at the sample
    centre, its image x axis as close to ``x_axis`` as the viewing direction allows."""
    c = np.asarray(center_dir, float)
    c = c / np.linalg.norm(c)
    z_c = -c
    x = np.asarray(x_axis, float) - np.dot(x_axis, z_c) * z_c
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("camera x axis is parallel to the viewing direction")
    x_c = x / n
    y_c = np.cross(z_c, x_c)
    return CameraPose(R=np.stack([x_c, y_c, z_c]), C=distance_mm * c)
