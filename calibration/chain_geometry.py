"""The geometry of any rig chain from the ChArUco board's poses the camera calibration captures:
every joint's zero and axis, a rail's radius, the joints' origins (link lengths) and the fixed
frames' and the camera's mounting (:mod:`btfrig.rig.chain_geometry`), by least squares over the
chain's forward kinematics (a hand-eye style solve, as the survey's rigs are calibrated: the
board's image gives the camera's pose to the sample at every joint state, [FH09] sec. 3).

Observations: for each capture ``i`` the joint readings ``q_i`` the rig reported and the board's
pose in the camera frame, ``x_cam = R_i x_board + t_i`` (a :class:`~btfrig.calibration.pose.PoseFit`
against the calibrated camera). The board lies in the sample's place: its frame is the sample
frame. Model, with ``(R_s, t_s)`` the sample frame's pose in the world and ``(A, C)`` the camera's
optical axes (columns) and centre at ``q_i`` from the chain with corrections ``p``
(:func:`btfrig.rig.chain_geometry.perturbed_chain`):

    R_i(p) = A^T R_s,    t_i(p) = A^T (t_s - C)

Residuals per capture: the rotation ``log(R_obs R_i^T)`` (rad) and the translation ``t_obs - t_i``
(mm), whitened by each pose fit's covariance, or without one weighted per group (rotation,
lateral, depth) by the scatter of a first fit. ``scipy.optimize.least_squares`` (trust region,
bounded by each parameter's search range; finite-difference Jacobian). The covariance is
``(J^T J)^-1`` of the whitened residuals, scaled by the chi^2 per degree of freedom when the poses
scatter more than their fits say.

What the poses cannot separate
------------------------------
A camera sees the sample only relative to itself: a rotation or a shift of the whole rig (the
world) changes no pose, a joint that never moves among the captures has a zero no different from
its child frame's rotation, a shift along a revolute axis is the same as the next frame's. Such
parameters make columns of the Jacobian that others span. They are found on the column-scaled
Jacobian ``J D^-1`` at the nominal chain: while its condition number (largest over smallest
singular value) exceeds :data:`DEGENERATE_CONDITION`, the right singular vector of the smallest
singular value (the near-null space of ``J^T J``) names the parameters it loads; the one of them
least worth fitting (a camera's or a frame's translation before its rotation before a joint's
origin, radius, axis, zero: :data:`PRIORITY`) is held at its nominal value and reported with the
parameters it cannot be told from (which absorb its error: the poses, and so the views, stay
right). A column that is zero (a parameter no pose moves) is held the same way. The solution
states the singular values of the fitted set and its condition number, and names every pair of
fitted parameters correlated beyond :data:`CORRELATION_NOTE`.

Residuals per joint: the rotation residual (world frame) about each revolute joint's axis (how far
the poses say the joint stands from its reading), a prismatic joint's translation residual along
its axis; RMS over the captures, with the nominal chain (before) and the calibrated one (after).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from btfrig.calibration.geometry import (
    MAX_POSITION_RMS_MM,
    MAX_ROTATION_RMS_DEG,
    GeometryError,
    ViewPose,
    _log,
    _rot,
    _weights,
    _whitening,
    view_direction,
)
from btfrig.rig.chain import Chain, angle_deg, axis_angle
from btfrig.rig.chain_geometry import (
    CAMERA_PREFIX,
    ChainGeometry,
    ChainParam,
    chain_parameters,
    perturbed_chain,
    tip_directions,
)

#: The column-scaled Jacobian's condition number above which a parameter is held (not separated).
DEGENERATE_CONDITION = 1e6
#: Fitted pairs correlated beyond this are named in the solution's notes.
CORRELATION_NOTE = 0.99
#: Which parameter of a near-null direction is held first (higher first).
PRIORITY = {("camera", "mm"): 7, ("frame", "mm"): 6, ("camera", "deg"): 5, ("frame", "deg"): 4}
_JOINT_PRIORITY = {"zero": 0, "tip": 1, "radius_mm": 2, "origin": 3}
#: A priori residual weights (1 / sigma: 0.1 mrad, 0.05 mm lateral, 0.5 mm depth) for the first pass.
A_PRIORI = np.array([1e4, 1e4, 1e4, 20.0, 20.0, 2.0])


def _priority(p: ChainParam) -> int:
    if p.owner_kind != "joint":
        return PRIORITY[(p.owner_kind, p.unit)]
    key = "tip" if p.what.startswith("tip_") else "origin" if p.what in ("x_mm", "y_mm", "z_mm") else p.what
    return _JOINT_PRIORITY[key]


def _half_range(chain: Chain, p: ChainParam) -> float:
    """The search range about the nominal value."""
    if p.owner_kind == "joint":
        j = chain.joints[chain.index[p.owner]]
        if p.what == "zero":
            return 5.0 if j.units == "deg" else (math.radians(5.0) / j.scale if j.revolute else 30.0)
        if p.what == "radius_mm":
            return 0.05 / j.scale
    return 5.0 if p.unit == "deg" else 30.0


@dataclass
class ChainSolution:
    """A chain's geometry from board poses (module docstring)."""

    geometry: ChainGeometry               # the corrections, held parameters at 0
    values: dict[str, float]              # every parameter (held: 0)
    stdev: dict[str, float]               # the fitted ones
    held: dict[str, str]                  # parameter (or joint) -> why it was not fitted
    singular_values: list[float]          # of the column-scaled Jacobian of the fitted set
    condition: float                      # their ratio
    correlated: list[tuple[str, str, float]]
    per_joint_before: dict[str, float]    # RMS residual about each joint's axis (deg or mm)
    per_joint_after: dict[str, float]
    residual_rms_before: dict[str, float]
    residual_rms_after: dict[str, float]
    view_before: dict[str, float]         # view-direction error (deg) of the nominal / calibrated chain
    view_after: dict[str, float]
    n_views: int
    units: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    stdev_fit: dict[str, float] | None = None      # the pose fits' noise: the fit part of stdev
    stdev_camera: dict[str, float] | None = None   # the calibrated camera's error (common to every pose)

    def as_dict(self) -> dict:
        return {"kind": "chain", "geometry": self.geometry.as_dict(), "values": self.values, "stdev": self.stdev,
                "stdev_fit": self.stdev_fit, "stdev_camera": self.stdev_camera, "units": self.units,
                "not_fitted": self.held, "singular_values": self.singular_values,
                "condition": self.condition,
                "correlated": [{"a": a, "b": b, "correlation": c} for a, b, c in self.correlated],
                "residual_per_joint": {"before": self.per_joint_before, "after": self.per_joint_after},
                "residual_rms": {"before": self.residual_rms_before, "after": self.residual_rms_after},
                "view_error_deg": {"before": self.view_before, "after": self.view_after},
                "n_views": self.n_views, "notes": self.notes,
                "model": "corrections to the rig's chain (btfrig.rig.chain_geometry): R = A^T R_s, t = A^T (t_s - C)"}


