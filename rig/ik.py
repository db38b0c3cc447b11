"""Inverse kinematics of any chain: every joint solution of many (view, light) pairs at once.

A planner needs *all* the solutions of every step, so that the choice among them (the camera on
either side of the pole, turntable angles 360 degrees apart, the free angle at a pole, which LED,
which camera) is part of the search for the step order. :func:`solve_candidates` computes them
for a whole schedule with numpy and checks every candidate with the chain's forward model
(:mod:`rig.chain`), the tolerances and the joint limits; :meth:`rig.kinematics.Kinematics.inverse`
is the same computation for one step (so the two cannot disagree).

The structure (:class:`Structure`)
----------------------------------
The chain is three kinds of branches from the world: the sample's (joints ``S``, giving the
rotation ``R_S``), each camera's (giving the unit vector ``c`` from the sample centre to the
camera) and each light source's (``l``). The request is ``R_S^T c = v`` and ``R_S^T l = l_s``.
Sources that share their joints form a *group* (an LED arc on one joint); the fixed cameras and
fixed sources of the rig form one *pool* each. When every revolute axis passes through the sample
centre (every system of [FH09] Tables 1-2 is built so), the directions compose as rotations
(product of exponentials at the zero pose: ``c = Rot(w_1, theta_1) ... c_0``), and the solution
is a few subproblems (Paden-Kahan: SP1 rotate a vector onto another about one axis, SP2 about two
axes, SP3 put it at an angle from another), Euler decompositions and nearest-neighbour choices:

=========================  ==================================================================
sample DOF (``k``)         solve
=========================  ==================================================================
0 (dome, light stage, ...) each branch on its own: ``c = R_S v`` (SP1 / SP2 / nearest camera),
                           ``l = R_S l_s`` (SP1 / SP2 / nearest source)
1 (turntable: default,     the angle to the turntable axis ``w`` is invariant: the camera branch
KULETH05)                  puts the camera at the view's angle to ``w`` (SP3: both sides of the
                           pole), the turntable then turns the view under it (SP1); a light
                           group then brings a source to ``R_S l_s`` (the LED nearest in its
                           angle to the group's axis, SP1 for the arc joint; the nearest fixed
                           source)
2 (pan / tilt: Yale03)     a fixed camera: ``R_S v = c`` by SP2 (two branches); the light then
3 (Bonn03)                 the angle between view and light is invariant: the camera branch puts
                           the camera at that angle from the lamp (SP3), ``R_S`` is the unique
                           rotation of the pair onto (camera, lamp), decomposed about the three
                           axes (two branches)
=========================  ==================================================================

At a pole a joint is free: the view on the turntable's axis (the turntable angle), the gimbal of
three axes (the sum or difference of the outer two), the light on an arc's axis (the arc angle does
not matter: NaN, "leave it where it is"). A free family is sampled every ``free_step_deg`` with
``coef`` saying how the joints move along it (the turntable +1 and a coaxial arc +1 with it), so
that the planner slides such a step along its family once its neighbours are known
(:func:`slide_free`). A periodic joint's solutions repeat every 360 degrees: every turn count
inside the range is a candidate (at most ``max_turns``, those nearest home). A joint with
``settings`` takes only those values: its branch is a discrete set of leaves.

A chain without these closed forms (an axis off the sample centre: a robot arm holding the sample,
a calibrated rig's tilted axes) is solved numerically (:func:`_numeric`): damped Gauss-Newton
(Levenberg-Marquardt) on all steps at once, seeded from the nearest of a precomputed set of poses
(a KD-tree on their view and light directions), the converged solutions deduplicated modulo turns.
A calibrated geometry is aimed by the closed form on the nominal chain followed by Gauss-Newton on
the calibrated one (:func:`refine`), which keeps poses shared by several steps shared.

Unreachable steps: :class:`Reasons` holds, per step, a bit per reason any of its candidates
failed for (and the numbers that go with it), computed with the candidates; the text is made only
when a report asks (:meth:`Reasons.text`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import product

import numpy as np

from btfrig.rig.chain import Chain, angle_deg, rotate, sph

_POLE_DEG = 1e-6
_EPS = 1e-9
#: kept for callers that want the defaults of the chain's [ik] table
FREE_STEP_DEG = 45.0
MAX_TURNS = 3

# ---------------------------------------------------------------------------- reasons
VIEW_THETA, LIGHT_THETA, NO_CAMERA, NO_LIGHT, SEPARATION, LIMIT, TURNS, VIEW_ERROR, NO_SOLUTION = (
    1 << k for k in range(9))


@dataclass
class Reasons:
    """Why steps have no candidate: a bit per reason (any candidate of the step failed for it) and
    the numbers of the closest failure of each kind; formatted only for a report."""

    code: np.ndarray                                  # (n,) int
    value: dict[int, np.ndarray] = field(default_factory=dict)   # reason -> (n, 3) numbers
    limits: dict | None = None                         # text pieces the formatter needs
    names: list[str] = field(default_factory=list)     # joint names

    @classmethod
    def empty(cls, n: int, limits: dict, names: list[str]) -> "Reasons":
        return cls(np.zeros(n, np.int64), {}, limits, names)

    def add(self, reason: int, steps: np.ndarray, v0=0.0, v1=0.0, v2=0.0, prefer: str = "min") -> None:
        """Mark ``steps`` with ``reason``; the numbers ``v0..v2`` of the row whose ``v0`` is the
        smallest (``prefer = "min"``) or largest are kept per step."""
        steps = np.asarray(steps, int)
        if len(steps) == 0:
            return
        vals = np.stack(np.broadcast_arrays(np.asarray(v0, float), np.asarray(v1, float), np.asarray(v2, float)), -1)
        vals = np.broadcast_to(vals, (len(steps), 3))
        self.code[steps] |= reason
        cur = self.value.get(reason)
        if cur is None:
            cur = self.value[reason] = np.full((len(self.code), 3), np.nan)
        key = vals[:, 0] if prefer == "min" else -vals[:, 0]
        order = np.lexsort((key, steps))
        s, first = np.unique(steps[order], return_index=True)
        pick = vals[order][first]
        old = cur[s, 0]
        better = np.isnan(old) | ((pick[:, 0] < old) if prefer == "min" else (pick[:, 0] > old))
        cur[s[better]] = pick[better]

    def counts(self, steps: np.ndarray | None = None) -> dict[str, int]:
        """How many steps (of ``steps``) have each reason."""
        code = self.code if steps is None else self.code[steps]
        return {_LABEL[b]: int(np.count_nonzero(code & b)) for b in _LABEL if np.any(code & b)}

    def text(self, i: int) -> str:
        """The reasons of step ``i``, as the scalar inverse reports them."""
        lim = self.limits or {}
        out = []
        for b in _LABEL:
            if not self.code[i] & b:
                continue
            v = self.value.get(b, np.full((len(self.code), 3), np.nan))[i]
            if b == VIEW_THETA:
                out.append(f"view theta {v[0]:.3f} outside [0, {lim['max_view']}]")
            elif b == LIGHT_THETA:
                out.append(f"light theta {v[0]:.3f} outside [0, {lim['max_light']}]")
            elif b == NO_CAMERA:
                out.append(f"no camera position reaches the view: the nearest is {v[0]:.2f} deg off")
            elif b == NO_LIGHT:
                out.append(f"nearest LED (arc {int(v[1])}, index {int(v[2])}) is {v[0]:.2f} deg off > tolerance "
                           f"{lim['light_tol']}")
            elif b == SEPARATION:
                out.append(f"camera and lamp {v[0]:.2f} deg apart < min_separation {lim['min_sep']} (occlusion)")
            elif b == LIMIT:
                j = self.names[int(v[1])]
                lo, hi = lim["range"][int(v[1])]
                out.append(f"{j} target {v[2]:.3f} outside limits [{lo}, {hi}]")
            elif b == TURNS:
                j = self.names[int(v[1])]
                lo, hi = lim["range"][int(v[1])]
                out.append(f"{j} {v[2] % 360.0:.2f} (mod 360) has no equivalent inside [{lo}, {hi}]")
            elif b == VIEW_ERROR:
                out.append(f"view error {v[0]:.3f} deg > tolerance {lim['view_tol']:.3f}")
            elif b == NO_SOLUTION:
                out.append(f"no joint solution found: the nearest pose is {v[0]:.3f} deg off")
        return "; ".join(out) or "no candidate solution"


_LABEL = {VIEW_THETA: "view theta out of range", LIGHT_THETA: "light theta out of range",
          NO_CAMERA: "no camera reaches the view", NO_LIGHT: "no light near enough",
          SEPARATION: "camera occludes the light", LIMIT: "joint limit", TURNS: "no turn count inside the range",
          VIEW_ERROR: "view error above tolerance", NO_SOLUTION: "no numerical solution"}


@dataclass
class Candidates:
    """Every valid joint solution of a list of steps (flat, sorted by ``step``)."""

    step: np.ndarray      # (M,) index of the request the candidate solves
    joints: np.ndarray    # (M, J) joint targets in the chain's joint order; NaN = any value
    led: np.ndarray       # (M, 2) (arc, index) of the light source to switch on
    coef: np.ndarray      # (M, J) direction of the free family (zeros: an isolated solution)
    n: int                # number of requests
    camera: np.ndarray | None = None     # (M,) the camera (leaf index) that takes the view
    source: np.ndarray | None = None     # (M,) the light source (index into Chain.sources)
    reasons: Reasons | None = None       # why the steps without a candidate have none

    def rows(self) -> np.ndarray:
        """Offsets: candidates of request i are ``[rows[i], rows[i+1])``."""
        return np.searchsorted(self.step, np.arange(self.n + 1))

    def solved(self) -> np.ndarray:
        """(n,) bool: requests with at least one candidate."""
        return np.bincount(self.step, minlength=self.n) > 0


# ---------------------------------------------------------------------------- subproblems
def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def sp1(w: np.ndarray, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paden-Kahan subproblem 1: the angle (rad) about unit axis ``w`` that turns ``p`` towards
    ``q`` (their components across ``w``; exact when both make the same angle with ``w``), and
    whether it is undefined (either vector on the axis)."""
    w = np.broadcast_to(w, np.broadcast_shapes(np.shape(p), np.shape(q)))
    pp = p - np.sum(w * p, -1, keepdims=True) * w
    qq = q - np.sum(w * q, -1, keepdims=True) * w
    deg = (np.linalg.norm(pp, axis=-1) < 1e-12) | (np.linalg.norm(qq, axis=-1) < 1e-12)
    th = np.arctan2(np.sum(w * np.cross(pp, qq), -1), np.sum(pp * qq, -1))
    return th, deg


