"""A rig as a kinematic chain: frames linked by joints, from the world to the sample, to every
camera and to every light; cameras, camera arrays, lamps, LED arcs and domes as its leaves.

One description of the rig serves everything that needs its geometry: the forward kinematics and
the inverse (:mod:`rig.ik`), the planner's motion model (the joints' speeds and drivers), the
geometry calibration's parameters (every joint's axis, zero and the links' lengths), the
simulator's poses and the emulators it starts. A rig file in this form (``configs/*-rig.toml``,
``format = "btfrig-chain/1"``) is read by :func:`rig.config.load_rig_config`; the older
``[kinematics] topology = ...`` files are converted to a chain on load (:mod:`rig.config`), and a
rig drawn in ROS tools is read from URDF with a TOML overlay (:mod:`rig.urdf`).

Frames
------
``world`` is the rig frame: origin at the sample centre (where the camera aims), z up, lengths
in mm, angles in degrees. Every other frame has one parent: through a joint (``[[joints]]``, the
joint's ``child``) or through a fixed transform (``[[frames]]``). A transform is written as URDF
writes it: ``origin = { xyz = [x, y, z], rpy = [roll, pitch, yaw] }`` (mm, degrees; the rotation
is ``Rz(yaw) Ry(pitch) Rx(roll)``, fixed axes). The sample frame (``[sample] frame``) has z along
the surface normal and x along the sample's reference edge ([FH09] Fig. 3).

Joints
------
A joint moves its child frame relative to ``parent ∘ origin``: a *revolute* joint rotates it
about ``axis`` (in the joint's frame) by ``theta``, a *prismatic* one translates it along
``axis`` by ``d``. The value a joint is commanded to and reports is its *reading* ``q``, in its
units: degrees (``units = "deg"``), or for a revolute joint driven in mm of arc (a camera
carriage on a curved rail, ``units = "mm"``) ``theta = (q + zero) / arc_radius_mm`` radians; a
prismatic joint in mm, ``d = q + zero``. ``zero`` is the reading's offset (a calibration: where
the homing switch really is). ``range``, ``speed`` (units/s), ``accel`` (units/s^2),
``settle_s``, ``tolerance`` and ``home`` are the driver's and the planner's; ``periodic`` says
that readings 360 degrees apart are the same pose (turntables, spin stages, rotating arcs: the
planner chooses among the turn counts inside the range). ``driver`` names the ``[drivers.*]``
section that moves the joint and ``channel`` its axis there (a GRBL letter, a DYNAMIXEL id); or
``driver = "manual"``: the operator sets the joint (``prompt``, ``manual_s`` seconds per change,
optionally discrete ``settings``), and the executor waits for a confirmation.

Leaves
------
``[[cameras]]`` (one camera: its optical frame, OpenCV axes, z along the lens), ``[[camera_arrays]]``
(fixed cameras at directions from their frame's origin, each aimed at it), ``[[lights]]`` (one lamp:
a distant direction or a position), ``[[led_arcs]]`` (LEDs at elevations along an arc at an azimuth
of its frame), ``[[led_domes]]`` (any fixed set of LEDs or flashes). Every light source has an
address on the light controller, ``(arc, index)``. A view direction is the direction from the
sample centre to a camera's centre, in the sample frame; a light direction the direction of the
lit source (distant: its direction; near: from the sample centre to it).

The runtime :class:`Chain` holds the description as arrays and evaluates the forward kinematics
for many joint rows at once (:meth:`Chain.directions`, :meth:`Chain.poses`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import Field, model_validator

from btfrig.core.config import Azimuth, Elevation, Millimetres, Name, PathText, StrictModel
from btfrig.core.directions import Direction, bonn_dome1, ring_directions
from btfrig.core.limits import MAX_DIRECTIONS
from btfrig.rig.device_config import (
    CameraConfig,
    GantryBase,
    JointPosition,
    LightControllerConfig,
    ServoBusBase,
)

FORMAT = "btfrig-chain/1"
#: Names a joint's ``driver`` may take besides a ``[drivers.*]`` section.
MANUAL = "manual"
#: At most this many joints, frames and leaves of each kind (a rig, not a robot farm).
MAX_JOINTS = 32
MAX_FRAMES = 64
MAX_LEAVES = 256

Angle = Annotated[float, Field(ge=-3600.0, le=3600.0)]
#: A direction's component (an axis need not be unit: it is normalised).
Component = Annotated[float, Field(ge=-1000.0, le=1000.0)]
Vector = tuple[Component, Component, Component]


# ---------------------------------------------------------------------------- small rotations
def rpy_matrix(rpy_deg) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw (degrees) as ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = np.radians(np.asarray(rpy_deg, float))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ Ry @ Rx


def matrix_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """The (roll, pitch, yaw) degrees of a rotation (inverse of :func:`rpy_matrix`; pitch in
    [-90, 90], roll 0 at the gimbal)."""
    R = np.asarray(R, float)
    sp = -float(np.clip(R[2, 0], -1.0, 1.0))
    p = math.asin(sp)
    if abs(sp) < 1.0 - 1e-12:
        r = math.atan2(R[2, 1], R[2, 2])
        y = math.atan2(R[1, 0], R[0, 0])
    else:
        r = 0.0
        y = math.atan2(-R[0, 1], R[1, 1])
    return math.degrees(r), math.degrees(p), math.degrees(y)


def axis_angle(axis: np.ndarray, angle_rad) -> np.ndarray:
    """(..., 3, 3) rotations by ``angle_rad`` (...) about the unit ``axis`` ((3,) or (..., 3)),
    by Rodrigues' formula."""
    k = np.asarray(axis, float)
    a = np.asarray(angle_rad, float)
    k = np.broadcast_to(k, a.shape + (3,)) if k.ndim == 1 else k
    s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    x, y, z = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def rotate(axis: np.ndarray, angle_rad, p: np.ndarray) -> np.ndarray:
    """Vectors ``p`` (..., 3) rotated by ``angle_rad`` (...) about unit ``axis`` ((3,) or (..., 3))."""
    k = np.asarray(axis, float)
    p = np.asarray(p, float)
    a = np.asarray(angle_rad, float)[..., None]
    kxp = np.cross(np.broadcast_to(k, p.shape), p)
    kdp = np.sum(k * p, axis=-1, keepdims=True)
    return p * np.cos(a) + kxp * np.sin(a) + k * kdp * (1.0 - np.cos(a))


