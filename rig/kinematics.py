"""Rig kinematics: axis positions <-> light and view directions in the sample frame.

Frames
------
*Rig frame*: origin at the sample centre, z up (away from the sample holder), x towards the camera
rail's positive end (or, for ``yale03``, an arbitrary horizontal reference). *Sample frame*: z =
sample surface normal, x = the sample's reference edge, azimuth counter-clockwise from +x ([FH09]
Fig. 3). A rotation ``R`` maps sample-frame vectors to the rig frame; a direction ``d_r`` in the
rig frame is ``d_s = R.T @ d_r`` in the sample frame.

Topologies (see ``docs/rig.md`` for drawings):

``gantry-turntable-arcs`` (default)
    Camera on a curved rail of radius R in the rig xz plane, always aimed at the sample: joint
    ``camera`` in mm of arc length, camera rig direction ``(sin c, 0, cos c)`` with ``c = X / R``
    (negative X: the camera is on the far side, rig azimuth 180). Sample on a turntable, joint
    ``turntable`` = psi (deg, counter-clockwise seen from above), ``R = Rz(psi)``. Light arcs carry
    LEDs at fixed elevations, at rig azimuth ``alpha = arc.azimuth_deg + joint`` for a rotating arc.
    So ``phi_v = 0 - psi`` (or ``180 - psi``) and ``phi_i = alpha - psi``.
``bonn03``
    Camera on a half-circle rail (as above), one fixed lamp at rig direction
    (``light_theta_deg``, ``light_phi_deg``), sample held by a yaw / tilt / spin stage:
    ``R = Rz(yaw) Ry(tilt) Rz(spin)``.
``yale03``
    Fixed camera on the rig z axis, sample on a pan / tilt head ``R = Ry(tilt) Rz(pan)`` (pan turns
    the sample about its own normal), lamp on a two-axis arm at rig direction
    (``arm_elevation``, ``arm_azimuth``).

Inverse kinematics enumerates the equivalent solutions (camera on either side of the pole,
ZYZ Euler flips, turntable angles 360 apart, free joints at singular configurations such as the
view pole theta = 0 where phi is undefined), verifies every candidate with the forward model,
drops those outside the joint limits and picks the one that is fastest to reach from the current
position under the trapezoidal time model. An impossible target raises
:class:`~rig.errors.UnreachableError` with every reason that ruled a candidate out.

Calibrated geometry (default topology): a :class:`RigGeometry` (solved by
:mod:`btfrig.calibration.geometry`, or a simulated rig's true errors) corrects the nominal model:
camera angle ``c = (X + camera_zero_mm) / rail_radius_mm``, sample rotation
``R = Ry(tilt_y) Rx(tilt_x) Rz(psi + turntable_zero_deg)`` (the turntable's axis tipped by
``tilt_x`` about the rig x axis, across the rail's plane, and ``tilt_y`` about y, within it), arc
azimuths ``azimuth_deg + arc_azimuth_deg[arc]``. The inverse then refines the nominal candidates
by Gauss-Newton on the camera and turntable joints so that the calibrated forward model gives the
target view (:func:`rig.ik.refine_rows`, which the planner applies to every candidate at once); a
rotating arc follows the turntable's correction, so the light keeps its azimuth on the sample (its
elevation is the LED's). A view nearer the pole than the axis's tilt across the rail's plane is out
of the camera's reach: :attr:`Kinematics.aim_floor_deg` widens the view tolerance by that much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from btfrig.rig.config import PERIODIC_JOINTS, JointSpec, KinematicsConfig, RigConfig
from btfrig.rig.errors import UnreachableError
from btfrig.rig.motion import RigMotion

from btfrig.core.directions import Direction, angle_between

_EPS = 1e-9
_POLE_DEG = 1e-6


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def sph(theta_deg: float, phi_deg: float) -> np.ndarray:
    """Unit vector of (theta, phi) in degrees."""
    return Direction(theta_deg, phi_deg).unit()


@dataclass(frozen=True)
class RigGeometry:
    """Corrections to a gantry-turntable-arcs rig's nominal geometry (see the module docstring).
    ``rail_radius_mm`` None keeps the config's radius; ``arc_azimuth_deg`` maps an arc index to
    its azimuth offset (degrees). With ``camera_distance_mm`` the view direction is the camera
    centre's seen from the sample centre, the camera at that distance from the rail's axis (and
    ``camera_offset_y_mm`` out of the rail's plane), the sample centre off the rail's axis by
    ``axis_offset_mm`` (rig x, z: the turntable axis) plus ``sample_offset_mm`` (x, y on the
    turntable, turning with it); without it the sample centre is on the rail's axis."""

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


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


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


def _wrap_near(target_deg: float, current: float, spec: JointSpec) -> float | None:
    """Among ``target + 360 k`` the value inside the limits nearest ``current``, or None."""
    base = target_deg % 360.0
    k0 = math.floor((current - base) / 360.0)
    best = None
    for k in range(k0 - 3, k0 + 5):
        v = base + 360.0 * k
        if spec.min - 1e-9 <= v <= spec.max + 1e-9:
            if best is None or abs(v - current) < abs(best - current):
                best = v
    return best


def _zyz(R: np.ndarray, current_a: float) -> list[tuple[float, float, float]]:
    """All ZYZ Euler triples (a, b, g) in degrees with R = Rz(a) Ry(b) Rz(g)."""
    b = math.degrees(math.acos(max(-1.0, min(1.0, R[2, 2]))))
    if math.sin(math.radians(b)) > 1e-7:
        a = math.degrees(math.atan2(R[1, 2], R[0, 2]))
        g = math.degrees(math.atan2(R[2, 1], -R[2, 0]))
        return [(a, b, g), (a + 180.0, -b, g + 180.0)]
    # gimbal: only a + g (b = 0) or a - g (b = 180) is defined; keep a where it is
    if R[2, 2] > 0:
        total = math.degrees(math.atan2(R[1, 0], R[0, 0]))
        return [(current_a, 0.0, total - current_a)]
    diff = math.degrees(math.atan2(R[1, 0], -R[0, 0]))  # R = Rz(a) Ry(180) Rz(g): depends on a - g
    return [(current_a, 180.0, current_a - diff)]


def _frame(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Orthonormal frame (columns) with first axis u and w in the span of the first two."""
    e1 = u / np.linalg.norm(u)
    w2 = w - np.dot(w, e1) * e1
    e2 = w2 / np.linalg.norm(w2)
    return np.column_stack([e1, e2, np.cross(e1, e2)])


class Kinematics:
    """Forward and inverse kinematics of one rig configuration.

    Parameters
    ----------
    cfg : RigConfig
        The validated rig config; its ``kinematics`` section gives topology and geometry, the
        device sections give each joint's limits and motion parameters.
    """

    def __init__(self, cfg: RigConfig, geometry: RigGeometry | None = None):
        self.cfg = cfg
        self.k: KinematicsConfig = cfg.kinematics
        self.topology = self.k.topology
        self.geometry = geometry if geometry is not None and not geometry.nominal else None
        if self.geometry is not None and self.topology != "gantry-turntable-arcs":
            from btfrig.core.errors import InputError

            raise InputError(f"rig {cfg.name!r}: a calibrated geometry applies to the gantry-turntable-arcs topology, "
                             f"not {self.topology}")
        g = self.geometry or RigGeometry()
        self.rail_radius: float = g.rail_radius_mm or self.k.rail_radius_mm
        self.tilt_matrix = rot_y(g.tilt_y_deg) @ rot_x(g.tilt_x_deg)
        self._floor: float | None = None
        self.specs: dict[str, JointSpec] = cfg.joints()
        self.arcs = {a.index: a for a in self.k.arcs}
        self.motion = RigMotion.from_config(cfg, {n for n in self.specs if self.is_periodic(n)})

    # ------------------------------------------------------------------ helpers
    @property
    def view_tolerance_deg(self) -> float:
        """The view tolerance the inverse and the planner accept: the config's, plus the
        calibrated geometry's :attr:`aim_floor_deg`."""
        return self.k.view_tolerance_deg + self.aim_floor_deg

    def home_joints(self) -> dict[str, float]:
        return {n: s.home for n, s in self.specs.items()}

    def leds(self) -> list[Led]:
        return [Led(a.index, i) for a in self.k.arcs for i in range(len(a.elevations_deg))]

    def _rail_dir(self, x_mm: float) -> np.ndarray:
        if self.geometry is not None:
            x_mm = x_mm + self.geometry.camera_zero_mm
        c = x_mm / self.rail_radius
        return np.array([math.sin(c), 0.0, math.cos(c)])

    def sample_rotation(self, j: dict[str, float]) -> np.ndarray:
        """Rotation sample frame -> rig frame for joint positions ``j``."""
        if self.topology == "gantry-turntable-arcs":
            if self.geometry is not None:
                return self.tilt_matrix @ rot_z(j["turntable"] + self.geometry.turntable_zero_deg)
            return rot_z(j["turntable"])
        if self.topology == "bonn03":
            return rot_z(j["yaw"]) @ rot_y(j["tilt"]) @ rot_z(j["spin"])
        return rot_y(j["tilt"]) @ rot_z(j["pan"])

    def camera_rig(self, j: dict[str, float]) -> np.ndarray:
        """Unit vector sample centre -> camera in the rig frame."""
        if self.topology == "yale03":
            return np.array([0.0, 0.0, 1.0])
        g = self.geometry
        if g is not None and g.camera_distance_mm is not None:
            c = self._rail_dir(j["camera"])
            cam = g.camera_distance_mm * c + np.array([0.0, g.camera_offset_y_mm, 0.0])
            o = np.array([g.axis_offset_mm[0], 0.0, g.axis_offset_mm[1]]) + \
                self.sample_rotation(j) @ np.array([g.sample_offset_mm[0], g.sample_offset_mm[1], 0.0])
            d = cam - o
            return d / np.linalg.norm(d)
        return self._rail_dir(j["camera"])

    def light_rig_angles(self, j: dict[str, float], led: Led) -> tuple[float, float]:
        """(elevation, azimuth) in degrees of the LED in the rig frame: its arc elevation and the
        arc's azimuth (plus the arc joint), the fixed lamp's or the lamp arm's angles."""
        if self.topology == "bonn03":
            return float(self.k.light_theta_deg), float(self.k.light_phi_deg)
        if self.topology == "yale03":
            return float(j["arm_elevation"]), float(j["arm_azimuth"])
        arc = self.arcs[led.arc]
        alpha = arc.azimuth_deg + (j[arc.joint] if arc.joint else 0.0)
        if self.geometry is not None:
            alpha += self.geometry.arc_azimuth_deg.get(led.arc, 0.0)
        return float(arc.elevations_deg[led.index]), alpha

    def light_rig(self, j: dict[str, float], led: Led, offset_deg: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Unit vector sample centre -> LED in the rig frame; ``offset_deg`` (elevation, azimuth)
        is added to :meth:`light_rig_angles` (an LED mounted off its nominal place, as a light
        calibration measures it)."""
        e, a = self.light_rig_angles(j, led)
        return sph(e + offset_deg[0], a + offset_deg[1])

    # ------------------------------------------------------------------ forward
    def forward(self, joints: dict[str, float], led: Led | None = None) -> tuple[Direction, Direction]:
        """Axis positions (and the LED switched on) -> (view, light) in the sample frame.

        A direction below the sample's horizon is returned as it is (theta > 90): the caller
        decides whether that matters (the inverse rejects it).
        """
        led = led or self.leds()[0]
        Rt = self.sample_rotation(joints).T
        v = Direction.from_unit(Rt @ self.camera_rig(joints))
        l_ = Direction.from_unit(Rt @ self.light_rig(joints, led))
        return v, l_

    # ------------------------------------------------------------------ inverse
    def inverse(self, view: Direction, light: Direction, current: dict[str, float] | None = None) -> Pose:
        """Directions in the sample frame -> the best reachable axis targets and LED.

        Parameters
        ----------
        view, light : Direction
            Requested view and light directions (degrees, sample frame).
        current : dict, optional
            Current joint positions (default: the home positions); among equivalent solutions the
            one fastest to reach from here wins, which also resolves the azimuth at the poles.

        Raises
        ------
        UnreachableError
            With the reasons every candidate failed (joint limit, no LED near enough, camera
            occluding the lamp, direction below the horizon or beyond the maximum elevation).
        """
        cur = dict(self.home_joints())
        if current:
            cur.update({k: float(v) for k, v in current.items() if k in cur})
        what = f"view (theta {view.theta_deg:.3f}, phi {view.phi_deg:.3f}) / light (theta {light.theta_deg:.3f}, phi {light.phi_deg:.3f})"
        if not (0.0 <= view.theta_deg <= self.k.max_view_theta_deg):
            raise UnreachableError(what, f"view theta {view.theta_deg:.3f} outside [0, {self.k.max_view_theta_deg}]")
        if not (0.0 <= light.theta_deg <= self.k.max_light_theta_deg):
            raise UnreachableError(what, f"light theta {light.theta_deg:.3f} outside [0, {self.k.max_light_theta_deg}]")
        vs, ls = view.unit(), light.unit()
        gen = {"gantry-turntable-arcs": self._cand_default, "bonn03": self._cand_bonn,
               "yale03": self._cand_yale}[self.topology]
        reasons: list[str] = []
        best: Pose | None = None
        for joints, led, note in gen(view, light, vs, ls, cur, reasons):
            pose = self._finish(joints, led, note, vs, ls, cur, reasons)
            if pose is not None and (best is None or pose.move_time_s < best.move_time_s - 1e-9):
                best = pose
        if best is None:
            uniq = list(dict.fromkeys(reasons)) or ["no candidate solution"]
            raise UnreachableError(what, "; ".join(uniq))
        return best

    def _finish(self, joints, led, note, vs, ls, cur, reasons) -> Pose | None:
        out: dict[str, float] = {}
        for name, spec in self.specs.items():
            v = joints.get(name, cur[name])
            if self.is_periodic(name):
                w = _wrap_near(v, cur[name], spec)
                if w is None:
                    reasons.append(f"{name} {v % 360.0:.2f} (mod 360) has no equivalent inside [{spec.min}, {spec.max}]")
                    return None
                v = w
            elif not (spec.min - 1e-9 <= v <= spec.max + 1e-9):
                reasons.append(f"{name} target {v:.3f} outside limits [{spec.min}, {spec.max}]")
                return None
            out[name] = float(v)
        if self.geometry is not None:
            out = self._refine(out, led, vs, ls)
            for name, spec in self.specs.items():
                if not (spec.min - 1e-9 <= out[name] <= spec.max + 1e-9):
                    reasons.append(f"{name} target {out[name]:.3f} outside limits [{spec.min}, {spec.max}] "
                                   "(calibrated geometry)")
                    return None
        v_got, l_got = self.forward(out, led)
        ev = angle_between(v_got.unit(), vs)
        el = angle_between(l_got.unit(), ls)
        if ev > self.view_tolerance_deg:
            reasons.append(f"view error {ev:.3f} deg > tolerance {self.view_tolerance_deg:.3f}")
            return None
        if el > self.k.light_tolerance_deg:
            reasons.append(f"nearest LED (arc {led.arc}, index {led.index}) is {el:.2f} deg off > tolerance "
                           f"{self.k.light_tolerance_deg}")
            return None
        sep = angle_between(self.camera_rig(out), self.light_rig(out, led))
        if sep < self.k.min_separation_deg:
            reasons.append(f"camera and lamp {sep:.2f} deg apart < min_separation {self.k.min_separation_deg} (occlusion)")
            return None
        m = self.motion
        t = float(m.cost(np.array([cur[n] for n in m.names]), np.array([out[n] for n in m.names])))
        return Pose(out, led, v_got, l_got, ev, el, t, [note] if note else [])

    def _refine(self, joints: dict[str, float], led: Led, vs: np.ndarray, ls: np.ndarray) -> dict[str, float]:
        """The joints that aim the calibrated geometry at ``vs`` from a nominal candidate: the
        planner's rule (:func:`rig.ik.refine_rows`) on one row."""
        from btfrig.rig.ik import refine_rows

        names = list(self.specs)
        q = np.array([[joints[n] for n in names]], float)
        pole = np.array([np.linalg.norm(vs[:2]) < 1e-6])
        out = refine_rows(self, q, np.array([[led.arc, led.index]]), vs[None, :], pole)[0]
        return {n: float(v) for n, v in zip(names, out)}

    @property
    def aim_floor_deg(self) -> float:
        """The view error a calibrated rig cannot aim away: the turntable axis tipped across the
        camera rail's plane keeps the camera that far off the sample's normal at best (the view
        pole; directions that close to the pole likewise). Added to ``view_tolerance_deg`` when
        the inverse and the planner accept a calibrated solution; 0 for the nominal model."""
        if self.geometry is None:
            return 0.0
        if self._floor is None:
            from btfrig.rig.ik import forward_dirs

            names = list(self.specs)
            xs = np.linspace(-4.0, 4.0, 8001) * self.rail_radius / 57.29577951308232
            worst = 0.0
            for psi in np.arange(0.0, 360.0, 45.0):
                q = np.zeros((len(xs), len(names)))
                q[:, names.index("camera")] = xs
                q[:, names.index("turntable")] = psi
                v = forward_dirs(self, q, np.tile([self.k.arcs[0].index, 0], (len(xs), 1)))[0]
                worst = max(worst, float(np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0))).min()))
            self._floor = worst
        return self._floor

    def is_periodic(self, name: str) -> bool:
        """Whether joint ``name`` turns about a full circle, so that targets 360 degrees apart are
        the same pose (turntables, yaw/spin/pan stages, rotating light arcs)."""
        return name in PERIODIC_JOINTS or any(a.joint == name for a in self.k.arcs)

    # -- default: camera rail + turntable + arcs
    def _cand_default(self, view, light, vs, ls, cur, reasons):
        R = self.k.rail_radius_mm
        pole = view.theta_deg < _POLE_DEG
        signs = (1.0,) if pole else (1.0, -1.0)
        for s in signs:
            x = s * math.radians(view.theta_deg) * R
            cam_az = 0.0 if s > 0 else 180.0
            for arc in self.k.arcs:
                # LED nearest in elevation (the elevation is unaffected by any rotation about z)
                k = int(np.argmin([abs(e - light.theta_deg) for e in arc.elevations_deg]))
                led = Led(arc.index, k)
                light_pole = arc.elevations_deg[k] < _POLE_DEG
                if pole:
                    if arc.joint is None and not light_pole:
                        psi = arc.azimuth_deg - light.phi_deg      # turntable brings the light azimuth
                    else:
                        psi = cur["turntable"]                       # phi_v undefined: stay put
                else:
                    psi = cam_az - view.phi_deg
                j = {"camera": x, "turntable": psi}
                if arc.joint is not None:
                    j[arc.joint] = cur[arc.joint] if light_pole else light.phi_deg + psi - arc.azimuth_deg
                yield j, led, "pole" if pole else ""
                if pole and arc.joint is not None and not light_pole:
                    # the turntable could take the light azimuth instead of the arc
                    j2 = {"camera": x, "turntable": arc.azimuth_deg + cur[arc.joint] - light.phi_deg}
                    yield j2, led, "pole"

    # -- bonn03: camera rail, fixed lamp, sample yaw/tilt/spin
    def _cand_bonn(self, view, light, vs, ls, cur, reasons):
        L = sph(self.k.light_theta_deg, self.k.light_phi_deg)
        gamma = angle_between(vs, ls)
        if gamma < self.k.min_separation_deg:
            reasons.append(f"view and light {gamma:.2f} deg apart < min_separation {self.k.min_separation_deg} "
                           "(the camera would occlude the lamp)")
            return
        # camera rail direction V(c) = (sin c, 0, cos c); need angle(V(c), L) = gamma
        lx, lz = L[0], L[2]
        rho, beta = math.hypot(lx, lz), math.atan2(lx, lz)
        cg = math.cos(math.radians(gamma))
        if rho < 1e-12 or abs(cg / rho) > 1.0:
            reasons.append(f"no rail position sees the lamp at {gamma:.2f} deg")
            return
        d = math.acos(cg / rho)
        spec = self.specs["camera"]
        for c in (beta + d, beta - d, beta + d - 2 * math.pi, beta - d + 2 * math.pi):
            x = c * self.k.rail_radius_mm
            if not (spec.min - 1e-9 <= x <= spec.max + 1e-9):
                reasons.append(f"camera rail position {x:.1f} mm outside [{spec.min}, {spec.max}]")
                continue
            V = self._rail_dir(x)
            Rm = _frame(V, L) @ _frame(vs, ls).T
            for a, b, g in _zyz(Rm, cur["yaw"]):
                yield {"camera": x, "yaw": a, "tilt": b, "spin": g}, Led(self.k.arcs[0].index, 0), ""

    # -- yale03: fixed camera, sample pan/tilt, lamp arm
    def _cand_yale(self, view, light, vs, ls, cur, reasons):
        pole = view.theta_deg < _POLE_DEG
        opts = [(0.0, cur["pan"])] if pole else [(view.theta_deg, 180.0 - view.phi_deg),
                                                  (-view.theta_deg, -view.phi_deg)]
        for tilt, pan in opts:
            R = rot_y(tilt) @ rot_z(pan)
            Lr = R @ ls
            e = math.degrees(math.acos(max(-1.0, min(1.0, Lr[2]))))
            if math.hypot(Lr[0], Lr[1]) < 1e-9:
                arms = [(e, cur["arm_azimuth"])]
            else:
                az = math.degrees(math.atan2(Lr[1], Lr[0]))
                arms = [(e, az), (-e, az + 180.0)]
            for el, az in arms:
                yield {"tilt": tilt, "pan": pan, "arm_elevation": el, "arm_azimuth": az}, \
                    Led(self.k.arcs[0].index, 0), "pole" if pole else ""

    # ------------------------------------------------------------------ lights
    def nearest_led(self, joints: dict[str, float], light: Direction) -> tuple[Led, float]:
        """The LED whose direction (at these joint positions) is nearest ``light``; and the error."""
        ls = light.unit()
        best, err = None, 1e9
        for led in self.leds():
            d = angle_between(self.sample_rotation(joints).T @ self.light_rig(joints, led), ls)
            if d < err:
                best, err = led, d
        return best, err