def sp2(w1: np.ndarray, w2: np.ndarray, p: np.ndarray, q: np.ndarray):
    """Paden-Kahan subproblem 2: ``Rot(w1, t1) Rot(w2, t2) p = q`` for unit ``p``, ``q`` (n, 3).

    Returns ``t1, t2`` (n, 2), ``ok`` (n, 2) (the solution exists: two, one where they coincide),
    ``free2`` (n,) (``p`` on ``w2``: t2 is free, t1 turns p onto q) and ``free1`` (n,) (``q`` on
    ``w1``: t1 does not matter)."""
    n = len(p)
    c12 = float(np.dot(w1, w2))
    cross = np.cross(w1, w2)
    s2 = float(np.dot(cross, cross))
    t1 = np.zeros((n, 2))
    t2 = np.zeros((n, 2))
    ok = np.zeros((n, 2), bool)
    wp, wq = p @ w2, q @ w1
    free2 = np.abs(np.abs(wp) - 1.0) < 1e-12
    free1 = np.abs(np.abs(wq) - 1.0) < 1e-12
    if s2 < 1e-18:
        raise ValueError("subproblem 2 with parallel axes")
    a = (wq - c12 * wp) / s2
    b = (wp - c12 * wq) / s2
    g2 = (1.0 - a * a - b * b - 2.0 * a * b * c12) / s2
    real = g2 >= -1e-9
    g = np.sqrt(np.clip(g2, 0.0, None))
    for k, sgn in enumerate((1.0, -1.0)):
        z = a[:, None] * w1 + b[:, None] * w2 + (sgn * g)[:, None] * cross
        t2[:, k] = sp1(w2, p, z)[0]
        t1[:, k] = sp1(w1, z, q)[0]
        ok[:, k] = real
    ok[:, 1] &= g > 1e-9                      # a double root: one solution
    # p on w2: t2 free (0 here), t1 from p onto q directly
    if np.any(free2):
        f = np.flatnonzero(free2)
        t2[f] = 0.0
        t1[f, 0] = sp1(w1, p[f], q[f])[0]
        ok[f, 0], ok[f, 1] = True, False
    if np.any(free1 & ~free2):
        f = np.flatnonzero(free1 & ~free2)
        t1[f] = 0.0
        t2[f, 0] = sp1(w2, p[f], q[f])[0]
        ok[f, 0], ok[f, 1] = True, False
    return t1, t2, ok, free2, free1 & ~free2


def sp3(w: np.ndarray, p: np.ndarray, q: np.ndarray, cos_delta: np.ndarray):
    """Paden-Kahan subproblem 3 for directions: the angles (rad) about unit ``w`` that put ``p``
    at the angle ``acos(cos_delta)`` from ``q``. Returns ``t`` (n, 2), ``ok`` (n, 2) (two
    solutions, one at a double root) and the nearest reachable angle's error in degrees (0 where
    reachable)."""
    w = np.broadcast_to(w, p.shape)
    wp = np.sum(w * p, -1)
    A = wp * np.sum(w * q, -1)
    pperp = p - wp[:, None] * w
    B = np.sum(pperp * q, -1)
    C = np.sum(np.cross(w, p) * q, -1)
    rho = np.hypot(B, C)
    phi = np.arctan2(C, B)
    x = (cos_delta - A) / np.where(rho > 1e-15, rho, 1.0)
    reach = (rho > 1e-15) & (np.abs(x) <= 1.0 + 1e-12)
    d = np.arccos(np.clip(x, -1.0, 1.0))
    t = np.stack([phi + d, phi - d], -1)
    ok = np.stack([reach, reach & (d > 1e-12)], -1)
    # how far the nearest reachable angle is from the requested one
    lo = np.arccos(np.clip(A + rho, -1.0, 1.0))
    hi = np.arccos(np.clip(A - rho, -1.0, 1.0))
    want = np.arccos(np.clip(cos_delta, -1.0, 1.0))
    miss = np.degrees(np.where(want < lo, lo - want, np.where(want > hi, want - hi, 0.0)))
    return t, ok, miss