def sph(theta_deg, phi_deg) -> np.ndarray:
    """Unit vectors of (theta, phi) in degrees (broadcasting)."""
    t, p = np.radians(np.asarray(theta_deg, float)), np.radians(np.asarray(phi_deg, float))
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between vectors along the last axis (robust near 0 and 180)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


# ---------------------------------------------------------------------------- the file format
class Origin(StrictModel):
    """A fixed transform: translation ``xyz`` (mm) then rotation ``rpy`` (degrees, URDF)."""

    xyz: tuple[Millimetres, Millimetres, Millimetres] = (0.0, 0.0, 0.0)
    rpy: tuple[Angle, Angle, Angle] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = rpy_matrix(self.rpy)
        T[:3, 3] = self.xyz
        return T


class Limits(StrictModel):
    """Which directions the rig is asked for, and how close a pose must come to them."""

    max_view_theta_deg: float = Field(80.0, gt=0, le=90, description="views up to this elevation (90: edge-on)")
    max_light_theta_deg: float = Field(85.0, gt=0, le=90)
    view_tolerance_deg: float = Field(0.05, gt=0, le=45, description="a pose's view must be this close to the step's")
    light_tolerance_deg: float = Field(2.0, gt=0, le=45, description="a discrete light must be this close to the step's")
    min_separation_deg: float = Field(5.0, ge=0, le=90, description="camera and light closer than this occlude")


class IkPolicy(StrictModel):
    """How the inverse kinematics enumerates the solutions the planner chooses among."""

    free_step_deg: float = Field(45.0, gt=0, le=180, description="sampling of a free family (a pole) before it is slid")
    max_turns: int = Field(3, ge=1, le=16, description="equivalent turn counts kept per periodic joint (nearest home)")
    numeric: Literal["auto", "never", "always"] = Field(
        "auto", description="closed forms where the chain has them (auto), the numerical solve everywhere (always), "
                            "or only closed forms (never)")
    seeds: int = Field(4, ge=1, le=64, description="numerical solve: seeds per step (nearest precomputed poses)")


class GrblDriver(GantryBase):
    kind: Literal["grbl"]


class DynamixelDriver(ServoBusBase):
    kind: Literal["dynamixel"]


class LightsDriver(LightControllerConfig):
    kind: Literal["lights"]


class CameraDriver(CameraConfig):
    kind: Literal["camera"]


Driver = Annotated[Union[GrblDriver, DynamixelDriver, LightsDriver, CameraDriver], Field(discriminator="kind")]


class GrblJoint(StrictModel):
    """What a GRBL axis needs beyond the joint's limits (:class:`rig.device_config.GrblAxis`)."""

    home_switch: Literal["max", "min"] = "max"
    invert_direction: bool = False
    limit_switches: tuple[JointPosition, JointPosition] | None = None


class DynamixelJoint(StrictModel):
    """What a DYNAMIXEL servo needs beyond the joint's limits (:class:`rig.device_config.ServoSpec`)."""

    model_number: int = Field(1020, ge=0, le=65535)
    move_timeout_margin_s: float = Field(2.0, ge=0, le=600)
    return_delay_us: int = Field(500, ge=0, le=508, multiple_of=2)
    reverse: bool = False
    shutdown: list[Literal["input voltage", "overheating", "motor encoder", "electrical shock", "overload"]] = Field(
        default=["overheating", "electrical shock", "overload"], max_length=5)