def camera_index(chain: Chain, camera: str | None = None) -> int:
    """The index of the single camera the board was photographed with (default the chain's first)."""
    single = [i for i, c in enumerate(chain.cameras) if c.leaf == c.name]
    if camera is not None:
        single = [i for i in single if chain.cameras[i].name == camera]
    if not single:
        raise GeometryError(f"chain {chain.name!r}: no single camera {camera or ''} to calibrate the geometry with "
                            "(a camera array's cameras are fixed directions)")
    return single[0]


def joint_rows(chain: Chain, views: list[ViewPose]) -> np.ndarray:
    """(N, J) readings of the captures in the chain's joint order (a joint not reported: NaN, home)."""
    return np.array([[float(v.joints[n]) if n in v.joints else np.nan for n in chain.names] for v in views], float)


def board_poses(chain: Chain, Q: np.ndarray, camera: int) -> tuple[np.ndarray, np.ndarray]:
    """(R (N, 3, 3), t (N, 3)): the board's (sample frame's) pose in the camera frame at rows ``Q``."""
    cam = chain.cameras[camera]
    poses = chain.poses(Q, [chain.sample, cam.frame])
    Rs, ts = poses[chain.sample]
    Rf, tf = poses[cam.frame]
    A = Rf @ cam.R
    C = tf + Rf @ cam.t
    At = np.swapaxes(A, -1, -2)
    return At @ Rs, np.einsum("nij,nj->ni", At, ts - C)


