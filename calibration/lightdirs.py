"""LED directions from the specular highlight of a flat glossy tile (black glass) in the sample's
place: each LED's direction in the sample frame, refined from where the rig's kinematics puts it,
with its uncertainty.

Image formation (what the estimator inverts). A point ``x`` of the tile (sample frame, z = 0),
lit by an LED at ``P`` (``|P| = D`` from the sample centre along the unit direction ``u``; a
distant light when ``D`` is infinite) and seen from the camera centre ``C`` (from the fiducial
pose of the same view), gives the flat-fielded HDR value

    I(x) = K g(x) cos(theta_i(x)) (rho_d + k_s (n + 2) / 2 cos(theta_h(x))^n)

with ``l(x) = (P - x) / |P - x|``, ``v(x) = (C - x) / |C - x|``, the half vector
``h = (l + v) / |l + v|``, ``cos theta_h = h_z`` (the tile's normal is +z), a Blinn-Phong lobe of
exponent ``n`` and the LED's falloff ``g = (D / r)^2 cos(alpha)^m`` (``calibration/radiometry.py``).
The highlight peaks where ``h = z``: there ``l`` is ``v`` mirrored in the tile, so the highlight's
place and the camera centre give the LED's direction. A near LED is not a direction: the mirrored
ray from the peak ``x*`` meets the LED on the sphere ``|P| = D`` (``P = x* + s m``, ``m`` the
mirrored view direction), so the LED distance (from the white reference's falloff) enters, and the
highlight of an LED at 500 mm moves by about 3.3 mm per degree on a tile 300 mm from the camera
(the distant-light formula would put it at the wrong place by a part of its offset from the
centre).

Estimator. The brightest texel (3 x 3 box filter) seeds the direction (the mirror construction
above). Then, on the texels of a disk around it (three half-maximum radii), least squares fits
``u = (u0 + a e1 + b e2) / |.|`` (``e1``, ``e2`` orthonormal to the seed ``u0``) and ``log n``;
the lobe amplitude ``A = K k_s (n + 2) / 2`` and the diffuse term ``c = K rho_d`` enter linearly
and are solved at every step (variable projection, so the Jacobian is of the reduced problem and
its covariance the marginal one [Golub & Pereyra 1973]). The weights are ``1 / sqrt(I + 0.02
I_peak)`` (shot noise, with a floor for the dark texels).

Uncertainty (reported per LED, in degrees, per axis of the direction's tangent plane):
``sigma^2 (J^T J)^{-1}`` of the fit (its larger axis), ``sigma`` from the weighted residuals
(N - 5 degrees of freedom); the LED distance's standard deviation propagated linearly (the refit
``dq = -J^+ dr`` with the distance one standard deviation off); the board pose's, its corners'
noise and the camera model's, through the tile's mapping and the camera centre together
(:func:`tile_stdev_deg`, the root mean of the two eigenvalues of each part's covariance, so that
``sd^2 (I - u u^T)`` has the direction covariance's trace). Conditioning: ``J^T J`` with scaled
columns must have a condition number below 1e10; the lobe must be resolved (its half-maximum
radius at least 1.5 texels) -- otherwise the fit is refused, not returned.

Refusals (:class:`LightDirectionError`, naming the LED): incidence beyond ``max_incidence_deg``
(near grazing: the highlight stretches along the tile without bound and its place no longer fixes
the elevation), too many saturated texels in the highlight, no highlight above the tile's
background, a highlight whose peak lies within ``edge_margin_mm`` of the tile's edge (it falls
off the target: its peak is not observed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from btfrig.core.errors import InputError


class LightDirectionError(InputError):
    """A highlight that cannot give its LED's direction (names the LED and the cause)."""


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(float(np.dot(_unit(a), _unit(b))), -1.0, 1.0))))


def mirrored_light(x: np.ndarray, camera_centre: np.ndarray, distance_mm: float) -> np.ndarray:
    """The unit LED direction (from the sample centre) whose highlight on the tile z = 0 peaks at
    ``x``, seen from ``camera_centre``; an LED at ``distance_mm`` (``inf``: distant)."""
    x = np.array([x[0], x[1], 0.0])
    v = _unit(np.asarray(camera_centre, float) - x)
    m = np.array([-v[0], -v[1], v[2]])              # v mirrored in the tile: the light's ray
    if not np.isfinite(distance_mm):
        return m
    b = float(x @ m)
    disc = b * b - float(x @ x) + distance_mm ** 2
    if disc <= 0:
        raise LightDirectionError(f"an LED {distance_mm:.0f} mm from the centre cannot light the tile at "
                                  f"({x[0]:.1f}, {x[1]:.1f}) mm")
    s = -b + np.sqrt(disc)
    return _unit(x + s * m)


def highlight_point(direction: np.ndarray, camera_centre: np.ndarray, distance_mm: float) -> np.ndarray:
    """Where on the tile z = 0 the highlight of the LED along unit ``direction`` (at
    ``distance_mm``, ``inf``: distant) peaks, seen from ``camera_centre``: (x, y) mm."""
    C = np.asarray(camera_centre, float)
    u = _unit(direction)
    if not np.isfinite(distance_mm):
        # the view ray from the peak is u mirrored: x = C - (C_z / u_z) (-u_x, -u_y, u_z)
        w = np.array([-u[0], -u[1], u[2]])
        x = C - (C[2] / max(u[2], 1e-12)) * w
        return x[:2]
    P = distance_mm * u
    Pm = np.array([P[0], P[1], -P[2]])               # the LED's mirror image below the tile
    t = C[2] / (C[2] + P[2])
    return (C + t * (Pm - C))[:2]


