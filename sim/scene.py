"""Scene files for the simulated rig: the sample, its fiducial board, the camera, the sensor,
the lights and the effects to simulate (TOML, validated on load).

Units: millimetres for lengths, degrees for angles, seconds for time. The sample frame is the
rig's: z = surface normal, x = the sample's reference edge, azimuth counter-clockwise from +x.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_serializer, model_validator

from btfrig.core.board import FiducialBoard
from btfrig.core.config import Azimuth, Elevation, Millimetres, Name, PathText, Seed, StrictModel, Unit, load_config

#: A feature size or pitch of a procedural pattern (mm).
FeatureMm = Annotated[float, Field(gt=0, le=1000.0)]
#: A lens polynomial coefficient (distortion, vignetting).
LensCoefficient = Annotated[float, Field(ge=-100.0, le=100.0)]
#: A pixel coordinate or size on the sensor.
SensorPx = Annotated[int, Field(ge=0, le=8192)]
from btfrig.core.targets import CharucoTarget, FlatFieldTarget, GlossyTarget, MirrorBallTarget, WhiteTarget

EFFECTS = (
    "masking", "shadows", "specular", "interreflection", "lens_distortion", "vignetting",
    "light_falloff", "sensor_noise", "saturation", "positioning_error", "vibration_blur",
    "led_drift", "sample_slip",
)
Effect = Literal[
    "masking", "shadows", "specular", "interreflection", "lens_distortion", "vignetting",
    "light_falloff", "sensor_noise", "saturation", "positioning_error", "vibration_blur",
    "led_drift", "sample_slip",
]


class Patch(StrictModel):
    """A rectangle of the sample (sample-frame mm, origin at the sample centre) painted with a
    constant value over whatever the texture draws there (e.g. a black region)."""

    rect_mm: tuple[Millimetres, Millimetres, Millimetres, Millimetres]     # x0, y0, x1, y1
    value: tuple[Unit, Unit, Unit] = (0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _rect(self):
        x0, y0, x1, y1 = self.rect_mm
        if not (x1 > x0 and y1 > y0):
            raise ValueError("rect_mm must be (x0, y0, x1, y1) with x1 > x0 and y1 > y0")
        if any(not (0.0 <= c <= 1.0) for c in self.value):
            raise ValueError("each component of value must be in [0, 1]")
        return self


class Texture(StrictModel):
    """A spatially varying reflectance map over the sample (procedural and seeded, or an image).

    ``kind = "constant"`` is ``base`` everywhere. ``kind = "blobs"`` mixes ``base`` and ``alt``
    with a smooth random field of feature size ``scale_mm`` (seeded). ``kind = "stripes"``
    alternates them with period ``scale_mm`` along x (a woven-like pattern with ``cross`` set).
    ``kind = "wood"``: growth rings of period ``scale_mm`` (distorted by a seeded smooth field)
    mixing ``base`` (early wood) and ``alt`` (late wood). ``kind = "image"`` reads ``image``
    (8/16-bit PNG or TIFF, sRGB-encoded unless ``image_linear``), stretched over the sample.
    ``patches`` are painted on top.
    """

    kind: Literal["constant", "blobs", "stripes", "checker", "wood", "image"] = "constant"
    base: tuple[Unit, Unit, Unit] = (0.5, 0.5, 0.5)
    alt: tuple[Unit, Unit, Unit] = (0.2, 0.2, 0.2)
    scale_mm: FeatureMm = 4.0
    cross: bool = False
    image: PathText | None = None
    image_linear: bool = False
    patches: list[Patch] = Field([], max_length=256)

    @field_validator("base", "alt")
    @classmethod
    def _in_unit(cls, v):
        if any(not (0.0 <= c <= 1.0) for c in v):
            raise ValueError("each component must be in [0, 1]")
        return v

    @model_validator(mode="after")
    def _image(self):
        if self.kind == "image" and not self.image:
            raise ValueError("kind = 'image' needs an image path")
        return self


class ScalarMap(StrictModel):
    """A spatially varying scalar (specular albedo, roughness): the patterns of :class:`Texture`
    with scalar ``base`` and ``alt``."""

    kind: Literal["constant", "blobs", "stripes", "checker", "wood", "image"] = "constant"
    base: float = Field(0.5, ge=0.0, le=1.0)
    alt: float = Field(0.2, ge=0.0, le=1.0)
    scale_mm: FeatureMm = 4.0
    cross: bool = False
    image: PathText | None = None
    image_linear: bool = True
    patches: list[Patch] = Field([], max_length=256)

    def as_texture(self) -> Texture:
        p = [Patch(rect_mm=q.rect_mm, value=q.value) for q in self.patches]
        return Texture(kind=self.kind, base=(self.base,) * 3, alt=(self.alt,) * 3, scale_mm=self.scale_mm,
                       cross=self.cross, image=self.image, image_linear=self.image_linear, patches=p)


class HeightField(StrictModel):
    """The sample's relief above the board plane (z, mm), sampled every ``pitch_mm``.

    ``kind = "flat"``: z = 0. ``kind = "procedural"``: ``pattern = "noise"`` (smooth seeded
    random relief of feature size ``scale_mm``), ``"weave"`` (a plain weave of threads of pitch
    ``scale_mm``, plus ``noise`` of the amplitude as fibre roughness) or ``"ridges"``
    (cosine grooves of period ``scale_mm`` along x). ``kind = "image"``: grey levels of
    ``image`` (black 0, white ``amplitude_mm``). The relief spans [0, ``amplitude_mm``] and is
    tapered to 0 over ``border_mm`` at the sample's edge so the sample meets the board."""

    kind: Literal["flat", "procedural", "image"] = "flat"
    pattern: Literal["noise", "weave", "ridges"] = "noise"
    amplitude_mm: float = Field(0.5, ge=0.0, le=20.0)
    scale_mm: FeatureMm = 2.0
    noise: float = Field(0.0, ge=0.0, le=1.0)
    image: PathText | None = None
    pitch_mm: float = Field(0.1, gt=0.005, le=5.0)
    border_mm: float = Field(1.0, ge=0.0, le=1000.0)

    @model_validator(mode="after")
    def _image(self):
        if self.kind == "image" and not self.image:
            raise ValueError("kind = 'image' needs an image path")
        return self