def view_directions(chain: Chain, Q: np.ndarray, camera: int) -> np.ndarray:
    """(N, 3) unit view directions (sample centre -> camera centre) in the sample frame."""
    R, t = board_poses(chain, Q, camera)
    c = -np.einsum("nji,nj->ni", R, t)
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def aim_error_deg(true: Chain, model: Chain, Q: np.ndarray, camera: int = 0) -> np.ndarray:
    """(N,) angle (deg) between the view directions the ``model`` chain gives at rows ``Q`` and the
    ``true`` chain's (where a rig aimed through ``model`` really looks)."""
    return angle_deg(view_directions(true, Q, camera), view_directions(model, Q, camera))


def _rodrigues(v: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotations of rotation vectors ``v`` (M, 3) in radians."""
    a = np.linalg.norm(v, axis=1)
    k = v / np.where(a > 0, a, 1.0)[:, None]
    return axis_angle(k, a)


class _BatchModel:
    """The board's pose at many (parameter row, joint row) pairs at once: the chain's forward
    kinematics with the corrections of :mod:`btfrig.rig.chain_geometry` per row (what
    :func:`~btfrig.rig.chain_geometry.perturbed_chain` does for one set), so that a Jacobian's
    columns are one evaluation."""

    def __init__(self, chain: Chain, params: list[ChainParam], camera: int):
        self.chain, self.camera = chain, camera
        self.col = {p.name: k for k, p in enumerate(params)}
        cam = chain.cameras[camera]
        self.frames = sorted(set(chain.path(chain.sample)) | set(chain.path(cam.frame)),
                             key=lambda f: len(chain.path(f)))

    def _c(self, P: np.ndarray, name: str) -> np.ndarray:
        k = self.col.get(name)
        return P[:, k] if k is not None else np.zeros(len(P))

    def _origin(self, P, owner: str, T: np.ndarray, rotations: bool):
        t = T[:3, 3][None, :] + np.stack([self._c(P, f"{owner}.{a}") for a in ("x_mm", "y_mm", "z_mm")], axis=1)
        R = np.broadcast_to(T[:3, :3], (len(P), 3, 3))
        if rotations:
            r = np.radians(np.stack([self._c(P, f"{owner}.{a}") for a in ("rx_deg", "ry_deg", "rz_deg")], axis=1))
            R = R @ _rodrigues(r)
        return R, t

    def board_poses(self, P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R (M, 3, 3), t (M, 3)) of the board in the camera frame for parameter rows ``P`` (M, n)
        and joint rows ``Q`` (M, J)."""
        ch = self.chain
        M = len(Q)
        pose = {0: (np.broadcast_to(np.eye(3), (M, 3, 3)), np.zeros((M, 3)))}
        for f in self.frames:
            Rp, tp = pose[ch.frame_parent[f]]
            k = ch.frame_joint[f]
            if k >= 0:
                j = ch.joints[k]
                Ro, to = self._origin(P, j.name, ch.frame_origin[f], rotations=False)
                (nu, nw), u, w = tip_directions(j.axis)
                axis = (j.axis[None, :] + np.tan(np.radians(self._c(P, f"{j.name}.tip_{nu}_deg")))[:, None] * u
                        + np.tan(np.radians(self._c(P, f"{j.name}.tip_{nw}_deg")))[:, None] * w)
                axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
                q = np.where(np.isnan(Q[:, k]), j.home, Q[:, k])
                scale = 1.0 / (1.0 / j.scale + self._c(P, f"{j.name}.radius_mm")) if j.units == "mm" and j.revolute \
                    else j.scale
                v = (q + j.zero + self._c(P, f"{j.name}.zero")) * scale
                R = Rp @ Ro
                t = tp + np.einsum("mij,mj->mi", Rp, to)
                if j.revolute:
                    R = R @ axis_angle(axis, v)
                else:
                    t = t + np.einsum("mij,mj->mi", R, axis) * v[:, None]
            else:
                Ro, to = self._origin(P, ch.frame_names[f], ch.frame_origin[f], rotations=True)
                R, t = Rp @ Ro, tp + np.einsum("mij,mj->mi", Rp, to)
            pose[f] = (R, t)
        cam = ch.cameras[self.camera]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cam.R, cam.t
        Rc, tc = self._origin(P, f"{CAMERA_PREFIX}{cam.name}", T, rotations=True)
        Rs, ts = pose[ch.sample]
        Rf, tf = pose[cam.frame]
        A = Rf @ Rc
        C = tf + np.einsum("mij,mj->mi", Rf, tc)
        At = np.swapaxes(A, -1, -2)
        return At @ Rs, np.einsum("mij,mj->mi", At, ts - C)


class _Problem:
    def __init__(self, chain: Chain, views: list[ViewPose], camera: int, params: list[ChainParam]):
        self.chain, self.camera = chain, camera
        self.names = [p.name for p in params]
        self.model = _BatchModel(chain, params, camera)
        self.Q = joint_rows(chain, views)
        self.R = np.stack([_rot(v.rt[:3]) for v in views])
        self.t = np.stack([np.asarray(v.rt[3:], float) for v in views])
        self.W = np.stack([_whitening(v) for v in views]) if all(v.cov_rt is not None for v in views) else None

    def raw_rows(self, P: np.ndarray) -> np.ndarray:
        """(K, N, 6) residuals for K parameter vectors (K, n) (full parameter list)."""
        K, N = len(P), len(self.Q)
        R, t = self.model.board_poses(np.repeat(P, N, axis=0), np.tile(self.Q, (K, 1)))
        Ro, to = np.tile(self.R, (K, 1, 1)), np.tile(self.t, (K, 1))
        out = np.concatenate([_log(Ro @ np.swapaxes(R, -1, -2)), to - t], axis=1)
        return out.reshape(K, N, 6)

    def raw(self, values: dict[str, float]) -> np.ndarray:
        """(N, 6): rotation error (rad) and translation error (mm), camera frame."""
        P = np.array([[values.get(n, 0.0) for n in self.names]])
        return self.raw_rows(P)[0]

    def whiten(self, raw: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Whitened residuals of (..., N, 6), flattened over the last two axes."""
        if self.W is not None:
            out = np.einsum("nij,...nj->...ni", self.W, raw)
        else:
            out = raw * w
        return out.reshape(out.shape[:-2] + (-1,))

    def fun(self, free_idx: list[int], w: np.ndarray, base: np.ndarray | None = None):
        """(residual function of the free parameters, its central-difference Jacobian); the other
        parameters at ``base`` (default 0: nominal)."""
        n = len(self.names)
        base = np.zeros(n) if base is None else base

        def full(x):
            P = base.copy()
            P[free_idx] = x
            return P

        def f(x):
            return self.whiten(self.raw_rows(full(x)[None, :])[0], w)

        def jac(x, step):
            base = full(x)
            P = np.repeat(base[None, :], 2 * len(free_idx), axis=0)
            for c, k in enumerate(free_idx):
                P[2 * c, k] += step[c]
                P[2 * c + 1, k] -= step[c]
            r = self.whiten(self.raw_rows(P), w)
            return ((r[0::2] - r[1::2]) / (2.0 * np.asarray(step)[:, None])).T

        return f, jac


def _separable(J: np.ndarray, names: list[str], params: dict[str, ChainParam], n_views: int,
               held: dict[str, str]) -> list[str]:
    """The parameters ``J``'s columns separate; the others into ``held`` with the reason."""
    free = list(names)
    norms = np.linalg.norm(J, axis=0)
    scale = float(norms.max()) if len(norms) else 0.0
    for n, s in zip(names, norms):
        if not s > 1e-9 * scale:
            held[n] = "moves none of these board poses (held at its nominal value)"
            free.remove(n)
    while free:
        cols = [names.index(n) for n in free]
        Js = J[:, cols] / norms[cols]
        _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
        if cond <= DEGENERATE_CONDITION:
            break
        null = Vt[-1]
        big = float(np.max(np.abs(null)))
        cands = [free[k] for k in range(len(free)) if abs(null[k]) > 0.1 * big]
        drop = max(cands, key=lambda n: (_priority(params[n]), abs(null[free.index(n)])))
        partners = [free[k] for k in np.argsort(-np.abs(null)) if free[k] != drop and abs(null[k]) > 0.1 * big]
        held[drop] = (f"not separable from {', '.join(partners) or 'nothing'} by these {n_views} board poses "
                      f"(near-null direction of J^T J, singular value ratio {cond:.3g}); held at its nominal value, "
                      "those absorb its error")
        free.remove(drop)
    return free


def _per_joint(chain: Chain, Q: np.ndarray, camera: int, raw: np.ndarray) -> dict[str, float]:
    """RMS residual about (revolute, deg) or along (prismatic, mm) each joint's axis, world frame."""
    cam = chain.cameras[camera]
    Rf, _ = chain.poses(Q, [cam.frame])[cam.frame]
    A = Rf @ cam.R
    w_rot = np.einsum("nij,nj->ni", A, raw[:, :3])          # camera -> world
    w_tr = np.einsum("nij,nj->ni", A, raw[:, 3:])
    axes, _ = chain.joint_axes(Q)
    out = {}
    path = set(chain.path(chain.sample)) | set(chain.path(cam.frame))
    for k, j in enumerate(chain.joints):
        if j.child not in path:
            continue
        if j.revolute:
            out[j.name] = float(np.degrees(np.sqrt(np.mean(np.einsum("ni,ni->n", w_rot, axes[:, k]) ** 2))))
        else:
            out[j.name] = float(np.sqrt(np.mean(np.einsum("ni,ni->n", w_tr, axes[:, k]) ** 2)))
    return out


def _rms(raw: np.ndarray) -> dict[str, float]:
    return {"rotation_deg": float(np.degrees(np.sqrt(np.mean(np.sum(raw[:, :3] ** 2, axis=1))))),
            "lateral_mm": float(np.sqrt(np.mean(np.sum(raw[:, 3:5] ** 2, axis=1)))),
            "depth_mm": float(np.sqrt(np.mean(raw[:, 5] ** 2)))}


def _view_errors(chain: Chain, views: list[ViewPose], Q: np.ndarray, camera: int) -> dict[str, float]:
    obs = np.stack([view_direction(v.rt) for v in views])
    err = angle_deg(obs, view_directions(chain, Q, camera))
    return {"rms": float(np.sqrt(np.mean(err ** 2))), "max": float(np.max(err))}


#: A camera further from the board than the config says by more than this starts the solve there.
DISTANCE_SEED_MM = 5.0


def _distance_seed(prob: "_Problem", names: list[str], notes: list[str]) -> np.ndarray:
    """The parameters the solve starts from: nominal, but with the camera moved along its optical
    axis by the median difference between the board's distance in the poses and in the nominal
    chain when that exceeds :data:`DISTANCE_SEED_MM` (a config's camera leaf is often only roughly
    where the lens's centre is; the search range is then about the seed)."""
    base = np.zeros(len(names))
    ch = prob.chain
    cam = ch.cameras[prob.camera]
    _, t = board_poses(ch, prob.Q, prob.camera)
    d = float(np.median(np.linalg.norm(t, axis=1) - np.linalg.norm(prob.t, axis=1)))
    keys = [f"{CAMERA_PREFIX}{cam.name}.{a}" for a in ("x_mm", "y_mm", "z_mm")]
    if abs(d) > DISTANCE_SEED_MM and all(k in names for k in keys):
        shift = cam.R[:, 2] * d                    # toward the board along the optical axis (parent frame)
        for k, v in zip(keys, shift):
            base[names.index(k)] = float(v)
        notes.append(f"the board stands {d:+.1f} mm nearer the camera (median) than the config's camera leaf "
                     f"{cam.name!r} says: the solve starts with the camera moved that far along its optical axis")
    return base


def solve_chain_geometry(spec, views: list[ViewPose], camera: str | None = None,
                         camera_model=None) -> ChainSolution:
    """The chain's geometry from the board's poses (module docstring).

    Parameters
    ----------
    spec : ChainSpec or RigConfig
        The nominal chain (the rig config): the solve's start and the parameters it has.
    views : list of ViewPose
        The board's pose (with its covariance, when the fit gave one) at the measured joints of
        each capture.
    camera : str, optional
        The camera leaf the board was photographed with (default the chain's first camera).
    camera_model : CameraModel, optional
        The calibrated camera the poses were fitted through (with its optimisation inputs, and
        each view's ``points`` and ``px``): its own error, common to every pose, is then
        propagated through the poses and the solve
        (:func:`btfrig.calibration.geometry._camera_covariance`) and added to the standard
        deviations (``stdev_fit`` and ``stdev_camera`` the parts); without it they are the fit's
        alone (the camera taken as exact).

    Returns
    -------
    ChainSolution

    Raises
    ------
    GeometryError
        Fewer than 3 poses, a parameter at its search bound, or poses the calibrated chain still
        misses by more than :data:`~btfrig.calibration.geometry.MAX_ROTATION_RMS_DEG` /
        :data:`~btfrig.calibration.geometry.MAX_POSITION_RMS_MM` (a rig further from its config
        than the search range, or poses of another rig).
    """
    from scipy.optimize import least_squares

    spec = spec.chain if hasattr(spec, "chain") else spec
    chain = Chain(spec)
    if len(views) < 3:
        raise GeometryError(f"{len(views)} board poses; the chain's geometry needs at least 3")
    cam = camera_index(chain, camera)
    plist = chain_parameters(chain)
    prob = _Problem(chain, views, cam, plist)
    params = {p.name: p for p in plist}
    names = list(params)
    held: dict[str, str] = {}
    for j in chain.joints:
        if all(p.owner != j.name for p in params.values()):
            held[j.name] = ("moves no camera and not the sample: the board's poses do not see it (the light-direction "
                            "calibration does)")
    half = np.array([_half_range(chain, params[n]) for n in names])
    step = 1e-4 * np.maximum(half / 5.0, 1e-3)
    w = A_PRIORI.copy()
    notes = []
    raw0 = prob.raw({})
    base = _distance_seed(prob, names, notes)

    # which parameters these poses separate: the column-scaled Jacobian at the nominal chain
    all_idx = list(range(len(names)))
    J0 = prob.fun(all_idx, w, base)[1](base.copy(), step)
    free = _separable(J0, names, params, len(views), held)
    for n in held:
        if n in names and base[names.index(n)] != 0.0:
            held[n] = held[n].replace("held at its nominal value", f"held at {base[names.index(n)]:+.4g} "
                                      "(where the poses' median distance puts the camera)")
    if not free:
        raise GeometryError(f"chain {chain.name!r}: these {len(views)} board poses determine none of its geometry")
    idx = [names.index(n) for n in free]
    lo, hi = base[idx] - half[idx], base[idx] + half[idx]
    x = base[idx].copy()
    for _ in range(1 if prob.W is not None else 2):
        f, jac = prob.fun(idx, w, base)
        sol = least_squares(f, x, jac=lambda x_: jac(x_, step[idx]), bounds=(lo, hi), x_scale=hi - lo,
                            method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=100)
        x = sol.x
        w = _weights(prob.raw({**dict(zip(names, base)), **dict(zip(free, x))}), len(free))
    values = {n: float(b) for n, b in zip(names, base)}
    values.update(zip(free, (float(v) for v in x)))
    raw1 = prob.raw(values)
    rms = _rms(raw1)
    at_bound = [n for n, v, a, b in zip(free, x, lo, hi) if min(v - a, b - v) < 1e-4 * (b - a)]
    if at_bound or rms["rotation_deg"] > MAX_ROTATION_RMS_DEG or \
            math.hypot(rms["lateral_mm"], rms["depth_mm"]) > MAX_POSITION_RMS_MM:
        bounds = "; ".join(f"{n} at its search bound {values[n]:+.4g} (searched +-{half[names.index(n)]:.4g})"
                           for n in at_bound)
        raise GeometryError(f"chain {chain.name!r}: geometry outside the search range: {bounds + '; ' if bounds else ''}"
                            f"after the fit the board poses are off by {rms['rotation_deg']:.3f} deg / "
                            f"{rms['lateral_mm']:.3f} mm lateral / {rms['depth_mm']:.3f} mm depth RMS. Check the rig "
                            "config's joints (axes, zeros, origins) against the rig")
    fun, jac = prob.fun(idx, w, base)
    J = jac(x, step[idx])
    norms = np.linalg.norm(J, axis=0)
    Js = J / norms
    _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if not cond < DEGENERATE_CONDITION * 10:
        raise GeometryError(f"chain {chain.name!r}: the fitted parameters' Jacobian is singular at the solution "
                            f"(condition {cond:.3g}); the board poses do not determine {free[int(np.argmax(np.abs(Vt[-1])))]}")
    cov_s = (Vt.T / sv ** 2) @ Vt                    # (Js^T Js)^-1
    cov = cov_s / np.outer(norms, norms)
    r = fun(x)
    dof = max(len(r) - len(free), 1)
    chi2 = float(r @ r) / dof
    if prob.W is not None:
        cov = cov * max(chi2, 1.0)
        notes.append(f"poses scatter {math.sqrt(chi2):.2f} x what their fits predict (chi^2 per degree of freedom; "
                     "the standard deviations are scaled by it when above 1)")
    else:
        notes.append("no pose covariances: residuals weighted per group (rotation, lateral, depth) by a first fit's "
                     "scatter")
    sd_fit = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sd_cam = None
    if camera_model is not None:
        from btfrig.calibration.geometry import _camera_covariance

        def refit(rts: np.ndarray) -> np.ndarray:
            moved = copy.copy(prob)
            moved.R, moved.t = np.stack([_rot(r[:3]) for r in rts]), rts[:, 3:].copy()
            f2, j2 = moved.fun(idx, w, base)
            return least_squares(f2, x, jac=lambda x_: j2(x_, step[idx]), bounds=(lo, hi), x_scale=hi - lo,
                                 method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=50).x

        cov_cam, note = _camera_covariance(camera_model, views, refit)
        notes.append(note)
        cov = cov + cov_cam
        sd_cam = np.sqrt(np.clip(np.diag(cov_cam), 0.0, None))
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(sd)) or not np.all(np.isfinite(x)):
        raise GeometryError(f"chain {chain.name!r}: the solve gave a value or a standard deviation that is not finite")
    corr = cov / np.outer(sd, sd)
    correlated = [(free[a], free[b], float(corr[a, b])) for a in range(len(free)) for b in range(a + 1, len(free))
                  if abs(corr[a, b]) > CORRELATION_NOTE]
    if correlated:
        notes.append(f"{len(correlated)} fitted pair(s) correlated beyond {CORRELATION_NOTE} (separated, but each "
                     "one's standard deviation is mostly their common part)")
    cal = perturbed_chain(chain, values)
    return ChainSolution(ChainGeometry({n: v for n, v in values.items() if v}), values,
                         {n: float(s) for n, s in zip(free, sd)}, held, [float(s) for s in sv], cond, correlated,
                         _per_joint(chain, prob.Q, cam, raw0), _per_joint(cal, prob.Q, cam, raw1), _rms(raw0), rms,
                         _view_errors(chain, views, prob.Q, cam), _view_errors(cal, views, prob.Q, cam), len(views),
                         {n: params[n].unit for n in names}, notes,
                         {n: float(v) for n, v in zip(free, sd_fit)},
                         None if sd_cam is None else {n: float(v) for n, v in zip(free, sd_cam)})


__all__ = ["ChainSolution", "solve_chain_geometry", "aim_error_deg", "board_poses", "view_directions", "joint_rows",
           "camera_index", "angle_deg", "DEGENERATE_CONDITION"]