def highlight_terms(points: np.ndarray, direction: np.ndarray, camera_centre: np.ndarray, distance_mm: float,
                    cone_m: float, exponent: float, normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(lobe, diffuse) at surface points (N, 3): ``g cos(theta_i) cos(theta_h)^n`` and
    ``g cos(theta_i)`` for the LED along unit ``direction`` (module docstring), about the points'
    unit ``normals`` (N, 3) (default: the tile's, +z)."""
    u = _unit(direction)
    if np.isfinite(distance_mm):
        vec = distance_mm * u - points
        r = np.linalg.norm(vec, axis=-1)
        lv = vec / r[:, None]
        g = (distance_mm / r) ** 2 * np.clip(lv @ u, 0.0, 1.0) ** cone_m
    else:
        lv = np.broadcast_to(u, points.shape)
        g = np.ones(len(points))
    vv = _unit(np.asarray(camera_centre, float) - points)
    h = lv + vv
    if normals is None:
        cos_h = np.clip(h[:, 2] / np.linalg.norm(h, axis=-1), 0.0, 1.0)
        diffuse = g * np.clip(lv[:, 2], 0.0, None)
    else:
        cos_h = np.clip(np.einsum("nk,nk->n", h, normals) / np.linalg.norm(h, axis=-1), 0.0, 1.0)
        diffuse = g * np.clip(np.einsum("nk,nk->n", lv, normals), 0.0, None)
    return diffuse * cos_h ** exponent, diffuse


@dataclass
class HighlightFit:
    """One LED's direction from its highlight (sample frame) and how well it is determined."""

    led: tuple[int, int]
    direction: np.ndarray          # unit vector, sample frame
    nominal: np.ndarray            # unit vector the rig's kinematics gave
    stdev_deg: float               # total: fit, LED distance and pose, in quadrature
    fit_stdev_deg: float
    distance_stdev_deg: float
    pose_stdev_deg: float
    exponent: float                # the tile's fitted lobe exponent n
    peak_mm: tuple[float, float]   # where the fitted highlight peaks on the tile
    residual_rms: float            # weighted RMS residual relative to the peak's scale
    n_texels: int
    condition: float
    notes: list[str] = field(default_factory=list)
    #: the linearised change of ``direction`` (3,) when the fit's geometry is recomputed, the same
    #: texels refitted: (tile) ``delta(camera_centre, seen)`` (:func:`fit_highlight`), (mirror
    #: ball) ``delta(ball, rt)`` with another board pose and ball
    delta: object = field(default=None, repr=False, compare=False)

    @property
    def correction_deg(self) -> float:
        """The angle between the kinematic direction and the refined one."""
        return _angle_deg(self.nominal, self.direction)

    def as_dict(self) -> dict:
        return {"led": list(self.led), "direction": self.direction.tolist(), "nominal": self.nominal.tolist(),
                "stdev_deg": self.stdev_deg, "fit_stdev_deg": self.fit_stdev_deg,
                "distance_stdev_deg": self.distance_stdev_deg, "pose_stdev_deg": self.pose_stdev_deg,
                "correction_deg": self.correction_deg, "exponent": self.exponent,
                "peak_mm": list(self.peak_mm), "residual_rms": self.residual_rms, "n_texels": self.n_texels,
                "condition": self.condition, "notes": list(self.notes)}


def check_incidence(direction: np.ndarray, led: tuple[int, int], max_incidence_deg: float = 80.0) -> None:
    """Refuse an LED lighting the tile beyond ``max_incidence_deg`` (near grazing)."""
    inc = float(np.degrees(np.arccos(np.clip(_unit(direction)[2], -1.0, 1.0))))
    if inc > max_incidence_deg:
        raise LightDirectionError(f"LED {led[0]}/{led[1]}: incidence {inc:.1f} deg is beyond {max_incidence_deg:.0f} "
                                  "deg (near grazing): its highlight stretches along the tile and does not fix the "
                                  "elevation")


def _box3(a: np.ndarray) -> np.ndarray:
    p = np.pad(a, 1, mode="edge")
    return sum(p[i:i + a.shape[0], j:j + a.shape[1]] for i in range(3) for j in range(3)) / 9.0


def _tangent_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to unit ``u`` and to each other."""
    e1 = _unit(np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.999 else np.cross(u, [1.0, 0.0, 0.0]))
    return e1, np.cross(u, e1)


def _solve_lobe(residual, args, exponent_hint: float, n_obs: int, name: str):
    """Least squares of a highlight model over (a, b, log n) from (0, 0, log hint) and its marginal
    covariance: (result, s^2, J, covariance, fit standard deviation in degrees, condition)."""
    from scipy.optimize import least_squares

    res = least_squares(residual, np.array([0.0, 0.0, np.log(max(exponent_hint, 1.0))]), args=args,
                        x_scale=[1e-3, 1e-3, 0.1], method="lm", xtol=1e-12, ftol=1e-12)
    s2 = float(np.sum(res.fun ** 2)) / max(n_obs - 5, 1)
    J = res.jac
    scale = np.linalg.norm(J, axis=0)
    if not np.all(scale > 0):
        raise LightDirectionError(f"{name}: the highlight does not determine the direction (a flat residual)")
    JtJ = (J / scale).T @ (J / scale)
    cond = float(np.linalg.cond(JtJ))
    if not np.isfinite(cond) or cond > 1e10:
        raise LightDirectionError(f"{name}: the highlight does not determine the direction (condition {cond:.2g})")
    cov = np.linalg.inv(JtJ) / np.outer(scale, scale) * s2
    fit_sd = float(np.degrees(np.sqrt(max(float(np.linalg.eigvalsh(cov[:2, :2]).max()), 0.0))))
    return res, s2, J, cov, fit_sd, cond


def _refit(unpack, x: np.ndarray, J: np.ndarray, r0: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The direction the fit at ``x`` (Jacobian ``J``, residual ``r0``) moves to when the data's
    geometry changes so that its residual at ``x`` becomes ``r``: the linearised refit
    dq = -J^+ (r - r0)."""
    dq = -np.linalg.lstsq(J, r - r0, rcond=None)[0]
    return unpack(x + dq)[0]


def fit_highlight(values: np.ndarray, valid: np.ndarray, points: np.ndarray, camera_centre: np.ndarray,
                  nominal: np.ndarray, led: tuple[int, int], *, distance_mm: float = float("inf"),
                  distance_stdev_mm: float = float("nan"), cone_m: float = 0.0, exponent_hint: float = 2000.0,
                  saturated: np.ndarray | None = None, max_incidence_deg: float = 80.0,
                  edge_margin_mm: float = 1.0, max_saturated_fraction: float = 0.05,
                  min_contrast: float = 20.0, max_texels: int = 6000) -> HighlightFit:
    """The direction of LED ``led`` from the rectified image of the glossy tile it lights.

    Parameters
    ----------
    values : (ny, nx, 3) or (ny, nx)
        Flat-fielded HDR texels of the tile (any positive scale).
    valid : (ny, nx) bool
        Texels seen and not saturated.
    points : (ny, nx, 3)
        The texels' centres on the tile (sample frame, mm, z = 0); the grid's extent is the tile.
    camera_centre : (3,)
        The camera centre in the sample frame (mm), from the view's fiducial pose.
    nominal : (3,)
        The LED's unit direction from the rig's kinematics (the refusal tests and the report).
    led : (int, int)
        The LED (arc, index), named in refusals.
    distance_mm, distance_stdev_mm, cone_m
        The LED's distance (``inf``: distant), its standard deviation and cone exponent (from the
        white reference, :func:`btfrig.calibration.radiometry.fit_led_falloff`).
    exponent_hint : float
        The tile's nominal lobe exponent (the fit's start; the fit estimates it).
    saturated : (ny, nx) bool, optional
        Texels clipped in the highlight exposure (left out of the fit; too many is an error).
    max_incidence_deg : float
        LEDs nearer grazing than this are refused.
    edge_margin_mm : float
        A highlight peaking this near the tile's edge is refused (partly off the tile).
    max_saturated_fraction : float
        The fraction of the highlight's texels that may be clipped.
    min_contrast : float
        The highlight's peak over the tile's median below which there is no highlight.
    max_texels : int
        The texels around the peak the fit uses at most.

    Returns
    -------
    HighlightFit
        The unit direction (sample frame) with its standard deviations (the fit's and the LED
        distance's; the board pose's is :func:`tile_stdev_deg`'s, from ``delta``), the lobe
        exponent, where the highlight peaks and the residual.

    Raises
    ------
    LightDirectionError
        Near grazing, saturated, no highlight, highlight off the tile, an undetermined fit.
    """

    key = tuple(int(k) for k in led)
    name = f"LED {key[0]}/{key[1]}"
    nominal = _unit(nominal)
    check_incidence(nominal, key, max_incidence_deg)
    vals = np.asarray(values, float)
    grey = vals.mean(axis=-1) if vals.ndim == 3 else vals
    pts = np.asarray(points, float)
    ok = np.asarray(valid, bool) & np.isfinite(grey)
    sat = np.zeros_like(ok) if saturated is None else np.asarray(saturated, bool)
    seen = float((ok | sat).mean())
    if seen < 0.5:
        raise LightDirectionError(f"{name}: only {seen:.0%} of the tile is seen in its highlight image")
    xs, ys = pts[..., 0], pts[..., 1]
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    pitch = float(np.hypot(*(pts[0, 1, :2] - pts[0, 0, :2])))
    bg = float(np.median(grey[ok])) if ok.any() else 0.0
    smooth = _box3(np.where(ok | sat, np.where(sat, np.nanmax(np.where(ok, grey, -np.inf)), grey), 0.0))
    iy, ix = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    peak = float(smooth[iy, ix])
    noise = float(np.median(np.abs(grey[ok] - bg))) * 1.4826 if ok.any() else 0.0
    if not peak > bg + min_contrast * max(noise, 1e-3 * abs(bg), 1e-30):
        raise LightDirectionError(f"{name}: no highlight on the tile (brightest texel {peak:.3g} against a "
                                  f"background of {bg:.3g} +- {noise:.2g}): the mirror direction misses the tile")
    px, py = float(xs[iy, ix]), float(ys[iy, ix])
    if min(px - x0, x1 - px, py - y0, y1 - py) < edge_margin_mm:
        raise LightDirectionError(f"{name}: the highlight falls off the target (brightest texel at "
                                  f"({px:.1f}, {py:.1f}) mm, at the tile's edge)")
    half = (np.where(ok, grey, 0.0) - bg > 0.5 * (peak - bg)) | sat
    n_half = int(half.sum())
    r_half = float(np.sqrt(max(n_half, 1) / np.pi)) * pitch
    if r_half < 1.5 * pitch:
        raise LightDirectionError(f"{name}: the highlight is not resolved ({n_half} texels above half its "
                                  "maximum): rectify the tile finer")
    n_sat = int((sat & (np.hypot(xs - px, ys - py) < 3 * r_half)).sum())
    if n_sat > max(3, max_saturated_fraction * n_half):
        raise LightDirectionError(f"{name}: the highlight is saturated ({n_sat} clipped texels, "
                                  f"{n_sat / max(n_half, 1):.0%} of its core): expose it shorter or dim the LED")
    notes = []
    if n_sat:
        notes.append(f"{n_sat} saturated texels left out")
    use = ok & ~sat & (np.hypot(xs - px, ys - py) < 3.0 * r_half) & (xs > x0 + 0.5 * pitch) & \
        (xs < x1 - 0.5 * pitch) & (ys > y0 + 0.5 * pitch) & (ys < y1 - 0.5 * pitch)
    idx = np.flatnonzero(use.ravel())
    if len(idx) > max_texels:
        idx = idx[:: int(np.ceil(len(idx) / max_texels))]
    P = pts.reshape(-1, 3)[idx]
    obs = grey.ravel()[idx]
    w = 1.0 / np.sqrt(np.clip(obs, 0.0, None) + 0.02 * peak)

    u0 = mirrored_light(np.array([px, py]), camera_centre, distance_mm)
    e1, e2 = _tangent_basis(u0)

    def unpack(q):
        return _unit(u0 + q[0] * e1 + q[1] * e2), float(np.exp(q[2]))

    def residual(q, C, D, P_=P):
        u, n = unpack(q)
        lobe, diff = highlight_terms(P_, u, C, D, cone_m, n)
        M = np.stack([lobe * w, diff * w], axis=1)
        coef, *_ = np.linalg.lstsq(M, obs * w, rcond=None)
        return M @ coef - obs * w

    res, s2, J, cov, fit_sd, cond = _solve_lobe(residual, (np.asarray(camera_centre, float), distance_mm),
                                                exponent_hint, len(obs), name)
    u, n_exp = unpack(res.x)
    C0 = np.asarray(camera_centre, float)
    r0 = residual(res.x, C0, distance_mm)

    def shifted(C, D) -> float:
        """The direction's change (deg) when C or D moves: the linearised refit dq = -J^+ dr."""
        return _angle_deg(u, _refit(unpack, res.x, J, r0, residual(res.x, C, D)))

    def delta(C, seen=None, D=distance_mm) -> np.ndarray:
        """The direction's change (3,) when the camera centre is ``C`` and the tile's mapping into
        the image changes so that the texel at each fitted point ``x`` shows what the fitted
        rectification showed at ``seen(x)`` (points (N, 3) -> (N, 3); None: unchanged): the same
        texels refitted (linearised) with the model evaluated at ``2 x - seen(x)``, the highlight
        moved by ``x - seen(x)`` on the tile."""
        P_ = P if seen is None else 2.0 * P - np.asarray(seen(P), float)
        return _refit(unpack, res.x, J, r0, residual(res.x, np.asarray(C, float), D, P_)) - u

    dist_sd = 0.0
    if np.isfinite(distance_mm) and np.isfinite(distance_stdev_mm) and distance_stdev_mm > 0:
        dist_sd = shifted(C0, distance_mm + distance_stdev_mm)
    pose_sd = 0.0                      # the board pose's part: tile_stdev_deg (through fit.delta)
    xp = highlight_point(u, camera_centre, distance_mm)
    if not (x0 + edge_margin_mm <= xp[0] <= x1 - edge_margin_mm and y0 + edge_margin_mm <= xp[1] <= y1 - edge_margin_mm):
        raise LightDirectionError(f"{name}: the fitted highlight peaks at ({xp[0]:.1f}, {xp[1]:.1f}) mm, off the "
                                  "tile (or at its edge): its place is not observed")
    rms = float(np.sqrt(s2) * np.sqrt(1.02 * peak) / max(peak, 1e-30))
    total = float(np.sqrt(fit_sd ** 2 + dist_sd ** 2 + pose_sd ** 2))
    return HighlightFit(key, u, nominal, total, fit_sd, dist_sd, pose_sd, n_exp, (float(xp[0]), float(xp[1])),
                        rms, len(obs), cond, notes, delta)


def tile_stdev_deg(fit: HighlightFit, camera, rt: np.ndarray, board_points: np.ndarray, corners_px: np.ndarray,
                   cov_rt: np.ndarray, eps: float = 0.1) -> tuple[float, float]:
    """(corners' part, camera model's part) of the uncertainty (degrees, per axis: the root mean
    of the direction covariance's two eigenvalues) of a tile LED's direction ``fit``
    (:func:`fit_highlight`), from the board pose ``rt`` of its highlight view, fitted through
    ``camera`` to ``corners_px`` (N, 2) of ``board_points`` (N, 3) with covariance ``cov_rt`` (the
    corners' noise, the camera model taken as exact: :func:`btfrig.calibration.pose.solve_pose`).

    The direction is the highlight's place on the tile seen from the camera centre; a pose error
    moves both. The rectification puts the tile's point ``x`` where the pose and the camera
    model project it, ``m(x) = project(R x + t)``; under another model and pose ``(i', rt')`` the
    texel at ``x`` shows what the fitted rectification showed at ``seen(x)``, the tile point whose
    pixel is ``m'(x)`` (``m'(x)``'s ray through the fitted model and pose, met with the tile), and
    the camera centre is ``-R'^T t'``. :meth:`HighlightFit.delta` refits the highlight's texels to
    that (linearised), along each principal axis:

    - the corners' noise, ``cov_rt``: the pose moved, the camera model as it is; the tile's
      mapping moves with the pose, so the frame's rotation is in the highlight's place and the
      centre together, counted once;
    - the camera model's (``CameraModel.intrinsics_covariance``, when it has one): the model
      moved by ``di`` and the pose **refitted** to the same corners through it. The refit keeps
      the board's corners where they were seen, and the tile (inside the board's ring) nearly so:
      what the direction sees is what the refit cannot absorb, mostly the centre's move, not the
      pose's own change. (Taken as a pose error through the fitted model, the camera's part of a
      near-fronto-parallel pose, 0.02 degrees of tilt, would all move the direction.)

    The two are independent (the highlight view's corners; the calibration's board images), so
    their covariances add. Each axis is stepped by ``eps`` of its standard deviation and scaled
    back (the refit is linear there). Conditioning: the pose refit is the Gauss-Newton of
    :func:`~btfrig.calibration.pose.solve_pose` from the fitted pose, and the fit's own Jacobian
    was checked (:func:`fit_highlight`)."""
    import cv2

    from btfrig.calibration.camera import CameraModel
    from btfrig.calibration.pose import solve_pose

    if fit.delta is None:
        raise ValueError(f"LED {fit.led[0]}/{fit.led[1]}: the fit has no linearised refit (fit_highlight gives one)")
    rt = np.asarray(rt, float)
    if not (np.all(np.isfinite(rt)) and np.all(np.isfinite(cov_rt))):
        raise LightDirectionError(f"LED {fit.led[0]}/{fit.led[1]}: the board pose or its covariance is not finite")
    R0 = cv2.Rodrigues(rt[:3])[0]
    C0 = -R0.T @ rt[3:]
    e1, e2 = _tangent_basis(fit.direction)
    basis = np.stack([e1, e2])

    def change(cam, rt_) -> np.ndarray:
        R = cv2.Rodrigues(np.asarray(rt_[:3], float))[0]
        t = np.asarray(rt_[3:], float)

        def seen(x):
            ray = camera.unproject(cam.project(x @ R.T + t)) @ R0        # R0^T d, sample frame
            return C0 - (C0[2] / ray[:, 2])[:, None] * ray
        return basis @ fit.delta(-R.T @ t, seen)

    lam, vec = np.linalg.eigh(np.asarray(cov_rt, float))
    cov_c = np.zeros((2, 2))
    for k in range(6):
        if lam[k] > 0:
            d = change(camera, rt + eps * np.sqrt(lam[k]) * vec[:, k]) / eps
            cov_c += np.outer(d, d)
    cov_i = np.zeros((2, 2))
    if camera.has_uncertainty:
        pts = np.asarray(board_points, float)
        px = np.asarray(corners_px, float)
        lam, vec = np.linalg.eigh(camera.intrinsics_covariance())
        for k in range(len(lam)):
            if lam[k] > 0:
                cam = CameraModel(camera.lensmodel, np.asarray(camera.intrinsics) + eps * np.sqrt(lam[k]) * vec[:, k],
                                  camera.resolution)
                d = change(cam, solve_pose(cam, pts, px, rt_seed=rt).rt) / eps
                cov_i += np.outer(d, d)
    out = (float(np.degrees(np.sqrt(0.5 * np.trace(cov_c)))), float(np.degrees(np.sqrt(0.5 * np.trace(cov_i)))))
    if not np.all(np.isfinite(out)):
        raise LightDirectionError(f"LED {fit.led[0]}/{fit.led[1]}: the pose's part of the uncertainty is not finite "
                                  "(a texel of the highlight the camera model cannot unproject)")
    return out


# ------------------------------------------------------------------ the mirror ball

def _led_on_ray(x: np.ndarray, m: np.ndarray, distance_mm: float) -> np.ndarray:
    """The unit direction (from the sample centre) of an LED on the ray ``x + s m`` (s > 0) at
    ``distance_mm`` from the centre (``inf``: the ray's direction itself)."""
    m = _unit(m)
    if not np.isfinite(distance_mm):
        return m
    b = float(x @ m)
    disc = b * b - float(x @ x) + distance_mm ** 2
    if disc <= 0:
        raise LightDirectionError(f"no LED {distance_mm:.0f} mm from the centre lies on the mirrored ray")
    return _unit(x + (-b + np.sqrt(disc)) * m)


def ball_geometry(camera, rt: np.ndarray, px: np.ndarray, ball) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ball points seen at pixels ``px`` (N, 2) through ``camera`` at the sample-plane pose
    ``rt`` (sample -> camera): (hit (N,), points (N, 3), unit normals (N, 3), camera centre (3,)),
    sample frame; ``ball`` a :class:`~btfrig.core.targets.MirrorBallTarget` where it sits."""
    import cv2

    R = cv2.Rodrigues(np.asarray(rt[:3], float))[0]
    C = -R.T @ np.asarray(rt[3:], float)
    rays = camera.unproject(np.asarray(px, float)) @ R          # R^T d for row vectors
    hit, X = ball.intersect(C, rays)
    hit &= np.isfinite(rays).all(axis=-1)
    return hit, X, (X - ball.centre()) / ball.radius_mm, C


def fit_ball_highlight(image: np.ndarray, valid: np.ndarray, camera, rt: np.ndarray, ball, nominal: np.ndarray,
                       led: tuple[int, int], *, distance_mm: float = float("inf"),
                       distance_stdev_mm: float = float("nan"), cone_m: float = 0.0, exponent_hint: float = 1000.0,
                       saturated: np.ndarray | None = None, pose_cov: np.ndarray | None = None,
                       centre_cov_mm2: np.ndarray | None = None, max_limb_deg: float = 70.0,
                       max_saturated_fraction: float = 0.05, min_contrast: float = 20.0) -> HighlightFit:
    """The direction of LED ``led`` from its highlight on a mirror ball (a chrome sphere resting on
    the sample plane, :class:`~btfrig.core.targets.MirrorBallTarget` at its measured centre).

    The image is fitted in its own pixels: every pixel's ray through ``camera`` at the board pose
    ``rt`` meets the ball at a point ``X`` with normal ``(X - S) / r``, and the model of
    :func:`fit_highlight` (the lobe about that normal, the LED at ``distance_mm``) is fitted to the
    pixels around the brightest one: the LED's two angles and ``log n`` by least squares, the
    amplitudes by variable projection. The seed is the mirror construction at the brightest pixel
    (the view ray reflected about the ball's normal, continued to the LED's distance).

    Uncertainty: the fit's covariance, the LED distance's, and -- through a refit of the same
    pixels with the geometry recomputed (``dq = -J^+ dr``) -- the board pose's (``pose_cov``, 6 x 6,
    with the ball where it is; a ball placed by LEDs of known direction follows the pose, and
    :func:`ball_stdev_deg` propagates through that) and the ball centre's (``centre_cov_mm2``,
    2 x 2 in x, y) along their principal axes, in quadrature. A lateral error ``d`` of the ball's centre turns the
    normal by ``d / r`` and the LED's direction by twice that: the centre must be known to a few
    micrometres (it is measured from LEDs of known direction, ``locate_ball``).

    Parameters
    ----------
    image : (H, W, 3) or (H, W)
        The flat-fielded HDR image (camera pixels).
    valid : (H, W) bool
        Pixels seen and not saturated.
    camera : CameraModel
    rt : (6,)
        The board's pose in the camera frame (Rodrigues r, t in mm).
    ball : MirrorBallTarget
        The ball at its measured centre.
    nominal : (3,)
        The LED's unit direction from the rig's kinematics.
    led : (int, int)
        The LED (arc, index), named in refusals.
    distance_mm, distance_stdev_mm, cone_m
        The LED's distance (``inf``: distant), its standard deviation and cone exponent.
    exponent_hint : float
        The ball's nominal lobe exponent (the fit's start).
    saturated : (H, W) bool, optional
        Pixels clipped in the highlight exposure.
    pose_cov : (6, 6), optional
        The board pose's covariance, the ball's centre held.
    centre_cov_mm2 : (2, 2), optional
        The ball centre's covariance in x, y.
    max_limb_deg, max_saturated_fraction, min_contrast
        The refusals' thresholds.

    Returns
    -------
    HighlightFit
        The unit direction (sample frame) with its standard deviations.

    Raises
    ------
    LightDirectionError
        Naming the LED: below the horizon, no highlight on the ball (its bisector with the camera
        is hidden), a highlight within ``max_limb_deg`` of the ball's limb (foreshortened),
        saturated, or not resolved.
    """

    key = tuple(int(k) for k in led)
    name = f"LED {key[0]}/{key[1]}"
    nominal = _unit(nominal)
    if nominal[2] <= 0.0:
        raise LightDirectionError(f"{name}: below the sample's horizon (elevation "
                                  f"{np.degrees(np.arccos(np.clip(nominal[2], -1, 1))):.1f} deg)")
    img = np.asarray(image, float)
    grey_full = img.mean(axis=-1) if img.ndim == 3 else img
    H, W = grey_full.shape
    S, r = ball.centre(), float(ball.radius_mm)
    # the ball's image: the bounding box of its projected surface
    import cv2

    R = cv2.Rodrigues(np.asarray(rt[:3], float))[0]
    t = np.asarray(rt[3:], float)
    g = np.linspace(0, np.pi, 13)
    a = np.linspace(0, 2 * np.pi, 25)
    sph = S + r * np.stack([np.outer(np.sin(g), np.cos(a)), np.outer(np.sin(g), np.sin(a)),
                            np.outer(np.cos(g), np.ones_like(a))], axis=-1).reshape(-1, 3)
    q = camera.project(sph @ R.T + t)
    u0_, v0_ = np.floor(q.min(axis=0)).astype(int) - 2
    u1_, v1_ = np.ceil(q.max(axis=0)).astype(int) + 3
    u0_, v0_, u1_, v1_ = max(u0_, 0), max(v0_, 0), min(u1_, W), min(v1_, H)
    if u1_ - u0_ < 5 or v1_ - v0_ < 5:
        raise LightDirectionError(f"{name}: the mirror ball is not in the image")
    vv, uu = np.mgrid[v0_:v1_, u0_:u1_]
    px = np.stack([uu, vv], axis=-1).reshape(-1, 2).astype(float)
    hit, X, N, C = ball_geometry(camera, rt, px, ball)
    grey = grey_full[v0_:v1_, u0_:u1_]
    ok = np.asarray(valid, bool)[v0_:v1_, u0_:u1_] & np.isfinite(grey)
    sat = np.zeros_like(ok) if saturated is None else np.asarray(saturated, bool)[v0_:v1_, u0_:u1_]
    hit2 = hit.reshape(grey.shape)
    V = _unit(C - np.where(hit[:, None], X, 0.0))
    cos_v = np.where(hit, np.einsum("nk,nk->n", np.nan_to_num(N), V), -1.0).reshape(grey.shape)
    on = hit2 & (cos_v > 0.05)
    if not (on & ok).any():
        raise LightDirectionError(f"{name}: no pixel of the mirror ball is usable")
    bg = float(np.median(grey[on & ok]))
    noise = float(np.median(np.abs(grey[on & ok] - bg))) * 1.4826
    fill = np.nanmax(np.where(ok, grey, -np.inf))
    smooth = _box3(np.where(on & (ok | sat), np.where(sat, fill, grey), 0.0))
    smooth = np.where(on, smooth, -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    peak = float(smooth[iy, ix])
    if not peak > bg + min_contrast * max(noise, 1e-3 * abs(bg), 1e-30):
        raise LightDirectionError(f"{name}: no highlight on the mirror ball (brightest pixel {peak:.3g} against "
                                  f"{bg:.3g} +- {noise:.2g}): the normal bisecting the LED and the camera is hidden")
    limb = float(np.degrees(np.arccos(np.clip(cos_v[iy, ix], -1.0, 1.0))))
    if limb > max_limb_deg:
        raise LightDirectionError(f"{name}: the highlight sits {90 - limb:.0f} deg from the ball's limb (its normal "
                                  f"{limb:.0f} deg off the view): too foreshortened to place; take another view")
    half = on & (((np.where(ok, grey, 0.0) - bg) > 0.5 * (peak - bg)) | sat)
    n_half = int(half.sum())
    r_half = float(np.sqrt(max(n_half, 1) / np.pi))
    if r_half < 1.2:
        raise LightDirectionError(f"{name}: the highlight on the ball is not resolved ({n_half} pixels above half "
                                  "its maximum)")
    dist_px = np.hypot(vv - vv[iy, ix], uu - uu[iy, ix])
    n_sat = int((sat & on & (dist_px < 3 * r_half)).sum())
    if n_sat > max(3, max_saturated_fraction * n_half):
        raise LightDirectionError(f"{name}: the highlight is saturated ({n_sat} clipped pixels): expose it shorter")
    use = (on & ok & ~sat & (dist_px < 3.0 * r_half + 1.0)).ravel()
    idx = np.flatnonzero(use)
    pix = px[idx]
    obs = grey.ravel()[idx]
    w = 1.0 / np.sqrt(np.clip(obs, 0.0, None) + 0.02 * peak)
    k0 = iy * grey.shape[1] + ix
    m0 = 2.0 * float(N[k0] @ V[k0]) * N[k0] - V[k0]
    u0 = _led_on_ray(X[k0], m0, distance_mm)
    e1, e2 = _tangent_basis(u0)

    def unpack(qv):
        return _unit(u0 + qv[0] * e1 + qv[1] * e2), float(np.exp(qv[2]))

    def geometry(rt_, ball_, camera_=camera):
        h_, X_, N_, C_ = ball_geometry(camera_, rt_, pix, ball_)
        if not h_.all():
            X_ = np.where(h_[:, None], X_, X[idx])
            N_ = np.where(h_[:, None], N_, N[idx])
        return X_, N_, C_

    geo0 = geometry(rt, ball)

    def residual(qv, geo, D):
        u, n = unpack(qv)
        P_, N_, C_ = geo
        lobe, diff = highlight_terms(P_, u, C_, D, cone_m, n, normals=N_)
        M = np.stack([lobe * w, diff * w], axis=1)
        coef, *_ = np.linalg.lstsq(M, obs * w, rcond=None)
        return M @ coef - obs * w

    res, s2, J, cov, fit_sd, cond = _solve_lobe(residual, (geo0, distance_mm), exponent_hint, len(obs), name)
    u, n_exp = unpack(res.x)
    r0 = residual(res.x, geo0, distance_mm)

    def delta(ball_, rt_=None, D=distance_mm, camera_=None) -> np.ndarray:
        """The direction's change when the geometry is recomputed (the linearised refit) with the
        ball ``ball_``, the board pose ``rt_`` and the camera model ``camera_`` (None: the fit's)."""
        geo = geometry(np.asarray(rt, float) if rt_ is None else rt_, ball_, camera if camera_ is None else camera_)
        return _refit(unpack, res.x, J, r0, residual(res.x, geo, D)) - u

    def shifted(geo, D) -> float:
        return _angle_deg(u, _refit(unpack, res.x, J, r0, residual(res.x, geo, D)))

    dist_sd = 0.0
    if np.isfinite(distance_mm) and np.isfinite(distance_stdev_mm) and distance_stdev_mm > 0:
        dist_sd = shifted(geo0, distance_mm + distance_stdev_mm)
    pose_sd2 = 0.0
    if pose_cov is not None:
        lam, vec = np.linalg.eigh(np.asarray(pose_cov, float))
        for k in range(6):
            if lam[k] > 0:
                pose_sd2 += shifted(geometry(np.asarray(rt, float) + np.sqrt(lam[k]) * vec[:, k], ball),
                                    distance_mm) ** 2
    centre_sd2 = 0.0
    if centre_cov_mm2 is not None:
        lam, vec = np.linalg.eigh(np.asarray(centre_cov_mm2, float))
        for k in range(2):
            if lam[k] > 0:
                c = np.asarray(ball.centre_mm, float) + np.sqrt(lam[k]) * vec[:, k]
                centre_sd2 += shifted(geometry(rt, ball.model_copy(update={"centre_mm": tuple(c)})), distance_mm) ** 2
    pose_sd = float(np.sqrt(pose_sd2 + centre_sd2))
    rms = float(np.sqrt(s2) * np.sqrt(1.02 * peak) / max(peak, 1e-30))
    total = float(np.sqrt(fit_sd ** 2 + dist_sd ** 2 + pose_sd ** 2))
    notes = [f"mirror ball r = {r:g} mm at ({ball.centre_mm[0]:.3f}, {ball.centre_mm[1]:.3f}) mm"]
    if n_sat:
        notes.append(f"{n_sat} saturated pixels left out")
    xk = X[k0]
    return HighlightFit(key, u, nominal, total, fit_sd, dist_sd, pose_sd, n_exp, (float(xk[0]), float(xk[1])),
                        rms, len(obs), cond, notes, delta)


def ball_stdev_deg(fit: HighlightFit, references: list[tuple[HighlightFit, float]], ball, rt: np.ndarray,
                   pose_cov: np.ndarray, centre_cov_mm2: np.ndarray, step_mm: float = 1e-3,
                   eps: float = 0.01, camera=None, board_points: np.ndarray | None = None,
                   corners_px: np.ndarray | None = None) -> tuple[float, float, float]:
    """(pose part, ball-centre part, camera model's part) of the uncertainty (degrees, per axis:
    the root mean of the direction covariance's two eigenvalues) of an LED direction ``fit`` from
    a mirror ball whose centre was placed by ``references`` ((fit, known direction's sd) in the
    same image set: :func:`locate_ball`). A board-pose error moves the reference highlights'
    fitted directions too, and the centre follows them; so each principal axis of ``pose_cov``
    (the corners' noise, the camera model taken as exact) is propagated through the reference
    fits, the centre's least squares and the LED's own fit together (all linearised), not through
    the LED's fit alone, which would count the pose's error twice over (the centre absorbs most of
    it). The centre's own uncertainty (``centre_cov_mm2``: the references' noise and their known
    directions') is the second part. With ``camera`` (a model with an intrinsics covariance) and
    the pose's ``board_points`` (N, 3) and ``corners_px`` (N, 2), the camera model's part: along
    each principal axis of its intrinsics covariance the model moved, the pose refitted to the
    same corners through it, and every pixel's ray recomputed through both, then the same chain
    (the refit keeps the board where it was seen, so this is not the pose's change through the
    fitted model: :func:`tile_stdev_deg`)."""
    def at(c):
        return ball.model_copy(update={"centre_mm": (float(c[0]), float(c[1]))})

    c0 = np.asarray(ball.centre_mm, float)
    bases, scales = [], []
    for f, sd in references:
        bases.append(_tangent_basis(f.direction))
        scales.append(np.radians(np.hypot(sd, f.fit_stdev_deg)))

    def ref_change(rt_, ball_, cam_=None) -> np.ndarray:
        out = []
        for (f, _), (e1, e2), sc in zip(references, bases, scales):
            d = f.delta(ball_, rt_, camera_=cam_)
            out += [float(d @ e1) / sc, float(d @ e2) / sc]
        return np.array(out)

    Js = np.stack([ref_change(rt, at(c0 + step_mm * e)) / step_mm for e in np.eye(2)], axis=1)

    def through_centre(rt_k, cam_k=None) -> float:
        # a small step along the axis, scaled back: the changes are linear there (one standard
        # deviation of lateral pose moves the highlight by a part of its width, where the
        # linearised refit is no longer linear and the centre's compensation would not cancel)
        dc = -np.linalg.lstsq(Js, ref_change(rt_k, ball, cam_k), rcond=None)[0]
        return (float(np.linalg.norm(fit.delta(at(c0 + dc), rt_k, camera_=cam_k))) / eps) ** 2

    rt = np.asarray(rt, float)
    pose2 = 0.0
    lam, vec = np.linalg.eigh(np.asarray(pose_cov, float))
    for k in range(len(lam)):
        if lam[k] > 0:
            pose2 += through_centre(rt + eps * np.sqrt(lam[k]) * vec[:, k])
    centre2 = 0.0
    lam, vec = np.linalg.eigh(np.asarray(centre_cov_mm2, float))
    for k in range(2):
        if lam[k] > 0:
            centre2 += (float(np.linalg.norm(fit.delta(at(c0 + eps * np.sqrt(lam[k]) * vec[:, k])))) / eps) ** 2
    camera2 = 0.0
    if camera is not None and camera.has_uncertainty and board_points is not None and corners_px is not None:
        from btfrig.calibration.camera import CameraModel
        from btfrig.calibration.pose import solve_pose

        lam, vec = np.linalg.eigh(camera.intrinsics_covariance())
        for k in range(len(lam)):
            if lam[k] > 0:
                cam = CameraModel(camera.lensmodel, np.asarray(camera.intrinsics) + eps * np.sqrt(lam[k]) * vec[:, k],
                                  camera.resolution)
                through_k = solve_pose(cam, np.asarray(board_points, float), np.asarray(corners_px, float), rt_seed=rt)
                camera2 += through_centre(through_k.rt, cam)
    out = tuple(float(np.degrees(np.sqrt(0.5 * v))) for v in (pose2, centre2, camera2))
    if not np.all(np.isfinite(out)):
        raise LightDirectionError(f"LED {fit.led[0]}/{fit.led[1]}: the mirror ball's uncertainty is not finite "
                                  f"(pose, centre, camera model: {out})")
    return out


def locate_ball(fit, references: list[tuple[object, np.ndarray, float]], ball, *, iterations: int = 4,
                tol_mm: float = 1e-5):
    """The mirror ball's centre on the sample plane from LEDs of known direction.

    ``references``: (shot, known unit direction at the shot's joints, its standard deviation in
    degrees); ``fit(shot, ball)`` fits one highlight with the ball at a trial centre
    (:func:`fit_ball_highlight`). Gauss-Newton over the centre (x, y) on the highlights' fitted
    directions against the known ones, each whitened by the known direction's and its own fit's
    uncertainty; the Jacobian from the fits' linearised refits (``HighlightFit.delta``), a full
    refit at every new centre. Returns (ball at the solved centre, 2 x 2 covariance of the centre
    in mm^2, the RMS whitened residual, the reference fits at the centre). One reference fixes the
    centre (two equations, two unknowns); more average and test each other."""
    if not references:
        raise LightDirectionError("the mirror ball's place: no LED of known direction was captured on it")

    def at(c):
        return ball.model_copy(update={"centre_mm": (float(c[0]), float(c[1]))})

    bases = [_tangent_basis(u_ref) for _, u_ref, _ in references]
    c = np.asarray(ball.centre_mm, float)
    h = 1e-3
    for it in range(iterations):
        fits = [fit(shot, at(c)) for shot, _, _ in references]
        r, Js = [], []
        for f, (_, u_ref, sd), (e1, e2) in zip(fits, references, bases):
            s = np.radians(np.hypot(sd, f.fit_stdev_deg))
            d = f.direction - u_ref
            r += [float(d @ e1) / s, float(d @ e2) / s]
            cols = [f.delta(at(c + h * e)) / h for e in np.eye(2)]
            Js += [[float(col @ e1) / s for col in cols], [float(col @ e2) / s for col in cols]]
        r, Js = np.array(r), np.array(Js)
        step = -np.linalg.lstsq(Js, r, rcond=None)[0]
        if float(np.max(np.abs(step))) < tol_mm:
            break
        if it < iterations - 1:
            c = c + step
    cov = np.linalg.inv(Js.T @ Js)
    dof = len(r) - 2
    chi = float(np.sqrt(np.sum(r ** 2) / dof)) if dof > 0 else 1.0
    return at(c), cov, chi, fits


# ------------------------------------------------------------------ into the rig's kinematics

def mounting_offset(kinematics, joints: dict[str, float], led, direction: np.ndarray) -> tuple[float, float]:
    """(elevation, azimuth) offset in degrees, in the rig frame, that moves the kinematic LED
    direction at ``joints`` onto the measured unit ``direction`` (sample frame): what
    ``kinematics.light_rig(j, led, offset)`` then gives at any joint positions."""
    d_rig = kinematics.sample_rotation(joints) @ _unit(direction)
    theta = float(np.degrees(np.arccos(np.clip(d_rig[2], -1.0, 1.0))))
    phi = float(np.degrees(np.arctan2(d_rig[1], d_rig[0])))
    e0, a0 = kinematics.light_rig_angles(joints, led)
    return theta - e0, float((phi - a0 + 180.0) % 360.0 - 180.0)


@dataclass
class LightDirections:
    """Calibrated LED mounting offsets (elevation, azimuth, degrees, rig frame) by (arc, index):
    every image's light direction is the kinematics' at its measured joints with the LED's
    offset (LEDs without one: the kinematics' own)."""

    offsets: dict[tuple[int, int], tuple[float, float]]
    stdev_deg: dict[tuple[int, int], float] = field(default_factory=dict)
    source: str = ""

    def direction(self, kinematics, joints: dict[str, float], led) -> np.ndarray:
        """The unit light direction (sample frame) of ``led`` (a ``Led`` or (arc, index)) at ``joints``."""
        from btfrig.rig.kinematics import Led

        key = (int(led[0]), int(led[1])) if not isinstance(led, Led) else (led.arc, led.index)
        off = self.offsets.get(key, (0.0, 0.0))
        return kinematics.sample_rotation(joints).T @ kinematics.light_rig(joints, Led(*key), off)

    @staticmethod
    def from_dict(d: dict, source: str = "") -> "LightDirections":
        offs = {tuple(e["led"]): (float(e["elevation_offset_deg"]), float(e["azimuth_offset_deg"]))
                for e in d.get("leds", [])}
        sds = {tuple(e["led"]): float(e["stdev_deg"]) for e in d.get("leds", [])}
        return LightDirections(offs, sds, source)