class JointDef(StrictModel):
    """One joint of the chain (see the module docstring)."""

    name: Name
    type: Literal["revolute", "prismatic"]
    parent: Name = "world"
    child: Name
    origin: Origin = Origin()
    axis: Vector
    units: Literal["deg", "mm"] | None = Field(None, description="revolute: deg (default) or mm of arc; prismatic: mm")
    arc_radius_mm: float | None = Field(None, gt=0, le=10_000, description="revolute in mm: theta = (q + zero) / R")
    zero: JointPosition = Field(0.0, description="offset of the reading (calibrated)")
    range: tuple[JointPosition, JointPosition]
    periodic: bool = False
    speed: float = Field(gt=0, le=10_000, description="units per second")
    accel: float = Field(gt=0, le=100_000, description="units per second squared")
    settle_s: float = Field(0.1, ge=0, le=60)
    tolerance: float | None = Field(None, gt=0, le=360, description="in-position window (default: the driver's)")
    home: JointPosition = 0.0
    driver: Name = Field(description="a [drivers.*] name, or 'manual' (the operator sets it)")
    channel: Name | Annotated[int, Field(ge=0, le=100_000)] | None = Field(None, description="GRBL axis letter, DYNAMIXEL id")
    grbl: GrblJoint | None = None
    dynamixel: DynamixelJoint | None = None
    prompt: str | None = Field(None, max_length=500, description="manual: what the operator is asked "
                               "({name}, {value:g}, {units} are filled in)")
    manual_s: float = Field(30.0, ge=0, le=3600, description="manual: the operator's seconds per change")
    settings: list[JointPosition] | None = Field(None, min_length=1, max_length=1000,
                                                 description="the only values the joint takes (detents)")
    schedule_axis: Name | None = Field(None, description="a joint the schedule sets directly (a scale axis)")

    @property
    def unit(self) -> str:
        return self.units or ("deg" if self.type == "revolute" else "mm")

    @model_validator(mode="after")
    def _check(self):
        lo, hi = self.range
        if not lo < hi:
            raise ValueError(f"joint {self.name!r}: range [{lo}, {hi}] must be increasing")
        if not lo <= self.home <= hi:
            raise ValueError(f"joint {self.name!r}: home {self.home} outside its range [{lo}, {hi}]")
        n = math.sqrt(sum(a * a for a in self.axis))
        if not n > 1e-9:
            raise ValueError(f"joint {self.name!r}: axis {list(self.axis)} is not a direction")
        if self.type == "prismatic":
            if self.units == "deg":
                raise ValueError(f"joint {self.name!r}: a prismatic joint moves in mm, not degrees")
            if self.periodic:
                raise ValueError(f"joint {self.name!r}: only a revolute joint can be periodic")
            if self.arc_radius_mm is not None:
                raise ValueError(f"joint {self.name!r}: arc_radius_mm is for a revolute joint driven in mm")
        elif self.unit == "mm" and self.arc_radius_mm is None:
            raise ValueError(f"joint {self.name!r}: a revolute joint in mm (an arc) needs arc_radius_mm")
        elif self.unit == "deg" and self.arc_radius_mm is not None:
            raise ValueError(f"joint {self.name!r}: arc_radius_mm is only for units = 'mm'")
        if self.settings is not None:
            bad = [s for s in self.settings if not lo - 1e-9 <= s <= hi + 1e-9]
            if bad:
                raise ValueError(f"joint {self.name!r}: settings {bad} outside its range [{lo}, {hi}]")
        if self.driver == MANUAL:
            if self.channel is not None or self.grbl is not None or self.dynamixel is not None:
                raise ValueError(f"joint {self.name!r}: a manual joint has no channel, grbl or dynamixel table")
        elif self.prompt is not None:
            raise ValueError(f"joint {self.name!r}: prompt is for driver = 'manual'")
        return self


class FrameDef(StrictModel):
    """A frame fixed to its parent."""

    name: Name
    parent: Name = "world"
    origin: Origin = Origin()


class SampleDef(StrictModel):
    frame: Name
    thickness_mm: float = Field(0.0, ge=0, le=1000, description="the surface's height above the frame")


class Mirror(StrictModel):
    """A planar mirror: a point on it (mm, in the leaf's frame) and its normal (any length, on the
    reflecting side); with ``outline_mm`` a bounded facet, the convex polygon of its vertices in
    order on the plane (a kaleidoscope's image is divided among the facets: rig/kaleidoscope.py)."""

    point_mm: tuple[Millimetres, Millimetres, Millimetres]
    normal: Vector
    outline_mm: list[tuple[Millimetres, Millimetres, Millimetres]] | None = Field(
        None, min_length=3, max_length=16,
        description="the facet's convex outline on the plane, vertices in order (mm); none: an unbounded plane")

    @model_validator(mode="after")
    def _check(self):
        if not math.sqrt(sum(a * a for a in self.normal)) > 1e-9:
            raise ValueError(f"mirror normal {list(self.normal)} is not a direction")
        if self.outline_mm is not None:
            n = np.asarray(self.normal, float) / np.linalg.norm(self.normal)
            v = np.asarray(self.outline_mm, float)
            off = np.abs((v - np.asarray(self.point_mm, float)) @ n)
            if off.max() > 0.01:
                k = int(np.argmax(off))
                raise ValueError(f"outline_mm[{k}] {list(self.outline_mm[k])} is {off[k]:.3g} mm off the mirror's plane "
                                 "(at most 0.01 mm)")
            turns = np.cross(np.roll(v, -1, axis=0) - v, np.roll(v, -2, axis=0) - np.roll(v, -1, axis=0)) @ n
            if not (np.all(turns > 1e-9) or np.all(turns < -1e-9)):
                raise ValueError("outline_mm is not a convex polygon with its vertices in order (every corner turning "
                                 "the same way, none straight)")
        return self


def mirror_viewpoints(camera_mm, mirrors: list[Mirror], max_bounces: int, max_theta_deg: float
                      ) -> list[tuple[np.ndarray, tuple[int, ...]]]:
    """The virtual viewpoints of a camera at ``camera_mm`` seen through planar ``mirrors``: the camera
    reflected in every sequence of up to ``max_bounces`` mirrors (no mirror twice in a row: that is
    the identity), as (position mm, mirror sequence), those above the sample plane within
    ``max_theta_deg`` of its normal, each direction once (the shortest sequence kept). The mirrors
    are taken as unbounded planes here: which of these a tube of bounded facets shows, and where in
    the real camera's image, is :func:`btfrig.rig.kaleidoscope.kaleidoscope_regions`."""
    planes = [(np.asarray(m.point_mm, float), np.asarray(m.normal, float) / np.linalg.norm(m.normal))
              for m in mirrors]
    out: list[tuple[np.ndarray, tuple[int, ...]]] = []
    seen: list[np.ndarray] = []
    level = [(np.asarray(camera_mm, float), ())]
    for depth in range(max_bounces + 1):
        nxt = []
        for x, seq in level:
            n = float(np.linalg.norm(x))
            if n > 1e-9 and x[2] > 0:
                u = x / n
                theta = math.degrees(math.acos(min(1.0, max(-1.0, float(u[2])))))
                if theta <= max_theta_deg + 1e-9 and not any(float(u @ v) > 1.0 - 1e-12 for v in seen):
                    seen.append(u)
                    out.append((x, seq))
            if depth < max_bounces:
                for k, (p, nn) in enumerate(planes):
                    if seq and seq[-1] == k:
                        continue
                    nxt.append((x - 2.0 * float((x - p) @ nn) * nn, seq + (k,)))
        level = nxt
    return out


