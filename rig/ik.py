"""Vectorised inverse kinematics: every equivalent joint solution of many (view, light) pairs at once.

:meth:`rig.kinematics.Kinematics.inverse` answers one request and picks the solution fastest to
reach from where the rig stands. A planner needs more: *all* the solutions of every step, so that
the choice among them (camera on either side of the pole, turntable angles 360 degrees apart, the
free azimuth at a pole, which LED on which arc) is part of the search for the step order. This
module computes them for a whole schedule with numpy, and checks every candidate with the same
forward model, tolerances and joint limits as the scalar inverse.

Result (:class:`Candidates`): flat arrays over candidates, sorted by step; ``joints`` holds NaN
for a joint whose value does not matter (the arc at a light pole: the LED on the rotation axis
lights the same direction whatever the arc angle), which means "leave it where it is".
A *free family* (the view pole, where the turntable angle is undefined) is sampled every
``FREE_STEP_DEG``; ``coef`` says how the joints move along the family (turntable +1 and the arc
+1 with it, so the light stays put), so a planner can slide such a step along its family once its
neighbours are known (:func:`slide_free`).

Steps for which no candidate passes are not reasoned about here: the caller asks the scalar
inverse, whose :class:`~rig.errors.UnreachableError` names every reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_POLE_DEG = 1e-6
FREE_STEP_DEG = 45.0          # sampling of a free family before it is slid along (slide_free)
MAX_TURNS = 3                 # equivalent turn counts kept per periodic joint (nearest home)


@dataclass
class Candidates:
    """Every valid joint solution of a list of steps (flat, sorted by ``step``)."""

    step: np.ndarray      # (M,) index of the request the candidate solves
    joints: np.ndarray    # (M, J) joint targets in the order of RigMotion.names; NaN = any value
    led: np.ndarray       # (M, 2) (arc, LED index) to switch on
    coef: np.ndarray      # (M, J) direction of the free family (zeros: an isolated solution)
    n: int                # number of requests

    def rows(self) -> np.ndarray:
        """Offsets: candidates of request i are ``[rows[i], rows[i+1])``."""
        return np.searchsorted(self.step, np.arange(self.n + 1))

    def solved(self) -> np.ndarray:
        """(n,) bool: requests with at least one candidate."""
        return np.bincount(self.step, minlength=self.n) > 0


# ---------------------------------------------------------------------------- small vector maths
def _sph(theta_deg, phi_deg) -> np.ndarray:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def _rz(deg) -> np.ndarray:
    a = np.radians(np.asarray(deg, float))
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _ry(deg) -> np.ndarray:
    a = np.radians(np.asarray(deg, float))
    c, s, z, o = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between vectors along the last axis (robust near 0 and 180)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("...i,...i", a, b)))


def _frame(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(..., 3, 3) orthonormal frames (columns) with first axis u, w in the span of the first two."""
    e1 = u / np.linalg.norm(u, axis=-1, keepdims=True)
    w2 = w - np.einsum("...i,...i", w, e1)[..., None] * e1
    e2 = w2 / np.linalg.norm(w2, axis=-1, keepdims=True)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)


# ---------------------------------------------------------------------------- forward model
def _rotation(kin, J: dict) -> np.ndarray:
    """(M, 3, 3) sample -> rig rotations of :meth:`rig.kinematics.Kinematics.sample_rotation`."""
    g = kin.geometry
    if kin.topology == "gantry-turntable-arcs":
        if g is not None:
            return kin.tilt_matrix[None] @ _rz(J["turntable"] + g.turntable_zero_deg)
        return _rz(J["turntable"])
    if kin.topology == "bonn03":
        return _rz(J["yaw"]) @ _ry(J["tilt"]) @ _rz(J["spin"])
    return _ry(J["tilt"]) @ _rz(J["pan"])


