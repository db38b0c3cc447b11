"""A chain's geometry as parameters: every joint's zero, the tip of its axis, a rail's radius, the
offsets of its origin (the link lengths), and the pose of every fixed frame and camera leaf, as
corrections to the nominal chain (:mod:`rig.chain`).

One parameterisation serves the geometry calibration of any chain
(:mod:`btfrig.calibration.chain_geometry`), the simulated rig's deliberate errors (the scene's
``rig_errors.chain``) and the calibrated chain the rig is aimed, planned and rectified through
(:meth:`ChainGeometry.apply`, :class:`rig.kinematics.Kinematics`).

Parameters, each a correction added to the nominal value (named ``<owner>.<what>``):

``<joint>.zero``
    the reading's offset (the joint's units: degrees, mm of arc, mm), added to its ``zero``;
``<joint>.tip_<u>_deg``, ``<joint>.tip_<w>_deg``
    the joint's axis tipped toward ``u`` and toward ``w`` of the joint's frame, the two directions
    perpendicular to the nominal axis (for an axis along a coordinate axis, the two other
    coordinate axes, cyclic: ``z`` -> ``x``, ``y``; otherwise ``a``, ``b`` of
    :func:`tip_directions`): ``axis' = normalise(axis + tan(tip_u) u + tan(tip_w) w)``;
``<joint>.radius_mm``
    a revolute joint driven in mm of arc: its ``arc_radius_mm``;
``<joint>.x_mm`` / ``y_mm`` / ``z_mm``
    the joint origin's translation in its parent's frame (where the axis is, the link's length);
``<frame>.x_mm`` ... ``<frame>.rz_deg``, ``camera:<name>.x_mm`` ... ``camera:<name>.rz_deg``
    a fixed frame's (the sample's place on its stage) or a camera leaf's (its mounting)
    translation in its parent's frame and a small rotation about its own axes (a rotation vector
    in degrees, applied after the nominal rotation: ``R' = R Rot(r)``);
``arc:<name>.azimuth_deg``
    an LED arc's (``[[led_arcs]]`` ``<name>``) azimuth in its frame: every LED of the arc turned
    about the frame's z axis (no board's pose sees it: a parameter of the rig as built, e.g. a
    simulated rig's error, not of the geometry calibration).

:func:`perturbed_chain` evaluates a runtime :class:`~rig.chain.Chain` with corrections without
validating a spec (a least-squares solve calls it hundreds of times); :meth:`ChainGeometry.apply`
writes the same corrections into the :class:`~rig.chain.ChainSpec` (a rig file). The two agree
(tested).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from btfrig.rig.chain import Chain, ChainSpec, axis_angle, matrix_rpy

#: Parameter kinds: the owner's kind and the unit.
TRANSLATIONS = ("x_mm", "y_mm", "z_mm")
ROTATIONS = ("rx_deg", "ry_deg", "rz_deg")
CAMERA_PREFIX = "camera:"
ARC_PREFIX = "arc:"


@dataclass(frozen=True)
class ChainParam:
    """One geometry parameter of a chain (see the module docstring)."""

    name: str              # "<owner>.<what>"
    owner: str             # joint, frame or camera name
    owner_kind: str        # joint | frame | camera
    what: str              # zero | tip_x_deg ... | radius_mm | x_mm ... | rx_deg ...
    unit: str              # deg | mm

    @property
    def kinematic(self) -> bool:
        """A joint's parameter (its zero, axis, radius, origin) rather than a frame's or a camera's."""
        return self.owner_kind == "joint"


def tip_directions(axis: np.ndarray) -> tuple[tuple[str, str], np.ndarray, np.ndarray]:
    """((name u, name w), u, w): two unit directions perpendicular to the unit ``axis`` (and to
    each other, ``u x w = axis``) the axis is tipped toward; named after the coordinate axes when
    ``axis`` is one of them (``z``: ``x``, ``y``), else ``a``, ``b``."""
    axis = np.asarray(axis, float)
    k = int(np.argmax(np.abs(axis)))
    e = np.eye(3)
    if abs(abs(axis[k]) - 1.0) < 1e-12:
        i, j = (k + 1) % 3, (k + 2) % 3
        s = float(np.sign(axis[k]))
        u, w = e[i], s * e[j]
        return ("xyz"[i], "xyz"[j]), u, w
    ref = e[int(np.argmin(np.abs(axis)))]
    u = np.cross(axis, ref)
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    return ("a", "b"), u, w


def _moves_something(chain: Chain) -> set[int]:
    """Frames on the path of the sample or of a single camera (what a board's pose sees)."""
    frames = {chain.sample} | {c.frame for c in chain.cameras if c.leaf == c.name}
    out: set[int] = set()
    for f in frames:
        out.update(chain.path(f))
    return out


