"""Rig kinematics: joint readings <-> view and light directions in the sample frame, for any
rig described as a chain (:mod:`rig.chain`).

Frames
------
*Rig frame* (the chain's ``world``): origin at the sample centre, z up. *Sample frame*: z =
sample surface normal, x = the sample's reference edge, azimuth counter-clockwise from +x
([FH09] Fig. 3). A rotation ``R`` maps sample-frame vectors to the rig frame; a direction ``d_r``
in the rig frame is ``d_s = R.T @ d_r`` in the sample frame.

:class:`Kinematics` evaluates the chain forward (joint readings and the lit source -> the view
from the sample centre to the camera and the light, in the sample frame) and inverts it
(:mod:`rig.ik`: every equivalent solution, the fastest to reach from the current position
chosen). An impossible target raises :class:`~rig.errors.UnreachableError` with every reason that
ruled a candidate out.

Calibrated geometry: a geometry (the default topology's :class:`RigGeometry`, solved by
:mod:`btfrig.calibration.geometry`, or a simulated rig's true errors) is the chain with other
values of its parameters (a joint's zero, its axis tipped by the origin's rotation, a rail's
radius, a camera's or the sample's offset, an arc's azimuth). The inverse then takes the nominal
chain's closed form and refines it on the calibrated chain (:func:`rig.ik.refine`); a view
nearer the pole than the calibrated chain can aim (an axis tipped across the rail's plane) is out
of reach by :attr:`Kinematics.aim_floor_deg`, which widens the view tolerance by that much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from btfrig.core.directions import Direction, angle_between
from btfrig.rig.chain import Chain, ChainSpec, angle_deg
from btfrig.rig.errors import UnreachableError
from btfrig.rig.motion import RigMotion

_POLE_DEG = 1e-6


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def sph(theta_deg: float, phi_deg: float) -> np.ndarray:
    """Unit vector of (theta, phi) in degrees."""
    return Direction(theta_deg, phi_deg).unit()


@dataclass(frozen=True)
class RigGeometry:
    """Corrections to a gantry-turntable-arcs rig's nominal geometry, as the values of its
    chain's parameters (:meth:`apply`): ``rail_radius_mm`` (None keeps the config's) is the camera
    joint's ``arc_radius_mm``, ``camera_zero_mm`` its zero, ``turntable_zero_deg`` the turntable's
    zero, ``tilt_x_deg`` / ``tilt_y_deg`` the turntable joint origin's roll and pitch (its axis
    tipped about the rig x axis, across the rail's plane, and about y, within it), and
    ``arc_azimuth_deg`` (arc index -> degrees) is added to each LED arc's azimuth. With
    ``camera_distance_mm`` the view direction is the camera centre's seen from the sample centre:
    the camera at that distance from the rail's axis (and ``camera_offset_y_mm`` out of the rail's
    plane), the turntable axis off the rail's axis by ``axis_offset_mm`` (rig x, z) and the sample
    centre off the turntable's axis by ``sample_offset_mm`` (x, y on the turntable, turning with
    it); without it the sample centre is on the rail's axis."""

    rail_radius_mm: float | None = None
    camera_zero_mm: float = 0.0
    turntable_zero_deg: float = 0.0
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    arc_azimuth_deg: dict[int, float] = field(default_factory=dict)
    camera_distance_mm: float | None = None
    camera_offset_y_mm: float = 0.0
    axis_offset_mm: tuple[float, float] = (0.0, 0.0)
    sample_offset_mm: tuple[float, float] = (0.0, 0.0)

    @property
    def nominal(self) -> bool:
        return (self.rail_radius_mm is None and not any(self.arc_azimuth_deg.values()) and self.camera_distance_mm is None
                and not any((self.camera_zero_mm, self.turntable_zero_deg, self.tilt_x_deg, self.tilt_y_deg)))

    def as_dict(self) -> dict:
        return {"rail_radius_mm": self.rail_radius_mm, "camera_zero_mm": self.camera_zero_mm,
                "turntable_zero_deg": self.turntable_zero_deg, "tilt_x_deg": self.tilt_x_deg,
                "tilt_y_deg": self.tilt_y_deg, "arc_azimuth_deg": {str(k): v for k, v in self.arc_azimuth_deg.items()},
                "camera_distance_mm": self.camera_distance_mm, "camera_offset_y_mm": self.camera_offset_y_mm,
                "axis_offset_mm": list(self.axis_offset_mm), "sample_offset_mm": list(self.sample_offset_mm)}

    @classmethod
    def from_dict(cls, d: dict) -> "RigGeometry":
        r, D = d.get("rail_radius_mm"), d.get("camera_distance_mm")
        return cls(None if r is None else float(r), float(d.get("camera_zero_mm", 0.0)),
                   float(d.get("turntable_zero_deg", 0.0)), float(d.get("tilt_x_deg", 0.0)),
                   float(d.get("tilt_y_deg", 0.0)),
                   {int(k): float(v) for k, v in (d.get("arc_azimuth_deg") or {}).items()},
                   None if D is None else float(D), float(d.get("camera_offset_y_mm", 0.0)),
                   tuple(float(x) for x in d.get("axis_offset_mm", (0.0, 0.0))),
                   tuple(float(x) for x in d.get("sample_offset_mm", (0.0, 0.0))))

    def chain_values(self, spec: ChainSpec) -> dict[str, float]:
        """These corrections as the values of ``spec``'s chain geometry parameters
        (:mod:`rig.chain_geometry`): the same rig as :meth:`apply` gives (every camera, sample and
        light pose equal, tested), so that whatever poses a rig from a chain takes them as any
        chain's (the simulator does).

        The turntable origin's rotation ``Q`` (``R_o^T rpy(tilt_x, tilt_y, 0)``) becomes the
        turntable axis tipped to ``Q z`` and every frame it carries rotated by ``Q`` (``R_o Rot(Qz,
        psi) Q = R_o Q Rz(psi)``): the sample frame's rotation ``S^T Q S`` and its translation
        ``Q p - p``. The rail radius is ``camera.radius_mm``, the camera leaf's place on the rail
        ``camera:camera.*_mm``, an arc's azimuth ``arc:<name>.azimuth_deg``. Zero values are left out.

        Raises
        ------
        InputError
            ``spec`` is not a gantry-turntable-arcs chain (a camera rail ``camera`` in mm, a
            ``turntable`` joint about its z carrying the sample frame, a camera ``camera``).
        """
        from btfrig.core.errors import InputError
        from btfrig.rig.chain import rpy_matrix
        from btfrig.rig.chain_geometry import ARC_PREFIX, CAMERA_PREFIX, rotvec_deg

        joints = {j.name: j for j in spec.joints}
        cams = {c.name: c for c in spec.cameras}
        frames = {f.name: f for f in spec.frames}
        rail, tt, cam = joints.get("camera"), joints.get("turntable"), cams.get("camera")
        sample = frames.get(spec.sample.frame)
        axis = None if tt is None else np.asarray(tt.axis, float) / np.linalg.norm(tt.axis)
        if (rail is None or tt is None or cam is None or rail.unit != "mm" or rail.arc_radius_mm is None
                or sample is None or sample.parent != tt.child or not np.allclose(axis, (0.0, 0.0, 1.0))
                or any(f.parent == tt.child and f.name != sample.name for f in spec.frames)):
            raise InputError(f"rig {spec.name!r}: the rail radius, zeros and turntable tilt are the parameters of a "
                             "chain with a camera rail joint 'camera' in mm, a 'turntable' joint about its z carrying "
                             "the sample frame alone, and a camera 'camera' (the gantry-turntable-arcs rigs); give "
                             "other chains' errors by their chain parameters")
        v: dict[str, float] = {}
        R = self.rail_radius_mm or rail.arc_radius_mm
        v["camera.zero"] = self.camera_zero_mm
        v["camera.radius_mm"] = R - rail.arc_radius_mm
        v["turntable.zero"] = self.turntable_zero_deg
        Q = rpy_matrix(tt.origin.rpy).T @ rpy_matrix((self.tilt_x_deg, self.tilt_y_deg, 0.0))
        a = Q[:, 2]
        v["turntable.tip_x_deg"] = math.degrees(math.atan2(a[0], a[2]))
        v["turntable.tip_y_deg"] = math.degrees(math.atan2(a[1], a[2]))
        if self.camera_distance_mm:
            v["turntable.x_mm"], v["turntable.z_mm"] = self.axis_offset_mm
        S = rpy_matrix(sample.origin.rpy)
        for name, r in zip(("rx_deg", "ry_deg", "rz_deg"), rotvec_deg(S.T @ Q @ S)):
            v[f"{sample.name}.{name}"] = r
        p = np.asarray(sample.origin.xyz, float)
        p_new = np.array([self.sample_offset_mm[0], self.sample_offset_mm[1], 0.0]) if self.camera_distance_mm else p
        for name, d in zip(("x_mm", "y_mm", "z_mm"), Q @ p_new - p):
            v[f"{sample.name}.{name}"] = d
        c_new = (0.0, self.camera_offset_y_mm, self.camera_distance_mm) if self.camera_distance_mm else (0.0, 0.0, R)
        for name, n, o in zip(("x_mm", "y_mm", "z_mm"), c_new, cam.origin.xyz):
            v[f"{CAMERA_PREFIX}camera.{name}"] = n - o
        for arc in spec.led_arcs:
            v[f"{ARC_PREFIX}{arc.name}.azimuth_deg"] = self.arc_azimuth_deg.get(arc.controller_arc, 0.0)
        return {k: float(x) for k, x in v.items() if x != 0.0}

    def apply(self, spec: ChainSpec) -> ChainSpec:
        """The chain ``spec`` with these values: its joint ``camera`` (a rail in mm of arc), its joint
        ``turntable`` carrying the sample frame, its camera ``camera`` and its LED arcs ``arc<k>``."""
        from btfrig.core.errors import InputError

        joints = {j.name: j for j in spec.joints}
        cams = {c.name: c for c in spec.cameras}
        rail, tt, cam = joints.get("camera"), joints.get("turntable"), cams.get("camera")
        if rail is None or tt is None or cam is None or rail.unit != "mm" or rail.arc_radius_mm is None:
            raise InputError(f"rig {spec.name!r}: a RigGeometry (rail radius, zeros, turntable tilt) applies to a chain "
                             "with a camera rail joint 'camera' in mm, a 'turntable' joint and a camera 'camera' "
                             "(the gantry-turntable-arcs rigs); calibrate other chains with the chain geometry")
        R = self.rail_radius_mm or rail.arc_radius_mm
        new_joints = []
        for j in spec.joints:
            if j.name == "camera":
                j = j.model_copy(update={"arc_radius_mm": R, "zero": j.zero + self.camera_zero_mm})
            elif j.name == "turntable":
                xyz = (self.axis_offset_mm[0], 0.0, self.axis_offset_mm[1]) if self.camera_distance_mm else (0.0, 0.0, 0.0)
                origin = j.origin.model_copy(update={"rpy": (self.tilt_x_deg, self.tilt_y_deg, 0.0),
                                                     "xyz": tuple(a + b for a, b in zip(j.origin.xyz, xyz))})
                j = j.model_copy(update={"zero": j.zero + self.turntable_zero_deg, "origin": origin})
            new_joints.append(j)
        frames = []
        for f in spec.frames:
            if f.name == spec.sample.frame and self.camera_distance_mm:
                f = f.model_copy(update={"origin": f.origin.model_copy(
                    update={"xyz": (self.sample_offset_mm[0], self.sample_offset_mm[1], 0.0)})})
            frames.append(f)
        cameras = []
        for c in spec.cameras:
            if c.name == "camera":
                xyz = (0.0, self.camera_offset_y_mm, self.camera_distance_mm) if self.camera_distance_mm else (0.0, 0.0, R)
                c = c.model_copy(update={"origin": c.origin.model_copy(update={"xyz": xyz})})
            cameras.append(c)
        arcs = []
        for a in spec.led_arcs:
            off = self.arc_azimuth_deg.get(a.controller_arc, 0.0)
            arcs.append(a.model_copy(update={"azimuth_deg": a.azimuth_deg + off}) if off else a)
        return spec.model_copy(update={"joints": new_joints, "frames": frames, "cameras": cameras, "led_arcs": arcs})


