"""Measurement schedules: which view and light directions a scan visits, and with what exposures.

A schedule file (TOML) names a direction set for the views and one for the lights, the exposure
bracket and the rectified output size. Direction sets:

``rings``    explicit elevations ``theta_deg`` with ``n_phi`` equally spaced azimuths each
             (azimuth offset ``phi0_deg``), e.g. the Bonn/UTIA 81-direction hemisphere is
             theta 0, 15, 30, 45, 60, 75 deg with 1, 6, 12, 18, 20, 24 azimuths (seed section 2).
``bonn81``   that hemisphere.
``uniform``  ``n`` directions spread uniformly over the hemisphere up to ``max_theta_deg``
             (a Fibonacci lattice: equal solid angle per direction).
``list``     explicit ``directions = [[theta, phi], ...]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from btfrig.config import StrictModel, load_config
from rig.base import Direction

BONN81_THETA = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
BONN81_NPHI = (1, 6, 12, 18, 20, 24)


class DirectionSet(StrictModel):
    kind: Literal["rings", "bonn81", "uniform", "list"]
    theta_deg: list[float] | None = None
    n_phi: list[int] | None = None
    phi0_deg: float = 0.0
    n: int | None = Field(None, ge=1, le=100000)
    max_theta_deg: float = Field(75.0, gt=0, le=89.0)
    directions: list[tuple[float, float]] | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "rings":
            if not self.theta_deg or not self.n_phi:
                raise ValueError("kind 'rings' needs theta_deg and n_phi")
            if len(self.theta_deg) != len(self.n_phi):
                raise ValueError(f"theta_deg has {len(self.theta_deg)} entries but n_phi has {len(self.n_phi)}")
            if any(n < 1 for n in self.n_phi):
                raise ValueError("every n_phi must be at least 1")
            if any(not (0.0 <= t <= 89.0) for t in self.theta_deg):
                raise ValueError("theta_deg must lie in [0, 89] degrees")
        if self.kind == "uniform" and self.n is None:
            raise ValueError("kind 'uniform' needs n")
        if self.kind == "list":
            if not self.directions:
                raise ValueError("kind 'list' needs directions = [[theta, phi], ...]")
            if any(not (0.0 <= t <= 89.0) for t, _ in self.directions):
                raise ValueError("every direction's theta must lie in [0, 89] degrees")
        return self

    def resolve(self) -> list[Direction]:
        if self.kind == "bonn81":
            return rings(BONN81_THETA, BONN81_NPHI, 0.0)
        if self.kind == "rings":
            return rings(self.theta_deg, self.n_phi, self.phi0_deg)
        if self.kind == "uniform":
            return uniform_hemisphere(self.n, self.max_theta_deg)
        return [Direction(float(t), float(p) % 360.0) for t, p in self.directions]


class ExposureSpec(StrictModel):
    """The exposure bracket of every step.

    ``mode = "fixed"``: the times in ``bracket_s`` (strictly increasing).
    ``mode = "auto"``: metered per step (see :class:`acquisition.hdr.AutoBracket`): starting at
    ``meter_s``, shorter by ``ratio`` until no pixel saturates, then longer by ``ratio`` until the
    darkest pixels reach ``floor`` of full scale, within [``min_s``, ``max_s``] and at most
    ``max_frames`` frames. The metering frames are part of the bracket.
    """

    mode: Literal["fixed", "auto"] = "fixed"
    bracket_s: list[float] | None = Field(None, min_length=1, max_length=16)
    meter_s: float = Field(0.04, gt=0)
    ratio: float = Field(4.0, gt=1.0, le=64.0)
    min_s: float = Field(1e-4, gt=0)
    max_s: float = Field(2.0, gt=0)
    max_frames: int = Field(6, ge=1, le=16)
    floor: float = Field(0.02, gt=0, lt=1)
    dark_percentile: float = Field(1.0, ge=0, le=50)

    @model_validator(mode="after")
    def _check(self):
        if self.mode == "fixed":
            if not self.bracket_s:
                raise ValueError("mode 'fixed' needs bracket_s = [t1, t2, ...] in seconds")
            if any(not (t > 0) for t in self.bracket_s):
                raise ValueError("exposure times must be positive seconds")
            if sorted(self.bracket_s) != list(self.bracket_s) or len(set(self.bracket_s)) != len(self.bracket_s):
                raise ValueError("bracket_s must be strictly increasing")
        elif not (self.min_s <= self.meter_s <= self.max_s):
            raise ValueError(f"meter_s {self.meter_s} must lie in [min_s {self.min_s}, max_s {self.max_s}]")
        return self

    def bracket(self):
        """What the executor takes: a fixed list of times, or an :class:`AutoBracket`."""
        if self.mode == "fixed":
            return list(self.bracket_s)
        from acquisition.hdr import AutoBracket

        return AutoBracket(self.meter_s, self.ratio, self.min_s, self.max_s, self.max_frames, self.floor,
                           self.dark_percentile)

    def planning_bracket(self) -> list[float]:
        """Times the planner assumes per step (auto: the metering exposure and one either side)."""
        if self.mode == "fixed":
            return list(self.bracket_s)
        return [max(self.meter_s / self.ratio, self.min_s), self.meter_s, min(self.meter_s * self.ratio, self.max_s)]


class OutputSpec(StrictModel):
    resolution_px: int = Field(64, ge=4, le=4096)
    dtype: Literal["float16", "float32"] = "float16"


class Schedule(StrictModel):
    name: str
    views: DirectionSet
    lights: DirectionSet
    exposure: ExposureSpec
    output: OutputSpec = OutputSpec()


@dataclass(frozen=True)
class Step:
    """One capture step: a view and a light, by their indices in the schedule's tables."""

    index: int
    view_index: int
    light_index: int
    view: Direction
    light: Direction


def rings(thetas, n_phis, phi0_deg: float = 0.0) -> list[Direction]:
    out = []
    for t, n in zip(thetas, n_phis):
        if t == 0.0:
            out.append(Direction(0.0, 0.0))
            continue
        for k in range(n):
            out.append(Direction(float(t), float((phi0_deg + 360.0 * k / n) % 360.0)))
    return out


def uniform_hemisphere(n: int, max_theta_deg: float = 90.0) -> list[Direction]:
    """Fibonacci lattice on the spherical cap theta <= max_theta: equal-area cells."""
    zmin = np.cos(np.radians(max_theta_deg))
    k = np.arange(n) + 0.5
    z = 1.0 - k / n * (1.0 - zmin)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    phi = np.degrees(k * golden) % 360.0
    theta = np.degrees(np.arccos(z))
    return [Direction(float(t), float(p)) for t, p in zip(theta, phi)]


def direction_table(dirs: list[Direction]) -> np.ndarray:
    return np.array([[d.theta_deg, d.phi_deg] for d in dirs], dtype=np.float64).reshape(-1, 2)


def full_product(views: list[Direction], lights: list[Direction]) -> list[Step]:
    """Every (view, light) pair, view-major (the order a plain script would take)."""
    steps = []
    for vi, v in enumerate(views):
        for li, l in enumerate(lights):
            steps.append(Step(len(steps), vi, li, v, l))
    return steps


def load_schedule(path: Path | str) -> Schedule:
    return load_config(path, Schedule)