def chain_parameters(chain: Chain, seen_only: bool = True) -> list[ChainParam]:
    """The geometry parameters of ``chain``: of every joint, of every fixed frame and of every
    single camera (not a camera array's) leaf; with ``seen_only`` only those on the path from the
    world to the sample or a camera (a light's joint moves nothing a board's pose sees)."""
    on_path = _moves_something(chain) if seen_only else set(range(1, len(chain.frame_names)))
    out: list[ChainParam] = []
    for j in chain.joints:
        if j.child not in on_path:
            continue
        (nu, nw), _, _ = tip_directions(j.axis)
        out.append(ChainParam(f"{j.name}.zero", j.name, "joint", "zero", "deg" if j.units == "deg" else "mm"))
        out += [ChainParam(f"{j.name}.tip_{n}_deg", j.name, "joint", f"tip_{n}_deg", "deg") for n in (nu, nw)]
        if j.revolute and j.units == "mm":
            out.append(ChainParam(f"{j.name}.radius_mm", j.name, "joint", "radius_mm", "mm"))
        out += [ChainParam(f"{j.name}.{t}", j.name, "joint", t, "mm") for t in TRANSLATIONS]
    for f, name in enumerate(chain.frame_names):
        if f == 0 or chain.frame_joint[f] >= 0 or f not in on_path:
            continue
        out += [ChainParam(f"{name}.{t}", name, "frame", t, "mm") for t in TRANSLATIONS]
        out += [ChainParam(f"{name}.{r}", name, "frame", r, "deg") for r in ROTATIONS]
    for c in chain.cameras:
        if c.leaf != c.name:          # a camera array's cameras: fixed directions, not calibrated here
            continue
        n = f"{CAMERA_PREFIX}{c.name}"
        out += [ChainParam(f"{n}.{t}", c.name, "camera", t, "mm") for t in TRANSLATIONS]
        out += [ChainParam(f"{n}.{r}", c.name, "camera", r, "deg") for r in ROTATIONS]
    if not seen_only:
        out += [ChainParam(f"{ARC_PREFIX}{a.name}.azimuth_deg", a.name, "arc", "azimuth_deg", "deg")
                for a in chain.spec.led_arcs]
    return out


def _rotvec_deg(r) -> np.ndarray:
    v = np.radians(np.asarray(r, float))
    a = float(np.linalg.norm(v))
    return np.eye(3) if a == 0.0 else axis_angle(v / a, a)


def rotvec_deg(R: np.ndarray) -> np.ndarray:
    """The rotation vector (degrees) of a rotation matrix (inverse of the frames' ``Rot(r)``; the
    angle in [0, 180), an angle near 180 degrees is ill-conditioned and refused)."""
    R = np.asarray(R, float)
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-12:
        return np.degrees(w / 2.0)
    if angle > math.pi - 1e-6:
        raise ValueError("rotation by 180 degrees: its rotation vector's axis is ill-conditioned")
    return np.degrees(w * (angle / (2.0 * math.sin(angle))))


def _tipped(axis: np.ndarray, tips: tuple[float, float]) -> np.ndarray:
    _, u, w = tip_directions(axis)
    a = np.asarray(axis, float) + math.tan(math.radians(tips[0])) * u + math.tan(math.radians(tips[1])) * w
    return a / np.linalg.norm(a)