@dataclass(frozen=True)
class Led:
    """One light source: arc number on the controller and LED index on the arc."""

    arc: int
    index: int


@dataclass
class Pose:
    """A solution of the inverse kinematics (or an input of the forward one)."""

    joints: dict[str, float]
    led: Led
    view: Direction
    light: Direction
    view_error_deg: float = 0.0
    light_error_deg: float = 0.0
    move_time_s: float = 0.0
    notes: list[str] = field(default_factory=list)
    camera: int = 0


class Kinematics:
    """Forward and inverse kinematics of one rig.

    Parameters
    ----------
    cfg : RigConfig
        The validated rig config; its chain gives the geometry, every joint's limits and motion.
    geometry : RigGeometry, optional
        A calibrated geometry (:meth:`RigGeometry.apply`); the joints then aim the rig as
        calibrated.
    """

    def __init__(self, cfg, geometry=None):
        self.cfg = cfg
        spec: ChainSpec = cfg.chain if hasattr(cfg, "chain") else cfg
        self.spec = spec
        self.geometry = geometry if geometry is not None and not geometry.nominal else None
        self.nominal = Chain(spec)
        self.chain = Chain(self.geometry.apply(spec)) if self.geometry is not None else self.nominal
        self.k = spec.limits
        self._floor: float | None = None
        self.specs = {j.name: j for j in self.nominal.joints}
        self.motion = RigMotion.from_chain(self.nominal)

    # ------------------------------------------------------------------ helpers
    @property
    def positioning_slack_deg(self) -> float:
        """How far (degrees) a direction in the sample frame can move while every joint stays in
        its in-position window: the sum of the windows of the revolute joints (a rail in mm of
        arc: its window over the radius). Prismatic joints move no direction of a distant source."""
        out = 0.0
        for j in self.nominal.joints:
            if j.revolute:
                out += j.tolerance if j.units == "deg" else math.degrees(j.tolerance * j.scale)
        return out

    @property
    def view_tolerance_deg(self) -> float:
        """The view tolerance the inverse and the planner accept: the chain's, plus the calibrated
        geometry's :attr:`aim_floor_deg`."""
        return self.k.view_tolerance_deg + self.aim_floor_deg

    def home_joints(self) -> dict[str, float]:
        return {j.name: j.home for j in self.nominal.joints}

    def leds(self) -> list[Led]:
        """Every light source's controller address, in the chain's order."""
        return [Led(*s.address) for s in self.nominal.sources]

    def is_periodic(self, name: str) -> bool:
        """Whether joint ``name`` turns about a full circle (readings 360 degrees apart are one pose)."""
        return self.specs[name].periodic

    def _row(self, joints: dict[str, float]) -> np.ndarray:
        ch = self.chain
        q = np.array([float(joints[n]) if n in joints and joints[n] is not None else np.nan for n in ch.names], float)
        return q[None, :]

    def _source(self, led: Led | None) -> int:
        if led is None:
            return 0
        try:
            return self.chain.address[(int(led.arc), int(led.index))]
        except KeyError:
            raise ValueError(f"LED (arc {led.arc}, index {led.index}) is not a light source of rig "
                             f"{self.chain.name!r}") from None

    def sample_rotation(self, j: dict[str, float]) -> np.ndarray:
        """Rotation sample frame -> rig frame for joint readings ``j``."""
        R, _ = self.chain.sample_pose(self._row(j))
        return R[0]

    def camera_rig(self, j: dict[str, float], camera: int = 0) -> np.ndarray:
        """Unit vector sample centre -> camera centre in the rig frame."""
        Q = self._row(j)
        C, _ = self.chain.camera_world(Q, np.array([camera]))
        _, t = self.chain.sample_pose(Q)
        d = C[0] - t[0]
        return d / np.linalg.norm(d)

    def camera_axes(self, j: dict[str, float], camera: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(camera centre, optical axes as columns) in the rig frame at readings ``j``."""
        C, A = self.chain.camera_world(self._row(j), np.array([camera]))
        return C[0], A[0]

    def light_rig_angles(self, j: dict[str, float], led: Led) -> tuple[float, float]:
        """(elevation, azimuth) in degrees of the LED's direction in the rig frame (from the sample
        centre for a near source)."""
        Q = self._row(j)
        _, t = self.chain.sample_pose(Q)
        d = self.chain.light_world(Q, np.array([self._source(led)]), t)[0]
        return Direction.from_unit(d).theta_deg, math.degrees(math.atan2(d[1], d[0]))

    def light_rig(self, j: dict[str, float], led: Led, offset_deg: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Unit vector sample centre -> LED in the rig frame; ``offset_deg`` (elevation, azimuth)
        is added to :meth:`light_rig_angles` (an LED mounted off its nominal place, as a light
        calibration measures it)."""
        e, a = self.light_rig_angles(j, led)
        return sph(e + offset_deg[0], a + offset_deg[1])

    # ------------------------------------------------------------------ forward
    def forward(self, joints: dict[str, float], led: Led | None = None, camera: int = 0) -> tuple[Direction, Direction]:
        """Joint readings (and the LED switched on, the camera) -> (view, light) in the sample frame.

        A direction below the sample's horizon is returned as it is (theta > 90): the caller
        decides whether that matters (the inverse rejects it).
        """
        v, l_, _, _ = self.chain.directions(self._row(joints), np.array([camera]), np.array([self._source(led)]))
        return Direction.from_unit(v[0]), Direction.from_unit(l_[0])

    # ------------------------------------------------------------------ inverse
    def inverse(self, view: Direction, light: Direction, current: dict[str, float] | None = None) -> Pose:
        """Directions in the sample frame -> the best reachable joint targets, LED and camera.

        Parameters
        ----------
        view, light : Direction
            Requested view and light directions (degrees, sample frame).
        current : dict, optional
            Current joint readings (default: the home positions); among equivalent solutions the
            one fastest to reach from here wins (a free angle at a pole slid to the nearest point).

        Raises
        ------
        UnreachableError
            With the reasons every candidate failed (joint limit, no LED near enough, camera
            occluding the lamp, direction below the horizon or beyond the maximum elevation).
        """
        from btfrig.rig.ik import slide_free, solve_candidates

        m = self.motion
        cur = dict(self.home_joints())
        if current:
            cur.update({k: float(v) for k, v in current.items() if k in cur})
        q0 = m.vec(cur)
        C = solve_candidates(self, np.array([[view.theta_deg, view.phi_deg]]),
                             np.array([[light.theta_deg, light.phi_deg]]), m, ref=q0)
        what = (f"view (theta {view.theta_deg:.3f}, phi {view.phi_deg:.3f}) / light (theta {light.theta_deg:.3f}, "
                f"phi {light.phi_deg:.3f})")
        if len(C.step) == 0:
            raise UnreachableError(what, C.reasons.text(0))
        # the fastest to reach; among equally fast ones (another controller's move takes longest)
        # the one that moves the joints least (each joint's distance at its speed, summed). On a free
        # family (a pole) a joint of the family stays where it is: the one whose staying is fastest
        best, best_key = None, (math.inf, math.inf)
        for i in range(len(C.step)):
            q = np.where(np.isnan(C.joints[i]), q0, C.joints[i])
            coef = C.coef[i]
            if np.any(coef):
                stay = [q + (q0[j] - q[j]) / coef[j] * coef for j in np.flatnonzero(coef)]
                stay = [s for s in stay if np.all((s >= m.lo - 1e-9) & (s <= m.hi + 1e-9))]
                if stay:
                    q = min(stay, key=lambda s: (round(float(m.cost(q0, s)), 9), float(np.sum(m.delta(q0, s) / m.v))))
                else:
                    q = slide_free(m, q0, q, coef, None)
            t = float(m.cost(q0, q))
            travel = float(np.sum(m.delta(q0, q) / m.v))
            key = (round(t, 9), travel)
            if key < best_key:
                best, best_key, best_q = i, key, q
        best_t = best_key[0]
        joints = {n: float(v) for n, v in zip(m.names, best_q)}
        led = Led(*[int(x) for x in C.led[best]])
        cam = int(C.camera[best])
        v, l_ = self.forward(joints, led, cam)
        ev = angle_between(v.unit(), view.unit())
        el = angle_between(l_.unit(), light.unit())
        return Pose(joints, led, v, l_, ev, el, best_t, ["pole"] if view.theta_deg < _POLE_DEG else [], cam)

    @property
    def aim_floor_deg(self) -> float:
        """The view error a calibrated rig cannot aim away: the largest, over the free angle, of the
        smallest view error at the view pole (a turntable axis tipped across the camera rail's
        plane keeps the camera that far off the sample's normal); 0 for the nominal chain. Added
        to the view tolerance when the inverse and the planner accept a calibrated solution."""
        if self.geometry is None:
            return 0.0
        if self._floor is None:
            self._floor = 0.0
            from btfrig.rig.ik import aim_floor

            self._floor = aim_floor(self)
        return self._floor

    def errors(self, Q: np.ndarray, views: np.ndarray, lights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For joint rows ``Q`` (M, J) and unit requests ``views``, ``lights`` (M, 3): the view
        error of the nearest camera and the light error of the nearest source (degrees), through
        the calibrated chain when there is one."""
        V, L = self.chain.all_directions(Q)
        ev = np.degrees(np.arccos(np.clip(np.einsum("mki,mi->mk", V, views), -1.0, 1.0))).min(axis=1)
        el = np.degrees(np.arccos(np.clip(np.einsum("mki,mi->mk", L, lights), -1.0, 1.0))).min(axis=1)
        # arccos loses digits near 0: the nearest ones again, exactly
        kv = np.argmax(np.einsum("mki,mi->mk", V, views), axis=1)
        kl = np.argmax(np.einsum("mki,mi->mk", L, lights), axis=1)
        r = np.arange(len(Q))
        return angle_deg(V[r, kv], views), angle_deg(L[r, kl], lights)

    # ------------------------------------------------------------------ lights
    def nearest_led(self, joints: dict[str, float], light: Direction, camera: int = 0) -> tuple[Led, float]:
        """The LED whose direction (at these joint readings) is nearest ``light``; and the error."""
        ch = self.chain
        n = len(ch.sources)
        Q = np.repeat(self._row(joints), n, axis=0)
        _, l_, _, _ = ch.directions(Q, np.full(n, camera), np.arange(n))
        err = angle_deg(l_, np.broadcast_to(light.unit(), l_.shape))
        k = int(np.argmin(err))
        return Led(*ch.sources[k].address), float(err[k])
