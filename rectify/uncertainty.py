"""Per-texel uncertainty: the standard deviation of every texel's view direction, light direction
and reflectance, by linearised propagation of the calibration's and the measurement's covariances.

Every quantity a texel carries is a smooth function of a few parameters whose covariance is
known: ``value = f(parameters)``, ``Var(value) ~= J Cov(parameters) J^T`` with ``J`` the Jacobian
at the estimate (first order; the parameters' errors are small against the scale on which ``f``
bends -- fractions of a pixel, hundredths of a degree). The sources and their Jacobians:

View direction ``v = (C - X) / |C - X|`` of texel centre ``X`` (sample plane, z = 0), ``C = -R(r)^T t``
the camera centre of the image's pose ``rt = (r, t)``:

* the pose fit's covariance from the tags' corner noise (``PoseFit.cov_rt``, ``sigma^2 (J^T J)^-1``);
* the camera model's: the intrinsics covariance of the mrcal calibration
  (:meth:`CameraModel.intrinsics_covariance`) moves every projected corner by ``G di`` and the
  refitted pose by ``drt = -M di``, ``M = (J^T J)^-1 J^T G``
  (:func:`btfrig.calibration.pose.camera_pose_covariance`);
* ``dC/dt = -R^T``, ``dC/dr_k = -(dR/dr_k)^T t`` (``dR/dr`` from OpenCV's Rodrigues Jacobian),
  ``dv/dC = (I - v v^T) / |C - X|``.

Light direction ``l = (L - X) / |L - X|`` for an LED at ``L = D u`` (``u`` its calibrated unit
direction, ``D`` its distance; a distant light: ``l = u``): ``Cov(L) = D^2 s_u^2 (I - u u^T) +
s_D^2 u u^T`` with ``s_u`` the LED's calibrated direction standard deviation (its fit, its
distance, the fiducial pose; isotropic about ``u``) and the rig geometry's part (the LED's
direction at the image's joints through the calibrated kinematics, differentiated along every
geometry parameter), ``dl/dL = (I - l l^T) / |L - X|``.

A direction's standard deviation is reported on the two tangent axes of the sphere at it: along
``theta`` (``e_theta = (cos th cos ph, cos th sin ph, -sin th)``) and along the azimuth as an arc
(``e_phi = (-sin ph, cos ph, 0)``: ``sin(theta) sd(phi)``), both in degrees. Conditioning: the two
axes are defined everywhere on the sphere, at the pole too (where ``phi`` itself is not and its
standard deviation would be unbounded); the arc is what a renderer's direction error is.

Reflectance ``f = HDR(p) / (V(p) K g(x) cos theta_i(x))`` (:mod:`btfrig.calibration.radiometry`),
relative variances added (the sources are independent):

* the HDR merge's noise (:mod:`btfrig.acquisition.hdr`): per pixel ``Var(x) = 1 / sum_e
  1 / Var(x_e)`` over the unsaturated exposures, ``Var(x_e) = (x t_e F + s^2) / (F t_e)^2``,
  averaged over the texel's footprint: divided by the number of raw samples of the channel in it
  (``n_px`` camera pixels times the channel's share of the Bayer mosaic, 1/4 red and blue, 1/2
  green; at least one: a texel finer than the mosaic reads interpolated neighbours);
* the flat field's: the standard error of its fitted surface, ``residual^2 p / N`` on average (a
  least-squares fit of ``p`` terms to ``N`` pixels; the residual itself is mostly the panel images'
  own noise, which the smooth fit does not pass on), and the LED intensity's standard deviation;
* the LED's direction and distance through ``g cos theta_i`` (central differences of the divisor
  along the tangent axes of ``Cov(L)``);
* the colour mosaic's sampling of the image inside the texel: a channel's texel mean is, through
  the bilinear demosaic, a mean of that channel's own raw samples only (a quarter of the pixels
  for red and blue, half for green), so detail from pixel to pixel (fibres, shadows of a relief)
  that the sparser lattice misses moves it. Estimated from the image itself (:func:`mosaic_rel_var`):
  the green channel resampled on each of the four 2-pixel lattices (red's and blue's spacing) and
  interpolated back bilinearly changes its texel mean by ``d_k``; ``mean_k d_k^2``, less the part
  pixel noise alone gives it (``REMOSAIC_NOISE s^2 / N``, counted above), relative to the mean, is
  red's and blue's relative variance, a third of it green's (the ratio of ``1/N_c - 1/N`` for the
  two lattices). Measured against a render without the mosaic: the ratio of the actual errors to
  this sd is 0.7-1.8 per channel on the woven fabric, 1.0-1.8 on pixel-scale random content
  (``tests/rectify/test_uncertainty.py``). Nearly zero on a smooth sample;
* the registration: a pose error ``drt`` (and a camera model error ``di``) reads texel ``X`` from
  the pixel of ``X + dX``, ``dX = -(dq/dX)^-1 (dq/drt drt + (G - dq/drt M) di)``, so the value
  moves by ``grad f . dX``; ``grad f`` is the rectified image's own gradient (central differences
  over the texel grid);
* the storage's rounding (a float16 cube: half an ulp, uniformly: ``ulp / sqrt(12)``).

These are standard deviations of one realisation's error: the calibration's parts are the same
for every image taken through it (systematic, they do not average out over images), the noise
parts are independent from texel to texel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: The propagation's version (a store rectified under another one is not reused: its sds differ).
MODEL_VERSION = 2

#: The colour mosaic's relative variance of each channel against the re-mosaic estimate of red's
#: (:func:`mosaic_rel_var`): red and blue sampled on a 2-pixel lattice, green on the quincunx
#: (``1/N_c - 1/N``: 3/N and 1/N for N pixels of uncorrelated detail).
MOSAIC_CHANNEL = np.array([1.0, 1.0 / 3.0, 1.0])
#: What pixel noise alone of variance ``s^2`` gives the re-mosaic estimate of a texel of ``N``
#: pixels: ``REMOSAIC_NOISE s^2 / N`` (LibRaw's bilinear demosaic's green; measured on white noise:
#: 0.53, 0.62, 0.79 for texels of 2.6, 4, 7.3 px; ``tests/rectify/test_uncertainty.py``).
REMOSAIC_NOISE = 0.62
#: The bilinear interpolation of a channel sampled every other pixel in both axes.
_BILINEAR_2PX = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float32) / 4

#: Share of the Bayer mosaic's samples per colour channel (R, G, B).
BAYER_SHARE = np.array([0.25, 0.5, 0.25])


# ------------------------------------------------------------------------------- directions

def tangent_axes(vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit tangent vectors (..., 3) along theta and along phi at unit directions ``vec``
    (..., 3); at the pole the azimuth's axis is taken at phi = 0 (as :func:`vectors_to_dirs`)."""
    v = np.asarray(vec, float)
    rho = np.hypot(v[..., 0], v[..., 1])
    pole = rho < 1e-12
    cp = np.where(pole, 1.0, v[..., 0] / np.where(pole, 1.0, rho))
    sp = np.where(pole, 0.0, v[..., 1] / np.where(pole, 1.0, rho))
    ct = v[..., 2]
    st = rho
    e_t = np.stack([ct * cp, ct * sp, -st], axis=-1)
    e_p = np.stack([-sp, cp, np.zeros_like(cp)], axis=-1)
    return e_t, e_p