def _frame(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(..., 3, 3) orthonormal frames (columns) with first axis u, w in the span of the first two."""
    e1 = _unit(u)
    w2 = w - np.sum(w * e1, -1, keepdims=True) * e1
    e2 = _unit(w2)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)


def _rot(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    from btfrig.rig.chain import axis_angle

    return axis_angle(np.asarray(w, float), np.asarray(t, float))


# ---------------------------------------------------------------------------- the structure
@dataclass
class Group:
    """Leaves (cameras or light sources) moved by the same joints: ``joints`` (continuous
    revolute, from the world), ``axes`` their world axes at the zero pose, ``setting_joints``
    the joints that take discrete settings and ``leaves`` (leaf index, settings tuple, unit
    direction at the zero pose from the sample centre, after the settings)."""

    joints: list[int]
    axes: np.ndarray
    leaves: list[tuple[int, tuple, np.ndarray]]
    setting_joints: list[int]
    prismatic: list[int]

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def dirs(self) -> np.ndarray:
        return np.array([d for _, _, d in self.leaves]).reshape(-1, 3)


class Structure:
    """What the closed forms need of a chain, at its zero pose (every joint's theta 0)."""

    def __init__(self, chain: Chain):
        self.chain = chain
        Q0 = chain.readings_at_zero()[None, :]
        ax, pt = chain.joint_axes(Q0)
        self.w = ax[0]
        self.p = pt[0]
        RS, tS = chain.sample_pose(Q0)
        self.RS0, self.o = RS[0], tS[0]
        self.S = [k for k in chain.path_joints(chain.sample)]
        self.notes: list[str] = []
        self.centred = np.allclose(self.o, 0.0, atol=1e-6) or True
        off = [k for k in self.S if not self._through_centre(k)]
        sample_prismatic = [k for k in self.S if not chain.joints[k].revolute]
        self.closed = not off and not sample_prismatic and len(self.S) <= 3
        if off:
            self.notes.append("sample joints off the sample centre: " + ", ".join(chain.names[k] for k in off))
        if sample_prismatic:
            self.notes.append("prismatic sample joints: " + ", ".join(chain.names[k] for k in sample_prismatic))
        self.camera_groups = self._groups([(i, c.frame, None) for i, c in enumerate(chain.cameras)], kind="camera")
        self.light_groups = self._groups([(i, s.frame, s) for i, s in enumerate(chain.sources)], kind="light")

    def _through_centre(self, k: int) -> bool:
        j = self.chain.joints[k]
        if not j.revolute:
            return False
        d = self.o - self.p[k]
        return float(np.linalg.norm(np.cross(d, self.w[k]))) < 1e-6

    def _leaf_dir(self, kind: str, index: int, Q: np.ndarray) -> np.ndarray:
        ch = self.chain
        if kind == "camera":
            C, _ = ch.camera_world(Q, np.full(len(Q), index))
            _, t = ch.sample_pose(Q)
            return _unit(C - t)
        _, t = ch.sample_pose(Q)
        return ch.light_world(Q, np.full(len(Q), index), t)

    def _groups(self, leaves, kind: str) -> list[Group]:
        ch = self.chain
        by: dict[tuple, list[int]] = {}
        for i, frame, _ in leaves:
            path = tuple(k for k in ch.path_joints(frame) if k not in self.S)
            by.setdefault(path, []).append(i)
        out = []
        pool: list[tuple[int, tuple, np.ndarray]] = []
        for path, idx in by.items():
            cont = [k for k in path if ch.joints[k].revolute and ch.joints[k].settings is None]
            sets = [k for k in path if ch.joints[k].settings is not None]
            pris = [k for k in path if not ch.joints[k].revolute and ch.joints[k].settings is None]
            bad = [k for k in cont if not self._through_centre(k)]
            if bad:
                self.closed = False
                self.notes.append(f"{kind} joints off the sample centre: " + ", ".join(ch.names[k] for k in bad))
            # every combination of the discrete settings is a leaf of its own; a joint the schedule
            # sets (schedule_axis, a scale axis) is not the inverse kinematics' to choose: it stays at
            # its home setting here (the schedule's value replaces it, solve_candidates' axes), so its
            # settings do not multiply every step's solutions
            combos = list(product(*[(ch.joints[k].home,) if ch.joints[k].schedule_axis is not None
                                    else ch.joints[k].settings for k in sets])) if sets else [()]
            for combo in combos:
                Q = ch.readings_at_zero()[None, :].copy()
                for k, v in zip(sets, combo):
                    Q[0, k] = v
                leaves_here = [(i, combo, self._leaf_dir(kind, i, Q)[0]) for i in idx]
                # the continuous axes at this pose of the settings (PoE: at theta 0 of the others)
                axes = ch.joint_axes(Q)[0][0][cont] if cont else np.zeros((0, 3))
                for k in pris:                         # a prismatic joint must not change the direction
                    Q2 = Q.copy()
                    Q2[0, k] += 10.0
                    moved = [np.linalg.norm(self._leaf_dir(kind, i, Q2)[0] - d) for i, _, d in leaves_here]
                    if max(moved) > 1e-9:
                        self.closed = False
                        self.notes.append(f"prismatic joint {ch.names[k]} changes a {kind}'s direction")
                if not cont and not pris:
                    pool += leaves_here
                    pool_sets = sets
                    continue
                out.append(Group(cont, axes, leaves_here, sets, pris))
        if pool:
            # fixed leaves: one pool (settings of a pool-only path are kept per leaf)
            out.insert(0, Group([], np.zeros((0, 3)), pool, pool_sets if pool else [], []))
        return out


# ---------------------------------------------------------------------------- rows
@dataclass
class _Rows:
    """Candidate rows under construction (joint values in theta units: rad or mm)."""

    step: list = field(default_factory=list)
    theta: list = field(default_factory=list)
    camera: list = field(default_factory=list)
    source: list = field(default_factory=list)
    coef: list = field(default_factory=list)
    light_exact: list = field(default_factory=list)
    free: list = field(default_factory=list)

    def add(self, step, theta, camera, source, coef, light_exact: bool, free):
        n = len(step)
        if n == 0:
            return
        self.step.append(np.asarray(step, int))
        self.theta.append(theta)
        self.camera.append(np.broadcast_to(np.asarray(camera, int), (n,)).copy())
        self.source.append(np.broadcast_to(np.asarray(source, int), (n,)).copy())
        self.coef.append(coef)
        self.light_exact.append(np.full(n, light_exact))
        self.free.append(np.broadcast_to(np.asarray(free, int), (n,)).copy())

    def arrays(self, J: int):
        if not self.step:
            z = np.zeros(0, int)
            return z, np.zeros((0, J)), z, z, np.zeros((0, J)), np.zeros(0, bool), z
        return (np.concatenate(self.step), np.concatenate(self.theta), np.concatenate(self.camera),
                np.concatenate(self.source), np.concatenate(self.coef), np.concatenate(self.light_exact),
                np.concatenate(self.free))


class _Solver:
    """The closed forms of one chain for one batch of requests (see the module docstring)."""

    def __init__(self, st: Structure, vs: np.ndarray, ls: np.ndarray, reasons: Reasons, free_step_deg: float):
        self.st, self.ch = st, st.chain
        self.J = len(self.ch.names)
        self.v0 = vs @ st.RS0.T                # the requests in the world at the sample's zero pose
        self.l0 = ls @ st.RS0.T
        self.reasons = reasons
        self.grid = np.radians(np.arange(-180.0, 180.0, free_step_deg))
        self.rows = _Rows()
        lim = self.ch.limits
        self.view_tol = math.radians(lim.view_tolerance_deg)
        self.light_tol = lim.light_tolerance_deg

    # -- helpers
    def _blank(self, n: int):
        th = np.full((n, self.J), np.nan)
        return th, np.zeros((n, self.J))

    def _set_settings(self, th, group: Group, combo):
        for k, v in zip(group.setting_joints, combo):
            th[:, k] = self.ch.joints[k].value(v)

    # -- lights: bring a source of every light group to the world direction L (n, 3)
    def lights(self, steps, th, coef, cam, L, free_axis, free):
        """For every light group, rows completing ``th`` (n, J) with the light joints. ``free_axis``
        (n, 3) or None: the world axis of the free family of these rows (their light follows
        ``Rot(free_axis, u) L`` along it)."""
        for g in self.st.light_groups:
            if g.dof == 0:
                self._light_pool(g, steps, th, coef, cam, L, free_axis, free)
            elif g.dof == 1:
                self._light_arc(g, steps, th, coef, cam, L, free_axis, free)
            elif g.dof == 2:
                self._light_arm(g, steps, th, coef, cam, L, free_axis, free)

    def _light_pool(self, g, steps, th, coef, cam, L, free_axis, free):
        D = g.dirs
        best = np.argmax(L @ D.T, axis=1)
        for k in np.unique(best):
            m = best == k
            leaf, combo, _ = g.leaves[k]
            t = th[m].copy()
            self._set_settings(t, g, combo)
            c = coef[m].copy()
            if free_axis is not None:
                c[:] = 0.0                # the light is fixed: the family does not carry it (isolated rows)
            self.rows.add(steps[m], t, cam[m], leaf, c, False, -1 if free_axis is not None else free[m])

    def _light_arc(self, g, steps, th, coef, cam, L, free_axis, free):
        w = g.axes[0]
        D = g.dirs
        inv_src = angle_deg(D, np.broadcast_to(w, D.shape))
        inv_l = angle_deg(L, np.broadcast_to(w, L.shape))
        best = np.argmin(np.abs(inv_l[:, None] - inv_src[None, :]), axis=1)
        j = g.joints[0]
        for k in np.unique(best):
            m = best == k
            leaf, combo, d = g.leaves[k]
            t = th[m].copy()
            c = coef[m].copy()
            self._set_settings(t, g, combo)
            ang, on_axis = sp1(w, np.broadcast_to(d, L[m].shape), L[m])
            t[:, j] = np.where(on_axis, np.nan, ang)
            if free_axis is not None:
                fa = free_axis[m]
                par = np.abs(np.sum(fa * w, -1))
                follow = (par > 1.0 - 1e-12) & ~on_axis
                c[:, j] = np.where(follow, np.sign(np.sum(fa * w, -1)), 0.0)
                # a light group that cannot follow the family linearly: isolated rows
                lone = ~follow & ~on_axis
                c[lone] = 0.0
            self.rows.add(steps[m], t, cam[m], leaf, c, False, free[m])

    def _light_arm(self, g, steps, th, coef, cam, L, free_axis, free):
        w1, w2 = g.axes
        j1, j2 = g.joints
        for k, (leaf, combo, d) in enumerate(g.leaves):
            t1, t2, ok, free2, free1 = sp2(w1, w2, np.broadcast_to(d, L.shape), L)
            for b in range(2):
                m = ok[:, b]
                if not m.any():
                    continue
                t = th[m].copy()
                c = coef[m].copy()
                self._set_settings(t, g, combo)
                t[:, j1] = np.where(free1[m], np.nan, t1[m, b])
                t[:, j2] = t2[m, b]
                if free_axis is not None:
                    fa = free_axis[m]
                    par = np.abs(np.sum(fa * w1, -1)) > 1.0 - 1e-12
                    c[:, j1] = np.where(par & ~free1[m], np.sign(np.sum(fa * w1, -1)), 0.0)
                    c[~par & ~free1[m]] = 0.0
                self.rows.add(steps[m], t, cam[m], leaf, c, True, free[m])

    # -- the classes
    def _camera_direct(self, g, idx, V):
        """Rows of camera group ``g`` pointing at world directions ``V`` (n, 3)."""
        out = []
        if g.dof == 0:
            D = g.dirs
            best = np.argmax(V @ D.T, axis=1)
            for k in np.unique(best):
                m = best == k
                leaf, combo, _ = g.leaves[k]
                th, coef = self._blank(int(m.sum()))
                self._set_settings(th, g, combo)
                out.append((np.full(int(m.sum()), leaf), (idx[m], th), coef))
        elif g.dof == 1:
            w, j = g.axes[0], g.joints[0]
            for leaf, combo, d in g.leaves:
                ang, deg = sp1(w, np.broadcast_to(d, V.shape), V)
                th, coef = self._blank(len(idx))
                self._set_settings(th, g, combo)
                th[:, j] = np.where(deg, 0.0, ang)
                out.append((np.full(len(idx), leaf), (idx, th), coef))
        elif g.dof == 2:
            w1, w2 = g.axes
            j1, j2 = g.joints
            for leaf, combo, d in g.leaves:
                t1, t2, ok, free2, free1 = sp2(w1, w2, np.broadcast_to(d, V.shape), V)
                for b in range(2):
                    m = ok[:, b]
                    th, coef = self._blank(int(m.sum()))
                    self._set_settings(th, g, combo)
                    th[:, j1] = np.where(free1[m], np.nan, t1[m, b])
                    th[:, j2] = np.where(free2[m], 0.0, t2[m, b])
                    out.append((np.full(int(m.sum()), leaf), (idx[m], th), coef))
        return out

    def sample1(self, idx):
        """One sample joint (a turntable, axis ``w``)."""
        st = self.st
        (jS,) = st.S
        w = st.w[jS]
        v0 = self.v0[idx]
        alpha = angle_deg(v0, np.broadcast_to(w, v0.shape))
        pole = alpha < _POLE_DEG
        for g in st.camera_groups:
            if g.dof == 0:
                D = g.dirs
                inv = angle_deg(D, np.broadcast_to(w, D.shape))
                diff = np.abs(alpha[:, None] - inv[None, :])
                near = diff <= np.maximum(diff.min(axis=1, keepdims=True) + 1e-9, 0.0)
                ii, kk = np.nonzero(near)
                far = diff[ii, kk] > math.degrees(self.view_tol)
                self.reasons.add(NO_CAMERA, idx[ii[far]], diff[ii[far], kk[far]])
                for k in np.unique(kk):
                    m = kk == k
                    leaf, combo, d = g.leaves[k]
                    rows = ii[m]
                    th, coef = self._blank(len(rows))
                    self._set_settings(th, g, combo)
                    self._turntable(idx[rows], th, coef, np.broadcast_to(d, (len(rows), 3)), pole[rows], jS, w,
                                    np.full(len(rows), leaf))
            elif g.dof == 1:
                wc, jc = g.axes[0], g.joints[0]
                for leaf, combo, d in g.leaves:
                    t, ok, miss = sp3(wc, np.broadcast_to(d, v0.shape), np.broadcast_to(w, v0.shape),
                                      np.cos(np.radians(alpha)))
                    ok[:, 1] &= ~pole
                    self.reasons.add(NO_CAMERA, idx[~ok[:, 0]], miss[~ok[:, 0]])
                    for b in range(2):
                        m = ok[:, b]
                        th, coef = self._blank(int(m.sum()))
                        self._set_settings(th, g, combo)
                        th[:, jc] = t[m, b]
                        c = rotate(wc, t[m, b], np.broadcast_to(d, (int(m.sum()), 3)))
                        self._turntable(idx[m], th, coef, c, pole[m], jS, w, np.full(int(m.sum()), leaf))
            else:
                raise _NoClosedForm(f"a turntable with a {g.dof}-joint camera branch")

    def _turntable(self, steps, th, coef, c, pole, jS, w, cam):
        """Rows with the camera at world directions ``c``: the turntable turns the view under it
        (SP1), or at the pole is free (sampled on the grid)."""
        v0 = self.v0[steps]
        l0 = self.l0[steps]
        reg = ~pole
        if reg.any():
            psi = sp1(w, v0[reg], c[reg])[0]
            t = th[reg].copy()
            t[:, jS] = psi
            L = rotate(w, psi, l0[reg])
            self.lights(steps[reg], t, coef[reg], cam[reg], L, None, np.full(int(reg.sum()), -1))
        if pole.any():
            p = np.flatnonzero(pole)
            # fixed sources: the turntable brings the light onto each source of the nearest ring
            for g in self.st.light_groups:
                if g.dof == 0:
                    self._pole_pool(g, steps[p], th[p], coef[p], cam[p], jS, w)
            # moving lights (and a source on the axis): the family, sampled
            n, G = len(p), len(self.grid)
            sp = np.repeat(p, G)
            t = np.repeat(th[p], G, axis=0)
            cf = np.repeat(coef[p], G, axis=0)
            psi = np.tile(self.grid, n)
            t[:, jS] = psi
            cf[:, jS] = 1.0
            L = rotate(w, psi, l0[sp])
            fa = np.broadcast_to(w, L.shape)
            for g in self.st.light_groups:
                if g.dof == 0:
                    self._pole_pool_axis(g, steps[sp], t, cf, cam[sp], L, jS)
                elif g.dof == 1:
                    self._light_arc(g, steps[sp], t, cf, cam[sp], L, fa, np.full(len(sp), jS))
                elif g.dof == 2:
                    self._light_arm(g, steps[sp], t, cf, cam[sp], L, fa, np.full(len(sp), jS))

    def _pole_pool(self, g, steps, th, coef, cam, jS, w):
        """View on the turntable axis, fixed sources off it: the turntable angle that puts the light
        on each source of the ring nearest the light's elevation (within the light tolerance)."""
        l0 = self.l0[steps]
        D = g.dirs
        inv_src = angle_deg(D, np.broadcast_to(w, D.shape))
        inv_l = angle_deg(l0, np.broadcast_to(w, l0.shape))
        diff = np.abs(inv_l[:, None] - inv_src[None, :])
        cut = np.maximum(diff.min(axis=1, keepdims=True) + 1e-9, np.minimum(self.light_tol, 90.0))
        near = (diff <= cut) & (inv_src[None, :] >= _POLE_DEG)
        ii, kk = np.nonzero(near)
        for k in np.unique(kk):
            m = kk == k
            leaf, combo, d = g.leaves[k]
            r = ii[m]
            t = th[r].copy()
            self._set_settings(t, g, combo)
            t[:, jS] = sp1(w, l0[r], np.broadcast_to(d, (len(r), 3)))[0]
            self.rows.add(steps[r], t, cam[r], leaf, coef[r].copy(), False, -1)

    def _pole_pool_axis(self, g, steps, th, coef, cam, L, jS):
        """View and a fixed source both on the turntable axis: every turntable angle (the family)."""
        w = self.st.w[jS]
        D = g.dirs
        on = angle_deg(D, np.broadcast_to(w, D.shape)) < _POLE_DEG
        if not on.any():
            return
        best = np.argmax(L @ D.T, axis=1)
        m = on[best]
        for k in np.unique(best[m]):
            mm = m & (best == k)
            leaf, combo, _ = g.leaves[k]
            t = th[mm].copy()
            self._set_settings(t, g, combo)
            self.rows.add(steps[mm], t, cam[mm], leaf, coef[mm], False, np.full(int(mm.sum()), jS))

    def sample2(self, idx):
        """Two sample joints (pan / tilt), a fixed camera: SP2."""
        st = self.st
        j1, j2 = st.S
        w1, w2 = st.w[j1], st.w[j2]
        v0 = self.v0[idx]
        l0 = self.l0[idx]
        for g in st.camera_groups:
            if g.dof != 0:
                raise _NoClosedForm(f"a two-joint sample stage with a moving camera branch ({g.dof} joints)")
            for leaf, combo, d in g.leaves:
                t1, t2, ok, free2, free1 = sp2(w1, w2, v0, np.broadcast_to(d, v0.shape))
                self.reasons.add(NO_CAMERA, idx[~ok[:, 0]], 90.0)
                for b in range(2):
                    m = ok[:, b] & ~free2
                    if m.any():
                        th, coef = self._blank(int(m.sum()))
                        self._set_settings(th, g, combo)
                        th[:, j1], th[:, j2] = t1[m, b], t2[m, b]
                        L = rotate(w1, t1[m, b], rotate(w2, t2[m, b], l0[m]))
                        self.lights(idx[m], th, coef, np.full(int(m.sum()), leaf), L, None, np.full(int(m.sum()), -1))
                f = np.flatnonzero(ok[:, 0] & free2)
                if len(f):
                    G = len(self.grid)
                    sp = np.repeat(f, G)
                    th, coef = self._blank(len(sp))
                    self._set_settings(th, g, combo)
                    th[:, j1] = np.repeat(t1[f, 0], G)
                    th[:, j2] = np.tile(self.grid, len(f))
                    coef[:, j2] = 1.0
                    L = rotate(w1, th[:, j1], rotate(w2, th[:, j2], l0[sp]))
                    fa = rotate(w1, th[:, j1], np.broadcast_to(w2, L.shape))
                    self.lights(idx[sp], th, coef, np.full(len(sp), leaf), L, fa, np.full(len(sp), j2))

    def sample3(self, idx, vs, ls):
        """Three sample joints: the view-light angle picks the camera (or light) position, the pair
        then fixes R_S, decomposed about the three axes."""
        st = self.st
        j1, j2, j3 = st.S
        w1, w2, w3 = st.w[j1], st.w[j2], st.w[j3]
        V, Lq = vs[idx], ls[idx]
        cosg = np.sum(V * Lq, -1)
        for gc in st.camera_groups:
            for gl in st.light_groups:
                if gc.dof == 1 and gl.dof == 0:
                    wc, jc = gc.axes[0], gc.joints[0]
                    for (cl, ccombo, cd), (sl, lcombo, ld) in product(gc.leaves, gl.leaves):
                        t, ok, miss = sp3(wc, np.broadcast_to(cd, V.shape), np.broadcast_to(ld, V.shape), cosg)
                        self.reasons.add(NO_CAMERA, idx[~ok[:, 0]], miss[~ok[:, 0]])
                        for b in range(2):
                            m = ok[:, b]
                            if not m.any():
                                continue
                            c = rotate(wc, t[m, b], np.broadcast_to(cd, (int(m.sum()), 3)))
                            th, coef = self._blank(int(m.sum()))
                            self._set_settings(th, gc, ccombo)
                            self._set_settings(th, gl, lcombo)
                            th[:, jc] = t[m, b]
                            self._euler(idx[m], th, coef, c, np.broadcast_to(ld, c.shape), V[m], Lq[m],
                                        np.full(int(m.sum()), cl), sl, (j1, j2, j3), (w1, w2, w3))
                elif gc.dof == 0 and gl.dof == 0:
                    for (cl, ccombo, cd), (sl, lcombo, ld) in product(gc.leaves, gl.leaves):
                        # a fixed camera-light angle: the pair's angle must match it within the view
                        # and light tolerances together (the forward check then holds each to its own)
                        gam = math.degrees(math.acos(max(-1.0, min(1.0, float(cd @ ld)))))
                        miss = np.abs(np.degrees(np.arccos(np.clip(cosg, -1, 1))) - gam)
                        m = miss <= math.degrees(self.view_tol) + self.light_tol
                        self.reasons.add(NO_CAMERA, idx[~m], miss[~m])
                        th, coef = self._blank(int(m.sum()))
                        self._set_settings(th, gc, ccombo)
                        self._set_settings(th, gl, lcombo)
                        c = np.broadcast_to(cd, (int(m.sum()), 3))
                        self._euler(idx[m], th, coef, c, np.broadcast_to(ld, c.shape), V[m], Lq[m],
                                    np.full(int(m.sum()), cl), sl, (j1, j2, j3), (w1, w2, w3))
                else:
                    raise _NoClosedForm(f"a three-joint sample stage with a {gc.dof}-joint camera and a "
                                        f"{gl.dof}-joint light branch")

    def _euler(self, steps, th, coef, c, L, V, Lq, cam, source, js, ws):
        j1, j2, j3 = js
        w1, w2, w3 = ws
        if len(steps) == 0:
            return
        G = _frame(c, L) @ np.swapaxes(_frame(V, Lq), -1, -2) @ self.st.RS0.T
        q = np.einsum("mij,j->mi", G, w3)
        t1, t2, ok, free2, free1 = sp2(w1, w2, np.broadcast_to(w3, q.shape), q)
        r = np.cross(w3, [1.0, 0.0, 0.0] if abs(w3[0]) < 0.9 else [0.0, 1.0, 0.0])
        r = r / np.linalg.norm(r)
        for b in range(2):
            m = ok[:, b] & ~free1
            if m.any():
                t = th[m].copy()
                t[:, j1], t[:, j2] = t1[m, b], t2[m, b]
                tgt = rotate(w2, -t2[m, b], rotate(w1, -t1[m, b], np.einsum("mij,j->mi", G[m], r)))
                t[:, j3] = sp1(w3, np.broadcast_to(r, tgt.shape), tgt)[0]
                self.rows.add(steps[m], t, cam[m], source, coef[m], True, -1)
        f = np.flatnonzero(ok[:, 0] & free1)          # the gimbal: the outer two combine
        if len(f):
            Gn = len(self.grid)
            sp = np.repeat(f, Gn)
            t = np.repeat(th[f], Gn, axis=0)
            cf = np.repeat(coef[f], Gn, axis=0)
            a = np.tile(self.grid, len(f))
            t[:, j1] = a
            t[:, j2] = np.repeat(t2[f, 0], Gn)
            tgt = rotate(w2, -t[:, j2], rotate(w1, -a, np.einsum("mij,j->mi", G[sp], r)))
            t[:, j3] = sp1(w3, np.broadcast_to(r, tgt.shape), tgt)[0]
            w3p = rotate(w2, t[:, j2], np.broadcast_to(w3, tgt.shape))
            cf[:, j1] = 1.0
            cf[:, j3] = -np.sign(np.sum(w3p * w1, -1))
            self.rows.add(steps[sp], t, cam[sp], source, cf, True, np.full(len(sp), j1))


class _NoClosedForm(Exception):
    pass


# ---------------------------------------------------------------------------- the pieces together
def _to_readings(chain: Chain, theta: np.ndarray, coef: np.ndarray, free: np.ndarray):
    """theta (rad / mm) rows -> readings; coef in readings per reading of the free joint."""
    scale = np.array([j.scale for j in chain.joints])
    zero = np.array([j.zero for j in chain.joints])
    q = theta / scale - zero
    for j, jt in enumerate(chain.joints):
        if jt.revolute and jt.units == "deg":
            q[:, j] = np.degrees(theta[:, j]) - zero[j]
    q = np.round(q, 9)               # exact decimals where the arithmetic only blurs them (180 vs -180)
    cf = coef.copy()
    has = free >= 0
    if has.any():
        fs = scale[free[has]]
        cf[has] = coef[has] * fs[:, None] / scale[None, :]
    return q, cf


def _wraps(chain: Chain, q: np.ndarray, keep: list[np.ndarray]):
    """Rows repeated at +-1 turn of every non-periodic revolute joint, where inside its range."""
    for j, jt in enumerate(chain.joints):
        if not jt.revolute or jt.periodic:
            continue
        turn = 2.0 * math.pi / jt.scale
        extra_q, extra_k = [], []
        for s in (-1.0, 1.0):
            v = q[:, j] + s * turn
            m = np.isfinite(v) & (v >= jt.min - 1e-9) & (v <= jt.max + 1e-9)
            if m.any():
                e = q[m].copy()
                e[:, j] = v[m]
                extra_q.append(e)
                extra_k.append(np.flatnonzero(m))
        if extra_q:
            idx = np.concatenate([np.arange(len(q))] + extra_k)
            q = np.concatenate([q] + extra_q)
            keep = [k[idx] for k in keep]
    return q, keep


def _expand_turns(chain: Chain, joints: np.ndarray, rows: np.ndarray, ref: np.ndarray, max_turns: int):
    """Every candidate repeated for each equivalent turn count of the periodic joints (value +
    360 k inside the limits, at most ``max_turns`` per joint, those nearest ``ref``)."""
    out_j, out_r = [joints], [rows]
    for j, jt in enumerate(chain.joints):
        if not jt.periodic:
            continue
        lo, hi, home = jt.min, jt.max, float(ref[j])
        J_list, R_list = [], []
        for jts, rr in zip(out_j, out_r):
            base = (jts[:, j] - home + 180.0) % 360.0 - 180.0 + home
            span = int(np.ceil((hi - lo) / 360.0)) + 1
            ks = sorted(range(-span, span + 1), key=abs)
            took = np.zeros(len(jts), int)
            for kk in ks:
                v = base + 360.0 * kk
                m = (v >= lo - 1e-9) & (v <= hi + 1e-9) & (took < max_turns)
                m |= np.isnan(base) & (kk == 0)
                if not m.any():
                    continue
                took += m
                t2 = jts[m].copy()
                t2[:, j] = np.where(np.isnan(base[m]), np.nan, v[m])
                J_list.append(t2)
                R_list.append(rr[m])
        out_j, out_r = J_list, R_list
    if not out_j:
        return joints[:0], rows[:0]
    return np.concatenate(out_j), np.concatenate(out_r)


def structure(chain: Chain) -> Structure:
    st = getattr(chain, "_structure", None)
    if st is None:
        st = Structure(chain)
        chain._structure = st
    return st


def closed_form(chain: Chain, vs: np.ndarray, ls: np.ndarray, reasons: Reasons):
    """Rows (step, theta, camera, source, coef, light_exact, free) of the closed forms, or raise
    :class:`_NoClosedForm` when the chain has none."""
    st = structure(chain)
    if not st.closed:
        raise _NoClosedForm("; ".join(st.notes))
    solver = _Solver(st, vs, ls, reasons, chain.policy.free_step_deg)
    idx = np.arange(len(vs))
    k = len(st.S)
    if k == 0:
        for g in st.camera_groups:
            for cam, (steps, th), coef in solver._camera_direct(g, idx, solver.v0):
                solver.lights(steps, th, coef, cam, solver.l0[steps], None, np.full(len(steps), -1))
    elif k == 1:
        solver.sample1(idx)
    elif k == 2:
        solver.sample2(idx)
    elif k == 3:
        solver.sample3(idx, vs, ls)
    return solver.rows.arrays(len(chain.names))


# ---------------------------------------------------------------------------- checks
def forward_dirs(kin, joints: np.ndarray, led: np.ndarray, camera: np.ndarray | None = None):
    """(view unit, light unit) in the sample frame and (camera, light) from the sample centre in
    the world, for joint rows ``joints`` (M, J) (NaN: the joint's home; it does not move the
    directions where a candidate has it) and light sources ``led`` ((M, 2) controller addresses,
    or (M,) source indices), through the kinematics' calibrated chain when it has one."""
    ch = kin.chain if hasattr(kin, "chain") else kin
    led = np.asarray(led)
    src = led if led.ndim == 1 else np.array([ch.address[(int(a), int(b))] for a, b in led], int).reshape(-1)
    cam = np.zeros(len(joints), int) if camera is None else np.asarray(camera, int)
    return ch.directions(joints, cam, src)


def _numbers(reasons: Reasons, chain: Chain) -> None:
    lim = chain.limits
    reasons.limits = {"max_view": lim.max_view_theta_deg, "max_light": lim.max_light_theta_deg,
                      "light_tol": lim.light_tolerance_deg, "min_sep": lim.min_separation_deg,
                      "view_tol": lim.view_tolerance_deg,
                      "range": [(j.min, j.max) for j in chain.joints]}


def solve_candidates(kin, views: np.ndarray, lights: np.ndarray, motion=None, *, ref: np.ndarray | None = None,
                     axes: np.ndarray | None = None) -> Candidates:
    """All valid joint solutions of the requests ``views`` / ``lights`` ((n, 2) theta, phi deg)
    on the kinematics ``kin`` (:class:`rig.kinematics.Kinematics`: its chain, and its calibrated
    chain when it has one). ``ref``: the configuration whose nearest turn counts are kept (default
    home). ``axes``: (n, J) values of the joints the schedule sets (NaN elsewhere)."""
    views = np.asarray(views, float).reshape(-1, 2)
    lights = np.asarray(lights, float).reshape(-1, 2)
    n = len(views)
    nominal: Chain = kin.nominal
    aim: Chain = kin.chain
    J = len(nominal.names)
    lim = aim.limits
    reasons = Reasons.empty(n, {}, list(nominal.names))
    _numbers(reasons, aim)
    reasons.limits["view_tol"] = kin.view_tolerance_deg
    vt, vp, lt, lp = views[:, 0], views[:, 1], lights[:, 0], lights[:, 1]
    bad_v = ~((vt >= 0) & (vt <= lim.max_view_theta_deg))
    bad_l = ~((lt >= 0) & (lt <= lim.max_light_theta_deg))
    reasons.add(VIEW_THETA, np.flatnonzero(bad_v), vt[bad_v])
    reasons.add(LIGHT_THETA, np.flatnonzero(bad_l), lt[bad_l])
    inside = np.flatnonzero(~bad_v & ~bad_l)
    vs, ls = sph(vt, vp), sph(lt, lp)
    policy = nominal.policy
    use_numeric = policy.numeric == "always"
    rows = None
    if not use_numeric and len(inside):
        try:
            sub = Reasons.empty(len(inside), {}, reasons.names)
            rows = closed_form(nominal, vs[inside], ls[inside], sub)
            _merge(reasons, sub, inside)
            rows = (inside[rows[0]],) + tuple(rows[1:])
        except _NoClosedForm as exc:
            if policy.numeric == "never":
                raise ValueError(f"chain {nominal.name!r}: no closed-form inverse kinematics ({exc}) and "
                                 "[ik] numeric = 'never'") from None
            use_numeric = True
    if use_numeric and len(inside):
        from btfrig.rig.numeric_ik import numeric_rows

        step, q, cam, src, coef, exact, free = numeric_rows(kin, vs, ls, inside, reasons, structure(kin.chain),
                                                            NO_SOLUTION)
    else:
        if rows is None:
            z = np.zeros(0, int)
            rows = (z, np.zeros((0, J)), z, z, np.zeros((0, J)), np.zeros(0, bool), z)
        step, theta, cam, src, coef, exact, free = rows
        q, coef = _to_readings(nominal, theta, coef, free)
        q, (step, cam, src, coef, exact, free) = _wraps(nominal, q, [step, cam, src, coef, exact, free])
        if kin.geometry is not None and len(step):
            q = refine(kin, q, step, cam, src, exact, free, vs, ls)
    if axes is not None:
        ax = np.asarray(axes, float)[step]
        q = np.where(np.isnan(ax), q, ax)
    # the forward model, tolerances and the camera / light separation
    if len(step):
        v_s, l_s, cdir, ldir = aim.directions(q, cam, src)
        ev = angle_deg(v_s, vs[step])
        el = angle_deg(l_s, ls[step])
        sep = angle_deg(cdir, ldir)
        fin = np.all(np.isfinite(v_s), axis=1) & np.all(np.isfinite(l_s), axis=1)
        okv = ev <= kin.view_tolerance_deg
        okl = el <= lim.light_tolerance_deg
        oks = sep >= lim.min_separation_deg
        addr = np.array([aim.sources[s].address for s in src]).reshape(-1, 2)
        r = ~okv & fin
        reasons.add(VIEW_ERROR if kin.geometry is not None else NO_CAMERA, step[r], ev[r])
        r = okv & ~okl & fin
        reasons.add(NO_LIGHT, step[r], el[r], addr[r, 0], addr[r, 1])
        r = okv & okl & ~oks & fin
        reasons.add(SEPARATION, step[r], sep[r], prefer="max")
        ok = okv & okl & oks & fin
        step, q, cam, src, coef = step[ok], q[ok], cam[ok], src[ok], coef[ok]
    # the joint limits (a periodic joint: some turn count inside its range), then the turn counts
    lo, hi = nominal.lo, nominal.hi
    per = np.array([jt.periodic for jt in nominal.joints])
    off = (q - lo[None, :]) % 360.0
    fits = np.where(per[None, :], (off <= (hi - lo)[None, :] + 1e-9) | ((hi - lo)[None, :] >= 360.0),
                    (q >= lo - 1e-9) & (q <= hi + 1e-9))
    fits |= np.isnan(q)
    within = np.all(fits, axis=1)
    bad = np.flatnonzero(~within)
    if len(bad):
        j = np.argmax(~fits[bad], axis=1)
        code_turn = per[j]
        for code, m in ((TURNS, code_turn), (LIMIT, ~code_turn)):
            reasons.add(code, step[bad[m]], 0.0, j[m], q[bad[m], j[m]])
    step, q, cam, src, coef = step[within], q[within], cam[within], src[within], coef[within]
    order = np.arange(len(step))
    refc = nominal.home if ref is None else np.asarray(ref, float)
    q, order = _expand_turns(nominal, q, order, refc, policy.max_turns)
    inlim = np.isnan(q) | ((q >= lo - 1e-9) & (q <= hi + 1e-9))
    keep = np.all(inlim, axis=1)
    q, order = q[keep], order[keep]
    step, cam, src, coef = step[order], cam[order], src[order], coef[order]
    # sorted by step; within a step by joint values, so equal solution sets line up
    key = np.round(np.nan_to_num(q, nan=1e9), 6)
    srt = np.lexsort(tuple(key[:, j] for j in range(J - 1, -1, -1)) + (step,))
    step, q, cam, src, coef = step[srt], q[srt], cam[srt], src[srt], coef[srt]
    led = np.array([nominal.sources[s].address for s in src], int).reshape(-1, 2)
    solved = np.bincount(step, minlength=n) > 0
    reasons.code[solved] = 0
    C = Candidates(step, q, led, coef, n, cam, src, reasons)
    return C


def _merge(into: Reasons, sub: Reasons, where: np.ndarray) -> None:
    into.code[where] |= sub.code
    for b, v in sub.value.items():
        cur = into.value.setdefault(b, np.full((len(into.code), 3), np.nan))
        cur[where] = np.where(np.isnan(cur[where]), v, cur[where])


# ---------------------------------------------------------------------------- calibrated aiming
def refine(kin, q: np.ndarray, step, cam, src, exact, free, vs, ls, iterations: int = 8) -> np.ndarray:
    """Joint rows of the nominal chain -> the rows that aim the calibrated chain at the same
    targets: Gauss-Newton on the camera and sample joints for the view (the free joint of a
    family kept where it is), with the light's joints and its direction too where the light is
    continuous (an arm, a lamp seen through a three-axis sample stage); an LED arc coaxial with a
    sample joint keeps its angle to the sample (it turns by that joint's correction and by both
    zeros' and the arc's azimuth's differences), so steps that share a pose in the nominal plan
    (one view, several LEDs of the arc) share it here too; at the pole, where the sample joint is
    free, it takes the fixed arc's azimuth difference instead."""
    nom, cal = kin.nominal, kin.chain
    st = structure(nom)
    J = len(nom.names)
    q = q.copy()
    S = list(st.S)
    cam_joints = {}
    for g in st.camera_groups:
        for leaf, _, _ in g.leaves:
            cam_joints[leaf] = list(g.joints)
    light_of = {}
    for g in st.light_groups:
        for leaf, _, _ in g.leaves:
            light_of[leaf] = g
    # unknowns per row: a (M, J) mask
    mask = np.zeros((len(q), J), bool)
    mask[:, S] = True
    for c in np.unique(cam):
        mask[np.ix_(cam == c, cam_joints.get(int(c), []))] = True
    for s in np.unique(src):
        g = light_of.get(int(s))
        if g is not None and g.joints:
            rows = (src == s) & exact
            mask[np.ix_(rows, g.joints)] = True
    has = free >= 0
    mask[np.flatnonzero(has), free[has]] = False
    mask &= np.isfinite(q)
    target_v = vs[step]
    target_l = ls[step]
    h = np.array([1e-3 * (1.0 / jt.scale if not (jt.revolute and jt.units == "deg") else 57.29577951308232) / 57.3
                  for jt in nom.joints])
    q0 = q.copy()
    for _ in range(iterations):
        v, l_, _, _ = cal.directions(q, cam, src)
        r = v - target_v
        rl = np.where(exact[:, None], l_ - target_l, 0.0)
        res = np.concatenate([r, rl], axis=1)
        if np.max(np.abs(res)) < 1e-13:
            break
        cols = np.zeros((len(q), 6, J))
        for j in range(J):
            if not mask[:, j].any():
                continue
            dq = q.copy()
            dq[:, j] += h[j]
            v2, l2, _, _ = cal.directions(dq, cam, src)
            cols[:, :3, j] = (v2 - v) / h[j]
            cols[:, 3:, j] = np.where(exact[:, None], (l2 - l_) / h[j], 0.0)
        cols = cols * mask[:, None, :]
        stepq = np.einsum("mij,mj->mi", np.linalg.pinv(cols, rcond=1e-10), res)
        q = q - np.where(mask, stepq, 0.0)
    # LED arcs coaxial with a sample joint: the relative angle kept (see the docstring)
    for s in np.unique(src):
        g = light_of.get(int(s))
        rows = src == s
        if g is None:
            continue
        leaf = nom.sources[int(s)].leaf
        daz = _leaf_azimuth_change(kin, leaf)
        if g.dof == 1:
            jl = g.joints[0]
            for jS in S:
                par = float(np.dot(st.w[jS], g.axes[0]))
                if abs(abs(par) - 1.0) > 1e-9:
                    continue
                sgn = math.copysign(1.0, par)
                dzS = (cal.joints[jS].zero - nom.joints[jS].zero)
                dzL = (cal.joints[jl].zero - nom.joints[jl].zero)
                r = rows & ~exact
                q[r, jl] = q0[r, jl] + sgn * (q[r, jS] - q0[r, jS] + dzS) - dzL - daz
        elif g.dof == 0 and len(S) == 1:
            jS = S[0]
            r = rows & has & (free == -1)
            pole_rows = rows & (~has)
            # the pole rows whose turntable took a fixed source's azimuth (isolated, marked free -1)
            pr = pole_rows & (vs[step][:, 2] > math.cos(math.radians(_POLE_DEG)))
            dzS = (cal.joints[jS].zero - nom.joints[jS].zero)
            q[pr, jS] = q0[pr, jS] + daz - dzS
    return q


def _leaf_azimuth_change(kin, leaf: str) -> float:
    """How far a light leaf's azimuth moved from the nominal chain to the calibrated one (deg)."""
    nom = {x.name: x for x in kin.nominal.spec.led_arcs}
    cal = {x.name: x for x in kin.chain.spec.led_arcs}
    if leaf in nom and leaf in cal:
        return float(cal[leaf].azimuth_deg - nom[leaf].azimuth_deg)
    return 0.0


def aim_floor(kin) -> float:
    """The largest, over the free angle of the view pole, of the smallest view error the
    calibrated chain leaves at the pole (:attr:`rig.kinematics.Kinematics.aim_floor_deg`)."""
    nom = kin.nominal
    vs, ls = sph(0.0, 0.0)[None, :], sph(45.0, 0.0)[None, :]
    sub = Reasons.empty(1, {}, list(nom.names))
    try:
        step, theta, cam, src, coef, exact, free = closed_form(nom, vs, ls, sub)
    except _NoClosedForm:
        return 0.0
    if len(step) == 0:
        return 0.0
    q, _ = _to_readings(nom, theta, coef, free)
    q = refine(kin, q, step, cam, src, exact, free, vs, ls, iterations=30)
    v = kin.chain.directions(q, cam, src)[0]
    err = angle_deg(v, vs[step])
    return float(np.max(err)) if np.max(err) > 1e-9 else 0.0


# ---------------------------------------------------------------------------- free families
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


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return angle_deg(a, b)


def _sph(theta_deg, phi_deg) -> np.ndarray:
    return sph(theta_deg, phi_deg)
