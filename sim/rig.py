"""An in-process simulated rig: a :class:`rig.base.RigBackend` that renders the scene for the
requested directions and writes DNG frames from the simulated sensor.

This backend positions the virtual camera and light exactly at the requested directions; it is
the minimal rig behind ``btfrig demo``. The device-level simulation (GRBL, DYNAMIXEL and the light
controller emulated on pseudo-terminals, driven by the real drivers) replaces the positioning part
without changing the camera side.
"""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import numpy as np

from rig.base import Direction, RawFrame
from rig.camera import decode_raw
from sim.dng import dng_bytes, write_atomic
from sim.render import AlbedoMaps, CameraPose, ViewGeometry, camera_pose, shade, view_geometry
from sim.scene import Scene
from sim.sensor import expose


def capture_seed(seed: int, view: Direction, light: Direction | None, exposure_s: float) -> np.random.Generator:
    """A Generator determined by the scene seed and the capture's nominal state (not by call order),
    so a resumed scan draws the same noise as an uninterrupted one."""
    lt = (light.theta_deg, light.phi_deg) if light else (-1.0, -1.0)
    key = struct.pack("<q5d", seed, view.theta_deg, view.phi_deg, lt[0], lt[1], exposure_s)
    words = np.frombuffer(hashlib.sha256(key).digest(), dtype=np.uint32)
    return np.random.default_rng(words)


class SimulatedRig:
    """Simulated rig (camera, turntable and lights reduced to their effect on the image)."""

    def __init__(self, scene: Scene, supersample: int = 2):
        self.scene = scene
        self.supersample = supersample
        self.maps: AlbedoMaps | None = None
        self._view: Direction | None = None
        self._geom: ViewGeometry | None = None
        self._light: Direction | None = None
        self._level = 0.0
        self._radiance: np.ndarray | None = None
        self.connected = False
        self.captures = 0

    # -- RigBackend -------------------------------------------------------------------------
    def connect(self) -> None:
        self.maps = AlbedoMaps(self.scene)
        self.connected = True

    def home(self) -> None:
        self._view = None
        self._geom = None

    def move_to(self, view: Direction, light: Direction) -> dict[str, float]:
        self._require()
        if self._view != view:
            self._view = view
            self._geom = view_geometry(self.scene, self.maps, self.pose(view), self.supersample)
            self._radiance = None
        self._target_light = light
        return {"view_theta_deg": view.theta_deg, "view_phi_deg": view.phi_deg,
                "light_theta_deg": light.theta_deg, "light_phi_deg": light.phi_deg}

    def light_on(self, light: Direction, level: float = 1.0) -> None:
        self._require()
        if (self._light, self._level) != (light, level):
            self._radiance = None
        self._light, self._level = light, level

    def lights_off(self) -> None:
        if self._light is not None:
            self._radiance = None
        self._light, self._level = None, 0.0

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        self._require()
        if self._geom is None:
            raise RuntimeError("simulated rig: capture before any move")
        if self._radiance is None:
            if self._light is None:
                h, w = self.scene.camera.resolution[::-1]
                self._radiance = np.zeros((h, w, 3), np.float32)
            else:
                self._radiance = shade(self.scene, self._geom, self._light, self._level)
        rng = capture_seed(self.scene.seed, self._view, self._light, exposure_s)
        mosaic = expose(self.scene, self._radiance, exposure_s, rng)
        s = self.scene.sensor
        write_atomic(Path(path), dng_bytes(mosaic, s.bayer, s.black_level, s.white_level, exposure_s))
        self.captures += 1
        return decode_raw(path, exposure_s)

    def make_safe(self) -> None:
        self.lights_off()

    def close(self) -> None:
        self.make_safe()
        self.connected = False

    # -- simulator extras -------------------------------------------------------------------
    def pose(self, view: Direction) -> CameraPose:
        return camera_pose(view, self.scene.camera.distance_mm)

    def current_radiance(self) -> np.ndarray | None:
        return self._radiance

    def _require(self) -> None:
        if not self.connected:
            raise RuntimeError("simulated rig: not connected")
