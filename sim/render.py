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
from btfrig.sim.brdf import blinn_phong_exponent
from btfrig.sim.scene import Scene
from btfrig.sim.texture import sample_albedo_map, scalar_map

from btfrig.core.board import board_albedo_map
from btfrig.core.directions import Direction

ALBEDO_MM_PER_PX = 0.05
BACKGROUND_ALBEDO = 0.02
#: A printed edge is not a step: toner and ink spread over some 0.05-0.1 mm. The board's albedo
#: is blurred by this Gaussian sigma (mm). It also keeps the camera's 2 x 2 point supersampling
#: from aliasing the tag edges, which (measured with the sharp map) moves an edge that runs along
#: the pixel grid by up to 0.15 px, more than the registration error being judged.
PRINT_EDGE_SIGMA_MM = 0.075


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
    points_mm: np.ndarray     # (H*s, W*s, 2) surface-point (x, y); nan where missed
    albedo: np.ndarray        # (H*s, W*s, 3) diffuse albedo at the hit points
    specular_mask: np.ndarray # (H*s, W*s) 1 on the sample, 0 on the board and background
    view_vec: np.ndarray      # (H*s, W*s, 3) unit vectors from the surface point to the camera
    hit: np.ndarray           # (H*s, W*s) bool
    supersample: int
    points3: np.ndarray | None = None   # (H*s, W*s, 3) surface points (relief / masking)
    normals: np.ndarray | None = None   # (H*s, W*s, 3) surface normals (None: +z everywhere)
    spec: np.ndarray | float | None = None    # specular albedo map at the points (None: material)
    rough: np.ndarray | float | None = None   # roughness map at the points (None: material)
    maps: "AlbedoMaps | None" = None
    raster: object = None                     # sim.gl.Rasterizer for shadows
    ball: np.ndarray | None = None            # (H*s, W*s) bool: on a mirror-ball target