class Directions(StrictModel):
    """Where fixed cameras or sources sit, as directions from their frame's origin: the Bonn
    Dome 1 sampling, rings of elevations with equally spaced azimuths, an explicit list, or the
    virtual viewpoints of a camera seen through planar mirrors (``sampling = "mirrors"``: a
    kaleidoscope, :func:`mirror_viewpoints`)."""

    sampling: Literal["bonn-dome1", "rings", "list", "mirrors"] = "bonn-dome1"
    directions_deg: list[tuple[Elevation, Azimuth]] | None = Field(None, max_length=MAX_DIRECTIONS)
    theta_deg: list[Elevation] | None = Field(None, max_length=1000)
    n_phi: list[Annotated[int, Field(ge=1, le=MAX_DIRECTIONS)]] | None = Field(None, max_length=1000)
    phi0_deg: Azimuth = 0.0
    camera_mm: tuple[Millimetres, Millimetres, Millimetres] | None = Field(
        None, description="mirrors: the real camera's centre (it looks at the frame's origin)")
    mirrors: list[Mirror] | None = Field(None, min_length=1, max_length=8)
    max_bounces: int = Field(2, ge=0, le=4, description="mirrors: reflections per viewpoint at most")
    max_theta_deg: float = Field(90.0, gt=0, le=90, description="mirrors: viewpoints up to this elevation")

    @model_validator(mode="after")
    def _check(self):
        if self.sampling == "mirrors":
            if self.camera_mm is None or not self.mirrors:
                raise ValueError("sampling 'mirrors' needs camera_mm = [x, y, z] and mirrors = [{point_mm, normal}, ...]")
        elif self.camera_mm is not None or self.mirrors is not None:
            raise ValueError("camera_mm and mirrors are only for sampling = 'mirrors'")
        if self.sampling == "list" and not self.directions_deg:
            raise ValueError("sampling 'list' needs directions_deg = [[theta, phi], ...]")
        if self.sampling != "list" and self.directions_deg is not None:
            raise ValueError("directions_deg is only for sampling = 'list'")
        if self.sampling == "rings":
            if not self.theta_deg or not self.n_phi or len(self.theta_deg) != len(self.n_phi):
                raise ValueError("sampling 'rings' needs theta_deg and n_phi of the same length")
        elif self.theta_deg is not None or self.n_phi is not None:
            raise ValueError("theta_deg and n_phi are only for sampling = 'rings'")
        dirs = self.resolve()
        if not dirs:
            raise ValueError(f"sampling {self.sampling!r} gives no direction (mirrors: no viewpoint above the "
                             f"sample within max_theta_deg {self.max_theta_deg:g})")
        if len(set(dirs)) != len(dirs):
            raise ValueError("a direction is listed twice")
        return self

    def resolve(self) -> list[Direction]:
        if self.sampling == "bonn-dome1":
            return bonn_dome1()
        if self.sampling == "rings":
            return ring_directions(self.theta_deg, self.n_phi, self.phi0_deg)
        if self.sampling == "mirrors":
            # rounded to 1e-4 deg: viewpoints equal by symmetry (to the precision the mirrors are written
            # to) share a ring, the controller's arc
            out = []
            for x, _ in mirror_viewpoints(self.camera_mm, self.mirrors, self.max_bounces, self.max_theta_deg):
                d = Direction.from_unit(x)
                out.append(Direction(round(d.theta_deg, 4), round(d.phi_deg, 4) % 360.0))
            return out
        return [Direction(float(t), float(p) % 360.0) for t, p in self.directions_deg]


class CameraDef(StrictModel):
    """One camera: its optical frame (OpenCV: x right, y down, z along the lens) in ``frame``."""

    name: Name
    frame: Name
    origin: Origin = Origin()


class CameraArrayDef(StrictModel):
    """Fixed cameras at ``directions`` from ``frame``'s origin, ``distance_mm`` away, each aimed at
    it (image x horizontal, as the simulator's cameras)."""

    name: Name
    frame: Name = "world"
    directions: Directions = Directions()
    distance_mm: float = Field(650.0, gt=0, le=10_000)


class LightDef(StrictModel):
    """One lamp: a distant light of direction ``direction_deg`` (theta, phi in its frame), or a near
    one at ``position_mm``; ``controller`` its (arc, index) on the light controller."""

    name: Name
    frame: Name = "world"
    direction_deg: tuple[Annotated[float, Field(ge=0.0, le=180.0)], Azimuth] | None = None
    position_mm: tuple[Millimetres, Millimetres, Millimetres] | None = None
    controller: tuple[Annotated[int, Field(ge=0, le=15)], Annotated[int, Field(ge=0, le=999)]] = (0, 0)

    @model_validator(mode="after")
    def _check(self):
        if (self.direction_deg is None) == (self.position_mm is None):
            raise ValueError(f"light {self.name!r}: give direction_deg or position_mm (one of them)")
        return self


class LedArcDef(StrictModel):
    """LEDs at ``elevations_deg`` (from the frame's z) at azimuth ``azimuth_deg`` of ``frame``: LED k
    is controller LED (``controller_arc``, k). Distant lights, or at ``radius_mm`` from the origin."""

    name: Name
    frame: Name = "world"
    azimuth_deg: Azimuth = 0.0
    elevations_deg: list[Annotated[float, Field(ge=-90.0, le=180.0)]] = Field(min_length=1, max_length=1000)
    radius_mm: float | None = Field(None, gt=0, le=10_000)
    controller_arc: int = Field(0, ge=0, le=15)


