"""Trapezoidal velocity profiles: the motion-time model shared by the planner and the emulators.

A move of length ``d`` with speed limit ``v`` and acceleration ``a`` accelerates at ``a``, cruises
at ``v`` and decelerates at ``a``; when ``d < v**2 / a`` the cruise phase vanishes and the profile
is a triangle with peak speed ``sqrt(a d)``. Real controllers (GRBL's planner, the DYNAMIXEL
profile generator) follow this model up to jerk limiting and step quantisation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Trapezoid:
    """A rest-to-rest move of ``distance`` (>= 0) with speed limit ``v_max`` and acceleration ``a``.

    Units are whatever the axis uses (mm, degrees), per second and per second squared.
    """

    distance: float
    v_max: float
    accel: float

    def __post_init__(self):
        if self.distance < 0 or self.v_max <= 0 or self.accel <= 0:
            raise ValueError(f"invalid trapezoid {self}")

    @property
    def v_peak(self) -> float:
        return min(self.v_max, math.sqrt(self.accel * self.distance))

    @property
    def t_accel(self) -> float:
        return self.v_peak / self.accel

    @property
    def duration(self) -> float:
        """Total time of the move in seconds."""
        if self.distance == 0:
            return 0.0
        vp = self.v_peak
        cruise = (self.distance - vp * vp / self.accel) / vp
        return 2.0 * vp / self.accel + max(cruise, 0.0)

    def position(self, t: float) -> float:
        """Distance travelled at time ``t`` after the start (clamped to [0, distance])."""
        if t <= 0 or self.distance == 0:
            return 0.0
        T = self.duration
        if t >= T:
            return self.distance
        vp, a, ta = self.v_peak, self.accel, self.t_accel
        if t < ta:
            return 0.5 * a * t * t
        if t <= T - ta:
            return 0.5 * a * ta * ta + vp * (t - ta)
        tr = T - t
        return self.distance - 0.5 * a * tr * tr

    def velocity(self, t: float) -> float:
        """Speed at time ``t`` (>= 0)."""
        if t <= 0 or t >= self.duration:
            return 0.0
        vp, a, ta, T = self.v_peak, self.accel, self.t_accel, self.duration
        return min(a * t, vp, a * (T - t))


def move_time(distance: float, v_max: float, accel: float, settle_s: float = 0.0) -> float:
    """Time to move ``abs(distance)`` rest to rest and settle, in seconds."""
    return Trapezoid(abs(float(distance)), v_max, accel).duration + (settle_s if distance else 0.0)


# ---------------------------------------------------------------------------------------------
# Axes on one GRBL controller: one coordinated straight path.
#
# GRBL interpolates every axis of a block along one straight line and applies the feed rate to
# the *path* (GRBL 1.1 doc/markdown/commands.md, G1; verified on the 1.1h firmware: 100 mm on X
# and Y at F6000 with $120=200 takes 1.77 s, not the 1.50 s of either axis alone). Its planner
# limits the path's speed and acceleration so that no axis exceeds its own $11x / $12x
# (planner.c, limit_value_by_axis_maximum): with u the unit direction of the move,
#
#     v_path = min(F, min_i vmax_i / |u_i|),      a_path = min_i amax_i / |u_i|.
#
# A single block from rest to rest is then a trapezoid on the path length (no junctions). The
# driver sends the fastest F at which no axis exceeds its configured speed, so F drops out.


def path_limits(deltas, v_max, accel, feed: float | None = None) -> tuple[float, float, float]:
    """(path length, path speed limit, path acceleration) of one straight GRBL block.

    ``deltas``, ``v_max``, ``accel`` are per axis (units, units/s, units/s^2); ``feed`` (units/s)
    caps the path speed (G1 F), ``None`` for none (the axes' own limits).
    """
    import numpy as np

    d = np.abs(np.asarray(deltas, float))
    length = float(np.sqrt((d * d).sum()))
    if length == 0.0:
        return 0.0, float(feed or np.min(v_max)), float(np.min(accel))
    u = d / length
    moving = u > 1e-12
    v = float(np.min(np.asarray(v_max, float)[moving] / u[moving]))
    a = float(np.min(np.asarray(accel, float)[moving] / u[moving]))
    if feed is not None:
        v = min(v, float(feed))
    return length, v, a


def path_move_time(deltas, v_max, accel, feed: float | None = None) -> float:
    """Rest-to-rest time of one coordinated straight move (see :func:`path_limits`)."""
    length, v, a = path_limits(deltas, v_max, accel, feed)
    return Trapezoid(length, v, a).duration if length > 0 else 0.0


def path_times(d, v_max, accel):
    """Vectorised :func:`path_move_time` over leading axes of ``d`` (..., k), no feed cap."""
    import numpy as np

    d = np.abs(np.asarray(d, float))
    length = np.sqrt((d * d).sum(-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(length[..., None] > 0, d / np.where(length[..., None] > 0, length[..., None], 1.0), 0.0)
        big = u > 1e-12
        safe = np.where(big, u, 1.0)
        v = np.where(big, v_max / safe, np.inf).min(-1)
        a = np.where(big, accel / safe, np.inf).min(-1)
        v = np.where(np.isfinite(v), v, 1.0)
        a = np.where(np.isfinite(a), a, 1.0)
        tri = length < v * v / a
        t = np.where(tri, 2.0 * np.sqrt(length / a), length / v + v / a)
    return np.where(length > 1e-9, t, 0.0)


class RigMotion:
    """The transition time between two joint configurations of a rig: the one function the
    planner, the inverse kinematics (choosing among equivalent solutions) and the time estimate
    use, so the motion model has a single definition.

    Model. Joints are grouped by the driver that moves them (a chain's ``[drivers.*]`` names; the
    joints the operator sets are the group ``manual``). Every joint ``j`` that moves ``d_j``
    takes the trapezoid time ``T_j(d_j)`` (speed limit, acceleration); a group waits for its
    slowest joint and then settles for the longest settle time among the joints that moved, as
    the drivers do (:meth:`rig.hardware.DeviceRig.move_joints`); groups run concurrently, so a
    transition costs ``max_g (max_{j in g} T_j + max_{j in g, d_j > 0} s_j)``. A joint that does
    not move costs nothing (the driver sends it nothing). A manual joint costs its ``manual_s``
    whatever the distance (the operator's time), and the operator sets one joint after another:
    the manual group's time is the sum. The operator works before the motors move (the capture
    engine asks for the settings with every motor holding: :mod:`rig.manual`), so the manual
    group's time adds to the motor groups' instead of running beside them.

    ``group_time`` is where a controller's own model plugs in: a GRBL driver's joints move
    along one coordinated straight path (:func:`path_times`), so its part of a move is the path
    trapezoid, never shorter than its slowest axis alone; everything else calls :meth:`cost`.

    Arrays: configurations are ``(..., J)`` float arrays in the order of :attr:`names`; a NaN
    target means "this joint may stay where it is" (it costs nothing and is not moved).
    """

    def __init__(self, specs: dict, groups: dict[str, list[str]], periodic: set[str] = frozenset(),
                 kinds: dict[str, str] | None = None, manual_s: dict[str, float] | None = None):
        import numpy as np

        self.names = list(specs)
        sp = [specs[n] for n in self.names]
        self.v = np.array([s.max_velocity for s in sp], float)
        self.a = np.array([s.acceleration for s in sp], float)
        self.settle = np.array([s.settle_s for s in sp], float)
        self.lo = np.array([s.min for s in sp], float)
        self.hi = np.array([s.max for s in sp], float)
        self.home = np.array([s.home for s in sp], float)
        self.periodic = np.array([n in periodic for n in self.names], bool)
        manual_s = manual_s or {}
        self.manual = np.array([n in manual_s for n in self.names], bool)
        self.fixed = np.array([manual_s.get(n, 0.0) for n in self.names], float)
        index = {n: i for i, n in enumerate(self.names)}
        self.groups = {g: np.array([index[j] for j in js], int) for g, js in groups.items() if js}
        # the group's model: "path" (GRBL: one straight coordinated path), "sequential" (the operator),
        # "parallel" (every other driver: its slowest joint)
        kinds = kinds if kinds is not None else {"gantry": "path"}
        self.kinds = {g: kinds.get(g, "parallel") for g in self.groups}
        for n in self.names:
            if not any(index[n] in g for g in self.groups.values()):
                raise ValueError(f"joint {n!r} belongs to no controller group")

    @classmethod
    def from_config(cls, cfg, periodic: set[str] = frozenset()) -> "RigMotion":
        """The motion model of a :class:`rig.config.RigConfig`'s driven joints (groups: gantry, servos)."""
        groups = {"gantry": [a.joint for a in cfg.gantry.axes] if cfg.gantry else [],
                  "servos": [s.joint for s in cfg.servos.servos] if cfg.servos else []}
        return cls(cfg.joints(), groups, periodic)

    @classmethod
    def from_chain(cls, chain) -> "RigMotion":
        """The motion model of a :class:`rig.chain.Chain`: its joints in order, grouped by driver."""
        groups: dict[str, list[str]] = {}
        kinds: dict[str, str] = {}
        for j in chain.joints:
            groups.setdefault(j.driver, []).append(j.name)
            kinds[j.driver] = {"grbl": "path", "manual": "sequential"}.get(j.driver_kind, "parallel")
        specs = {j.name: j for j in chain.joints}
        return cls(specs, groups, {j.name for j in chain.joints if j.periodic}, kinds,
                   {j.name: j.manual_s for j in chain.joints if j.manual})

    def vec(self, joints: dict) -> "np.ndarray":
        """A configuration dict -> its array in the order of :attr:`names`."""
        import numpy as np

        return np.array([joints[n] for n in self.names], float)

    # ------------------------------------------------------------------ per joint
    def joint_times(self, d):
        """(trapezoid time, settle time) per joint for distances ``d`` (..., J), zero where
        ``d`` is zero."""
        import numpy as np

        d = np.abs(np.asarray(d, float))
        v, a = self.v, self.a
        tri = d < v * v / a
        t = np.where(tri, 2.0 * np.sqrt(d / a), d / v + v / a)
        if self.manual.any():
            t = np.where(self.manual, self.fixed, t)
        moving = d > 1e-9
        return np.where(moving, t, 0.0), np.where(moving, self.settle, 0.0)

    def delta(self, a, b, periodic: bool = False):
        """|b - a| per joint (NaN targets: 0). ``periodic=True`` takes periodic joints the short way
        round (a lower bound of any move between the two poses, whatever turn count is chosen)."""
        import numpy as np

        d = np.asarray(b, float) - np.asarray(a, float)
        d = np.where(np.isnan(d), 0.0, d)
        if periodic:
            d = np.where(self.periodic, (d + 180.0) % 360.0 - 180.0, d)
        return np.abs(d)

    # ------------------------------------------------------------------ per transition
    def group_time(self, group: str, d, t, s):
        """Time of one controller's part of a move, from its joints' distances ``d``, trapezoid
        times ``t`` and settle times ``s`` (``(..., len(group))``). The GRBL gantry moves its axes
        along one straight path (:func:`path_limits`); other groups wait for their slowest joint."""
        kind = self.kinds.get(group, "parallel")
        if kind == "path" and d.shape[-1] > 1:
            return path_times(d, self.v[self.groups[group]], self.a[self.groups[group]]) + s.max(axis=-1)
        if kind == "sequential":
            return t.sum(axis=-1) + s.max(axis=-1)
        return t.max(axis=-1) + s.max(axis=-1)

    def time_of(self, d):
        """Transition time for per-joint distances ``d`` (..., J)."""
        import numpy as np

        d = np.abs(np.asarray(d, float))
        t, s = self.joint_times(d)
        out = np.zeros(np.shape(d)[:-1])
        by_hand = np.zeros(np.shape(d)[:-1])
        for g, idx in self.groups.items():
            tg = self.group_time(g, d[..., idx], t[..., idx], s[..., idx])
            if self.kinds.get(g) == "sequential":
                by_hand = by_hand + tg           # the operator first, then the motors
            else:
                out = np.maximum(out, tg)
        return out + by_hand

    def cost(self, a, b, periodic: bool = False):
        """Seconds to go from configuration ``a`` to ``b`` (broadcasting over leading axes)."""
        return self.time_of(self.delta(a, b, periodic))

    def lower_cost(self, a, b):
        """A lower bound of :meth:`cost` over every equivalent turn count of the periodic joints,
        and of every way the controller groups combine: ``max_j (T_j + s_j)`` the short way round."""
        t, s = self.joint_times(self.delta(a, b, periodic=True))
        return (t + s).max(axis=-1)

    def split(self, a, b):
        """(motion seconds, settle seconds) of transitions a -> b (arrays over the leading axes):
        the trapezoid and settle parts of the group that takes longest."""
        import numpy as np

        d = self.delta(a, b)
        t, s = self.joint_times(d)
        best = np.full(t.shape[:-1], -1.0)
        mot = np.zeros(t.shape[:-1])
        st = np.zeros(t.shape[:-1])
        by_hand = np.zeros(t.shape[:-1])
        for g, idx in self.groups.items():
            tg, sg = t[..., idx].max(axis=-1), s[..., idx].max(axis=-1)
            tot = self.group_time(g, d[..., idx], t[..., idx], s[..., idx])
            if self.kinds.get(g) == "sequential":
                by_hand = by_hand + tot          # the operator's time (with its settle) comes first
                continue
            better = tot > best
            best = np.where(better, tot, best)
            mot = np.where(better, tot - sg, mot)
            st = np.where(better, sg, st)
        return mot + by_hand, st


class WallClock:
    """The rig's clock on a real rig: waits are wall time (``time_scale`` 1). A driver given a
    clock with a ``time_scale`` (this one, or an emulated rig's compressed clock) knows how long
    a planned move takes on the wall and polls sparsely until shortly before its end."""

    time_scale = 1.0

    def __call__(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class WallMoveTimer:
    """How long the rig's moves took, on a real rig: the wall time since a mark (the motion, the
    drivers' polls and the settle waits, as the rig spent it)."""

    def mark(self) -> float:
        return time.monotonic()

    def elapsed(self, mark) -> float:
        return time.monotonic() - float(mark)


# the poll interval while a move is far from its planned end: a fault (a servo's alert, a GRBL
# alarm) is still seen within this, with a tenth of the bus traffic and host time
QUIET_POLL_S = 0.1


def poll_pause(quiet_until: float, poll_interval_s: float, clock=None) -> float:
    """Wall seconds to the next status poll: sparse (:data:`QUIET_POLL_S` of rig time, on the
    driver's ``clock``; never denser than ``poll_interval_s``) before ``quiet_until``
    (``time.monotonic()``), ``poll_interval_s`` after."""
    left = quiet_until - time.monotonic()
    if left <= poll_interval_s:
        return poll_interval_s
    sparse = max(poll_interval_s, QUIET_POLL_S / float(getattr(clock, "time_scale", 1.0) or 1.0))
    return min(sparse, left)


def quiet_s(expected_s: float, clock=None) -> float:
    """Wall seconds a driver may poll sparsely after starting a move planned to take
    ``expected_s`` rig seconds: a little short of it (5 % and 50 ms), so that fast polling
    starts just before the end. ``clock`` is the driver's ``settle_wait``: a clock with a
    ``time_scale`` (:class:`WallClock`, an emulated rig's clock running that many times faster
    than the wall); without one (a bare ``time.sleep``) the driver polls from the start."""
    scale = getattr(clock, "time_scale", None)
    if not scale:
        return 0.0
    return max(0.0, 0.95 * float(expected_s) - 0.05) / float(scale)