class AlbedoMaps:
    """The board (with tags) and the sample's reflectance maps and relief, rasterised once per
    scene. Specular and roughness are maps only when the scene makes them vary."""

    def __init__(self, scene: Scene):
        b = scene.board
        charuco = scene.target is not None and scene.target.kind == "charuco"
        grey = _charuco_map(scene.target) if charuco else board_albedo_map(b, ALBEDO_MM_PER_PX)
        grey = cv2.GaussianBlur(grey, (0, 0), PRINT_EDGE_SIGMA_MM / ALBEDO_MM_PER_PX)
        rgb = np.repeat(grey[:, :, None], 3, axis=2)
        n = rgb.shape[0]
        size_mm = n * ALBEDO_MM_PER_PX if charuco else b.size_mm
        sx, sy = scene.sample.size_mm
        mat = scene.sample.material
        sample = sample_albedo_map(mat.diffuse, sx, sy, ALBEDO_MM_PER_PX, scene.seed)
        mask = np.zeros((n, n), np.float32)
        # Sample rectangle in map pixels (row 0 at +y).
        c0 = int(round((size_mm / 2 - sx / 2) / ALBEDO_MM_PER_PX))
        r0 = int(round((size_mm / 2 - sy / 2) / ALBEDO_MM_PER_PX))
        sl = (slice(r0, r0 + sample.shape[0]), slice(c0, c0 + sample.shape[1]))
        self.board_rgb = np.ascontiguousarray(rgb, dtype=np.float32)      # the holder without the sample
        if not charuco:        # a ChArUco board covers the sample's place
            rgb[sl] = sample
            mask[sl] = 1.0
        self.rgb = np.ascontiguousarray(rgb, dtype=np.float32)
        self.mask = mask
        self.size_mm = size_mm
        self.sample_rgb = sample
        self.spec_value = scalar_map(mat.specular, sx, sy, ALBEDO_MM_PER_PX, scene.seed)
        self.rough_value = scalar_map(mat.roughness, sx, sy, ALBEDO_MM_PER_PX, scene.seed + 1)
        self.spec_map = self.rough_map = None
        if not isinstance(self.spec_value, float):
            self.spec_map = np.zeros((n, n), np.float32)
            self.spec_map[sl] = self.spec_value
        if not isinstance(self.rough_value, float):
            self.rough_map = np.ones((n, n), np.float32)
            self.rough_map[sl] = np.maximum(self.rough_value, 0.01)
        h = scene.sample.height
        self.measured = None
        if mat.btf is not None:
            from btfrig.sim.measured import measured_material

            # the BTF is the sample's whole reflectance: no diffuse albedo under it
            self.measured = measured_material(mat.btf, (sx, sy))
            if not charuco:
                self.rgb[sl] = 0.0
            self.sample_rgb = np.zeros_like(sample)
        self.height = None
        if h.kind != "flat" and h.amplitude_mm > 0:
            from btfrig.sim.heightfield import height_map

            self.height = height_map(h, (sx, sy), scene.seed)
        self._sky = None
        self.slip_mm: tuple[float, float] | None = None     # sample_slip: where the sample has moved to

    def on_sample(self, pts: np.ndarray) -> np.ndarray:
        """Points (..., 2) in the sample's own frame: ``pts`` less the slip (the board does not move)."""
        if not self.slip_mm or self.slip_mm == (0.0, 0.0):
            return pts
        return pts - np.asarray(self.slip_mm, pts.dtype)

    @property
    def relief(self) -> bool:
        return self.height is not None and not self.height.flat

    def sky(self) -> np.ndarray:
        if self._sky is None:
            from btfrig.sim.heightfield import sky_visibility

            self._sky = sky_visibility(self.height)
        return self._sky

    def _coords(self, pts):
        map_x = ((pts[..., 0] + self.size_mm / 2) / ALBEDO_MM_PER_PX - 0.5).astype(np.float32)
        map_y = ((self.size_mm / 2 - pts[..., 1]) / ALBEDO_MM_PER_PX - 0.5).astype(np.float32)
        bad = ~np.isfinite(map_x) | ~np.isfinite(map_y)
        map_x[bad] = -1e6
        map_y[bad] = -1e6
        return map_x, map_y

    def lookup(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear lookup at board points (..., 2) in mm; outside the board: background. With a
        slip the sample (the mask's part) is looked up where it has moved to, over the holder."""
        border = (BACKGROUND_ALBEDO,) * 3
        map_x, map_y = self._coords(self.on_sample(pts))
        rgb = cv2.remap(self.rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
        mask = cv2.remap(self.mask, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self.on_sample(pts) is not pts:
            bx, by = self._coords(pts)
            board = cv2.remap(self.board_rgb, bx, by, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=border)
            rgb = mask[..., None] * rgb + (1.0 - mask[..., None]) * board
        return rgb, mask

    def lookup_scalar(self, which: str, pts: np.ndarray):
        m = self.spec_map if which == "spec" else self.rough_map
        if m is None:
            return None
        map_x, map_y = self._coords(self.on_sample(pts))
        border = 0.0 if which == "spec" else 1.0
        return cv2.remap(m, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def _charuco_map(target) -> np.ndarray:
    """A ChArUco board's albedo on a square map centred on the sample centre (background around
    a board that is not square), row 0 at +y."""
    board = target.albedo_map(ALBEDO_MM_PER_PX)
    h, w = board.shape
    n = max(h, w)
    out = np.full((n, n), BACKGROUND_ALBEDO, np.float32)
    r0, c0 = (n - h) // 2, (n - w) // 2
    out[r0:r0 + h, c0:c0 + w] = board
    return out


_RAYS: dict = {}


def pixel_rays(scene: Scene, supersample: int) -> np.ndarray:
    """Cached per camera and supersampling (the rays do not depend on the pose); see
    :func:`_pixel_rays`."""
    lens = scene.has("lens_distortion") and any(scene.camera.distortion)
    key = (scene.camera.model_dump_json(), supersample, lens)
    r = _RAYS.get(key)
    if r is None:
        if len(_RAYS) > 8:
            _RAYS.clear()
        r = _RAYS[key] = _pixel_rays(scene, supersample)
        r.setflags(write=False)
    return r


def _pixel_rays(scene: Scene, supersample: int) -> np.ndarray:
    """Camera-frame ray directions (H*s, W*s, 3), z = 1, through every sub-pixel sample centre
    (pixel centres at integers). With ``lens_distortion`` the sample positions are *distorted*
    pixel coordinates and the rays go through their undistorted (ideal) positions, so an image
    rectified with the true camera model is undistorted exactly."""
    w, h = scene.camera.image_size
    s = supersample
    K = scene.camera.K()
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(w)[:, None] + offs[None, :]).ravel()
    vs = (np.arange(h)[:, None] + offs[None, :]).ravel()
    U, V = np.meshgrid(us, vs)
    if scene.has("lens_distortion") and any(scene.camera.distortion):
        from btfrig.sim.effects import undistort_normalized

        xn, yn = undistort_normalized(U, V, K, np.asarray(scene.camera.distortion, float))
    else:
        xn, yn = (U - K[0, 2]) / K[0, 0], (V - K[1, 2]) / K[1, 1]
    return np.stack([xn, yn, np.ones_like(U)], axis=-1)


def view_geometry(scene: Scene, maps: AlbedoMaps, pose: CameraPose, supersample: int = 2,
                  raster=None) -> ViewGeometry:
    """Surface points, normals and material seen by every sub-pixel of the camera at ``pose``.

    Without ``masking`` the ray meets the board plane z = 0 (a relief only tilts the normals and,
    with ``shadows``, lifts the point to its height). With ``masking`` the rasteriser's depth
    buffer gives the first surface along the ray (``raster``: a :class:`sim.gl.Rasterizer`)."""
    rays_c = pixel_rays(scene, supersample)
    rays_w = rays_c @ pose.R          # R^T applied to row vectors
    if scene.has("masking"):
        if raster is None:
            raise ValueError("masking needs a rasteriser (sim.gl.Rasterizer)")
        from btfrig.sim.effects import depth_along_rays

        z = depth_along_rays(raster, scene, pose, rays_c, supersample)
        hit = z > 0
        p3 = pose.C + z[..., None] * rays_w
    else:
        dz = rays_w[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tpar = -pose.C[2] / dz
        hit = (dz < -1e-9) & (tpar > 0)
        # component by component: the same products and sums as ``pose.C + tpar[..., None] *
        # rays_w``, without numpy's inner loop over the three components of every point
        p3 = np.empty_like(rays_w)
        for k in range(2):
            np.multiply(tpar, rays_w[..., k], out=p3[..., k])
            p3[..., k] += pose.C[k]
        p3[..., 2] = 0.0
    ball = scene.target if scene.target is not None and scene.target.kind == "mirror-ball" else None
    on_ball = None
    if ball is not None:
        # only the rays within the ball's cone from the camera (a few percent of the image)
        to_c = ball.centre() - pose.C
        dist = float(np.linalg.norm(to_c))
        cos_cone = np.sqrt(max(1.0 - (ball.radius_mm / dist) ** 2, 0.0)) if dist > ball.radius_mm else -1.0
        near = (rays_w @ (to_c / dist)) > (cos_cone - 1e-6) * np.sqrt(np.einsum("...k,...k->...", rays_w, rays_w))
        on_ball = np.zeros(hit.shape, bool)
        h_b, p_b = ball.intersect(pose.C, rays_w[near])
        on_ball[near] = h_b
        p3[on_ball] = p_b[h_b]
        hit = hit | on_ball
    p3[~hit] = np.nan
    pts = p3[..., :2]
    albedo, mask = maps.lookup(pts)
    albedo[~hit] = BACKGROUND_ALBEDO
    mask[~hit] = 0.0
    normals = None
    if on_ball is not None:
        # chrome: no diffuse part; the ball alone is specular (the plate under it is matte)
        albedo[on_ball] = 0.0
        mask = on_ball.astype(np.float32)
        normals = np.zeros(p3.shape, np.float32)
        normals[..., 2] = 1.0
        normals[on_ball] = (p3[on_ball] - ball.centre()) / ball.radius_mm
    if maps.relief:
        if not scene.has("masking") and scene.has("shadows"):
            p3[..., 2] = np.where(hit, maps.height.height_at(maps.on_sample(pts)), np.nan)
        normals = maps.height.normal_at(maps.on_sample(pts))
        normals[~hit] = (0.0, 0.0, 1.0)
    # (the points missed are NaN and get +z below: no np.where copy of the points for them)
    vv = np.empty_like(p3)
    for k in range(3):              # (component by component, as the points above)
        np.subtract(pose.C[k], p3[..., k], out=vv[..., k])
    norm = np.sqrt(np.einsum("...k,...k->...", vv, vv))
    for k in range(3):
        vv[..., k] /= norm
    vv[~hit] = (0.0, 0.0, 1.0)
    geom = ViewGeometry(pose, pts, albedo.astype(np.float32, copy=False), mask.astype(np.float32, copy=False),
                        vv.astype(np.float32), hit, supersample)
    geom.points3 = p3
    geom.normals = normals
    geom.spec = maps.lookup_scalar("spec", pts)
    geom.rough = maps.lookup_scalar("rough", pts)
    geom.maps = maps
    geom.raster = raster
    geom.ball = on_ball
    return geom


def _ball_shadowed(points: np.ndarray, lv: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Whether the segment from each point (..., 3) towards its light (unit ``lv``) meets the ball."""
    oc = points - centre
    b = np.einsum("...k,...k->...", lv, oc)
    c = np.einsum("...k,...k->...", oc, oc) - radius ** 2
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        far = -b + np.sqrt(disc)
    return (disc > 0) & (far > 0) & (c > 1e-9)


def _ball_reflection(scene: Scene, geom: "ViewGeometry", light: Direction, falloff: bool) -> np.ndarray:
    """The plate and the board as the chrome ball mirrors them (one bounce): at every ball point
    whose reflected view ray goes down, the ball's reflectance times the diffuse radiance of the
    plane point the ray meets (lit by the LED, in the ball's shadow or not). (..., 3)."""
    ball = scene.target
    out = np.zeros(geom.view_vec.shape, np.float32)
    sel = geom.ball & np.isfinite(geom.points3[..., 0])
    n = geom.normals[sel]
    v = geom.view_vec[sel].astype(float)
    r = 2.0 * np.einsum("nk,nk->n", n, v)[:, None] * n - v
    down = r[:, 2] < -1e-6
    X = geom.points3[sel][down]
    q = X - (X[:, 2] / r[down, 2])[:, None] * r[down]
    q[:, 2] = 0.0
    alb, _ = geom.maps.lookup(q[None, :, :2])
    alb = alb[0]
    if falloff:
        from btfrig.sim.effects import led_falloff

        lv, gain = led_falloff(scene, light.unit(), q[None], np.ones((1, len(q)), bool))
        lv, gain = lv[0], gain[0]
    else:
        lv = np.broadcast_to(light.unit(), q.shape)
        gain = np.ones(len(q))
    lit = np.clip(lv[:, 2], 0.0, None) * gain * ~_ball_shadowed(q, lv, ball.centre(), ball.radius_mm)
    vals = np.zeros((int(sel.sum()), 3), np.float32)
    vals[down] = (ball.specular * alb * lit[:, None]).astype(np.float32)
    out[sel] = vals
    return out


def brdf_cos(scene: Scene, albedo: np.ndarray, spec_mask: np.ndarray, l: np.ndarray, v: np.ndarray,
             normals: np.ndarray | None = None, spec=None, rough=None) -> np.ndarray:
    """cos(theta_i) * (rho_d + specular lobe) for unit light ``l`` (..., 3) and view ``v`` (..., 3)
    about the surface normal (``normals``, default +z); ``spec`` / ``rough``: per-point maps
    (default: the material's constants). The lobe is evaluated only with the ``specular`` effect.
    """
    mat = scene.sample.material
    if normals is None:
        cos_i = np.clip(l[..., 2], 0.0, None)
        cos_v = v[..., 2]
    else:
        cos_i = np.clip(np.einsum("...k,...k->...", normals, l), 0.0, None)
        cos_v = np.einsum("...k,...k->...", normals, v)
    out = _times_rows(albedo, cos_i)
    if scene.has("specular") and mat.has_specular():
        ks = mat.specular if spec is None else spec
        r = mat.roughness if rough is None else rough
        if not isinstance(r, float | int):
            r = np.asarray(r)
        hv = _add_rows(l, v)
        norm = np.maximum(np.sqrt(np.einsum("...k,...k->...", hv, hv)), 1e-12)
        for k in range(3):
            hv[..., k] /= norm
        cos_h = np.clip(hv[..., 2] if normals is None else np.einsum("...k,...k->...", normals, hv), 0.0, 1.0)
        n_u = blinn_phong_exponent(r if isinstance(r, float | int) else np.maximum(r, 0.01))
        if mat.anisotropy > 0:
            from btfrig.sim.effects import anisotropic_lobe

            lobe = anisotropic_lobe(mat, hv, cos_h, normals, r)
        else:
            lobe = (n_u + 2.0) / 2.0 * cos_h ** n_u
        front = (cos_v > 0).astype(np.float32)
        spec_part = spec_mask * ks * lobe * cos_i * front
        out = _add_rows(out, spec_part[..., None])
    return out


def _components(a: np.ndarray, k: int) -> np.ndarray:
    """Component ``k`` of ``a`` (..., 3), or of ``a`` (..., 1) broadcast along its last axis."""
    return a[..., k if a.shape[-1] == 3 else 0]


def _times_rows(a, s) -> np.ndarray:
    """``a * s[..., None]`` for ``a`` (..., 3) and ``s`` (...), component by component: the same
    products, without numpy's inner loop over the three components of every point."""
    a, s = np.asarray(a), np.asarray(s)
    out = np.empty(np.broadcast_shapes(a.shape, s.shape + (1,)), np.result_type(a, s))
    for k in range(3):
        np.multiply(a[..., k], s, out=out[..., k])
    return out


def _add_rows(a, b) -> np.ndarray:
    """``a + b`` for ``a`` and ``b`` of last axis 3 (or 1, broadcast), component by component
    (the same sums as numpy's broadcasting, a new array)."""
    a, b = np.asarray(a), np.asarray(b)
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1]) + (3,)
    out = np.empty(shape, np.result_type(a, b))
    for k in range(3):
        np.add(_components(a, k), _components(b, k), out=out[..., k])
    return out


def shade(scene: Scene, geom: ViewGeometry, light: Direction, level: float = 1.0,
          falloff: bool | None = None, downsample: bool = True,
          light_vectors: np.ndarray | None = None) -> np.ndarray:
    """Scene radiance (H, W, 3) float32 seen by the camera for one light (box-filtered over the
    supersamples). Each effect's code runs only when the scene lists it:
    ``light_falloff`` (LED at ``lights.distance_mm``: inverse square and cone, relative to the
    sample centre), ``shadows`` (rasterised), ``interreflection`` (one-bounce approximation,
    sim/effects.py)."""
    l = light.unit()
    falloff = scene.has("light_falloff") if falloff is None else falloff
    shape = geom.view_vec.shape
    if light_vectors is not None:
        # per-point unit light vectors (the truth at each texel's own light direction); ``light``
        # still decides the shadow test
        lv, gain = light_vectors, None
    elif falloff:
        from btfrig.sim.effects import led_falloff

        lv, gain = led_falloff(scene, l, geom.points3 if geom.points3 is not None else geom.points_mm, geom.hit)
    else:
        lv, gain = np.broadcast_to(l.astype(np.float32), shape), None
    L = brdf_cos(scene, geom.albedo, geom.specular_mask, lv, geom.view_vec, geom.normals, geom.spec, geom.rough)
    measured = geom.maps.measured if geom.maps is not None else None
    if measured is not None:
        # the measured material at each point's texel and local directions (sim/measured.py); the
        # sample mask weighs it against the board at the sample's edge
        sel = geom.hit & (geom.specular_mask > 0)
        if geom.ball is not None:
            sel &= ~geom.ball
        lsel = lv[sel] if np.ndim(lv) > 1 else lv
        L[sel] += geom.specular_mask[sel][:, None] * measured.evaluate(geom.points_mm[sel], geom.view_vec[sel], lsel)
    if scene.has("shadows") and l[2] > 0:
        if geom.raster is None:
            raise ValueError("shadows need a rasteriser (sim.gl.Rasterizer)")
        sh = geom.raster.shadowed(l, np.where(geom.hit[..., None], geom.points3, 0.0), geom.normals)
        L[sh & geom.hit] = 0.0
    if geom.ball is not None:
        pts3 = np.where(geom.hit[..., None], geom.points3, 0.0)
        sh = _ball_shadowed(pts3, np.asarray(lv, float), scene.target.centre(), scene.target.radius_mm)
        L[sh & geom.hit & ~geom.ball] = 0.0
    if scene.has("interreflection") and geom.maps is not None and geom.maps.relief:
        from btfrig.sim.effects import indirect_radiance

        L += indirect_radiance(scene, geom, l)
    if gain is not None:
        L *= gain[..., None]
    if geom.ball is not None:      # (with the LED's falloff at the mirrored plane point, not the ball's)
        L += _ball_reflection(scene, geom, light, falloff)
    L *= np.float32(scene.lights.intensity * level)
    L[~geom.hit] = 0.0
    s = geom.supersample
    if s > 1 and downsample:
        hs, ws = L.shape[:2]
        # box mean over each pixel's s x s supersamples (INTER_AREA is exact for an integer factor)
        L = cv2.resize(np.ascontiguousarray(L, np.float32), (ws // s, hs // s), interpolation=cv2.INTER_AREA)
    return L.astype(np.float32, copy=False)


class SceneRenderer:
    """A scene's renderer: camera pose -> :class:`ViewGeometry` -> radiance for the lit LEDs ->
    camera-side image stages. Takes the analytic path (numpy only) unless the scene asks for
    ``masking`` or ``shadows``; only then is pyrender imported and a rasteriser built."""

    def __init__(self, scene: Scene, supersample: int = 2, maps: AlbedoMaps | None = None):
        self.scene = scene
        self.supersample = supersample
        self.maps = maps or AlbedoMaps(scene)
        self.raster = None
        if scene.geometric:
            from btfrig.sim.gl import Rasterizer

            self.raster = Rasterizer(scene, self.maps.height)
        self._vignette = None

    @property
    def path(self) -> str:
        return "pyrender" if self.raster is not None else "analytic"

    def geometry(self, pose: CameraPose) -> ViewGeometry:
        return view_geometry(self.scene, self.maps, pose, self.supersample, self.raster)

    def radiance(self, geom: ViewGeometry, lights) -> np.ndarray:
        """Focal-plane radiance (H, W, 3) for ``lights`` = [(Direction, level), ...]. Vignetting
        weighs the sub-pixel samples before they are averaged into pixels."""
        w, h = self.scene.camera.image_size
        vignette = self.scene.has("vignetting")
        s = geom.supersample if vignette else 1
        rad = np.zeros((h * s, w * s, 3), np.float32)
        target = self.scene.target
        if target is not None and target.kind == "flat-field":
            rad[...] = np.float32(target.radiance * self.scene.lights.intensity)   # a panel filling the view
        else:
            for light, level in lights:
                if level > 0 and light.theta_deg < 90.0:
                    rad += shade(self.scene, geom, light, level, downsample=not vignette)
        if vignette:
            if self._vignette is None:
                from btfrig.sim.effects import vignetting_map

                self._vignette = vignetting_map(self.scene, s)
            for c in range(3):             # (channel by channel: the same products)
                rad[..., c] *= self._vignette
            if s > 1:
                rad = cv2.resize(rad, (w, h), interpolation=cv2.INTER_AREA)
        return rad

    def render(self, pose: CameraPose, lights) -> np.ndarray:
        return self.radiance(self.geometry(pose), lights)

    def close(self) -> None:
        if self.raster is not None:
            self.raster.close()