class LedDomeDef(StrictModel):
    """A fixed set of LEDs or flashes at ``directions`` of ``frame``; ``controller = "rings"``: ring r
    (by increasing elevation) is controller arc r + ``first_arc``, its LEDs by increasing azimuth."""

    name: Name
    frame: Name = "world"
    directions: Directions = Directions()
    radius_mm: float | None = Field(None, gt=0, le=10_000)
    controller: Literal["rings"] = "rings"
    first_arc: int = Field(0, ge=0, le=15)


class CaptureDef(StrictModel):
    """How a rig with a camera array captures: a shot fires one light while every camera with a
    step for it exposes (the survey's Bonn05 dome). The timings are the planner's."""

    flash_recycle_s: float = Field(3.0, ge=0, le=600, description="a flash fires again no earlier than this")
    exposure_change_s: float = Field(0.5, ge=0, le=600, description="setting a new exposure on every camera")
    max_group_flashes: int = Field(16, ge=1, le=4096, description="flashes captured before their frames are merged")


class ChainSpec(StrictModel):
    """A rig file in the chain form (see the module docstring and docs/rig.md)."""

    format: Literal["btfrig-chain/1"]
    name: Name
    note: str | None = Field(None, max_length=20_000, description="where the description comes from")
    urdf: PathText | None = Field(None, description="frames and joints read from this URDF file (rig.urdf)")
    limits: Limits = Limits()
    ik: IkPolicy = IkPolicy()
    drivers: dict[Name, Driver] = Field(default_factory=dict, max_length=16)
    joints: list[JointDef] = Field(default_factory=list, max_length=MAX_JOINTS)
    frames: list[FrameDef] = Field(default_factory=list, max_length=MAX_FRAMES)
    sample: SampleDef
    cameras: list[CameraDef] = Field(default_factory=list, max_length=MAX_LEAVES)
    camera_arrays: list[CameraArrayDef] = Field(default_factory=list, max_length=16)
    lights: list[LightDef] = Field(default_factory=list, max_length=MAX_LEAVES)
    led_arcs: list[LedArcDef] = Field(default_factory=list, max_length=16)
    led_domes: list[LedDomeDef] = Field(default_factory=list, max_length=16)
    capture: CaptureDef | None = None

    @model_validator(mode="after")
    def _tree(self):
        frames: dict[str, str] = {}
        for j in self.joints:
            if j.child in frames or j.child == "world":
                raise ValueError(f"joints: frame {j.child!r} (child of joint {j.name!r}) is defined twice")
            frames[j.child] = j.parent
        for f in self.frames:
            if f.name in frames or f.name == "world":
                raise ValueError(f"frames: frame {f.name!r} is defined twice")
            frames[f.name] = f.parent
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            raise ValueError(f"joints: a joint name repeats: {names}")
        for child, parent in frames.items():
            if parent != "world" and parent not in frames:
                raise ValueError(f"frame {child!r}: parent frame {parent!r} is not defined")
        for start in frames:
            seen, f = {start}, frames[start]
            while f != "world":
                if f in seen:
                    raise ValueError(f"frames: {start!r} is on a loop of parents (a chain is a tree from 'world')")
                seen.add(f)
                f = frames[f]
        known = set(frames) | {"world"}

        def need(what: str, frame: str):
            if frame not in known:
                raise ValueError(f"{what}: frame {frame!r} is not defined (frames: {sorted(known)})")

        need("sample", self.sample.frame)
        kinds = {CameraDef: "camera", CameraArrayDef: "camera_array", LightDef: "light", LedArcDef: "led_arc",
                 LedDomeDef: "led_dome"}
        for leaf in self.cameras + self.camera_arrays + self.lights + self.led_arcs + self.led_domes:
            need(f"{kinds[type(leaf)]} {leaf.name!r}", leaf.frame)
        leaves = [x.name for x in self.cameras + self.camera_arrays]
        if len(set(leaves)) != len(leaves):
            raise ValueError(f"cameras / camera_arrays: a name repeats: {leaves}")
        if not leaves:
            raise ValueError("a rig needs a camera ([[cameras]] or [[camera_arrays]])")
        lights = [x.name for x in self.lights + self.led_arcs + self.led_domes]
        if len(set(lights)) != len(lights):
            raise ValueError(f"lights / led_arcs / led_domes: a name repeats: {lights}")
        if not lights:
            raise ValueError("a rig needs a light ([[lights]], [[led_arcs]] or [[led_domes]])")
        return self

    @model_validator(mode="after")
    def _drivers(self):
        kinds: dict[str, str] = {}
        for name, d in self.drivers.items():
            if name == MANUAL:
                raise ValueError(f"drivers.{MANUAL}: the name is reserved for joints the operator sets")
            if d.kind in kinds:
                raise ValueError(f"drivers.{name}: a second {d.kind!r} driver (drivers.{kinds[d.kind]}); "
                                 "btfrig drives one of each kind")
            kinds[d.kind] = name
        used: dict[tuple[str, object], str] = {}
        for j in self.joints:
            if j.driver == MANUAL:
                continue
            d = self.drivers.get(j.driver)
            if d is None:
                raise ValueError(f"joint {j.name!r}: driver {j.driver!r} is not a [drivers.*] section "
                                 f"({sorted(self.drivers)}) nor 'manual'")
            if d.kind == "grbl":
                if j.channel not in ("X", "Y", "Z"):
                    raise ValueError(f"joint {j.name!r}: channel {j.channel!r} is not a GRBL axis (X, Y, Z)")
                if j.dynamixel is not None:
                    raise ValueError(f"joint {j.name!r}: a [joints.dynamixel] table on a GRBL axis")
            elif d.kind == "dynamixel":
                if not isinstance(j.channel, int) or not 0 <= j.channel <= 252:
                    raise ValueError(f"joint {j.name!r}: channel {j.channel!r} is not a DYNAMIXEL id (0..252)")
                if j.grbl is not None:
                    raise ValueError(f"joint {j.name!r}: a [joints.grbl] table on a DYNAMIXEL servo")
                if j.unit != "deg":
                    raise ValueError(f"joint {j.name!r}: a DYNAMIXEL servo turns in degrees, not {j.unit}")
            else:
                raise ValueError(f"joint {j.name!r}: driver {j.driver!r} is a {d.kind!r} driver, which moves no joint")
            key = (j.driver, j.channel)
            if key in used:
                raise ValueError(f"joint {j.name!r}: channel {j.channel!r} of driver {j.driver!r} already drives "
                                 f"joint {used[key]!r}")
            used[key] = j.name
        if "lights" not in kinds:
            raise ValueError("drivers: no light controller ([drivers.NAME] kind = \"lights\")")
        addresses: dict[tuple[int, int], str] = {}
        for s in light_addresses(self):
            if s[0] in addresses:
                raise ValueError(f"light controller LED (arc {s[0][0]}, index {s[0][1]}) is used by {addresses[s[0]]} "
                                 f"and {s[1]}")
            addresses[s[0]] = s[1]
        return self

    def driver_of(self, kind: str) -> tuple[str, object] | None:
        """(name, section) of the driver of ``kind`` (grbl, dynamixel, lights, camera), or None."""
        for name, d in self.drivers.items():
            if d.kind == kind:
                return name, d
        return None