class Material(StrictModel):
    """Reflectance of the sample: Lambertian diffuse albedo plus a normalised Blinn-Phong lobe
    (``specular`` is the lobe's albedo, ``roughness`` maps to the exponent n = 2 / r^2 - 2).
    Either may be a number or a :class:`ScalarMap`. ``anisotropy`` in [0, 1) stretches the lobe
    (Ashikhmin-Shirley exponents n_u = n, n_v from roughness r / (1 - anisotropy)) with the
    smooth direction along ``anisotropy_angle_deg`` from the sample's x axis (brushed metal,
    wood grain).

    ``btf``: a measured material instead, a btf.zarr (a path relative to the scene file): the
    sample's radiance at every point is that BTF at the point's texel and local view and light
    directions (sim/measured.py); the other fields are then not used and must be left out."""

    btf: PathText | None = None

    diffuse: Texture = Texture()
    specular: Unit | ScalarMap = Field(0.0)
    roughness: Annotated[float, Field(gt=0.0, le=1.0)] | ScalarMap = Field(0.3)
    anisotropy: float = Field(0.0, ge=0.0, lt=1.0)
    anisotropy_angle_deg: Azimuth = 0.0

    @field_validator("specular")
    @classmethod
    def _spec(cls, v):
        if isinstance(v, float | int) and not (0.0 <= v <= 1.0):
            raise ValueError("specular must be in [0, 1]")
        return v

    @field_validator("roughness")
    @classmethod
    def _rough(cls, v):
        if isinstance(v, float | int) and not (0.0 < v <= 1.0):
            raise ValueError("roughness must be in (0, 1]")
        if isinstance(v, ScalarMap) and min(v.base, v.alt) <= 0.0:
            raise ValueError("roughness map values must be in (0, 1]")
        return v

    @model_validator(mode="after")
    def _measured_alone(self):
        if self.btf is not None:
            given = sorted(self.model_fields_set - {"btf"})
            if given:
                raise ValueError(f"a measured material (btf) takes no other field ({', '.join(given)} given): the BTF "
                                 "is the whole reflectance")
        return self

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # a measured material is its btf alone: the other fields' defaults are not written, so
        # that the dump validates again (a study's worker, a manifest read back)
        doc = handler(self)
        return {"btf": doc["btf"]} if self.btf is not None and isinstance(doc, dict) else doc

    def has_specular(self) -> bool:
        if self.btf is not None:
            return False
        s = self.specular
        return (s > 0) if isinstance(s, float | int) else (max(s.base, s.alt) > 0 or s.kind == "image")


