"""Trapezoidal velocity profiles: the motion-time model shared by the planner and the emulators.

A move of length ``d`` with speed limit ``v`` and acceleration ``a`` accelerates at ``a``, cruises
at ``v`` and decelerates at ``a``; when ``d < v**2 / a`` the cruise phase vanishes and the profile
is a triangle with peak speed ``sqrt(a d)``. Real controllers (GRBL's planner, the DYNAMIXEL
profile generator) follow this model up to jerk limiting and step quantisation.
"""

from __future__ import annotations

import math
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
