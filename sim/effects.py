"""The simulator's switchable effects, each a separate function that runs only when the scene's
``effects`` list names it (the renderer and sensor call in here lazily).

==================  ==========================================================================
effect              model
==================  ==========================================================================
masking             first surface along each camera ray from the rasterised depth buffer
                    (sim/gl.py; pinhole camera; with lens distortion the depth image is sampled
                    at the undistorted position of every distorted pixel)
shadows             orthographic depth map from the (distant) light; a point is shadowed when
                    it lies behind the map by more than a slope-scaled bias (sim/gl.py)
specular            normalised Blinn-Phong lobe, optionally anisotropic (Ashikhmin-Shirley
                    exponents) -- sim/render.py brdf_cos
interreflection     one diffuse bounce, *approximated*: the cavity at p sees, in the part of
                    its hemisphere the relief hides from the sky (1 - V(p), cosine weighted,
                    horizon-based), the local mean radiance of the lit relief around it
                    (Gaussian of the relief's scale); L_ind = rho(p) (1 - V(p)) G*(rho E).
                    A plane gets nothing (it has no self-interreflection); board-to-sample
                    light and specular bounces are ignored.
lens_distortion     OpenCV (k1, k2, p1, p2[, k3[, k4, k5, k6]]) applied at render time: each distorted pixel's
                    ray goes through its undistorted position (iterative inverse)
vignetting          natural cos^4 of the off-axis angle times 1 + a1 r^2 + a2 r^4 + ... (image)
light_falloff       LED at ``lights.distance_mm`` along the light direction: per-point
                    direction, inverse square and cone cos^m (half power at the cone's
                    half-angle), normalised to 1 at the sample centre
sensor_noise        Poisson shot noise and Gaussian read noise (sim/sensor.py)
saturation          clipping at the white level (sim/sensor.py)
positioning_error   axes land off target by a seeded normal error (sim/camera.py, sim/rig.py)
vibration_blur      damped ringing after a move, integrated over the exposure (image)
led_drift           every LED's output x (1 + a t) (1 + b (T - 25 C)): rig time since power-on and
                    its arc's temperature, both from the light controller emulator (sim/camera.py)
sample_slip         the sample (not the board) moved by a fraction of a texel or more at a rig
                    time: texture, material maps and normals looked up at p - slip (sim/render.py)
==================  ==========================================================================
"""

from __future__ import annotations

import hashlib
import math
import os

import cv2
import numpy as np
from btfrig.sim.brdf import blinn_phong_exponent
from btfrig.sim.scene import Scene, VibrationSpec

# ---------------------------------------------------------------------------------- lens


def undistort_normalized(U: np.ndarray, V: np.ndarray, K: np.ndarray, dist: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ideal coordinates (x, y) of distorted pixel coordinates (U, V).

    OpenCV iterates each point on its own (the same result in any batch), so a large grid (the
    sub-pixels of a camera: about 2 s of CPU for the demo's 1.25 million) is split over the
    machine's cores, in threads (OpenCV releases the GIL)."""
    pts = np.stack([U.ravel(), V.ravel()], axis=-1).reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)

    def undistort(part):
        return cv2.undistortPoints(part, K, dist, R=None, P=None, criteria=crit)

    n = min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1), 4)
    if n > 1 and len(pts) >= UNDISTORT_SPLIT_POINTS:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(n, thread_name_prefix="undistort") as pool:
            und = np.concatenate(list(pool.map(undistort, np.array_split(pts, n))))
    else:
        und = undistort(pts)
    und = und.reshape(-1, 2)
    return und[:, 0].reshape(U.shape), und[:, 1].reshape(U.shape)


#: Points from which :func:`undistort_normalized` splits its work over the cores.
UNDISTORT_SPLIT_POINTS = 100_000