def forward_dirs(kin, joints: np.ndarray, led: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(view unit, light unit) in the sample frame and (camera, light) in the rig frame for joint
    rows ``joints`` (M, J) (NaN read as 0: such joints do not affect the directions) and LEDs;
    through the kinematics' calibrated geometry when it has one (as
    :meth:`rig.kinematics.Kinematics.forward`)."""
    names = list(kin.specs)
    J = {n: np.nan_to_num(joints[:, i]) for i, n in enumerate(names)}
    k = kin.k
    g = kin.geometry
    M = len(joints)
    R = _rotation(kin, J)
    if kin.topology == "yale03":
        cam = np.tile([0.0, 0.0, 1.0], (M, 1))
    else:
        x = J["camera"] + (g.camera_zero_mm if g is not None else 0.0)
        c = x / kin.rail_radius
        cam = np.stack([np.sin(c), np.zeros(M), np.cos(c)], axis=-1)
        if g is not None and g.camera_distance_mm is not None:
            off = np.array([g.axis_offset_mm[0], -g.camera_offset_y_mm, g.axis_offset_mm[1]])
            cam = g.camera_distance_mm * cam - off - R @ np.array([g.sample_offset_mm[0], g.sample_offset_mm[1], 0.0])
            cam = cam / np.linalg.norm(cam, axis=-1, keepdims=True)
    if kin.topology == "bonn03":
        lig = np.tile(_sph(k.light_theta_deg, k.light_phi_deg), (M, 1))
    elif kin.topology == "yale03":
        lig = _sph(J["arm_elevation"], J["arm_azimuth"])
    else:
        elev = np.zeros(M)
        az = np.zeros(M)
        for arc in k.arcs:
            m = led[:, 0] == arc.index
            if not m.any():
                continue
            elev[m] = np.asarray(arc.elevations_deg)[led[m, 1]]
            az[m] = arc.azimuth_deg + (J[arc.joint][m] if arc.joint else 0.0)
            if g is not None:
                az[m] += g.arc_azimuth_deg.get(arc.index, 0.0)
        lig = _sph(elev, az)
    Rt = np.swapaxes(R, -1, -2)
    return np.einsum("mij,mj->mi", Rt, cam), np.einsum("mij,mj->mi", Rt, lig), cam, lig


def refine_rows(kin, joints: np.ndarray, led: np.ndarray, views: np.ndarray, pole: np.ndarray) -> np.ndarray:
    """Joint rows of the nominal model -> the rows that aim the kinematics' calibrated geometry
    (default topology) at the same targets.

    The view (unit vectors ``views``, (M, 3)) by Gauss-Newton on the camera and turntable joints
    (the turntable kept where it is on the ``pole`` rows, where it is free); a rotating arc then
    turns by the turntable's correction plus the turntable's zero, minus the arc's azimuth offset,
    so that the light keeps its nominal azimuth on the sample (a fixed arc's view-pole row: the
    turntable takes that instead). The light's elevation is the LED's and is not aimed: steps that
    share a pose in the nominal plan (one view, several LEDs of an arc) share it here too."""
    g = kin.geometry
    if g is None or len(joints) == 0:
        return joints
    names = list(kin.specs)
    ic, it = names.index("camera"), names.index("turntable")
    q = joints.copy()
    h = np.array([1e-3 * kin.rail_radius / 57.3, 1e-3])
    for _ in range(8):
        v = forward_dirs(kin, q, led)[0]
        r = v - views
        if np.max(np.abs(r)) < 1e-12:
            break
        cols = []
        for j, hj in zip((ic, it), h):
            dq = q.copy()
            dq[:, j] += hj
            cols.append((forward_dirs(kin, dq, led)[0] - v) / hj)
        cols[1][pole] = 0.0
        Jm = np.stack(cols, axis=-1)                                  # (M, 3, 2)
        step = np.einsum("mij,mj->mi", np.linalg.pinv(Jm, rcond=1e-10), r)
        q[:, ic] -= step[:, 0]
        q[:, it] -= step[:, 1]
    tz = g.turntable_zero_deg
    for arc in kin.k.arcs:
        m = led[:, 0] == arc.index
        off = g.arc_azimuth_deg.get(arc.index, 0.0)
        if arc.joint is not None:
            ia = names.index(arc.joint)
            q[m, ia] = joints[m, ia] + (q[m, it] - joints[m, it]) + tz - off
        else:
            f = m & pole
            q[f, it] = joints[f, it] + off - tz
    return q


# ---------------------------------------------------------------------------- base solutions
def _base_default(kin, vt, vp, lt, lp, grid):
    """Rows (step, joints, led, coef) before turn counts are expanded, default topology."""
    names = list(kin.specs)
    ix = {n: i for i, n in enumerate(names)}
    R = kin.k.rail_radius_mm
    n = len(vt)
    rows = []
    pole = vt < _POLE_DEG
    for s in (1.0, -1.0):
        sel = np.flatnonzero(~pole) if s < 0 else np.arange(n)
        cam_az = 0.0 if s > 0 else 180.0
        for arc in kin.k.arcs:
            elev = np.asarray(arc.elevations_deg)
            k = np.argmin(np.abs(elev[None, :] - lt[sel, None]), axis=1)
            light_pole = elev[k] < _POLE_DEG
            p = pole[sel]
            # isolated solutions: views off the pole, or a fixed arc whose LED is off the pole
            fixed = ~p | ((arc.joint is None) & ~light_pole)
            for mask, psis in ((fixed, None), (~fixed, grid)):
                idx = sel[mask]
                if len(idx) == 0:
                    continue
                kk, lpole = k[mask], light_pole[mask]
                if psis is None:
                    psi = np.where(pole[idx], arc.azimuth_deg - lp[idx], cam_az - vp[idx])[:, None]
                else:
                    psi = np.broadcast_to(np.asarray(psis, float)[None, :], (len(idx), len(psis)))
                m = psi.shape[1]
                jt = np.full((len(idx), m, len(names)), np.nan)
                coef = np.zeros_like(jt)
                jt[..., ix["camera"]] = (s * np.radians(vt[idx]) * R)[:, None]
                jt[..., ix["turntable"]] = psi
                if psis is not None:
                    coef[..., ix["turntable"]] = 1.0
                if arc.joint is not None:
                    a = (lp[idx][:, None] + psi - arc.azimuth_deg)
                    jt[..., ix[arc.joint]] = np.where(lpole[:, None], np.nan, a)
                    if psis is not None:
                        coef[..., ix[arc.joint]] = np.where(lpole[:, None], 0.0, 1.0)
                for jn in names:       # joints of other arcs stay where they are
                    if jn not in ("camera", "turntable", arc.joint):
                        jt[..., ix[jn]] = np.nan
                led = np.stack([np.full(len(idx), arc.index), kk], -1)
                rows.append((np.repeat(idx, m), jt.reshape(-1, len(names)), np.repeat(led, m, axis=0),
                             coef.reshape(-1, len(names))))
    return rows


def _zyz(R: np.ndarray, grid):
    """ZYZ Euler solutions of rotations R (M, 3, 3): list of (row index, a, b, g, coef_a, coef_g)."""
    b = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1.0, 1.0)))
    regular = np.sin(np.radians(b)) > 1e-7
    out = []
    r = np.flatnonzero(regular)
    a = np.degrees(np.arctan2(R[r, 1, 2], R[r, 0, 2]))
    g = np.degrees(np.arctan2(R[r, 2, 1], -R[r, 2, 0]))
    z = np.zeros(len(r))
    out.append((r, a, b[r], g, z, z))
    out.append((r, a + 180.0, -b[r], g + 180.0, z, z))
    for top in (True, False):
        q = np.flatnonzero(~regular & ((R[:, 2, 2] > 0) == top))
        if len(q) == 0:
            continue
        for a0 in grid:
            aa = np.full(len(q), float(a0))
            if top:       # R = Rz(a + g): only the sum is defined
                tot = np.degrees(np.arctan2(R[q, 1, 0], R[q, 0, 0]))
                out.append((q, aa, np.zeros(len(q)), tot - aa, np.ones(len(q)), -np.ones(len(q))))
            else:         # R = Rz(a) Ry(180) Rz(g): only a - g is defined
                diff = np.degrees(np.arctan2(R[q, 1, 0], -R[q, 0, 0]))
                out.append((q, aa, np.full(len(q), 180.0), aa - diff, np.ones(len(q)), np.ones(len(q))))
    return out


def _base_bonn(kin, vt, vp, lt, lp, grid):
    names = list(kin.specs)
    ix = {n: i for i, n in enumerate(names)}
    k = kin.k
    vs, ls = _sph(vt, vp), _sph(lt, lp)
    L = _sph(k.light_theta_deg, k.light_phi_deg)
    gamma = _angle(vs, ls)
    lx, lz = L[0], L[2]
    rho, beta = np.hypot(lx, lz), np.arctan2(lx, lz)
    cg = np.cos(np.radians(gamma)) / max(rho, 1e-300)
    ok = (gamma >= k.min_separation_deg) & (np.abs(cg) <= 1.0) & (rho > 1e-12)
    d = np.arccos(np.clip(cg, -1.0, 1.0))
    spec = kin.specs["camera"]
    rows = []
    for c_off in (d, -d, d - 2 * np.pi, -d + 2 * np.pi):
        c = beta + c_off
        x = c * k.rail_radius_mm
        sel = np.flatnonzero(ok & (x >= spec.min - 1e-9) & (x <= spec.max + 1e-9))
        if len(sel) == 0:
            continue
        V = np.stack([np.sin(c[sel]), np.zeros(len(sel)), np.cos(c[sel])], -1)
        Rm = _frame(V, np.broadcast_to(L, V.shape)) @ np.swapaxes(_frame(vs[sel], ls[sel]), -1, -2)
        for r, a, b, g, ca, cgm in _zyz(Rm, grid):
            idx = sel[r]
            jt = np.zeros((len(idx), len(names)))
            coef = np.zeros_like(jt)
            jt[:, ix["camera"]] = x[idx]
            jt[:, ix["yaw"]], jt[:, ix["tilt"]], jt[:, ix["spin"]] = a, b, g
            coef[:, ix["yaw"]], coef[:, ix["spin"]] = ca, cgm
            led = np.tile([k.arcs[0].index, 0], (len(idx), 1))
            rows.append((idx, jt, led, coef))
    return rows


def _base_yale(kin, vt, vp, lt, lp, grid):
    names = list(kin.specs)
    ix = {n: i for i, n in enumerate(names)}
    ls = _sph(lt, lp)
    pole = vt < _POLE_DEG
    opts = []
    q = np.flatnonzero(~pole)
    opts.append((q, vt[q], 180.0 - vp[q], 0.0))
    opts.append((q, -vt[q], -vp[q], 0.0))
    p = np.flatnonzero(pole)
    for a0 in grid:
        opts.append((p, np.zeros(len(p)), np.full(len(p), float(a0)), 1.0))
    rows = []
    for idx, tilt, pan, free in opts:
        if len(idx) == 0:
            continue
        R = _ry(tilt) @ _rz(pan)
        Lr = np.einsum("mij,mj->mi", R, ls[idx])
        e = np.degrees(np.arccos(np.clip(Lr[:, 2], -1.0, 1.0)))
        at_pole = np.hypot(Lr[:, 0], Lr[:, 1]) < 1e-9
        az = np.degrees(np.arctan2(Lr[:, 1], Lr[:, 0]))
        for el, azz in ((e, np.where(at_pole, np.nan, az)), (-e, np.where(at_pole, np.nan, az + 180.0))):
            jt = np.zeros((len(idx), len(names)))
            coef = np.zeros_like(jt)
            jt[:, ix["tilt"]], jt[:, ix["pan"]] = tilt, pan
            jt[:, ix["arm_elevation"]], jt[:, ix["arm_azimuth"]] = el, azz
            coef[:, ix["pan"]] = free
            coef[:, ix["arm_azimuth"]] = np.where(at_pole, 0.0, free)
            keep = ~(at_pole & (el < 0))          # at the arm's pole the two arm solutions coincide
            rows.append((idx[keep], jt[keep], np.tile([kin.k.arcs[0].index, 0], (int(keep.sum()), 1)), coef[keep]))
    return rows


_BASE = {"gantry-turntable-arcs": _base_default, "bonn03": _base_bonn, "yale03": _base_yale}


# ---------------------------------------------------------------------------- turn counts, checks
def _expand_turns(kin, joints: np.ndarray, periodic: np.ndarray, lo, hi, home, rows: np.ndarray):
    """Every candidate repeated for each equivalent turn count (value + 360 k inside the limits,
    at most MAX_TURNS per periodic joint, those nearest home)."""
    out_j, out_r = [joints], [rows]
    for j in np.flatnonzero(periodic):
        J_list, R_list = [], []
        for jt, rr in zip(out_j, out_r):
            base = (jt[:, j] - home[j] + 180.0) % 360.0 - 180.0 + home[j]
            span = int(np.ceil((hi[j] - lo[j]) / 360.0)) + 1
            ks = sorted(range(-span, span + 1), key=abs)
            took = np.zeros(len(jt), int)
            for kk in ks:
                v = base + 360.0 * kk
                m = (v >= lo[j] - 1e-9) & (v <= hi[j] + 1e-9) & (took < MAX_TURNS)
                m |= np.isnan(base) & (kk == 0)
                if not m.any():
                    continue
                took += m
                t2 = jt[m].copy()
                t2[:, j] = np.where(np.isnan(base[m]), np.nan, v[m])
                J_list.append(t2)
                R_list.append(rr[m])
        out_j, out_r = J_list, R_list
    if not out_j:
        return joints[:0], rows[:0]
    return np.concatenate(out_j), np.concatenate(out_r)


def solve_candidates(kin, views: np.ndarray, lights: np.ndarray, motion) -> Candidates:
    """All valid joint solutions of the requests ``views`` / ``lights`` ((n, 2) theta, phi deg).

    ``motion`` (:class:`rig.motion.RigMotion`) gives the joint order, limits and periodicity.
    """
    views = np.asarray(views, float).reshape(-1, 2)
    lights = np.asarray(lights, float).reshape(-1, 2)
    n = len(views)
    k = kin.k
    J = len(motion.names)
    vt, vp, lt, lp = views[:, 0], views[:, 1], lights[:, 0], lights[:, 1]
    inside = (vt >= 0) & (vt <= k.max_view_theta_deg) & (lt >= 0) & (lt <= k.max_light_theta_deg)
    grid = np.arange(-180.0, 180.0, FREE_STEP_DEG)
    pieces = _BASE[kin.topology](kin, vt, vp, lt, lp, grid)
    if pieces:
        step = np.concatenate([p[0] for p in pieces]).astype(int)
        jts = np.concatenate([p[1] for p in pieces]).reshape(-1, J)
        led = np.concatenate([p[2] for p in pieces]).astype(int).reshape(-1, 2)
        coef = np.concatenate([p[3] for p in pieces]).reshape(-1, J)
    else:
        step, jts, led, coef = np.zeros(0, int), np.zeros((0, J)), np.zeros((0, 2), int), np.zeros((0, J))
    keep = inside[step]
    step, jts, led, coef = step[keep], jts[keep], led[keep], coef[keep]
    # the forward model, tolerances and the camera/lamp separation, as the scalar inverse checks them
    if len(step):
        if kin.geometry is not None:      # aim the rig as calibrated (the view exact where reachable)
            jts = refine_rows(kin, jts, led, _sph(vt[step], vp[step]), vt[step] < _POLE_DEG)
        v_s, l_s, cam, lig = forward_dirs(kin, jts, led)
        ok = (_angle(v_s, _sph(vt[step], vp[step])) <= kin.view_tolerance_deg)
        ok &= (_angle(l_s, _sph(lt[step], lp[step])) <= k.light_tolerance_deg)
        ok &= (_angle(cam, lig) >= k.min_separation_deg)
        ok &= np.all(np.isfinite(v_s), axis=1)
        step, jts, led, coef = step[ok], jts[ok], led[ok], coef[ok]
    # equivalent turn counts, then the joint limits
    order = np.arange(len(step))
    jts, order = _expand_turns(kin, jts, motion.periodic, motion.lo, motion.hi, motion.home, order)
    within = np.all(np.isnan(jts) | ((jts >= motion.lo - 1e-9) & (jts <= motion.hi + 1e-9)), axis=1)
    jts, order = jts[within], order[within]
    step, led, coef = step[order], led[order], coef[order]
    # sorted by step; within a step by joint values, so equal solution sets line up
    key = np.round(np.nan_to_num(jts, nan=1e9), 6)
    srt = np.lexsort(tuple(key[:, j] for j in range(J - 1, -1, -1)) + (step,))
    return Candidates(step[srt], jts[srt], led[srt], coef[srt], n)


def slide_free(motion, prev: np.ndarray, cand: np.ndarray, coef: np.ndarray, nxt: np.ndarray | None,
               step_deg: float = 1.0) -> np.ndarray:
    """Best point of a free family ``cand + u * coef`` between the configurations ``prev`` and
    ``nxt`` (None: the path ends here): u on a grid of ``step_deg`` over one turn either way plus
    the values that leave one coupled joint where ``prev`` or ``nxt`` has it; inside the limits.
    Returns the chosen configuration (NaN joints of ``cand`` stay NaN)."""
    us = [np.arange(-360.0, 360.0 + 1e-9, step_deg)]
    for ref in (prev, nxt):
        if ref is None:
            continue
        m = (coef != 0) & np.isfinite(ref) & np.isfinite(cand)
        us.append(((ref - cand)[m] / coef[m]))
    u = np.concatenate(us + [np.zeros(1)])
    pts = cand[None, :] + u[:, None] * coef[None, :]
    ok = np.all(np.isnan(pts) | ((pts >= motion.lo - 1e-9) & (pts <= motion.hi + 1e-9)), axis=1)
    pts = pts[ok]
    c = motion.cost(prev[None, :], pts)
    if nxt is not None:
        c = c + motion.cost(pts, nxt[None, :])
    return pts[int(np.argmin(c))]
