"""The rig configuration file (``configs/*-rig.toml``): ports, axes, motion limits, geometry.

A rig is described by the devices it has and by its kinematic topology. Every moving part is a
*joint* with a name the kinematics knows (``camera``, ``turntable``, ``tilt``...), driven by one
device axis: a GRBL axis letter on the gantry controller, or a DYNAMIXEL servo id on the servo bus.
Each joint carries its limits and its motion parameters (speed, acceleration, settle time), which
the drivers enforce and the acquisition planner uses for its time model.

Units: GRBL axes in the controller's units (mm of arc length for the camera rail, degrees for a
stage whose GRBL steps/mm are set so that 1 "mm" is 1 degree); servo joints in degrees; speeds per
second. Angles in degrees throughout the file.

A port is a device path (``/dev/ttyUSB0``) or ``"sim"``: :func:`sim.emulators.start_emulators`
then starts an emulator on a pseudo-terminal and returns the slave path to use instead.

Load with :func:`load_rig_config`; errors name the file, the field and what was expected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, PrivateAttr, model_validator

from btfrig.core.config import (
    Azimuth,
    Elevation,
    Name,
    StrictModel,
    read_config,
    validate_config,
)
from btfrig.rig.chain import FORMAT, ChainSpec, DynamixelJoint, GrblJoint, light_addresses
from btfrig.rig.device_config import (  # noqa: F401 - the device sections, re-exported
    FIRMATA_BOARDS,
    SHUTDOWN_BITS,
    PYLON_BAYER_FORMATS,
    CameraConfig,
    CameraTrigger,
    FirmataBoard,
    GantryBase,
    GantryConfig,
    GrblAxis,
    JointPosition,
    JointSpec,
    LightControllerConfig,
    PylonCameraConfig,
    ServoBusBase,
    ServoBusConfig,
    ServoSpec,
    pixel_format_bits,
    pixel_format_pattern,
)
from btfrig.rig.dome_config import DomeConfig

TOPOLOGY_JOINTS: dict[str, tuple[str, ...]] = {
    # camera on a curved rail (gantry), sample on a turntable, light arcs (optionally rotating)
    "gantry-turntable-arcs": ("camera", "turntable"),
    # Bonn03-like: camera on a half-circle rail, fixed lamp, sample yaw / tilt / spin
    "bonn03": ("camera", "yaw", "tilt", "spin"),
    # Yale03-like: fixed camera, sample pan / tilt head, light on a two-axis arm
    "yale03": ("pan", "tilt", "arm_azimuth", "arm_elevation"),
    # Bonn05-like dome: fixed cameras and flashes, nothing moves (rig.dome)
    "dome": (),
}

#: Joints that are rotations about a full circle (multi-turn capable): equivalent targets differ by 360.
PERIODIC_JOINTS = {"turntable", "yaw", "spin", "pan", "arm_azimuth"}


class LightArc(StrictModel):
    """An arc (or arm) of LEDs. ``index`` is the arc number on the light controller.

    The LED ``k`` of the arc sits at elevation ``elevations_deg[k]`` (from the rig's vertical)
    and at rig azimuth ``azimuth_deg`` plus, when the arc is rotated by a servo, that ``joint``.
    """

    index: int = Field(ge=0, le=15)
    elevations_deg: list[Elevation] = Field(min_length=1, max_length=1000)
    azimuth_deg: Azimuth = 0.0
    joint: Name | None = None

    @model_validator(mode="after")
    def _check(self):
        for e in self.elevations_deg:
            if not 0.0 <= e <= 90.0:
                raise ValueError(f"arc {self.index}: LED elevation {e} outside [0, 90]")
        return self



class KinematicsConfig(StrictModel):
    """Topology and geometry. Angles in degrees."""

    topology: Literal["gantry-turntable-arcs", "bonn03", "yale03", "dome"]
    rail_radius_mm: float | None = Field(default=None, gt=0, le=10_000, description="camera rail radius (arc length / angle)")
    light_theta_deg: Elevation = Field(default=45.0, description="bonn03: fixed lamp elevation in the rig frame")
    light_phi_deg: Azimuth = Field(default=0.0, description="bonn03: fixed lamp azimuth in the rig frame")
    max_view_theta_deg: float = Field(default=80.0, gt=0, le=90)
    max_light_theta_deg: float = Field(default=85.0, gt=0, le=90)
    light_tolerance_deg: float = Field(default=2.0, gt=0, le=45, description="max error of a discrete LED direction")
    view_tolerance_deg: float = Field(default=0.05, gt=0, le=10)
    min_separation_deg: float = Field(default=5.0, ge=0, le=90, description="camera and lamp closer than this occlude")
    arcs: list[LightArc] = Field(default_factory=list, max_length=16,
                                 description="light arcs (every topology but the dome)")
    dome: DomeConfig | None = Field(default=None, description="dome: its cameras and flashes (rig.dome_config)")


class TopologyRig(StrictModel):
    """A rig file in the topology form (``[kinematics] topology = ...``, before chains): read and
    converted to a chain (:func:`chain_from_topology`). ``gantry`` / ``servos`` may be absent when
    the topology needs no joint on them."""

    name: Name
    kinematics: KinematicsConfig
    gantry: GantryConfig | None = None
    servos: ServoBusConfig | None = None
    light_controller: LightControllerConfig
    camera: CameraConfig = CameraConfig()

    @model_validator(mode="after")
    def _joints(self):
        joints: dict[str, str] = {}
        for where, specs in (("gantry.axes", self.gantry.axes if self.gantry else []),
                             ("servos.servos", self.servos.servos if self.servos else [])):
            for s in specs:
                if s.joint in joints:
                    raise ValueError(f"{where}: joint {s.joint!r} is already driven by {joints[s.joint]}")
                joints[s.joint] = where
        if self.kinematics.topology == "dome":
            if self.kinematics.dome is None:
                raise ValueError("topology 'dome' needs a [kinematics.dome] section (cameras and flashes)")
            if self.kinematics.arcs:
                raise ValueError("kinematics.arcs: a dome's lights are its flashes ([kinematics.dome] flashes)")
        else:
            if self.kinematics.dome is not None:
                raise ValueError(f"kinematics.dome is only for topology 'dome', not {self.kinematics.topology!r}")
            if not self.kinematics.arcs:
                raise ValueError("kinematics.arcs: at least one light arc is needed")
        needed = list(TOPOLOGY_JOINTS[self.kinematics.topology])
        for arc in self.kinematics.arcs:
            if arc.joint is not None:
                if self.kinematics.topology != "gantry-turntable-arcs":
                    raise ValueError(f"kinematics.arcs: arc {arc.index} has a joint, but only "
                                     "gantry-turntable-arcs has rotating arcs")
                needed.append(arc.joint)
        missing = [j for j in needed if j not in joints]
        if missing:
            raise ValueError(f"topology {self.kinematics.topology!r} needs joints {needed}; "
                             f"not driven by any device: {missing}")
        extra = [j for j in joints if j not in needed]
        if extra:
            raise ValueError(f"joints {extra} are not used by topology {self.kinematics.topology!r}")
        idx = [a.index for a in self.kinematics.arcs]
        if len(set(idx)) != len(idx):
            raise ValueError(f"kinematics.arcs: arc indices repeat: {idx}")
        if self.kinematics.topology in ("gantry-turntable-arcs", "bonn03") and self.kinematics.rail_radius_mm is None:
            raise ValueError("kinematics.rail_radius_mm is required for a camera rail")
        return self

    def joints(self) -> dict[str, JointSpec]:
        """Every joint's spec by name: the gantry's axes, then the servos."""
        out: dict[str, JointSpec] = {}
        for s in (self.gantry.axes if self.gantry else []):
            out[s.joint] = s
        for s in (self.servos.servos if self.servos else []):
            out[s.joint] = s
        return out


class RigConfig(StrictModel):
    """A whole rig: its chain (:class:`rig.chain.ChainSpec`, the one description of its geometry,
    joints, cameras and lights) and the device sections the drivers take, derived from the chain's
    drivers and joints (:func:`device_sections`). Built by :func:`load_rig_config` /
    :func:`rig_config_from_dict` from a file in the chain form, the topology form or a dump of a
    RigConfig (whose device sections must then be the chain's)."""

    name: Name
    chain: ChainSpec
    gantry: GantryConfig | None = None
    servos: ServoBusConfig | None = None
    light_controller: LightControllerConfig
    camera: CameraConfig = CameraConfig()

    #: set once the device sections were checked against the chain (a RigConfig handed back to
    #: pydantic, as a manifest's field validator does, is not checked again)
    _checked: bool = PrivateAttr(False)

    @model_validator(mode="after")
    def _sections(self):
        if self._checked:
            return self
        if self.name != self.chain.name:
            raise ValueError(f"name {self.name!r} differs from the chain's name {self.chain.name!r}")
        derived = device_sections(self.chain)
        for key in ("gantry", "servos", "light_controller", "camera"):
            if getattr(self, key) != derived[key]:
                raise ValueError(f"{key}: differs from what the chain's drivers and joints give (the device sections "
                                 "of a rig are derived from its chain: edit chain.drivers / chain.joints)")
        cam = self.camera.pylon
        if cam is not None and self.chain.camera_arrays:
            n = sum(len(a.directions.resolve()) for a in self.chain.camera_arrays)
            if cam.serials is not None and len(cam.serials) != n:
                raise ValueError(f"camera.pylon.serials: {len(cam.serials)} serials for the dome's {n} cameras "
                                 "(one per camera, in the dome's camera order)")
            if cam.serials is None and not cam.emulated:
                raise ValueError("camera.pylon: a dome's cameras are given by serials = [...] (one per camera), "
                                 "or serial = \"sim\" (emulated)")
            if cam.trigger.source != "software":
                raise ValueError("camera.pylon.trigger: the dome's cameras are triggered by software, together, "
                                 "while the flash is lit")
        elif cam is not None and cam.serials is not None:
            raise ValueError("camera.pylon.serials: only for a dome (a rig with a camera array); one camera has "
                             "serial")
        if cam is not None and cam.trigger.fired_by == "gantry.coolant" and self.gantry is None:
            raise ValueError("camera.pylon.trigger.fired_by = \"gantry.coolant\": this rig has no [gantry] "
                             "(GRBL) whose coolant pin could drive the camera's trigger line")
        self._checked = True
        return self

    @classmethod
    def from_chain(cls, spec: ChainSpec) -> "RigConfig":
        return cls(name=spec.name, chain=spec, **device_sections(spec))

    def joints(self) -> dict[str, JointSpec]:
        """Every driven joint's spec by name (GRBL axes and servos alike; not the manual joints)."""
        out: dict[str, JointSpec] = {}
        for s in (self.gantry.axes if self.gantry else []):
            out[s.joint] = s
        for s in (self.servos.servos if self.servos else []):
            out[s.joint] = s
        return out

    def joint_device(self, joint: str) -> str:
        """``"gantry"`` or ``"servos"``."""
        if self.gantry and any(a.joint == joint for a in self.gantry.axes):
            return "gantry"
        if self.servos and any(s.joint == joint for s in self.servos.servos):
            return "servos"
        raise KeyError(joint)

    @property
    def is_array(self) -> bool:
        """Whether the rig captures with a camera array (a dome: one light, many views per shot)."""
        return bool(self.chain.camera_arrays)

    @property
    def limits(self):
        return self.chain.limits

    def with_ports(self, ports: dict[str, str]) -> "RigConfig":
        """A copy whose devices use ``ports`` (section name ``gantry`` / ``servos`` /
        ``light_controller`` -> device path), in the chain's drivers and the sections alike."""
        kinds = {"gantry": "grbl", "servos": "dynamixel", "light_controller": "lights"}
        drivers = dict(self.chain.drivers)
        for section, path in ports.items():
            found = self.chain.driver_of(kinds[section])
            if found is None:
                raise KeyError(section)
            name, d = found
            drivers[name] = d.model_copy(update={"port": path})
        return RigConfig.from_chain(self.chain.model_copy(update={"drivers": drivers}))


def device_sections(spec: ChainSpec) -> dict:
    """The device sections (``gantry``, ``servos``, ``light_controller``, ``camera``) of a chain:
    its GRBL driver with the joints it drives as axes, its DYNAMIXEL driver with its servos, its
    light controller and its camera backend. Raises ValueError naming the joint or the driver."""
    from pydantic import ValidationError

    def build(model_, what_: str, **kw):
        try:
            return model_(**kw)
        except ValidationError as exc:
            from btfrig.core.config import format_validation_error

            raise ValueError(f"{what_}: " + "; ".join(format_validation_error(exc))) from None

    def _motion_of(j) -> dict:
        """A motorised joint's fields every driver's axis takes (its name, range, speed,
        acceleration, settling, home and, when given, tolerance)."""
        tol = {} if j.tolerance is None else {"tolerance": j.tolerance}
        return dict(joint=j.name, min=j.range[0], max=j.range[1], max_velocity=j.speed, acceleration=j.accel,
                    settle_s=j.settle_s, home=j.home, **tol)

    out: dict = {"gantry": None, "servos": None, "camera": CameraConfig()}
    grbl = spec.driver_of("grbl")
    if grbl is not None:
        name, d = grbl
        axes = []
        for j in spec.joints:
            if j.driver != name:
                continue
            extra = j.grbl.model_dump() if j.grbl is not None else {}
            axes.append(build(GrblAxis, f"joint {j.name!r} (GRBL axis {j.channel})", letter=j.channel,
                              units=j.unit, **_motion_of(j), **extra))
        if not axes:
            raise ValueError(f"drivers.{name}: no joint names this GRBL driver")
        base = d.model_dump(exclude={"kind"})
        out["gantry"] = build(GantryConfig, f"drivers.{name} with its joints", **base, axes=axes)
    dxl = spec.driver_of("dynamixel")
    if dxl is not None:
        name, d = dxl
        servos = []
        for j in spec.joints:
            if j.driver != name:
                continue
            extra = j.dynamixel.model_dump() if j.dynamixel is not None else {}
            servos.append(build(ServoSpec, f"joint {j.name!r} (DYNAMIXEL id {j.channel})", id=j.channel,
                                **_motion_of(j), **extra))
        if not servos:
            raise ValueError(f"drivers.{name}: no joint names this DYNAMIXEL driver")
        out["servos"] = build(ServoBusConfig, f"drivers.{name} with its joints", **d.model_dump(exclude={"kind"}),
                              servos=servos)
    lights = spec.driver_of("lights")
    name, d = lights
    lc = build(LightControllerConfig, f"drivers.{name}", **d.model_dump(exclude={"kind"}))
    if lc.pins is not None:
        per_arc: dict[int, int] = {}
        for (arc, idx), _ in light_addresses(spec):
            per_arc[arc] = max(per_arc.get(arc, 0), idx + 1)
        for arc, n in sorted(per_arc.items()):
            have = len(lc.pins[arc]) if arc < len(lc.pins) else 0
            if have != n:
                raise ValueError(f"drivers.{name}.pins[{arc}]: controller arc {arc} has {n} LEDs, {have} pins given")
    out["light_controller"] = lc
    cam = spec.driver_of("camera")
    if cam is not None:
        out["camera"] = build(CameraConfig, f"drivers.{cam[0]}", **cam[1].model_dump(exclude={"kind"}))
    return out


def chain_from_topology(topo: TopologyRig) -> ChainSpec:
    """The chain of a rig file in the topology form, exactly its model (docs/rig.md):

    ``gantry-turntable-arcs``: the camera on a rail (``R(y)`` in mm of arc, the camera at the rail
    radius, aimed at the centre), the sample on a turntable (``R(z)``), the light arcs fixed or on
    their own ``R(z)`` joint, distant LEDs at their elevations; ``bonn03``: the rail, a fixed lamp,
    the sample on ``Rz(yaw) Ry(tilt) Rz(spin)``; ``yale03``: a fixed camera on the z axis, the
    sample on ``Ry(tilt) Rz(pan)``, the lamp on ``Rz(arm_azimuth) Ry(arm_elevation)``; ``dome``: a
    camera array and a flash dome. Joints in the file's order (gantry axes, then servos)."""
    k = topo.kinematics
    t = k.topology
    arc_joints = {a.joint for a in k.arcs if a.joint}
    specs = topo.joints()
    devices = {}
    if topo.gantry is not None:
        devices.update({a.joint: ("gantry", a) for a in topo.gantry.axes})
    if topo.servos is not None:
        devices.update({s.joint: ("servos", s) for s in topo.servos.servos})
    place = {
        "camera": ("revolute", "world", "rail", (0.0, 1.0, 0.0)),
        "turntable": ("revolute", "world", "turntable", (0.0, 0.0, 1.0)),
        "yaw": ("revolute", "world", "yaw", (0.0, 0.0, 1.0)),
        "tilt": ("revolute", "yaw" if t == "bonn03" else "world", "tilt", (0.0, 1.0, 0.0)),
        "spin": ("revolute", "tilt", "spin", (0.0, 0.0, 1.0)),
        "pan": ("revolute", "tilt", "pan", (0.0, 0.0, 1.0)),
        "arm_azimuth": ("revolute", "world", "arm_azimuth", (0.0, 0.0, 1.0)),
        "arm_elevation": ("revolute", "arm_azimuth", "arm", (0.0, 1.0, 0.0)),
    }
    joints = []
    for name in specs:
        kind, spec = devices[name]
        typ, parent, child, axis = place.get(name, ("revolute", "world", f"{name}_frame", (0.0, 0.0, 1.0)))
        j = {"name": name, "type": typ, "parent": parent, "child": child, "axis": axis,
             "range": (spec.min, spec.max), "speed": spec.max_velocity, "accel": spec.acceleration,
             "settle_s": spec.settle_s, "tolerance": spec.tolerance, "home": spec.home,
             "periodic": name in PERIODIC_JOINTS or name in arc_joints, "driver": kind}
        if kind == "gantry":
            j.update(channel=spec.letter, units=spec.units)
            extra = {"home_switch": spec.home_switch, "invert_direction": spec.invert_direction,
                     "limit_switches": spec.limit_switches}
            if extra != GrblJoint().model_dump():
                j["grbl"] = extra
            if name == "camera":
                j["arc_radius_mm"] = k.rail_radius_mm
        else:
            j["channel"] = spec.id
            extra = {"model_number": spec.model_number, "move_timeout_margin_s": spec.move_timeout_margin_s,
                     "return_delay_us": spec.return_delay_us, "reverse": spec.reverse, "shutdown": list(spec.shutdown)}
            if extra != DynamixelJoint().model_dump():
                j["dynamixel"] = extra
        joints.append(j)
    drivers: dict = {"lights": {"kind": "lights", **topo.light_controller.model_dump()},
                     "camera": {"kind": "camera", **topo.camera.model_dump()}}
    if topo.gantry is not None:
        drivers["gantry"] = {"kind": "grbl", **topo.gantry.model_dump(exclude={"axes"})}
    if topo.servos is not None:
        drivers["servos"] = {"kind": "dynamixel", **topo.servos.model_dump(exclude={"servos"})}
    d: dict = {"format": FORMAT, "name": topo.name, "drivers": drivers, "joints": joints, "frames": [],
               "limits": {"max_view_theta_deg": k.max_view_theta_deg, "max_light_theta_deg": k.max_light_theta_deg,
                          "view_tolerance_deg": k.view_tolerance_deg, "light_tolerance_deg": k.light_tolerance_deg,
                          "min_separation_deg": k.min_separation_deg}}
    rail = {"name": "camera", "frame": "rail", "origin": {"xyz": (0.0, 0.0, k.rail_radius_mm or 1.0),
                                                           "rpy": (180.0, 0.0, 90.0)}}
    if t == "gantry-turntable-arcs":
        d["frames"].append({"name": "sample", "parent": "turntable"})
        d["cameras"] = [rail]
        d["led_arcs"] = [{"name": f"arc{a.index}", "frame": f"{a.joint}_frame" if a.joint else "world",
                          "azimuth_deg": a.azimuth_deg, "elevations_deg": list(a.elevations_deg),
                          "controller_arc": a.index} for a in k.arcs]
    elif t == "bonn03":
        d["frames"].append({"name": "sample", "parent": "spin"})
        d["cameras"] = [rail]
        d["lights"] = [{"name": "lamp", "frame": "world", "direction_deg": (k.light_theta_deg, k.light_phi_deg),
                        "controller": (k.arcs[0].index, 0)}]
    elif t == "yale03":
        d["frames"].append({"name": "sample", "parent": "pan"})
        d["cameras"] = [{"name": "camera", "frame": "world", "origin": {"xyz": (0.0, 0.0, 1000.0),
                                                                         "rpy": (180.0, 0.0, 90.0)}}]
        d["lights"] = [{"name": "lamp", "frame": "arm", "direction_deg": (0.0, 0.0),
                        "controller": (k.arcs[0].index, 0)}]
    else:
        dome = k.dome
        d["frames"].append({"name": "sample", "parent": "world"})

        def dirs(x):
            return ({"sampling": "list", "directions_deg": [list(p) for p in x.directions_deg]}
                    if x.sampling == "list" else {"sampling": x.sampling})

        d["camera_arrays"] = [{"name": "cameras", "frame": "world", "directions": dirs(dome.cameras)}]
        d["led_domes"] = [{"name": "flashes", "frame": "world", "directions": dirs(dome.flashes)}]
        d["capture"] = {"flash_recycle_s": dome.flash_recycle_s, "exposure_change_s": dome.exposure_change_s,
                        "max_group_flashes": dome.max_group_flashes}
        d["limits"].update(view_tolerance_deg=dome.view_tolerance_deg, light_tolerance_deg=dome.light_tolerance_deg)
    d["sample"] = {"frame": "sample"}
    return validate_config(d, ChainSpec, f"{topo.name} (converted to a chain)")


def is_array_config(data: dict) -> bool:
    """Whether a rig config mapping (a manifest's ``rig.config``: a dump of a :class:`RigConfig`,
    a chain, or the topology form) is a dome's (a camera array, nothing moving)."""
    if not isinstance(data, dict):
        return False
    chain = data.get("chain", data if "format" in data else None)
    if isinstance(chain, dict):
        return bool(chain.get("camera_arrays")) and not chain.get("joints")
    return (data.get("kinematics") or {}).get("topology") == "dome"


def simulated_camera_problem(cfg: RigConfig) -> str | None:
    """Why this rig cannot have a simulated camera, or None.

    A ``"sim"`` camera renders the pose of the *emulated* devices (the positions the emulators
    reached, the LEDs they lit), so it needs every device of the rig on a ``"sim"`` port: with
    joints or lights on real ports it would render a rig that is not there.
    """
    cam = (cfg.chain.driver_of("camera") or ("camera", None))[0]
    if cfg.camera.backend == "pylon" and cfg.camera.pylon.emulated:
        what = f"[drivers.{cam}.pylon] serial = \"sim\" (an emulated camera fed with rendered frames)"
    elif cfg.camera.backend != "sim":
        return None
    else:
        what = f"[drivers.{cam}] backend = \"sim\""
    real = [f"drivers.{name}.port = {d.port!r}" for name, d in cfg.chain.drivers.items()
            if d.kind != "camera" and d.port != "sim"]
    if not real:
        return None
    return (what + " renders the emulated devices' pose, but " + ", ".join(real)
            + (" is a real port" if len(real) == 1 else " are real ports")
            + ": a simulated camera cannot see real joints or lights. Use a real camera "
            f"([drivers.{cam}] backend = \"gphoto2\") or set every port to \"sim\"")


def load_rig_config(path: Path | str) -> RigConfig:
    """Read and validate a rig TOML file (the chain form, or the topology form, converted); raise
    :class:`btfrig.core.config.ConfigError` on any problem, naming the file and the field."""
    path = Path(path)
    data = read_config(path)
    if isinstance(data, dict) and "urdf" in data and data.get("format") == FORMAT:
        from btfrig.rig.urdf import chain_with_urdf

        data = chain_with_urdf(data, path)
    return rig_config_from_dict(data, path)


def rig_config_from_dict(data: dict, path: Path | str = "<rig config>") -> RigConfig:
    """Validate an already-parsed mapping: a chain (``format = "btfrig-chain/1"``), a rig file
    in the topology form (``[kinematics] topology``), or a dump of a :class:`RigConfig`."""
    from btfrig.core.config import ConfigError

    if isinstance(data, dict) and "format" in data:
        spec = validate_config(data, ChainSpec, path)
    elif isinstance(data, dict) and "kinematics" in data:
        spec = chain_from_topology(validate_config(data, TopologyRig, path))
    else:
        return validate_config(data, RigConfig, path)
    try:
        return RigConfig.from_chain(spec)
    except ValueError as exc:
        # the device sections the chain's drivers and joints give (errors name the joint)
        msg = str(exc)
        if hasattr(exc, "errors"):
            from btfrig.core.config import format_validation_error

            msg = "; ".join(format_validation_error(exc))
        raise ConfigError(path, [msg]) from None


def _rig_of_any_form(data):
    # validated in JSON mode (a TOML or JSON array for a tuple field), whatever the form
    from btfrig.core.config import ConfigError

    if not isinstance(data, dict):
        return data
    try:
        return rig_config_from_dict(data, "rig.config")
    except ConfigError as exc:
        raise ValueError(str(exc)) from None


#: A manifest's ``rig.config``: a dump of a :class:`RigConfig`, or a rig in the chain or the
#: topology form (the manifests written before chains): read as the RigConfig it describes.
AnyFormRigConfig = Annotated[RigConfig, BeforeValidator(_rig_of_any_form)]