class Sample(StrictModel):
    size_mm: tuple[FeatureMm, FeatureMm] = (40.0, 40.0)
    material: Material = Material()
    height: HeightField = HeightField()

    @field_validator("size_mm")
    @classmethod
    def _positive(cls, v):
        if min(v) <= 0:
            raise ValueError("sample size must be positive")
        return v

    @model_validator(mode="after")
    def _measured_flat(self):
        if self.material.btf is not None and self.height.kind != "flat":
            raise ValueError("a measured material (material.btf) needs height.kind = 'flat': its relief, masking and "
                             "shadows are in its images")
        return self


class Intrinsics(StrictModel):
    fx: float = Field(gt=0, le=1e6)
    fy: float = Field(gt=0, le=1e6)
    cx: float = Field(ge=-1e5, le=1e5)
    cy: float = Field(ge=-1e5, le=1e5)


class CameraSpec(StrictModel):
    """The camera: a sensor of ``resolution`` pixels behind a lens (pinhole intrinsics plus, with
    the ``lens_distortion`` effect, OpenCV distortion), always aimed at the sample centre from
    ``distance_mm``.

    ``resolution``, ``intrinsics`` / ``focal_px`` and ``distortion`` describe the full sensor.
    The image the camera delivers is its readout: the sensor region ``roi`` (x0, y0, width,
    height in sensor pixels; default the whole sensor) binned ``binning`` x ``binning`` (sensor
    pixels averaged), as machine-vision cameras do in hardware; :attr:`image_size` and :meth:`K`
    describe that image (the distortion coefficients act on normalised coordinates and do not
    change). Vignetting is a property of the lens on the full sensor."""

    resolution: tuple[SensorPx, SensorPx] = (480, 480)   # sensor width, height (pixels)
    intrinsics: Intrinsics | None = None      # default: fx = fy = focal_px, centre of the frame
    focal_px: float = Field(1400.0, gt=0, le=1e6)
    distance_mm: float = Field(300.0, gt=0, le=10_000.0)
    distortion_model: Literal["opencv"] = "opencv"
    # OpenCV (k1, k2, p1, p2[, k3[, k4, k5, k6]]) with lens_distortion
    distortion: tuple[LensCoefficient, ...] = Field((), max_length=8)
    vignetting_cos4: bool = True              # natural cos^4 falloff with vignetting
    # 1 + a1 r^2 + a2 r^4 + ... (r: sensor half-diagonal = 1)
    vignetting_poly: tuple[LensCoefficient, ...] = Field((), max_length=8)
    binning: int = Field(1, ge=1, le=8)       # readout: b x b sensor pixels per image pixel
    # readout region on the sensor: x0, y0, width, height
    roi: tuple[SensorPx, SensorPx, SensorPx, SensorPx] | None = None

    @field_validator("distortion")
    @classmethod
    def _dist(cls, v):
        if len(v) not in (0, 4, 5, 8):
            raise ValueError("distortion must have 0, 4 (k1, k2, p1, p2), 5 (k1, k2, p1, p2, k3) or 8 "
                             "(k1, k2, p1, p2, k3, k4, k5, k6) coefficients")
        return v

    @field_validator("resolution")
    @classmethod
    def _res(cls, v):
        if min(v) < 32 or max(v) > 8192:
            raise ValueError("resolution must be between 32 and 8192 pixels per side")
        return v

    @model_validator(mode="after")
    def _readout(self):
        W, H = self.resolution
        x0, y0, w, h = self.roi if self.roi is not None else (0, 0, W, H)
        if self.roi is not None and (x0 < 0 or y0 < 0 or w <= 0 or h <= 0 or x0 + w > W or y0 + h > H):
            raise ValueError(f"roi {self.roi} does not lie on the {W} x {H} sensor")
        b = self.binning
        if w % b or h % b:
            raise ValueError(f"the readout region ({w} x {h}) is not a multiple of the binning ({b})")
        if min(w // b, h // b) < 32:
            raise ValueError(f"the delivered image ({w // b} x {h // b}) must be at least 32 pixels per side")
        return self

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the delivered image: the readout region over the binning."""
        W, H = self.resolution
        _, _, w, h = self.roi if self.roi is not None else (0, 0, W, H)
        return (w // self.binning, h // self.binning)

    def K_sensor(self):
        """Pinhole intrinsics of the full sensor."""
        import numpy as np
        if self.intrinsics is not None:
            i = self.intrinsics
            return np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
        w, h = self.resolution
        return np.array([[self.focal_px, 0, (w - 1) / 2], [0, self.focal_px, (h - 1) / 2], [0, 0, 1.0]])

    def K(self):
        """Pinhole intrinsics of the delivered image (pixel centres at integers): the sensor's,
        shifted to the readout region and scaled by the binning."""
        Ks = self.K_sensor()
        if self.binning == 1 and self.roi is None:
            return Ks
        x0, y0 = (self.roi[0], self.roi[1]) if self.roi is not None else (0, 0)
        b = self.binning
        K = Ks.copy()
        K[0, 0] /= b
        K[1, 1] /= b
        K[0, 2] = (Ks[0, 2] - x0 + 0.5) / b - 0.5
        K[1, 2] = (Ks[1, 2] - y0 + 0.5) / b - 0.5
        return K


class SensorSpec(StrictModel):
    """Bayer sensor. ``dn_per_radiance_s`` converts scene radiance x exposure into raw DN
    above black; ``full_well_e`` and ``read_noise_e`` set the noise (with ``sensor_noise``)."""

    bayer: Literal["RGGB", "BGGR", "GRBG", "GBRG"] = "RGGB"
    black_level: int = Field(256, ge=0, le=65535)
    white_level: int = Field(16383, gt=0, le=65535)
    full_well_e: float = Field(20000.0, gt=0, le=1e7)
    read_noise_e: float = Field(3.0, ge=0, le=1e4)
    dn_per_radiance_s: float = Field(60000.0, gt=0, le=1e12)
    gain: float = Field(1.0, gt=0, le=1000.0)            # analogue gain (ISO): DN per DN at gain 1

    @model_validator(mode="after")
    def _levels(self):
        if self.white_level <= self.black_level:
            raise ValueError("white_level must be above black_level")
        return self


#: An LED's mounting error (degrees): small, as a hand-built arc has them.
MountingDeg = Annotated[float, Field(ge=-10.0, le=10.0)]


class LedMounting(StrictModel):
    """The LEDs of arc ``arc`` as built: LED ``i`` sits ``elevation_deg[i]`` higher and
    ``azimuth_deg[i]`` further round (degrees, in the rig frame) than the rig config says
    (missing entries: 0). The rig's kinematics does not know it; a light calibration must find it."""

    arc: int = Field(ge=0, le=255)
    elevation_deg: tuple[MountingDeg, ...] = Field((), max_length=256)
    azimuth_deg: tuple[MountingDeg, ...] = Field((), max_length=256)


class LightSpec(StrictModel):
    """The rig's LEDs as seen by the sample: radiance scale and (with ``light_falloff``)
    distance and cone. Directions come from the rig's kinematics (the schedule and the rig
    config), off by ``mounting`` (the LEDs as built); the scene only says what one LED is like.
    ``cone_half_angle_deg`` is the angle off the LED's axis (aimed at the sample centre) where
    its intensity has halved."""

    intensity: float = Field(1.0, gt=0, le=1e6)
    distance_mm: float = Field(500.0, gt=0, le=10_000.0)
    cone_half_angle_deg: float = Field(30.0, gt=0, le=90)
    mounting: list[LedMounting] = Field([], max_length=64)

    @field_validator("mounting")
    @classmethod
    def _arcs_once(cls, v):
        if len({m.arc for m in v}) != len(v):
            raise ValueError("mounting lists an arc twice")
        return v

    def mounting_offset(self, arc: int, index: int) -> tuple[float, float]:
        """(elevation, azimuth) offset in degrees of LED ``index`` on arc ``arc`` as built."""
        for m in self.mounting:
            if m.arc == arc:
                e = m.elevation_deg[index] if index < len(m.elevation_deg) else 0.0
                a = m.azimuth_deg[index] if index < len(m.azimuth_deg) else 0.0
                return float(e), float(a)
        return 0.0, 0.0


class PositioningSpec(StrictModel):
    """With ``positioning_error``: every axis lands off its target by a normal error of this
    standard deviation (angular joints in degrees, linear ones in mm), drawn from the scene
    seed and the target (the same target lands at the same wrong place)."""

    sigma_deg: float = Field(0.1, ge=0, le=10.0)
    sigma_mm: float = Field(0.2, ge=0, le=100.0)


class RigErrors(StrictModel):
    """Fixed errors of the simulated device rig's geometry: the simulated camera renders with them,
    the rig's software knows only its nominal config. They are corrections of the chain's geometry
    parameters by name, ``chain`` (:mod:`btfrig.rig.chain_geometry`: a joint's zero and axis tip,
    its origin's offsets, a fixed frame's or the camera's mounting, an LED arc's azimuth), e.g.
    ``{"tilt.zero" = 0.5, "spin.tip_x_deg" = 0.4}``: the simulator poses the rig from the chain
    with them, whatever its topology.

    The named fields are a gantry-turntable-arcs rig's errors in its own terms, translated into
    its chain's parameters in one place (:meth:`btfrig.rig.kinematics.RigGeometry.chain_values`):
    ``rail_radius_mm`` is added to the config's radius (the camera's angle is ``X / R``),
    ``camera_zero_mm`` to the camera rail's position (its homing switch sits off the rail's
    zenith), ``turntable_zero_deg`` to the turntable's angle; the turntable's axis is tipped by
    ``tilt_x_deg`` about the rig x axis (across the rail's plane) and ``tilt_y_deg`` about y
    (within it); every light arc's azimuth is off by ``arc_azimuth_deg``. On a chain of another
    shape they do not apply (no error). The truth (``truth/captures.jsonl``) records the
    directions these give. Only the device rig's simulated camera (joints through the emulators)
    has them; the in-process rig has no joints to be off."""

    rail_radius_mm: float = Field(0.0, ge=-1000.0, le=1000.0)
    camera_zero_mm: float = Field(0.0, ge=-1000.0, le=1000.0)
    turntable_zero_deg: float = Field(0.0, ge=-180.0, le=180.0)
    tilt_x_deg: float = Field(0.0, ge=-10.0, le=10.0)
    tilt_y_deg: float = Field(0.0, ge=-10.0, le=10.0)
    arc_azimuth_deg: float = Field(0.0, ge=-180.0, le=180.0)
    chain: dict[Annotated[str, Field(max_length=200)], Annotated[float, Field(ge=-100.0, le=100.0)]] = Field(
        default_factory=dict, max_length=256,
        description="errors of any chain's geometry parameters (btfrig.rig.chain_geometry: '<joint>.zero', "
                    "'<joint>.tip_x_deg', '<joint>.z_mm', '<frame>.rx_deg', 'camera:<name>.z_mm', "
                    "'arc:<name>.azimuth_deg', ...)")

    @model_validator(mode="after")
    def _one_form(self):
        named = ("rail_radius_mm", "camera_zero_mm", "turntable_zero_deg", "tilt_x_deg", "tilt_y_deg", "arc_azimuth_deg")
        if self.chain and any(getattr(self, n) for n in named):
            raise ValueError("rig_errors: give the chain's parameters (rig_errors.chain) or the gantry-turntable-arcs "
                             f"errors ({', '.join(named)}), not both")
        return self

    def chain_values(self, rig_cfg) -> dict[str, float]:
        """The errors as values of ``rig_cfg``'s chain geometry parameters: ``chain``, or the named
        fields translated (:meth:`~btfrig.rig.kinematics.RigGeometry.chain_values`; empty on a
        chain they do not describe)."""
        if self.chain:
            return dict(self.chain)
        from btfrig.core.errors import InputError
        from btfrig.rig.kinematics import RigGeometry

        joints = {j.name: j for j in rig_cfg.chain.joints}
        rail = joints.get("camera")
        R = None if rail is None or rail.arc_radius_mm is None else rail.arc_radius_mm + self.rail_radius_mm
        g = RigGeometry(R if self.rail_radius_mm else None, self.camera_zero_mm, self.turntable_zero_deg,
                        self.tilt_x_deg, self.tilt_y_deg,
                        {a.controller_arc: self.arc_azimuth_deg for a in rig_cfg.chain.led_arcs}
                        if self.arc_azimuth_deg else {})
        if g.nominal:
            return {}
        try:
            return g.chain_values(rig_cfg.chain)
        except InputError:
            return {}

    def geometry(self, rig_cfg):
        """The rig as built: the :class:`~btfrig.rig.chain_geometry.ChainGeometry` of
        :meth:`chain_values` (its names checked against the rig's chain: an unknown one is an
        InputError naming it); None when there are none."""
        from btfrig.rig.chain_geometry import ChainGeometry

        g = ChainGeometry(self.chain_values(rig_cfg))
        g.check(rig_cfg.chain)
        return None if g.nominal else g


class VibrationSpec(StrictModel):
    """With ``vibration_blur``: after a move the camera rings as a damped oscillation of
    ``amplitude_px`` at ``frequency_hz`` along image direction ``direction_deg``, decaying to 1 %
    at ``settle_s``; an exposure that starts before then integrates the motion (blur).
    ``capture_delay_s`` is the time from the end of a move to the exposure on the in-process
    simulated rig (on emulated devices the real emulated time is used)."""

    amplitude_px: float = Field(3.0, ge=0, le=1000.0)
    frequency_hz: float = Field(12.0, gt=0, le=10_000.0)
    direction_deg: Azimuth = 90.0
    settle_s: float = Field(0.3, gt=0, le=60.0)
    capture_delay_s: float = Field(0.02, ge=0, le=60.0)


class LedDriftSpec(StrictModel):
    """With ``led_drift``: every LED's output changes with time and with its temperature, as
    ``(1 + per_hour * t / 3600 h) * (1 + per_degC * (T - 25 C))``, ``t`` the rig seconds since the
    light controller was powered on (the emulators started), ``T`` its arc's temperature (the
    light controller emulator's thermal model: sim/emulators/lights.py). A white LED's flux falls
    as its junction warms, typically by 0.1-0.3 % per degree C (the relative-flux-versus-junction-
    temperature curves of LED datasheets, e.g. Cree XLamp XP-G3: about 90 % at 85 C); a lamp that
    is still warming up, or an aging one, drifts with time. Only the device rig's simulated camera
    has it (its LEDs are the light emulator's)."""

    per_hour: float = Field(-0.02, ge=-0.9, le=0.9)
    per_degC: float = Field(-0.002, ge=-0.05, le=0.05)


class SampleSlipSpec(StrictModel):
    """With ``sample_slip``: the sample (its texture, its material maps, its relief's normals; not
    the fiducial board) slips on its holder by ``mm`` along ``direction_deg`` (sample frame) at
    ``at_s`` rig seconds after the rig was powered on (the emulators started), over ``ramp_s``
    (0: at once). The rasterised relief of ``masking`` and ``shadows`` does not move. Only the
    device rig's simulated camera has it (the time is the emulators')."""

    mm: float = Field(0.5, ge=0, le=50.0)
    direction_deg: Azimuth = 0.0
    at_s: float = Field(600.0, ge=0, le=1e7)
    ramp_s: float = Field(0.0, ge=0, le=1e7)


#: How far off the sample centre a target placed by hand may rest (mm).
PlacementMm = Annotated[float, Field(ge=-20.0, le=20.0)]


class TargetPlacement(StrictModel):
    """Where a calibration target placed by hand comes to rest (sample frame, mm): the simulator
    puts it there, the calibration measures it (a mirror ball's centre, ``mirror_ball_mm``, off
    the sample centre it is meant for)."""

    mirror_ball_mm: tuple[PlacementMm, PlacementMm] = (0.0, 0.0)


class Scene(StrictModel):
    name: Name
    seed: Seed = 0
    sample: Sample = Sample()
    board: FiducialBoard = FiducialBoard()
    camera: CameraSpec = CameraSpec()
    sensor: SensorSpec = SensorSpec()
    lights: LightSpec = LightSpec()
    positioning: PositioningSpec = PositioningSpec()
    rig_errors: RigErrors = RigErrors()
    vibration: VibrationSpec = VibrationSpec()
    drift: LedDriftSpec = LedDriftSpec()
    slip: SampleSlipSpec = SampleSlipSpec()
    effects: list[Effect] = Field(["specular", "sensor_noise", "saturation"], max_length=len(EFFECTS))
    # (view theta, view phi, light theta, light phi) in degrees: the directions ``btfrig sim``
    # renders for a preview or a cost measurement.
    preview: list[tuple[Elevation, Azimuth, Elevation, Azimuth]] = Field([(30.0, 0.0, 30.0, 180.0)], max_length=100)
    # A calibration target in the sample's place (see btfrig.core.targets and :meth:`for_target`).
    target: CharucoTarget | WhiteTarget | GlossyTarget | MirrorBallTarget | FlatFieldTarget | None = Field(
        None, discriminator="kind")
    placement: TargetPlacement = TargetPlacement()
    attended: bool = Field(True, description="a simulated person is at the rig and does what a prompt asks (places "
                                             "the target, sets a manual joint); false: a night nobody watches, "
                                             "every prompt waits for a person (docs/operations.md)")

    @model_validator(mode="after")
    def _geometry(self):
        sx, sy = self.sample.size_mm
        b = self.board
        inner = b.ring_mm - b.tag_size_mm * 1.5
        if max(sx, sy) > inner:
            raise ValueError(f"sample ({sx} x {sy} mm) overlaps the tag ring "
                             f"(inner clearance {inner:.1f} mm for ring {b.ring_mm} mm and tags {b.tag_size_mm} mm)")
        if b.ring_mm + b.tag_size_mm * 1.5 > b.size_mm:
            raise ValueError(f"tag ring ({b.ring_mm} mm) does not fit on the board ({b.size_mm} mm)")
        if len(set(self.effects)) != len(self.effects):
            raise ValueError("effects lists an effect twice")
        if any(self.camera.distortion) and "lens_distortion" not in self.effects:
            # the scan's camera model would claim a distortion the images do not have
            raise ValueError("camera.distortion is set but effects does not list 'lens_distortion' "
                             "(list it, or remove the coefficients)")
        return self

    def has(self, effect: str) -> bool:
        return effect in self.effects

    @property
    def geometric(self) -> bool:
        """True when the scene needs the rasterising (pyrender) path."""
        return self.has("masking") or self.has("shadows")

    def with_effects(self, effects) -> "Scene":
        return self.model_copy(update={"effects": list(effects)})

    def for_target(self, target) -> "Scene":
        """This rig's scene with a calibration target in the sample's place: the same camera,
        lens, sensor, lights and rig effects; the sample is flat (so ``masking``, ``shadows`` and
        ``interreflection``, which act on a relief, have nothing to do and are dropped).
        A ChArUco board replaces the fiducial board and the sample; a white or glossy tile
        replaces the sample's material inside the fiducial board; a mirror ball rests on a matte
        plate there, where ``placement`` puts it; a flat-field panel fills the view with a uniform
        radiance."""
        sample = self.sample.model_copy(update={"height": HeightField()})
        if isinstance(target, WhiteTarget):
            a = target.albedo
            sample = sample.model_copy(update={"material": Material(diffuse=Texture(base=(a, a, a)), specular=0.0)})
        elif isinstance(target, MirrorBallTarget):
            # the plate the ball rests on is matte; the material's lobe is the ball's (only the ball
            # carries the specular mask: sim/render.py)
            a = target.albedo
            target = target.model_copy(update={"centre_mm": tuple(self.placement.mirror_ball_mm)})
            sample = sample.model_copy(update={"material": Material(
                diffuse=Texture(base=(a, a, a)), specular=target.specular, roughness=target.roughness)})
        elif isinstance(target, GlossyTarget):
            a = target.albedo
            sample = sample.model_copy(update={"material": Material(
                diffuse=Texture(base=(a, a, a)), specular=target.specular, roughness=target.roughness)})
        else:
            sample = sample.model_copy(update={"material": Material(diffuse=Texture(base=(0.5, 0.5, 0.5)))})
        effects = [e for e in self.effects if e not in ("masking", "shadows", "interreflection", "sample_slip")]
        if isinstance(target, GlossyTarget | MirrorBallTarget) and "specular" not in effects:
            effects.append("specular")
        return self.model_copy(update={"sample": sample, "target": target, "effects": effects,
                                       "name": f"{self.name} [{target.kind} target]"})


#: Peak bytes of one render per image pixel and per supersample (tracemalloc, analytic path with
#: specular, vignetting and lens distortion: about 600 B per pixel at supersample 2, plus a
#: fixed ~50 MB of sample maps; tests/sim/test_scene_memory.py keeps the estimate an upper bound).
RENDER_BYTES_PER_SAMPLE = 200
RENDER_FIXED_BYTES = 80_000_000


def render_memory_bytes(scene: Scene, supersample: int = 2) -> int:
    """Upper estimate of the memory one render of ``scene`` takes (the camera's delivered image
    times the supersampling), so a config that would exhaust memory is refused before it runs."""
    w, h = scene.camera.image_size
    return RENDER_FIXED_BYTES + RENDER_BYTES_PER_SAMPLE * supersample * supersample * w * h


def _resolve_images(data, base: Path):
    """Relative ``image`` paths in a scene file are relative to the file."""
    if isinstance(data, dict):
        out = {}
        for k, v in data.items():
            if k in ("image", "btf") and isinstance(v, str) and not Path(v).is_absolute():
                out[k] = str((base / v).resolve())
            else:
                out[k] = _resolve_images(v, base)
        return out
    if isinstance(data, list):
        return [_resolve_images(v, base) for v in data]
    return data


def load_scene(path: Path | str) -> Scene:
    import tomllib

    from btfrig.core.config import ConfigError, validate_config

    path = Path(path)
    scene = load_config(path, Scene)   # every syntax and schema error, with file and field
    raw = tomllib.loads(path.read_text(encoding="utf-8"))
    scene = validate_config(_resolve_images(raw, path.parent), Scene, path)
    missing = [f"{where}: image file {img} does not exist"
               for where, img in _image_fields(scene) if not Path(img).is_file()]
    btf = scene.sample.material.btf
    if btf is not None and not (Path(btf) / "zarr.json").is_file():
        missing.append(f"sample.material.btf: {btf} is not a btf.zarr (no zarr.json in it)")
    if missing:
        raise ConfigError(path, missing)
    return scene


def _image_fields(scene: Scene):
    m = scene.sample.material
    cands = [("sample.material.diffuse.image", m.diffuse.image), ("sample.height.image", scene.sample.height.image)]
    for name in ("specular", "roughness"):
        v = getattr(m, name)
        if isinstance(v, ScalarMap):
            cands.append((f"sample.material.{name}.image", v.image))
    return [(w, i) for w, i in cands if i]