def depth_along_rays(raster, scene: Scene, pose, rays_c: np.ndarray, supersample: int) -> np.ndarray:
    """Optical-axis depth (mm, 0 = miss) of the first surface along each camera ray
    (``rays_c``: camera frame, z = 1), from one pinhole depth render."""
    K = scene.camera.K()
    s = supersample
    Ks = K.copy()
    Ks[0, 0] *= s
    Ks[1, 1] *= s
    Ks[0, 2] = s * (K[0, 2] + 0.5) - 0.5
    Ks[1, 2] = s * (K[1, 2] + 0.5) - 0.5
    hs, ws = rays_c.shape[:2]
    u = Ks[0, 0] * rays_c[..., 0] + Ks[0, 2]
    v = Ks[1, 1] * rays_c[..., 1] + Ks[1, 2]
    regular = np.allclose(u, np.arange(ws)[None, :], atol=1e-6) and np.allclose(v, np.arange(hs)[:, None], atol=1e-6)
    if regular:
        return raster.camera_depth(Ks, pose.R, pose.C, ws, hs)
    u0, v0 = math.floor(u.min()) - 1, math.floor(v.min()) - 1
    wc, hc = math.ceil(u.max()) - u0 + 2, math.ceil(v.max()) - v0 + 2
    if max(wc, hc) > 8192:
        raise ValueError("lens distortion too strong: the undistorted image would exceed 8192 px")
    Kc = Ks.copy()
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    d = raster.camera_depth(Kc, pose.R, pose.C, wc, hc)
    mx, my = (u - u0).astype(np.float32), (v - v0).astype(np.float32)
    lin = cv2.remap(d, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    near = cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ok = cv2.remap((d > 0).astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=0) > 0.999
    return np.where(ok, lin, near)


# ---------------------------------------------------------------------------------- specular


def anisotropic_lobe(mat, hv: np.ndarray, cos_h: np.ndarray, normals: np.ndarray | None, rough) -> np.ndarray:
    """Ashikhmin-Shirley lobe sqrt((n_u+2)(n_v+2))/2 cos_h^(n_u (h.t)^2 + n_v (h.b)^2)/(1-(h.n)^2),
    tangent t at ``anisotropy_angle_deg`` from x (narrow lobe along t), n_v from the roughness
    stretched by 1 / (1 - anisotropy)."""
    r = np.maximum(np.asarray(rough, np.float64), 0.01)
    n_u = blinn_phong_exponent(r if r.ndim else float(r))
    n_v = blinn_phong_exponent(np.minimum(r / (1 - mat.anisotropy), 1.0) if r.ndim else
                               float(min(float(r) / (1 - mat.anisotropy), 1.0)))
    a = math.radians(mat.anisotropy_angle_deg)
    t = np.array([math.cos(a), math.sin(a), 0.0])
    n = np.broadcast_to(np.array([0.0, 0.0, 1.0]), hv.shape) if normals is None else normals
    t = t - np.einsum("...k,k->...", n, t)[..., None] * n
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    b = np.cross(n, t)
    ht = np.einsum("...k,...k->...", hv, t)
    hb = np.einsum("...k,...k->...", hv, b)
    sin2 = np.maximum(1 - cos_h ** 2, 1e-12)
    expo = (n_u * ht ** 2 + n_v * hb ** 2) / sin2
    with np.errstate(under="ignore"):
        return np.sqrt((n_u + 2) * (n_v + 2)) / 2 * np.power(np.maximum(cos_h, 1e-12), expo) * (cos_h > 0)


# ---------------------------------------------------------------------------------- lights


def led_cone_exponent(half_angle_deg: float) -> float:
    c = math.cos(math.radians(half_angle_deg))
    return 0.0 if c <= 0 else math.log(0.5) / math.log(c) if c < 1 else 0.0


def led_falloff(scene: Scene, l: np.ndarray, pts: np.ndarray, hit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-point unit light direction and relative irradiance of an LED at ``distance_mm`` along
    unit ``l``, aimed at the sample centre: (D / r)^2 cos(alpha)^m, 1 at the centre."""
    D = scene.lights.distance_mm
    P = D * np.asarray(l, float)
    p = np.zeros(pts.shape[:-1] + (3,))
    p[..., :pts.shape[-1]] = np.where(hit[..., None], pts, 0.0)
    vec = P - p
    r = np.linalg.norm(vec, axis=-1)
    lv = vec / r[..., None]
    cos_a = np.clip(lv @ np.asarray(l, float), 0.0, 1.0)   # cosine of the angle off the LED's axis
    m = led_cone_exponent(scene.lights.cone_half_angle_deg)
    gain = (D / r) ** 2 * cos_a ** m
    return lv.astype(np.float32), gain.astype(np.float32)


# ---------------------------------------------------------------------------------- interreflection


def indirect_grid(scene: Scene, maps, raster, l: np.ndarray) -> np.ndarray:
    """(ny, nx, 3) one-bounce radiance factor (1 - V) G*(rho E) on the relief grid for light l
    (cached per light in ``maps``)."""
    cache = maps.__dict__.setdefault("_indirect", {})
    key = tuple(np.round(l, 9))
    if key in cache:
        return cache[key]
    hm = maps.height
    xs, ys = hm.grid_xy()
    X, Y = np.meshgrid(xs, ys)
    E = np.clip(hm.normals @ np.asarray(l, float), 0.0, None)
    if scene.has("shadows") and raster is not None and l[2] > 0:
        pts = np.stack([X, Y, hm.z], axis=-1)
        E = np.where(raster.shadowed(l, pts, hm.normals), 0.0, E)
    rho = cv2.resize(maps.sample_rgb, (hm.z.shape[1], hm.z.shape[0]), interpolation=cv2.INTER_AREA)
    sigma = max(2.0 * float(hm.z.max()), scene.sample.height.scale_mm / 2) / hm.pitch_mm
    Ls = cv2.GaussianBlur((rho * E[..., None]).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    out = ((1.0 - maps.sky())[..., None] * Ls).astype(np.float32)
    if len(cache) > 256:
        cache.clear()
    cache[key] = out
    return out


def indirect_radiance(scene: Scene, geom, l: np.ndarray) -> np.ndarray:
    grid = indirect_grid(scene, geom.maps, geom.raster, l)
    hm = geom.maps.height
    f = np.stack([hm.field_at(grid[..., c], geom.points_mm) for c in range(3)], axis=-1)
    return (geom.albedo * f * geom.specular_mask[..., None]).astype(np.float32)


# ---------------------------------------------------------------------------------- image stages


def vignetting_map(scene: Scene, supersample: int = 1) -> np.ndarray:
    """(H*s, W*s) relative illumination at the sub-pixel sample positions of the delivered image
    (``s = supersample``; pixel centres at integers): cos^4 of the off-axis angle and the
    polynomial in the radius on the sensor (its half-diagonal = 1). It multiplies the radiance
    before the samples are averaged into pixels, as it does on the sensor before binning."""
    cam = scene.camera
    w, h = cam.image_size
    K = cam.K()
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    us = (np.arange(w)[:, None] + offs[None, :]).ravel()
    vs = (np.arange(h)[:, None] + offs[None, :]).ravel()
    u, v = np.meshgrid(us, vs)
    xn, yn = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    out = np.ones(u.shape)
    if cam.vignetting_cos4:
        out /= (1 + xn ** 2 + yn ** 2) ** 2
    if cam.vignetting_poly:
        Ks = cam.K_sensor()
        W, H = cam.resolution
        r2 = ((xn * Ks[0, 0]) ** 2 + (yn * Ks[1, 1]) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
        out *= 1 + sum(a * r2 ** (k + 1) for k, a in enumerate(cam.vignetting_poly))
    return np.clip(out, 0, None).astype(np.float32)


def vibration_kernel(vib: VibrationSpec, t_start_s: float, exposure_s: float, n: int = 96) -> np.ndarray | None:
    """A 2-D blur kernel for an exposure of ``exposure_s`` starting ``t_start_s`` after the end of
    a move, or None when the camera has settled (or the motion is below 0.05 px)."""
    if t_start_s >= vib.settle_s or vib.amplitude_px <= 0:
        return None
    tau = vib.settle_s / math.log(100.0)
    t = t_start_s + (np.arange(n) + 0.5) / n * exposure_s
    x = vib.amplitude_px * np.exp(-t / tau) * np.sin(2 * math.pi * vib.frequency_hz * t)
    if np.ptp(x) < 0.05 and abs(x.mean()) < 0.05:
        return None
    r = int(math.ceil(np.abs(x).max())) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float64)
    a = math.radians(vib.direction_deg)
    px, py = r + x * math.cos(a), r + x * math.sin(a)
    x0, y0 = np.floor(px).astype(int), np.floor(py).astype(int)
    fx, fy = px - x0, py - y0
    for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (np.clip(y0 + dy, 0, 2 * r), np.clip(x0 + dx, 0, 2 * r)), wgt)
    return (k / k.sum()).astype(np.float32)


def apply_kernel(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REPLICATE).astype(np.float32)


# ---------------------------------------------------------------------------------- positioning


def _rng(*key) -> np.random.Generator:
    h = hashlib.sha256(repr(key).encode()).digest()
    return np.random.default_rng(np.frombuffer(h, dtype=np.uint32))


def perturb_joints(scene: Scene, joints: dict[str, float], linear: set[str]) -> dict[str, float]:
    """Joint positions off target by a seeded normal error per joint (mm for ``linear`` joints,
    degrees for the others); the same target always lands at the same wrong place."""
    p = scene.positioning
    out = {}
    for name, val in sorted(joints.items()):
        sigma = p.sigma_mm if name in linear else p.sigma_deg
        out[name] = float(val + sigma * _rng(scene.seed, "joint", name, round(float(val), 3)).standard_normal())
    return out


def perturb_direction(scene: Scene, d, kind: str, key: tuple):
    """A direction tilted by a seeded normal error of ``positioning.sigma_deg`` (per axis) about
    two axes perpendicular to it (the in-process rig has no joints)."""
    from btfrig.core.directions import Direction

    v = d.unit()
    e = scene.positioning.sigma_deg * _rng(scene.seed, kind, *key).standard_normal(2)
    ref = np.array([0.0, 0.0, 1.0]) if abs(v[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    a = np.cross(ref, v)
    a /= np.linalg.norm(a)
    b = np.cross(v, a)
    w = v + math.radians(e[0]) * a + math.radians(e[1]) * b
    return Direction.from_unit(w)




# ---------------------------------------------------------------------------------- drift, slip


def led_output(scene: Scene, t_s: float, temp_c: float = 25.0) -> float:
    """Relative output of an LED ``t_s`` rig seconds after the light controller powered on, its
    arc at ``temp_c`` (:class:`sim.scene.LedDriftSpec`); never negative."""
    d = scene.drift
    return max((1.0 + d.per_hour * t_s / 3600.0) * (1.0 + d.per_degC * (temp_c - 25.0)), 0.0)


def slip_offset(scene: Scene, t_s: float) -> tuple[float, float]:
    """(dx, dy) mm the sample has slipped by at rig time ``t_s`` (:class:`sim.scene.SampleSlipSpec`)."""
    s = scene.slip
    if t_s < s.at_s or s.mm <= 0:
        return 0.0, 0.0
    frac = 1.0 if s.ramp_s <= 0 else min((t_s - s.at_s) / s.ramp_s, 1.0)
    a = math.radians(s.direction_deg)
    return round(s.mm * frac * math.cos(a), 6), round(s.mm * frac * math.sin(a), 6)
