"""Rig geometry from the poses of a target on the sample stage: the camera rail's circle, the
turntable's axis and the kinematic parameters of :mod:`btfrig.rig.kinematics` (gantry-turntable-
arcs topology), by a hand-eye style least-squares solve.

Observations: for each view ``i`` the joints the rig reported (camera rail ``X_i`` mm, turntable
``psi_i`` deg) and the target's pose in the camera frame ``x_cam = R_i x_sample + t_i`` (a
:class:`~btfrig.calibration.pose.PoseFit` against the calibrated camera; the target's frame is the
sample frame). Model, with the rig frame of the kinematics (origin at the rail circle's centre,
y along the rail's axis):

    c_i   = (X_i + camera_zero_mm) / rail_radius_mm                 camera's angle on the rail
    S_i   = Ry(tilt_y) Rx(tilt_x) Rz(psi_i + turntable_zero_deg)    sample -> rig
    R_i   = M R0 Ry(c_i)^T S_i                                      R0: the nominal camera, c = 0
    t_i   = M R0 (Ry(c_i)^T o_i - (0, e_y, D))
    o_i   = (a_x, 0, a_z) + S_i (p_x, p_y, 0)                       the sample centre in the rig

with the camera's mounting ``M`` (small rotations about the camera's axes: where it points), its
centre's distance ``D`` from the rail's axis and offset ``e_y`` out of the rail's plane, the turntable axis's offset from the rail's
axis ``(a_x, a_z)`` and the target centre's offset from the turntable axis ``(p_x, p_y)`` as
nuisance parameters. Residuals per view: the rotation ``log(R_obs R_i^T)`` and the translation
``t_obs - t_i`` (lateral and depth apart), whitened by the covariance each pose fit reports (a
near-fronto-parallel view's camera direction is ten times less certain than an oblique one's), the
parameter covariance ``(J^T J)^-1`` scaled by the chi^2 per degree of freedom when the poses
scatter more than their fits predict (joint positioning noise); poses without a covariance are
weighted per group (rotation, lateral, depth) by the scatter of a first fit. ``scipy.optimize.least_squares`` (trust region,
bounded by the search range). That is the *fit part* of the uncertainty; given the calibrated
camera the poses were fitted through, its own error (common to every pose, so no number of views
averages it out) is propagated through the poses and the whole solve and added as the *camera
part* (:func:`_camera_covariance`).

Some parameters are never seen from the camera side, whatever the views: a tilt of the turntable
axis within the rail's plane (``tilt_y``) is the same as moving the camera rail's zero (only the
light directions separate them); the camera rail's zero is where the camera *centre* is (a camera
turned on its carriage, or a camera model whose principal point is off, only changes ``M``: the
view direction is the camera centre's); the rig's offset along the rail's axis is a gauge. Those are held at nominal and reported. The
others are checked on the views given: a column of the (scaled) Jacobian that the others span
(condition number above :data:`DEGENERATE_CONDITION`, e.g. one turntable angle only: the target's
offset from the axis is then the axis's offset) is reported as not observable and held at nominal,
never silently fitted. Arc azimuths are the light arcs' and not seen by the camera at all.

A rig further from its config than the search range (a turntable zero 90 degrees off) does not give
a fitted answer: a parameter that ends at its bound, or a residual far above the poses' precision,
is a :class:`GeometryError` naming the parameter and what the views show.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from btfrig.calibration.intrinsics import CalibrationError
from btfrig.core.directions import Direction
from btfrig.rig.kinematics import Kinematics, RigGeometry, rot_x, rot_y, rot_z

#: A scaled Jacobian with a larger condition number has a parameter the views do not determine.
DEGENERATE_CONDITION = 1e7
#: Residual RMS above which the views do not fit the rig's model at all (rotation deg, position mm).
MAX_ROTATION_RMS_DEG = 0.5
MAX_POSITION_RMS_MM = 5.0
#: Principal axes of the intrinsics covariance the camera part of the covariance is propagated along.
MAX_CAMERA_AXES = 40

R0 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])    # rig -> camera at c = 0


class GeometryError(CalibrationError):
    """Views that do not determine the rig's geometry, or a geometry outside the search range."""


@dataclass
class ViewPose:
    """One view: the joints the rig reported and the target's pose in the camera frame."""

    name: str
    joints: dict[str, float]
    rt: np.ndarray                 # (6,) Rodrigues r, t: x_cam = R(r) x_sample + t (mm)
    cov_rt: np.ndarray | None = None   # (6, 6) covariance of rt from the pose fit
    points: np.ndarray | None = None   # (N, 3) the target's points (sample frame, mm) the pose was fitted to
    px: np.ndarray | None = None       # (N, 2) their observed pixels (for the camera part of the covariance)