def light_addresses(spec: ChainSpec) -> list[tuple[tuple[int, int], str]]:
    """Every light source's controller address with the leaf that has it, in source order."""
    out = []
    for leaf in spec.lights:
        out.append(((int(leaf.controller[0]), int(leaf.controller[1])), f"light {leaf.name!r}"))
    for leaf in spec.led_arcs:
        out += [((leaf.controller_arc, k), f"led_arc {leaf.name!r}") for k in range(len(leaf.elevations_deg))]
    for leaf in spec.led_domes:
        for r, ring in enumerate(_rings(leaf.directions.resolve())):
            out += [((leaf.first_arc + r, k), f"led_dome {leaf.name!r}") for k in range(len(ring))]
    return out


def _rings(dirs: list[Direction]) -> list[list[int]]:
    """Indices of ``dirs`` by elevation ring (increasing theta), each ring by increasing azimuth."""
    thetas = sorted({d.theta_deg for d in dirs})
    return [sorted((i for i, d in enumerate(dirs) if d.theta_deg == t), key=lambda i: dirs[i].phi_deg) for t in thetas]


# ---------------------------------------------------------------------------- the runtime chain
@dataclass(frozen=True)
class Joint:
    """One joint of a :class:`Chain` (readings in its units; see the module docstring)."""

    name: str
    kind: str                       # revolute | prismatic
    parent: int                     # frame index
    child: int
    origin: np.ndarray              # (4, 4) parent -> joint frame at theta 0
    axis: np.ndarray                # (3,) unit, in the joint frame
    units: str                      # deg | mm
    scale: float                    # reading (+ zero) -> theta (rad) or d (mm)
    zero: float
    min: float
    max: float
    periodic: bool
    max_velocity: float
    acceleration: float
    settle_s: float
    tolerance: float
    home: float
    driver: str
    driver_kind: str                # grbl | dynamixel | manual
    channel: object
    manual_s: float
    prompt: str | None
    settings: tuple[float, ...] | None
    schedule_axis: str | None

    @property
    def revolute(self) -> bool:
        return self.kind == "revolute"

    @property
    def manual(self) -> bool:
        return self.driver_kind == MANUAL

    def value(self, q):
        """Readings -> theta (rad) or d (mm)."""
        return (np.asarray(q, float) + self.zero) * self.scale

    def reading(self, value):
        """theta (rad) or d (mm) -> readings."""
        return np.asarray(value, float) / self.scale - self.zero


@dataclass(frozen=True)
class Camera:
    """A camera leaf: its optical frame in frame ``frame`` (``R`` columns = its x, y, z axes, ``t``
    its centre); ``leaf`` the ``[[cameras]]`` / ``[[camera_arrays]]`` entry, ``index`` its place
    in an array."""

    name: str
    leaf: str
    index: int
    frame: int
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class Source:
    """A light source: distant (``direction``, unit, in ``frame``) or near (``position`` mm)."""

    leaf: str
    index: int
    frame: int
    address: tuple[int, int]
    direction: np.ndarray | None
    position: np.ndarray | None


