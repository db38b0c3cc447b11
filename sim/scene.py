"""Scene files for the simulated rig: the sample, its fiducial board, the camera, the sensor,
the lights and the effects to simulate (TOML, validated on load).

Units: millimetres for lengths, degrees for angles, seconds for time. The sample frame is the
rig's: z = surface normal, x = the sample's reference edge, azimuth counter-clockwise from +x.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from btfrig.config import StrictModel, load_config
from rectify.board import FiducialBoard

EFFECTS = (
    "masking", "shadows", "specular", "interreflection", "lens_distortion", "vignetting",
    "light_falloff", "sensor_noise", "saturation", "positioning_error", "vibration_blur",
)
Effect = Literal[
    "masking", "shadows", "specular", "interreflection", "lens_distortion", "vignetting",
    "light_falloff", "sensor_noise", "saturation", "positioning_error", "vibration_blur",
]


class Texture(StrictModel):
    """A procedural spatially varying reflectance map over the sample.

    ``kind = "constant"`` is ``base`` everywhere. ``kind = "blobs"`` mixes ``base`` and ``alt``
    with a smooth random field of feature size ``scale_mm`` (seeded). ``kind = "stripes"``
    alternates them with period ``scale_mm`` along x (a woven-like pattern with ``cross`` set).
    """

    kind: Literal["constant", "blobs", "stripes", "checker"] = "constant"
    base: tuple[float, float, float] = (0.5, 0.5, 0.5)
    alt: tuple[float, float, float] = (0.2, 0.2, 0.2)
    scale_mm: float = Field(4.0, gt=0)
    cross: bool = False

    @field_validator("base", "alt")
    @classmethod
    def _in_unit(cls, v):
        if any(not (0.0 <= c <= 1.0) for c in v):
            raise ValueError("each component must be in [0, 1]")
        return v


class Material(StrictModel):
    """Reflectance of the sample: Lambertian diffuse albedo plus a normalised Blinn-Phong lobe
    (``specular`` is the lobe's albedo, ``roughness`` maps to the exponent n = 2 / r^2 - 2)."""

    diffuse: Texture = Texture()
    specular: float = Field(0.0, ge=0.0, le=1.0)
    roughness: float = Field(0.3, gt=0.0, le=1.0)


class Sample(StrictModel):
    size_mm: tuple[float, float] = (40.0, 40.0)
    material: Material = Material()

    @field_validator("size_mm")
    @classmethod
    def _positive(cls, v):
        if min(v) <= 0:
            raise ValueError("sample size must be positive")
        return v


class Intrinsics(StrictModel):
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class CameraSpec(StrictModel):
    """Pinhole camera (plus lens distortion when the ``lens_distortion`` effect is on), always
    aimed at the sample centre from ``distance_mm``."""

    resolution: tuple[int, int] = (480, 480)   # width, height
    intrinsics: Intrinsics | None = None      # default: fx = fy = focal_px, centre of the frame
    focal_px: float = Field(1400.0, gt=0)
    distance_mm: float = Field(300.0, gt=0)
    distortion: tuple[float, ...] = ()        # OpenCV (k1, k2, p1, p2[, k3])

    @field_validator("resolution")
    @classmethod
    def _res(cls, v):
        if min(v) < 32 or max(v) > 8192:
            raise ValueError("resolution must be between 32 and 8192 pixels per side")
        return v

    def K(self):
        import numpy as np
        if self.intrinsics is not None:
            i = self.intrinsics
            return np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
        w, h = self.resolution
        return np.array([[self.focal_px, 0, (w - 1) / 2], [0, self.focal_px, (h - 1) / 2], [0, 0, 1.0]])


class SensorSpec(StrictModel):
    """Bayer sensor. ``dn_per_radiance_s`` converts scene radiance x exposure into raw DN
    above black; ``full_well_e`` and ``read_noise_e`` set the noise (with ``sensor_noise``)."""

    bayer: Literal["RGGB", "BGGR", "GRBG", "GBRG"] = "RGGB"
    black_level: int = Field(256, ge=0)
    white_level: int = Field(16383, gt=0, le=65535)
    full_well_e: float = Field(20000.0, gt=0)
    read_noise_e: float = Field(3.0, ge=0)
    dn_per_radiance_s: float = Field(60000.0, gt=0)

    @model_validator(mode="after")
    def _levels(self):
        if self.white_level <= self.black_level:
            raise ValueError("white_level must be above black_level")
        return self


class LightSpec(StrictModel):
    """The rig's LEDs as seen by the sample: radiance scale and (with ``light_falloff``)
    distance and cone."""

    intensity: float = Field(1.0, gt=0)
    distance_mm: float = Field(500.0, gt=0)
    cone_half_angle_deg: float = Field(30.0, gt=0, le=90)


class Scene(StrictModel):
    name: str
    seed: int = 0
    sample: Sample = Sample()
    board: FiducialBoard = FiducialBoard()
    camera: CameraSpec = CameraSpec()
    sensor: SensorSpec = SensorSpec()
    lights: LightSpec = LightSpec()
    effects: list[Effect] = ["specular", "sensor_noise", "saturation"]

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
        return self

    def has(self, effect: str) -> bool:
        return effect in self.effects


def load_scene(path: Path | str) -> Scene:
    return load_config(path, Scene)