@dataclass(frozen=True)
class Param:
    name: str
    unit: str
    kinematic: bool                # a parameter of rig/kinematics.py (else a nuisance of the solve)
    half_range: float              # the search range about the seed


def _params(radius_mm: float) -> list[Param]:
    return [
        Param("rail_radius_mm", "mm", True, 0.05 * radius_mm),
        Param("camera_zero_mm", "mm", True, math.radians(3.0) * radius_mm),
        Param("turntable_zero_deg", "deg", True, 5.0),
        Param("tilt_x_deg", "deg", True, 3.0),
        Param("camera_distance_mm", "mm", False, 0.0),          # set from the seed below
        Param("mount_x_deg", "deg", False, 5.0),
        Param("mount_y_deg", "deg", False, 5.0),
        Param("mount_z_deg", "deg", False, 5.0),
        Param("camera_offset_y_mm", "mm", False, 30.0),
        Param("axis_x_mm", "mm", False, 30.0),
        Param("axis_z_mm", "mm", False, 30.0),
        Param("target_x_mm", "mm", False, 30.0),
        Param("target_y_mm", "mm", False, 30.0),
    ]


#: Held at nominal whatever the views (see the module docstring).
NOT_SEEN_FROM_THE_CAMERA = {
    "tilt_y_deg": "a tilt of the turntable axis within the rail's plane moves every view as a shift of the camera "
                  "rail's zero does; only light directions separate the two (held at its nominal value, "
                  "camera_zero_mm absorbs it)",
    "arc_azimuth_deg": "the light arcs are not seen by the camera (a light-direction calibration finds them)",
}


def _rotvec(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(R, float))[0].ravel()


def _rot(r: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(r, float).reshape(3, 1))[0]


