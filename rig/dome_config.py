"""The ``[kinematics.dome]`` section of a dome rig's config: fixed cameras and flashes.

A dome (the survey's Bonn05, [FH09] Table 1: the Bonn Dome 1 with 151 digital still cameras on a
hemisphere, their built-in flashes as the light sources) has no moving part: a view direction is
a camera and a light direction is a flash, each chosen by its device index. The flashes are the
light controller's LEDs: the flashes of one elevation ring are one controller arc (ring r ->
arc r, at most 16 rings), numbered by increasing azimuth.

Timing (assumed values to be measured on a real dome; the planner uses them): a flash needs
``flash_recycle_s`` to recharge before it can fire again; setting a new exposure time on every
camera takes ``exposure_change_s``; the frames of at most ``max_group_flashes`` flashes are held
un-merged (on disk) before they are merged and journaled, which bounds what a fault can cost.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from btfrig.core.config import Azimuth, Elevation, StrictModel
from btfrig.core.directions import Direction, bonn_dome1
from btfrig.core.limits import MAX_DIRECTIONS

MAX_RINGS = 16      # light controller arcs 0..15


class DomeDirections(StrictModel):
    """Where the cameras (or flashes) sit: the Bonn Dome 1 sampling, or an explicit list."""

    sampling: Literal["bonn-dome1", "list"] = "bonn-dome1"
    directions_deg: list[tuple[Elevation, Azimuth]] | None = Field(None, max_length=MAX_DIRECTIONS)

    @model_validator(mode="after")
    def _check(self):
        if self.sampling == "list":
            if not self.directions_deg:
                raise ValueError("sampling 'list' needs directions_deg = [[theta, phi], ...]")
        elif self.directions_deg is not None:
            raise ValueError("directions_deg is only for sampling = 'list'")
        return self

    def resolve(self) -> list[Direction]:
        if self.sampling == "bonn-dome1":
            return bonn_dome1()
        return [Direction(float(t), float(p) % 360.0) for t, p in self.directions_deg]


class DomeConfig(StrictModel):
    cameras: DomeDirections = DomeDirections()
    flashes: DomeDirections = DomeDirections()
    view_tolerance_deg: float = Field(0.5, gt=0, le=45, description="a view must be this close to a camera")
    light_tolerance_deg: float = Field(0.5, gt=0, le=45, description="a light must be this close to a flash")
    flash_recycle_s: float = Field(3.0, ge=0, le=600, description="time a flash needs before it can fire again")
    exposure_change_s: float = Field(0.5, ge=0, le=600, description="setting a new exposure on every camera")
    max_group_flashes: int = Field(16, ge=1, le=4096,
                                   description="flashes whose frames are captured before they are merged")

    @model_validator(mode="after")
    def _check(self):
        for name in ("cameras", "flashes"):
            dirs = getattr(self, name).resolve()
            if len(set(dirs)) != len(dirs):
                raise ValueError(f"dome.{name}: a direction is listed twice")
        rings = {d.theta_deg for d in self.flashes.resolve()}
        if len(rings) > MAX_RINGS:
            raise ValueError(f"dome.flashes: {len(rings)} elevation rings; the light controller has {MAX_RINGS} arcs")
        return self