def tangent_sd_deg(vec: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(..., 2) standard deviations (degrees) along theta and along the azimuth (an arc,
    ``sin(theta) sd(phi)``) of unit directions ``vec`` (..., 3) with covariance ``cov`` (..., 3, 3)."""
    e_t, e_p = tangent_axes(vec)
    var_t = np.einsum("...i,...ij,...j->...", e_t, cov, e_t)
    var_p = np.einsum("...i,...ij,...j->...", e_p, cov, e_p)
    return np.degrees(np.sqrt(np.clip(np.stack([var_t, var_p], axis=-1), 0.0, None)))


def centre_jacobian(rt: np.ndarray) -> np.ndarray:
    """(3, 6) Jacobian of the camera centre ``C = -R(r)^T t`` w.r.t. ``rt = (r, t)``."""
    rt = np.asarray(rt, float)
    R, dR = cv2.Rodrigues(rt[:3])              # dR: (3, 9), row k = d vec(R) / d r_k (row-major)
    t = rt[3:]
    J = np.empty((3, 6))
    for k in range(3):
        J[:, k] = -dR[k].reshape(3, 3).T @ t
    J[:, 3:] = -R.T
    return J


def _unit_jacobian(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit vectors (..., 3), Jacobians (..., 3, 3) of d / |d| w.r.t. d)."""
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    u = d / n
    P = (np.eye(3) - u[..., :, None] * u[..., None, :]) / n[..., None]
    return u, P


def view_direction_cov(rt: np.ndarray, cov_rt: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit view directions (..., 3), their covariance (..., 3, 3)) from texel centres
    ``points`` (..., 3) (sample frame, mm) and the pose ``rt`` with covariance ``cov_rt`` (6, 6)."""
    rt = np.asarray(rt, float)
    R = cv2.Rodrigues(rt[:3])[0]
    C = -R.T @ rt[3:]
    v, P = _unit_jacobian(C - np.asarray(points, float))
    Jc = centre_jacobian(rt)
    covC = Jc @ np.asarray(cov_rt, float) @ Jc.T
    return v, P @ covC @ np.swapaxes(P, -1, -2)


def led_position_cov(direction: np.ndarray, distance_mm: float, direction_sd_rad: float,
                     distance_sd_mm: float, direction_cov: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) covariance of an LED at ``distance_mm`` along unit ``direction`` (a distant light:
    ``distance_mm`` inf, the covariance of the unit direction itself): isotropic
    ``direction_sd_rad`` about the direction, plus ``direction_cov`` (3, 3, of the unit direction:
    e.g. the rig geometry's part), plus ``distance_sd_mm`` along it."""
    u = np.asarray(direction, float)
    u = u / np.linalg.norm(u)
    T = np.eye(3) - np.outer(u, u)
    cu = direction_sd_rad ** 2 * T + (np.zeros((3, 3)) if direction_cov is None else np.asarray(direction_cov, float))
    if not np.isfinite(distance_mm):
        return cu
    sd_d = distance_sd_mm if np.isfinite(distance_sd_mm) else 0.0
    return distance_mm ** 2 * cu + sd_d ** 2 * np.outer(u, u)


def light_direction_cov(light_position: np.ndarray, cov_position: np.ndarray, points: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(unit light directions (..., 3), covariance (..., 3, 3)) at texel centres ``points``
    (..., 3) for an LED at homogeneous ``light_position`` (x, y, z, w) (w = 0: a distant light,
    ``cov_position`` then that of its unit direction) with covariance ``cov_position`` (3, 3)."""
    lp = np.asarray(light_position, float)
    X = np.asarray(points, float)
    cov = np.asarray(cov_position, float)
    if lp[3] == 0:
        u = lp[:3] / np.linalg.norm(lp[:3])
        return np.broadcast_to(u, X.shape).copy(), np.broadcast_to(cov, X.shape[:-1] + (3, 3)).copy()
    l, P = _unit_jacobian(lp[:3] / lp[3] - X)
    return l, P @ cov @ np.swapaxes(P, -1, -2)


def texel_points(sample_size_mm: tuple[float, float], n_x: int) -> np.ndarray:
    """(H, W, 3) texel centres on the sample plane (z = 0), as the cube's texel grid."""
    from btfrig.formats.btfzarr import texel_grid

    grid, _ = texel_grid(tuple(sample_size_mm), n_x, 1)
    return np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)


def direction_sds(rt: np.ndarray, cov_rt: np.ndarray, light_position: np.ndarray, cov_light: np.ndarray,
                  points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per texel, the (theta, azimuth-arc) standard deviations in degrees of the view and of the
    light direction: two (..., 2) arrays (the module docstring).

    The same values as :func:`tangent_sd_deg` of :func:`view_direction_cov` and
    :func:`light_direction_cov`, without their per-texel 3 x 3 products: the Jacobian of the unit
    vector ``u = d / |d|`` is ``P = (I - u u^T) / |d|`` and both tangent axes ``e`` at ``u`` are
    orthogonal to it, so ``e^T P Cov P^T e = e^T Cov e / |d|^2`` with ``Cov`` the camera centre's
    (or the LED's) one 3 x 3 covariance, shared by every texel."""
    rt = np.asarray(rt, float)
    X = np.asarray(points, float)
    R = cv2.Rodrigues(rt[:3])[0]
    Jc = centre_jacobian(rt)
    sv = _point_direction_sd_deg(-R.T @ rt[3:] - X, Jc @ np.asarray(cov_rt, float) @ Jc.T)
    lp = np.asarray(light_position, float)
    cov = np.asarray(cov_light, float)
    if lp[3] == 0:                              # a distant light: one direction at every texel
        u = lp[:3] / np.linalg.norm(lp[:3])
        sl = np.broadcast_to(tangent_sd_deg(u, cov), X.shape[:-1] + (2,)).copy()
    else:
        sl = _point_direction_sd_deg(lp[:3] / lp[3] - X, cov)
    return sv, sl


def _point_direction_sd_deg(d: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(..., 2) tangent standard deviations (degrees) of the unit vectors ``u = d / |d|`` (``d``
    (..., 3)) when the point ``d`` is measured from has covariance ``cov`` (3, 3): ``e^T cov e /
    |d|^2`` for the axes of :func:`tangent_axes` (at the pole, where ``|d_xy| / |d| < 1e-12``, the
    azimuth's axis at phi = 0 as there), written out component by component (no (..., 3, 3)
    temporaries: 640 000 texels in tens of milliseconds)."""
    c = np.asarray(cov, float)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    r2 = dx * dx + dy * dy
    n2 = r2 + dz * dz
    pole = r2 < 1e-24 * n2
    a = np.where(pole, 1.0, dx)                     # (a, b) / |(a, b)| = (cos phi, sin phi)
    b = np.where(pole, 0.0, dy)
    s2 = np.where(pole, 1.0, r2)
    var_p = (b * b * c[0, 0] - 2.0 * a * b * c[0, 1] + a * a * c[1, 1]) / (s2 * n2)
    g = dz / np.sqrt(s2)                            # e_t |d| = (g a, g b, -|d_xy|)
    x, y, z = g * a, g * b, -np.sqrt(r2)
    var_t = (x * x * c[0, 0] + y * y * c[1, 1] + z * z * c[2, 2]
             + 2.0 * (x * y * c[0, 1] + x * z * c[0, 2] + y * z * c[1, 2])) / (n2 * n2)
    return np.degrees(np.sqrt(np.clip(np.stack([var_t, var_p], axis=-1), 0.0, None)))


# ------------------------------------------------------------------------------- registration

@dataclass
class PoseUncertainty:
    """What the texels of one pose inherit from it: the covariance of the pose (corners and camera
    model, for the view direction) and of every texel centre's place on the sample (mm, for the
    value: where the texel was really read)."""

    cov_rt: np.ndarray           # (6, 6): the fit's plus the camera model's
    cov_x_mm: np.ndarray         # (H, W, 2, 2): the sample-plane displacement of each texel centre


def pose_uncertainty(lensmodel: str, intrinsics: np.ndarray, rt: np.ndarray, cov_fit: np.ndarray,
                     corners_mm: np.ndarray | None, intrinsics_cov: np.ndarray | None, points: np.ndarray,
                     shift_sd_px: float = 0.0) -> PoseUncertainty:
    """The pose's and the texel centres' covariances (:class:`PoseUncertainty`).

    ``cov_fit`` (6, 6): the pose fit's from the corner noise; ``corners_mm`` (N, 3) the corners it
    was fitted to and ``intrinsics_cov`` the camera model's intrinsics covariance (None: the model
    taken as exact); ``points`` (H, W, 3) the texel centres; ``shift_sd_px`` an isotropic pixel
    noise of the image's own placement (the image refinement's), added in the image.

    A texel centre ``X`` is read at ``q(rt, i; X)``. A pose error and a model error move that by
    ``dq = Jq drt + G di``; the pose refitted to the corners under the model error moves by
    ``drt = -M di`` (``M = (Jc^T Jc)^-1 Jc^T Gc`` over the corners), so ``dq = Jq drt_fit +
    (G - Jq M) di``. The sample point whose true pixel that is lies ``dX = (dq/dX)^-1 dq`` away,
    ``dq/dX = dq/dy R[:, :2]`` (y the camera-frame point).
    """
    import mrcal

    rt = np.asarray(rt, float)
    intr = np.asarray(intrinsics, float)
    shape = points.shape[:-1]
    X = np.ascontiguousarray(points.reshape(-1, 3), float)
    y, dy_drt, _ = mrcal.transform_point_rt(rt, X, get_gradients=True)
    _, dq_dy, dq_di = mrcal.project(y, lensmodel, intr, get_gradients=True)
    Jq = np.einsum("nij,njk->nik", dq_dy, dy_drt)                     # (N, 2, 6)
    R = cv2.Rodrigues(rt[:3])[0]
    A = dq_dy @ R[:, :2]                                               # (N, 2, 2) dq/dX
    cov_rt = np.asarray(cov_fit, float).copy()
    cov_q = Jq @ cov_rt @ np.swapaxes(Jq, 1, 2)
    if intrinsics_cov is not None and corners_mm is not None and len(corners_mm):
        pc = np.ascontiguousarray(corners_mm, float)
        yc, dyc, _ = mrcal.transform_point_rt(rt, pc, get_gradients=True)
        _, dqc_dy, dqc_di = mrcal.project(yc, lensmodel, intr, get_gradients=True)
        Jc = np.einsum("nij,njk->nik", dqc_dy, dyc).reshape(-1, 6)
        Gc = dqc_di.reshape(len(pc) * 2, -1)
        M = np.linalg.solve(Jc.T @ Jc, Jc.T @ Gc)                      # (6, ni)
        ic = np.asarray(intrinsics_cov, float)
        cov_rt = cov_rt + M @ ic @ M.T
        H = dq_di - Jq @ M                                            # (N, 2, ni)
        cov_q = cov_q + H @ ic @ np.swapaxes(H, 1, 2)
    if shift_sd_px > 0:
        cov_q = cov_q + shift_sd_px ** 2 * np.eye(2)
    Ai = np.linalg.inv(A)
    cov_x = Ai @ cov_q @ np.swapaxes(Ai, 1, 2)
    return PoseUncertainty(0.5 * (cov_rt + cov_rt.T), cov_x.reshape(shape + (2, 2)))


def registration_var(rect: np.ndarray, cov_x_mm: np.ndarray, pitch_mm: float) -> np.ndarray:
    """(H, W, 3) variance of the texels' values from their centres' placement uncertainty
    ``cov_x_mm`` (H, W, 2, 2): ``grad f^T Cov(X) grad f`` with ``grad f`` the cube's own gradient
    over the sample (x along the columns, y up the rows: row 0 is at +y), NaN texels as zero
    gradient."""
    f = np.nan_to_num(np.asarray(rect, np.float64))
    gy_rows, gx = np.gradient(f, pitch_mm, axis=(0, 1))
    gy = -gy_rows
    c = cov_x_mm
    return (gx * gx * c[..., 0, 0, None] + 2 * gx * gy * c[..., 0, 1, None] + gy * gy * c[..., 1, 1, None])


# ------------------------------------------------------------------------------- values

def hdr_variance(x: np.ndarray, exposures_s, full_well_e: float, read_noise_e: float,
                 saturation: float = 1.0) -> np.ndarray:
    """Per pixel and channel, the variance of the merged HDR value ``x`` (H, W, 3; full-scale
    fractions per second): ``1 / sum_e 1 / Var(x_e)`` over the exposures ``t_e`` at which every
    channel's ``x t_e`` is below ``saturation`` (the shortest when none is), ``Var(x_e) = (x t_e F + s^2) / (F t_e)^2``."""
    x = np.maximum(np.asarray(x, np.float64), 0.0)
    F = float(full_well_e)
    s2 = float(read_noise_e) ** 2
    ts = sorted(float(t) for t in exposures_s)
    inv = np.zeros_like(x)
    # a pixel saturates at an exposure when any channel does (the raw sample at the white level)
    top = x.max(axis=-1, keepdims=True) if x.ndim == 3 else x
    for t in ts:
        ok = top * t < saturation
        inv += np.where(ok, (F * t) ** 2 / (x * t * F + s2), 0.0)
    t0 = ts[0]
    short = (F * t0) ** 2 / (x * t0 * F + s2)
    inv = np.where(inv > 0, inv, short)
    return 1.0 / inv


def footprint_area_px(mx: np.ndarray, my: np.ndarray, s_x: int, s_y: int) -> np.ndarray:
    """(H, W) camera pixels each texel covers, from the map's sub-sample positions (the absolute
    Jacobian determinant of texel -> pixel at each texel, by central differences of its centre)."""
    h, w = mx.shape[0] // s_y, mx.shape[1] // s_x
    cx = mx.reshape(h, s_y, w, s_x).mean(axis=(1, 3)).astype(np.float64)
    cy = my.reshape(h, s_y, w, s_x).mean(axis=(1, 3)).astype(np.float64)
    if h < 2 or w < 2:
        return np.ones((h, w))
    dxr, dxc = np.gradient(cx)
    dyr, dyc = np.gradient(cy)
    return np.abs(dxc * dyr - dxr * dyc)


def remosaic_images(green: np.ndarray) -> np.ndarray:
    """(h, w, 4) float32: the channel ``green`` (h, w) kept on each of the four 2-pixel lattices
    (rows and columns of one parity each: the red and blue sites' spacing) and interpolated back
    bilinearly over the others, as a bilinear demosaic does for red and blue."""
    g = np.ascontiguousarray(green, np.float32)
    out = np.empty(g.shape + (4,), np.float32)
    for k, (oy, ox) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        m = np.zeros_like(g)
        m[oy::2, ox::2] = g[oy::2, ox::2]
        out[..., k] = cv2.filter2D(m, -1, _BILINEAR_2PX, borderType=cv2.BORDER_REFLECT)
    return out


def mosaic_rel_var(phase_means: np.ndarray, green_mean: np.ndarray, green_noise_var: np.ndarray | float,
                   n_px: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) relative variance of the texels' values from the colour mosaic's sampling of the
    image inside them (the module docstring): ``phase_means`` (H, W, 4) the texel means of
    :func:`remosaic_images` of the green channel, ``green_mean`` (H, W) its own texel means,
    ``green_noise_var`` (H, W) its pixels' noise variance (texel mean), ``n_px`` (H, W) the
    pixels in the footprint. ``max(mean_k (m_k - m)^2 - REMOSAIC_NOISE s^2 / N, 0) / m^2`` times
    :data:`MOSAIC_CHANNEL` (both terms averaged over the ``valid`` (H, W) texels of each 3 x 3
    neighbourhood before the difference: a texel at the sample's edge, mixing sample and board,
    does not pass its contrast to its neighbours); zero where the mean is not positive."""
    m = np.asarray(green_mean, np.float64)
    d2 = np.nan_to_num(np.mean((np.asarray(phase_means, np.float64) - m[..., None]) ** 2, axis=-1))
    n = np.maximum(np.asarray(n_px, np.float64), 1.0)
    noise = np.nan_to_num(REMOSAIC_NOISE * np.broadcast_to(np.asarray(green_noise_var, np.float64), d2.shape) / n)
    # one texel's estimate scatters by about its own size (four correlated lattices): the
    # difference is taken on the 3 x 3 texel means, so that cutting it at zero does not leave
    # a noise-only texel a positive variance on average
    if d2.shape[0] >= 3 and d2.shape[1] >= 3:
        w = np.ones(d2.shape) if valid is None else np.asarray(valid, np.float64)
        wb = cv2.blur(w, (3, 3), borderType=cv2.BORDER_REFLECT)
        wb = np.where(wb > 0, wb, 1.0)
        d2 = cv2.blur(d2 * w, (3, 3), borderType=cv2.BORDER_REFLECT) / wb
        noise = cv2.blur(noise * w, (3, 3), borderType=cv2.BORDER_REFLECT) / wb
    d2 = np.clip(d2 - noise, 0.0, None)
    pos = m > 0
    rel = np.where(pos, d2 / np.where(pos, m * m, 1.0), 0.0)
    return rel[..., None] * MOSAIC_CHANNEL


def flat_rel_var(flat) -> float:
    """Relative variance of a fitted flat field (:class:`btfrig.calibration.radiometry.FlatField`)
    at a pixel, on average: ``residual_rms^2 p / N`` for ``p`` polynomial terms fitted to ``N``
    pixels (the mean leverage of a least-squares fit)."""
    p = max(len(flat.coefficients), 1)
    n = max(int(np.prod(flat.map.shape)), p)
    return float(flat.residual_rms) ** 2 * p / n


def quantisation_var(rect: np.ndarray, dtype: str) -> np.ndarray:
    """Variance of rounding ``rect`` to ``dtype``: ``ulp^2 / 12`` (0 for float64)."""
    dt = np.dtype(dtype)
    if dt == np.float64:
        return np.zeros_like(rect, np.float64)
    a = np.abs(np.nan_to_num(np.asarray(rect, np.float64))).astype(dt)
    ulp = np.spacing(a).astype(np.float64)
    return ulp ** 2 / 12.0


def divisor_rel_var(led, points: np.ndarray, direction: np.ndarray, cov_u: np.ndarray,
                    distance_sd_mm: float) -> np.ndarray:
    """(H, W) relative variance of an LED's ``g cos theta_i`` from its direction's covariance
    ``cov_u`` (3, 3, of the unit direction) and its distance's standard deviation, by central
    differences of :meth:`LedRadiometry.divisor` along the principal axes of ``cov_u``."""
    from dataclasses import replace as _replace

    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    base = led.divisor(points, d)[..., 0]
    out = np.zeros(points.shape[:-1])
    lam, vec = np.linalg.eigh(np.asarray(cov_u, float))
    for k in range(3):
        if lam[k] <= 1e-18:
            continue
        s = np.sqrt(lam[k]) * vec[:, k]
        hi = led.divisor(points, d + s)[..., 0]
        lo = led.divisor(points, d - s)[..., 0]
        out += ((hi - lo) / (2.0 * base)) ** 2
    if np.isfinite(led.distance_mm) and np.isfinite(distance_sd_mm) and distance_sd_mm > 0:
        hi = _replace(led, distance_mm=led.distance_mm + distance_sd_mm).divisor(points, d)[..., 0]
        lo = _replace(led, distance_mm=max(led.distance_mm - distance_sd_mm, 1e-3)).divisor(points, d)[..., 0]
        out += ((hi - lo) / (2.0 * base)) ** 2
    return out