def _grouped(values: dict[str, float]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for name, v in values.items():
        owner, _, what = name.rpartition(".")
        if not owner or not what:
            raise KeyError(name)
        out.setdefault(owner, {})[what] = float(v)
    return out


def _check_names(chain: Chain, values: dict[str, float]) -> None:
    known = {p.name for p in chain_parameters(chain, seen_only=False)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise KeyError(f"geometry parameters {unknown} are not parameters of chain {chain.name!r} "
                       f"(its parameters: {sorted(known)})")


def _tips_of(axis: np.ndarray, d: dict[str, float]) -> tuple[float, float]:
    (nu, nw), _, _ = tip_directions(axis)
    return d.get(f"tip_{nu}_deg", 0.0), d.get(f"tip_{nw}_deg", 0.0)


def _origin(T: np.ndarray, d: dict[str, float], rotations: bool) -> np.ndarray:
    T = T.copy()
    T[:3, 3] += [d.get(t, 0.0) for t in TRANSLATIONS]
    if rotations:
        T[:3, :3] = T[:3, :3] @ _rotvec_deg([d.get(r, 0.0) for r in ROTATIONS])
    return T


def perturbed_chain(chain: Chain, values: dict[str, float]) -> Chain:
    """A copy of the runtime ``chain`` with the corrections ``values`` (parameter name -> value,
    :func:`chain_parameters`), without a spec's validation. Names are not checked here (see
    :class:`ChainGeometry`)."""
    groups = _grouped({k: v for k, v in values.items() if v})
    c = copy.copy(chain)
    c.frame_origin = list(chain.frame_origin)
    c.joints = list(chain.joints)
    c.cameras = list(chain.cameras)
    for k, j in enumerate(chain.joints):
        d = groups.get(j.name)
        if not d:
            continue
        T = _origin(j.origin, d, rotations=False)
        c.frame_origin[j.child] = T
        scale = j.scale
        if "radius_mm" in d:
            scale = 1.0 / (1.0 / j.scale + d["radius_mm"])
        c.joints[k] = dataclasses.replace(j, origin=T, axis=_tipped(j.axis, _tips_of(j.axis, d)),
                                          zero=j.zero + d.get("zero", 0.0), scale=scale)
    for f, name in enumerate(chain.frame_names):
        d = groups.get(name)
        if f == 0 or chain.frame_joint[f] >= 0 or not d:
            continue
        c.frame_origin[f] = _origin(chain.frame_origin[f], d, rotations=True)
    for i, cam in enumerate(chain.cameras):
        d = groups.get(f"{CAMERA_PREFIX}{cam.name}")
        if not d or cam.leaf != cam.name:
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cam.R, cam.t
        T = _origin(T, d, rotations=True)
        c.cameras[i] = dataclasses.replace(cam, R=T[:3, :3], t=T[:3, 3])
    turns = {name[len(ARC_PREFIX):]: d.get("azimuth_deg", 0.0) for name, d in groups.items()
             if name.startswith(ARC_PREFIX)}
    if any(turns.values()):
        c.sources = list(chain.sources)
        for i, s in enumerate(chain.sources):
            a = turns.get(s.leaf, 0.0) if s.leaf in {x.name for x in chain.spec.led_arcs} else 0.0
            if a:
                Rz = axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(a))
                c.sources[i] = dataclasses.replace(s, direction=None if s.direction is None else Rz @ s.direction,
                                                   position=None if s.position is None else Rz @ s.position)
    return c


@dataclass(frozen=True)
class ChainGeometry:
    """A chain's geometry as built: corrections (parameter name -> value, the module docstring) to
    the nominal chain of a rig, for :class:`rig.kinematics.Kinematics` (``geometry=``)."""

    values: dict[str, float] = field(default_factory=dict)

    @property
    def nominal(self) -> bool:
        return not any(self.values.values())

    def as_dict(self) -> dict:
        return {"kind": "chain", "values": {k: float(v) for k, v in sorted(self.values.items())}}

    @classmethod
    def from_dict(cls, d: dict) -> "ChainGeometry":
        vals = d["values"]
        if not isinstance(vals, dict):
            raise TypeError("'values' must be an object of parameter names and numbers")
        out = {}
        for k, v in vals.items():
            if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"parameter {k!r}: {v!r} is not a finite number")
            out[k] = float(v)
        return cls(out)

    def check(self, spec: ChainSpec) -> None:
        """Raise :class:`~btfrig.core.errors.InputError` naming a parameter ``spec``'s chain does not have."""
        from btfrig.core.errors import InputError

        try:
            _check_names(Chain(spec), self.values)
        except KeyError as exc:
            raise InputError(str(exc.args[0])) from None

    def apply(self, spec: ChainSpec) -> ChainSpec:
        """The chain ``spec`` with these corrections written into its joints, frames and cameras."""
        self.check(spec)
        groups = _grouped({k: v for k, v in self.values.items() if v})

        def origin(o, d, rotations):
            T = _origin(o.matrix(), d, rotations)
            xyz = tuple(float(x) for x in T[:3, 3])
            return o.model_copy(update={"xyz": xyz, "rpy": matrix_rpy(T[:3, :3]) if rotations else o.rpy})

        joints = []
        for j in spec.joints:
            d = groups.get(j.name)
            if d:
                axis = np.asarray(j.axis, float)
                axis = axis / np.linalg.norm(axis)
                upd = {"origin": origin(j.origin, d, False), "zero": j.zero + d.get("zero", 0.0),
                       "axis": tuple(float(x) for x in _tipped(axis, _tips_of(axis, d)))}
                if "radius_mm" in d:
                    upd["arc_radius_mm"] = j.arc_radius_mm + d["radius_mm"]
                j = j.model_copy(update=upd)
            joints.append(j)
        frames = [f.model_copy(update={"origin": origin(f.origin, groups[f.name], True)}) if f.name in groups else f
                  for f in spec.frames]
        cameras = [c.model_copy(update={"origin": origin(c.origin, groups[CAMERA_PREFIX + c.name], True)})
                   if CAMERA_PREFIX + c.name in groups else c for c in spec.cameras]
        arcs = [a.model_copy(update={"azimuth_deg": a.azimuth_deg + groups[ARC_PREFIX + a.name]["azimuth_deg"]})
                if ARC_PREFIX + a.name in groups else a for a in spec.led_arcs]
        return spec.model_copy(update={"joints": joints, "frames": frames, "cameras": cameras, "led_arcs": arcs})


__all__ = ["ARC_PREFIX", "CAMERA_PREFIX", "ChainGeometry", "ChainParam", "chain_parameters", "perturbed_chain", "rotvec_deg", "tip_directions"]