def _ry(a: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about y by ``a`` radians."""
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _log(R: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors of near-identity rotations (N, 3, 3) (residuals: well below 90 deg)."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(v, axis=-1)
    ang = np.arctan2(sin, cos)                      # accurate for small angles (arccos is not)
    k = np.where(sin < 1e-12, 0.5, ang / (2.0 * np.maximum(sin, 1e-300)))
    return v * k[:, None]


class _Views:
    """The views as arrays: joints, observed rotations and translations."""

    def __init__(self, views: list[ViewPose]):
        self.X = np.array([v.joints["camera"] for v in views], float)
        self.psi = np.array([v.joints["turntable"] for v in views], float)
        self.R = np.stack([_rot(v.rt[:3]) for v in views])
        self.t = np.stack([np.asarray(v.rt[3:], float) for v in views])
        # whitening of each view's residual (rotation, translation) by its pose fit's covariance
        self.W = None
        if all(v.cov_rt is not None for v in views):
            self.W = np.stack([_whitening(v) for v in views])


def _whitening(v: ViewPose) -> np.ndarray:
    """W with W^T W = C^-1, C the covariance of the residual (log(R R0^T), t) propagated from the
    pose fit's covariance of (r, t)."""
    R0_ = _rot(v.rt[:3])
    J = np.zeros((6, 6))
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        J[:3, k] = (_log((_rot(v.rt[:3] + d) @ R0_.T)[None])[0] - _log((_rot(v.rt[:3] - d) @ R0_.T)[None])[0]) / (2 * h)
    J[3:, 3:] = np.eye(3)
    C = J @ np.asarray(v.cov_rt, float) @ J.T
    C = 0.5 * (C + C.T) + 1e-18 * np.eye(6)
    L = np.linalg.cholesky(C)
    return np.linalg.inv(L)


def predict_all(p: dict, X: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (N, 3, 3), t (N, 3)) of the sample frame in the camera frame for parameter values ``p``
    at rail positions ``X`` (mm) and turntable angles ``psi`` (deg) (module docstring)."""
    c = (X + p["camera_zero_mm"]) / p["rail_radius_mm"]
    T = rot_y(p.get("tilt_y_deg", 0.0)) @ rot_x(p["tilt_x_deg"])
    S = T @ _rz(np.radians(psi + p["turntable_zero_deg"]))
    M = _rot(np.radians([p["mount_x_deg"], p["mount_y_deg"], p["mount_z_deg"]]))
    A = (M @ R0) @ np.swapaxes(_ry(c), -1, -2)
    o = np.array([p["axis_x_mm"], 0.0, p["axis_z_mm"]]) + S @ np.array([p["target_x_mm"], p["target_y_mm"], 0.0])
    t = np.einsum("nij,nj->ni", A, o) - M @ R0 @ np.array([0.0, p["camera_offset_y_mm"], p["camera_distance_mm"]])
    return A @ S, t


def predict(p: dict, joints: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the sample frame in the camera frame at one joint state."""
    R, t = predict_all(p, np.array([joints["camera"]], float), np.array([joints["turntable"]], float))
    return R[0], t[0]


def _raw_residuals(p: dict, views: _Views) -> np.ndarray:
    """(N, 6): rotation error (rad, camera frame) and translation error (mm, camera frame)."""
    R, t = predict_all(p, views.X, views.psi)
    return np.concatenate([_log(views.R @ np.swapaxes(R, -1, -2)), views.t - t], axis=1)


def covers(spec) -> bool:
    """Whether this solve's model covers the chain ``spec`` (a ChainSpec or a RigConfig): a camera
    rail ``camera`` in mm of arc, a ``turntable`` carrying the sample, the camera ``camera`` on the
    rail (the gantry-turntable-arcs rigs); any other chain is solved by
    :mod:`btfrig.calibration.chain_geometry`."""
    spec = spec.chain if hasattr(spec, "chain") else spec
    joints = {j.name: j for j in spec.joints}
    rail, tt = joints.get("camera"), joints.get("turntable")
    return (rail is not None and tt is not None and rail.unit == "mm" and rail.arc_radius_mm is not None
            and any(c.name == "camera" for c in spec.cameras))


def view_direction(rt: np.ndarray) -> np.ndarray:
    """Unit vector from the target's centre to the camera centre, in the target (sample) frame."""
    c = -_rot(rt[:3]).T @ np.asarray(rt[3:], float)
    return c / np.linalg.norm(c)


def direction_errors(kin: Kinematics, views: list[ViewPose]) -> dict:
    """Angle (deg) between each view's camera direction from its pose and the kinematics' view
    direction at its joints, and its parts per joint: the elevation (the camera rail's) and the
    azimuth on the sphere (the turntable's)."""
    tot, elev, azim = [], [], []
    for v in views:
        obs = Direction.from_unit(view_direction(v.rt))
        model, _ = kin.forward(v.joints)
        tot.append(math.degrees(math.acos(float(np.clip(obs.unit() @ model.unit(), -1.0, 1.0)))))
        elev.append(obs.theta_deg - model.theta_deg)
        dphi = (obs.phi_deg - model.phi_deg + 180.0) % 360.0 - 180.0
        azim.append(dphi * math.sin(math.radians(0.5 * (obs.theta_deg + model.theta_deg))))
    stats = lambda a: {"rms": float(np.sqrt(np.mean(np.square(a)))), "max": float(np.max(np.abs(a)))}  # noqa: E731
    return {"view_deg": stats(tot), "per_joint": {"camera (elevation)": stats(elev), "turntable (azimuth)": stats(azim)},
            "per_view_deg": [float(x) for x in tot]}


@dataclass
class GeometrySolution:
    geometry: RigGeometry
    values: dict[str, float]
    stdev: dict[str, float]
    nominal: dict[str, float]
    fixed: dict[str, str]                 # parameter -> why it was not fitted
    before: dict                          # direction errors with the nominal kinematics
    after: dict                           # ... with the calibrated kinematics
    residual_rms: dict[str, float]        # rotation (deg), lateral and depth (mm) after the fit
    condition: float
    n_views: int
    notes: list[str] = field(default_factory=list)
    stdev_fit: dict[str, float] | None = None      # the pose fits' noise (chi^2 scaled): the fit part
    stdev_camera: dict[str, float] | None = None   # the calibrated camera's error (common to every pose)

    def as_dict(self) -> dict:
        return {"geometry": self.geometry.as_dict(), "values": self.values, "stdev": self.stdev,
                "stdev_fit": self.stdev_fit, "stdev_camera": self.stdev_camera,
                "nominal": self.nominal, "not_fitted": self.fixed, "before": self.before, "after": self.after,
                "residual_rms": self.residual_rms, "condition": self.condition, "n_views": self.n_views,
                "notes": self.notes,
                "model": "c = (X + camera_zero_mm) / rail_radius_mm; R = Ry(tilt_y) Rx(tilt_x) Rz(psi + "
                         "turntable_zero_deg) (btfrig.rig.kinematics.RigGeometry)"}


def geometry_from_values(v: dict) -> RigGeometry:
    """The :class:`~btfrig.rig.kinematics.RigGeometry` of the solve's parameter values."""
    return RigGeometry(v["rail_radius_mm"], v["camera_zero_mm"], v["turntable_zero_deg"], v["tilt_x_deg"],
                       v.get("tilt_y_deg", 0.0), {}, v["camera_distance_mm"], v["camera_offset_y_mm"],
                       (v["axis_x_mm"], v["axis_z_mm"]), (v["target_x_mm"], v["target_y_mm"]))


def _weights(res: np.ndarray, n_free: int) -> np.ndarray:
    """Per-group 1/sigma (rotation 3, lateral 2, depth 1) from the residuals' scatter."""
    n = len(res)
    dof = max(1.0, 1.0 - n_free / max(6 * n, 1))
    groups = [slice(0, 3), slice(3, 5), slice(5, 6)]
    w = np.empty(6)
    for g in groups:
        s = math.sqrt(float(np.mean(res[:, g] ** 2)) / dof) if n else 1.0
        w[g] = 1.0 / max(s, 1e-9)
    return w


def solve_geometry(kin: Kinematics, views: list[ViewPose], camera=None) -> GeometrySolution:
    """The rig's geometry from the board's poses (see the module docstring).

    Parameters
    ----------
    kin : Kinematics
        The nominal kinematics (the rig config): the solve's start and the parameters it has.
    views : list of ViewPose
        The board's pose (with its covariance) at the measured joints of each image.
    camera : CameraModel, optional
        The calibrated camera the poses were fitted through (with its optimisation inputs, and
        each view's ``points`` and ``px``): its own error is then propagated through the poses and
        the solve (:func:`_camera_covariance`) and added to the standard deviations; without it
        they are the fit's alone (the camera taken as exact).

    Returns
    -------
    GeometrySolution
        The geometry, its values and standard deviations (the fit's and the camera's), what the
        views cannot determine, the view-direction errors before and after, the condition.
    """
    from scipy.optimize import least_squares

    joints = {j.name: j for j in kin.nominal.joints}
    if "camera" not in joints or "turntable" not in joints or joints["camera"].units != "mm":
        raise GeometryError(f"rig {kin.cfg.name!r}: the geometry solve covers a camera rail ('camera', mm of arc) "
                            "and a turntable ('turntable')")
    if len(views) < 3:
        raise GeometryError(f"{len(views)} target poses; the rig geometry needs at least 3 views")
    R_nom = float(1.0 / joints["camera"].scale)
    params = _params(R_nom)
    D0 = float(np.median([np.linalg.norm(v.rt[3:]) for v in views]))
    nominal = {p.name: 0.0 for p in params}
    nominal.update(rail_radius_mm=R_nom, camera_distance_mm=D0)
    half = {p.name: p.half_range for p in params}
    half["camera_distance_mm"] = 0.5 * D0
    names = [p.name for p in params]
    arrays = _Views(views)
    fixed = dict(NOT_SEEN_FROM_THE_CAMERA)
    notes: list[str] = []
    w = np.array([1e4, 1e4, 1e4, 20.0, 20.0, 2.0])       # a priori: 0.1 mrad, 0.05 mm lateral, 0.5 mm depth
    rail = {round(v.joints["camera"], 3) for v in views}
    turn = {round(v.joints["turntable"] % 360.0, 3) for v in views}

    def full(x, free):
        p = dict(nominal)
        p.update(zip(free, x))
        return p

    def fun(x, free, w, arrays=arrays):
        raw = _raw_residuals(full(x, free), arrays)
        if arrays.W is not None:
            return np.einsum("nij,nj->ni", arrays.W, raw).ravel()
        return (raw * w).ravel()

    def scaled_jacobian(x, free, w):
        J = np.empty((6 * len(views), len(free)))
        f0 = fun(x, free, w)
        for k, n in enumerate(free):
            h = 1e-6 * max(1.0, abs(x[k]))
            xk = x.copy()
            xk[k] += h
            J[:, k] = (fun(xk, free, w) - f0) / h
        norms = np.linalg.norm(J, axis=0)
        return J, norms

    # which parameters these views determine: drop, one at a time, the one a near-null direction
    # of the scaled Jacobian loads most (at a seed slightly off nominal: an exactly nominal rig has
    # symmetries a real one does not)
    free = list(names)
    probe = {n: nominal[n] + 0.01 * half[n] for n in names}
    while True:
        x = np.array([probe[n] for n in free])
        J, norms = scaled_jacobian(x, free, w)
        dead = [n for n, s in zip(free, norms) if s < 1e-12]
        if dead:
            for n in dead:
                fixed[n] = "has no effect on these views (held at its nominal value)"
                free.remove(n)
            continue
        sv, V = np.linalg.svd(J / norms, full_matrices=False)[1:]
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        if cond <= DEGENERATE_CONDITION:
            break
        null = V[-1]
        order = np.argsort(-np.abs(null))
        # a nuisance before a kinematic parameter when both load the null direction alike
        cands = [free[k] for k in order if abs(null[k]) > 0.5 * abs(null[order[0]])]
        drop = next((n for n in cands if not next(p for p in params if p.name == n).kinematic), cands[0])
        partners = [free[k] for k in order if free[k] != drop and abs(null[k]) > 0.2 * abs(null[order[0]])]
        why = "one camera rail position" if len(rail) < 2 else "one turntable angle" if len(turn) < 2 else \
            "too few distinct views"
        fixed[drop] = (f"not observable from these {len(views)} views ({why}): it moves them as "
                       f"{', '.join(partners) or 'nothing else'} do(es); held at its nominal value")
        free.remove(drop)
    lo = np.array([nominal[n] - half[n] for n in free])
    hi = np.array([nominal[n] + half[n] for n in free])
    x = np.array([nominal[n] for n in free])
    # with the pose fits' covariances one pass; without, a second one weighted by the first's scatter
    for _ in range(1 if arrays.W is not None else 2):
        sol = least_squares(fun, x, bounds=(lo, hi), args=(free, w), x_scale=hi - lo, method="trf",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=400)
        x = sol.x
        w = _weights(_raw_residuals(full(x, free), arrays), len(free))
    p = full(x, free)
    raw = _raw_residuals(p, arrays)
    rms = {"rotation_deg": float(np.degrees(np.sqrt(np.mean(np.sum(raw[:, :3] ** 2, axis=1))))),
           "lateral_mm": float(np.sqrt(np.mean(np.sum(raw[:, 3:5] ** 2, axis=1)))),
           "depth_mm": float(np.sqrt(np.mean(raw[:, 5] ** 2)))}
    span = hi - lo
    at_bound = [n for n, v, a, b, s in zip(free, x, lo, hi, span) if min(v - a, b - v) < 1e-4 * s]
    bad_fit = rms["rotation_deg"] > MAX_ROTATION_RMS_DEG or np.hypot(rms["lateral_mm"], rms["depth_mm"]) > MAX_POSITION_RMS_MM
    if at_bound or bad_fit:
        raise GeometryError(_out_of_range_message(kin, views, p, at_bound, half, rms))
    J, norms = scaled_jacobian(x, free, w)
    JtJ = J.T @ J
    cond = float(np.linalg.cond(JtJ / np.outer(norms, norms)))
    cov = np.linalg.inv(JtJ)
    if arrays.W is not None:
        # the scatter against what the pose fits predict (chi^2 per degree of freedom) scales them
        r = fun(x, free, w)
        scale2 = float(r @ r) / max(len(r) - len(free), 1)
        cov = cov * max(scale2, 1.0)
        notes.append(f"poses scatter {math.sqrt(scale2):.2f} x what their fits predict (chi^2 per degree of "
                     "freedom, the standard deviations are scaled by it when above 1)")
    stdev_fit = {n: float(s) for n, s in zip(free, np.sqrt(np.clip(np.diag(cov), 0.0, None)))}
    stdev_camera = None
    if camera is not None:
        def refit(rts: np.ndarray) -> np.ndarray:
            moved = copy.copy(arrays)
            moved.R, moved.t = np.stack([_rot(r[:3]) for r in rts]), rts[:, 3:].copy()
            return least_squares(fun, x, bounds=(lo, hi), args=(free, w, moved), x_scale=hi - lo, method="trf",
                                 xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=400).x

        cov_cam, note = _camera_covariance(camera, views, refit)
        notes.append(note)
        cov = cov + cov_cam
        stdev_camera = {n: float(s) for n, s in zip(free, np.sqrt(np.clip(np.diag(cov_cam), 0.0, None)))}
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    stdev = {n: float(s) for n, s in zip(free, sd)}
    values = {n: float(p[n]) for n in names}
    g = geometry_from_values(values)
    calibrated = Kinematics(kin.cfg, g)
    if len(turn) < 3:
        notes.append(f"{len(turn)} turntable angle(s): the axis is determined by the camera rail's motion alone")
    return GeometrySolution(g, values, stdev, nominal, fixed, direction_errors(kin, views),
                            direction_errors(calibrated, views), rms, cond, len(views), notes,
                            stdev_fit, stdev_camera)


def _camera_covariance(camera, views: list[ViewPose], refit) -> tuple[np.ndarray, str]:
    """(covariance of the fitted parameters that the camera model's own error causes, a note).

    Every pose comes through the same calibrated model, so its error moves all of them together
    (common mode, unlike the pose fits' noise). ``J Var(i) J^T`` with ``J = d(parameters)/d(intrinsics)``
    by central differences along the principal axes of the intrinsics covariance: with
    ``Var(i) = D C D`` (``C`` the correlation matrix, ``C = sum_k l_k u_k u_k^T``) the intrinsics
    are moved by ``+-sqrt(l_k) D u_k`` (one standard deviation along each axis), every board pose is
    refitted to its observed pixels through the moved model (:func:`solve_pose`, seeded at the
    pose) and the geometry re-solved (``refit``, seeded at the solution, the same weights): the
    half difference ``d_k`` of the solutions gives ``sum_k d_k d_k^T``. Axes of ``C`` below
    1e-9 of its largest carry nothing; at most :data:`MAX_CAMERA_AXES` are taken (the note says
    what fraction of ``C``'s trace they hold)."""
    from btfrig.calibration.camera import CameraModel
    from btfrig.calibration.pose import solve_pose

    if any(v.points is None or v.px is None for v in views):
        raise ValueError("solve_geometry(camera=...): every view needs the points and pixels its pose was fitted to")
    icov = camera.intrinsics_covariance()
    d = np.sqrt(np.clip(np.diag(icov), 0.0, None))
    d = np.where(d > 0, d, 1.0)
    lam, U = np.linalg.eigh(icov / np.outer(d, d))
    order = np.argsort(-lam)
    keep = [k for k in order if lam[k] > 1e-9 * lam[order[0]]][:MAX_CAMERA_AXES]
    i0 = np.asarray(camera.intrinsics, float)
    steps = []
    for k in keep:
        di = math.sqrt(lam[k]) * d * U[:, k]
        sols = []
        for sign in (1.0, -1.0):
            cam = CameraModel(camera.lensmodel, i0 + sign * di, camera.resolution, source=camera.source)
            rts = np.stack([solve_pose(cam, v.points, v.px, rt_seed=v.rt).rt for v in views])
            sols.append(refit(rts))
        steps.append(0.5 * (sols[0] - sols[1]))
    S = np.array(steps).reshape(len(keep), -1)
    share = float(np.sum(lam[keep]) / np.sum(np.clip(lam, 0.0, None)))
    return S.T @ S, (f"camera part: the intrinsics covariance ({camera.lensmodel}) through the poses and the solve "
                     f"along {len(keep)} principal axes ({100 * share:.4g} % of its correlation trace), added to "
                     "the fit's (the standard deviations are the total; stdev_fit and stdev_camera the parts)")


def _out_of_range_message(kin, views, p, at_bound, half, rms) -> str:
    """What the views show when the fit cannot explain them: the parameters at their bounds, and the
    median view-direction offsets from the nominal kinematics (turntable azimuth, camera elevation)."""
    dphi, dth = [], []
    for v in views:
        obs = Direction.from_unit(view_direction(v.rt))
        model, _ = kin.forward(v.joints)
        dth.append(obs.theta_deg - model.theta_deg)
        if obs.theta_deg > 5.0:
            dphi.append((obs.phi_deg - model.phi_deg + 180.0) % 360.0 - 180.0)
    seen = []
    if dphi:
        seen.append(f"the turntable stands {-np.median(dphi):+.1f} deg (median of {len(dphi)} views) from the angle "
                    "it reports")
    seen.append(f"the camera {np.median(dth):+.2f} deg (median) from the elevation the rail reports")
    bounds = "; ".join(f"{n} at its search bound {p[n]:+.4g} (searched +-{half[n]:.4g} about the config's value)"
                       for n in at_bound)
    return (f"rig geometry outside the search range: {bounds + '; ' if bounds else ''}after the fit the poses are "
            f"off by {rms['rotation_deg']:.2f} deg / {rms['lateral_mm']:.2f} mm RMS; {', '.join(seen)}. "
            "Check the rig config (rail_radius_mm, arc azimuths) and the axes' homing and zero positions "
            "against the rig")