def camera_array_pose(d: Direction, distance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(R columns = optical axes, centre) of a camera at ``d`` from the origin aimed at it, image x
    horizontal (perpendicular to the view's azimuth plane; continuous through the pole)."""
    v = d.unit()
    z_c = -v
    phi = math.radians(d.phi_deg)
    x_c = np.array([-math.sin(phi), math.cos(phi), 0.0])
    y_c = np.cross(z_c, x_c)
    return np.stack([x_c, y_c, z_c], axis=1), distance_mm * v


class Chain:
    """The runtime form of a :class:`ChainSpec`: frames, joints and leaves as arrays, and the
    forward kinematics of many joint rows at once.

    Joint rows are ``(M, J)`` readings in the order of :attr:`names` (the ``[[joints]]`` order);
    NaN reads as the joint's home (callers give NaN for joints that do not matter)."""

    def __init__(self, spec: ChainSpec):
        self.spec = spec
        self.name = spec.name
        self.limits = spec.limits
        self.policy = spec.ik
        self.frame_names: list[str] = ["world"]
        self.frame_parent: list[int] = [-1]
        self.frame_joint: list[int] = [-1]            # the joint that moves the frame, -1 fixed
        self.frame_origin: list[np.ndarray] = [np.eye(4)]
        pending = [("joint", j) for j in spec.joints] + [("frame", f) for f in spec.frames]
        index = {"world": 0}
        joints: list[Joint | None] = [None] * len(spec.joints)
        jpos = {j.name: k for k, j in enumerate(spec.joints)}
        while pending:                                   # parents before children
            progressed = False
            for item in list(pending):
                kind, d = item
                parent = d.parent
                if parent not in index:
                    continue
                name = d.child if kind == "joint" else d.name
                index[name] = len(self.frame_names)
                self.frame_names.append(name)
                self.frame_parent.append(index[parent])
                self.frame_origin.append(d.origin.matrix())
                if kind == "joint":
                    k = jpos[d.name]
                    self.frame_joint.append(k)
                    joints[k] = self._joint(d, index[parent], index[name])
                else:
                    self.frame_joint.append(-1)
                pending.remove(item)
                progressed = True
            if not progressed:
                raise ValueError(f"chain {spec.name!r}: frames {[d.name for _, d in pending]} do not reach 'world'")
        self.frames = index
        self.joints: list[Joint] = joints
        self.names = [j.name for j in self.joints]
        self.index = {n: i for i, n in enumerate(self.names)}
        self.sample = index[spec.sample.frame]
        self.cameras: list[Camera] = []
        for c in spec.cameras:
            T = c.origin.matrix()
            self.cameras.append(Camera(c.name, c.name, 0, index[c.frame], T[:3, :3], T[:3, 3]))
        for a in spec.camera_arrays:
            for k, d in enumerate(a.directions.resolve()):
                R, t = camera_array_pose(d, a.distance_mm)
                self.cameras.append(Camera(f"{a.name}[{k}]", a.name, k, index[a.frame], R, t))
        self.sources: list[Source] = []
        for leaf in spec.lights:
            u = None if leaf.direction_deg is None else sph(*leaf.direction_deg)
            p = None if leaf.position_mm is None else np.asarray(leaf.position_mm, float)
            self.sources.append(Source(leaf.name, 0, index[leaf.frame], tuple(leaf.controller), u, p))
        for leaf in spec.led_arcs:
            for k, e in enumerate(leaf.elevations_deg):
                u = sph(e, leaf.azimuth_deg)
                self.sources.append(Source(leaf.name, k, index[leaf.frame], (leaf.controller_arc, k),
                                           None if leaf.radius_mm else u, u * leaf.radius_mm if leaf.radius_mm else None))
        for leaf in spec.led_domes:
            dirs = leaf.directions.resolve()
            for r, ring in enumerate(_rings(dirs)):
                for k, i in enumerate(ring):
                    u = dirs[i].unit()
                    self.sources.append(Source(leaf.name, i, index[leaf.frame], (leaf.first_arc + r, k),
                                               None if leaf.radius_mm else u,
                                               u * leaf.radius_mm if leaf.radius_mm else None))
        self.address = {s.address: i for i, s in enumerate(self.sources)}
        self.lo = np.array([j.min for j in self.joints], float)
        self.hi = np.array([j.max for j in self.joints], float)
        self.home = np.array([j.home for j in self.joints], float)

    def _joint(self, d: JointDef, parent: int, child: int) -> Joint:
        axis = np.asarray(d.axis, float)
        axis = axis / np.linalg.norm(axis)
        if d.type == "prismatic":
            scale = 1.0
        elif d.unit == "mm":
            scale = 1.0 / d.arc_radius_mm
        else:
            scale = math.pi / 180.0
        drv = self.spec.drivers.get(d.driver)
        dkind = MANUAL if d.driver == MANUAL else drv.kind
        tol = d.tolerance if d.tolerance is not None else (0.5 if dkind == "dynamixel" else 0.1)
        return Joint(d.name, d.type, parent, child, d.origin.matrix(), axis, d.unit, scale, float(d.zero),
                     float(d.range[0]), float(d.range[1]), bool(d.periodic), float(d.speed), float(d.accel),
                     float(d.settle_s), float(tol), float(d.home), d.driver, dkind, d.channel, float(d.manual_s),
                     d.prompt, tuple(d.settings) if d.settings else None, d.schedule_axis)

    # ------------------------------------------------------------------ structure
    def path(self, frame: int) -> list[int]:
        """Frames from the world (excluded) down to ``frame`` (included)."""
        out = []
        while frame > 0:
            out.append(frame)
            frame = self.frame_parent[frame]
        return out[::-1]

    def path_joints(self, frame: int) -> list[int]:
        """Joints (indices) between the world and ``frame``, from the world down."""
        return [self.frame_joint[f] for f in self.path(frame) if self.frame_joint[f] >= 0]

    @property
    def camera_leaves(self) -> list[str]:
        return list(dict.fromkeys(c.leaf for c in self.cameras))

    def sources_of(self, leaf: str) -> list[int]:
        return [i for i, s in enumerate(self.sources) if s.leaf == leaf]

    # ------------------------------------------------------------------ forward kinematics
    def _rows(self, Q) -> np.ndarray:
        Q = np.asarray(Q, float)
        Q = Q[None, :] if Q.ndim == 1 else Q
        if Q.ndim != 2 or Q.shape[1] != len(self.names):
            raise ValueError(f"chain {self.name!r}: joint rows of shape {Q.shape}, expected (M, {len(self.names)})")
        return Q

    def poses(self, Q: np.ndarray, frames) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """World pose (R (M, 3, 3), t (M, 3)) of each frame in ``frames`` for joint rows ``Q``."""
        Q = self._rows(Q)
        M = len(Q)
        memo: dict[int, tuple[np.ndarray, np.ndarray]] = {0: (np.broadcast_to(np.eye(3), (M, 3, 3)), np.zeros((M, 3)))}

        def pose(f: int):
            if f in memo:
                return memo[f]
            R, t = pose(self.frame_parent[f])
            T = self.frame_origin[f]
            R2 = R @ T[:3, :3]
            t2 = t + np.einsum("mij,j->mi", R, T[:3, 3])
            k = self.frame_joint[f]
            if k >= 0:
                j = self.joints[k]
                q = Q[:, k]
                q = np.where(np.isnan(q), j.home, q)
                v = j.value(q)
                if j.revolute:
                    R2 = R2 @ axis_angle(j.axis, v)
                else:
                    t2 = t2 + np.einsum("mij,j->mi", R2, j.axis) * v[:, None]
            memo[f] = (R2, t2)
            return memo[f]

        return {f: pose(f) for f in frames}

    def camera_world(self, Q: np.ndarray, camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(camera centre (M, 3), optical axes (M, 3, 3) columns) in the world for rows ``Q`` with
        camera indices ``camera`` (M,)."""
        Q = self._rows(Q)
        camera = np.broadcast_to(np.asarray(camera, int), (len(Q),))
        C = np.zeros((len(Q), 3))
        A = np.zeros((len(Q), 3, 3))
        for f in {self.cameras[c].frame for c in np.unique(camera)}:
            (R, t), = self.poses(Q, [f]).values()
            for c in np.unique(camera):
                cam = self.cameras[c]
                if cam.frame != f:
                    continue
                m = camera == c
                C[m] = t[m] + R[m] @ cam.t
                A[m] = R[m] @ cam.R
        return C, A

    def light_world(self, Q: np.ndarray, source: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Unit light directions in the world for rows ``Q`` lit by ``source`` (M,): a distant
        source's direction, a near one's direction from ``origin`` (M, 3) (the sample centre)."""
        Q = self._rows(Q)
        source = np.broadcast_to(np.asarray(source, int), (len(Q),))
        out = np.zeros((len(Q), 3))
        frames = {self.sources[s].frame for s in np.unique(source)}
        poses = self.poses(Q, frames)
        for s in np.unique(source):
            src = self.sources[s]
            m = source == s
            R, t = poses[src.frame]
            if src.direction is not None:
                out[m] = R[m] @ src.direction
            else:
                w = t[m] + R[m] @ src.position - origin[m]
                out[m] = w / np.linalg.norm(w, axis=1, keepdims=True)
        return out

    def directions(self, Q: np.ndarray, camera, source) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(view, light) unit vectors in the sample frame, and (camera, light) directions from the
        sample centre in the world, for joint rows ``Q`` (M, J), camera and source indices (M,)."""
        Q = self._rows(Q)
        (RS, tS), = self.poses(Q, [self.sample]).values()
        C, _ = self.camera_world(Q, camera)
        cam = C - tS
        n = np.linalg.norm(cam, axis=1, keepdims=True)
        cam = cam / np.where(n > 0, n, 1.0)
        lig = self.light_world(Q, source, tS)
        Rt = np.swapaxes(RS, -1, -2)
        return np.einsum("mij,mj->mi", Rt, cam), np.einsum("mij,mj->mi", Rt, lig), cam, lig

    def all_directions(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(views (M, C, 3), lights (M, S, 3)) in the sample frame of every camera and every light
        source at joint rows ``Q`` (each frame's pose computed once for all its leaves)."""
        Q = self._rows(Q)
        frames = {c.frame for c in self.cameras} | {s.frame for s in self.sources} | {self.sample}
        poses = self.poses(Q, frames)
        RS, tS = poses[self.sample]
        Rt = np.swapaxes(RS, -1, -2)
        views = np.zeros((len(Q), len(self.cameras), 3))
        for k, c in enumerate(self.cameras):
            R, t = poses[c.frame]
            d = t + R @ c.t - tS
            views[:, k] = d / np.linalg.norm(d, axis=1, keepdims=True)
        lights = np.zeros((len(Q), len(self.sources), 3))
        for f in {s.frame for s in self.sources}:
            R, t = poses[f]
            idx = [i for i, s in enumerate(self.sources) if s.frame == f]
            far = [i for i in idx if self.sources[i].direction is not None]
            near = [i for i in idx if self.sources[i].direction is None]
            if far:
                D = np.array([self.sources[i].direction for i in far])
                lights[:, far] = np.einsum("mij,kj->mki", R, D)
            if near:
                P = np.array([self.sources[i].position for i in near])
                w = t[:, None, :] + np.einsum("mij,kj->mki", R, P) - tS[:, None, :]
                lights[:, near] = w / np.linalg.norm(w, axis=2, keepdims=True)
        return np.einsum("mij,mkj->mki", Rt, views), np.einsum("mij,mkj->mki", Rt, lights)

    def sample_pose(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (R, t), = self.poses(Q, [self.sample]).values()
        return R, t

    def joint_axes(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World axis (M, J, 3) and a point on it (M, J, 3) of every joint at rows ``Q``."""
        Q = self._rows(Q)
        frames = [j.child for j in self.joints]
        poses = self.poses(Q, frames)
        ax = np.zeros((len(Q), len(self.joints), 3))
        pt = np.zeros_like(ax)
        for k, j in enumerate(self.joints):
            R, t = poses[j.child]
            ax[:, k] = R @ j.axis
            pt[:, k] = t
        return ax, pt

    def readings_at_zero(self) -> np.ndarray:
        """The joint readings at which every joint's theta (or d) is 0."""
        return np.array([-j.zero for j in self.joints], float)


__all__ = ["FORMAT", "MANUAL", "ChainSpec", "Chain", "Joint", "Camera", "Source", "JointDef", "FrameDef",
           "Origin", "Limits", "IkPolicy", "Directions", "rpy_matrix", "matrix_rpy", "axis_angle", "rotate",
           "sph", "angle_deg", "light_addresses", "camera_array_pose", "Mirror", "mirror_viewpoints"]
