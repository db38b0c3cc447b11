"""The simulated camera of an emulated rig: it renders what the camera would see with the rig's
*actual* (emulated) axis positions and LEDs, then exposes the simulated sensor and writes a DNG.

The camera never hears of directions: it reads the GRBL, DYNAMIXEL and light-controller
emulators' state (what the drivers really did over their ptys), applies the rig's forward
kinematics, and renders. A driver bug that moves the wrong axis shows up in the images.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.base import Direction, RawFrame
from rig.camera import decode_raw
from sim.dng import dng_bytes, write_atomic
from sim.render import AlbedoMaps, camera_pose_from_axes, shade, view_geometry
from sim.rig import capture_seed
from sim.scene import Scene
from sim.sensor import expose

# The camera's image x axis in the rig frame: horizontal, perpendicular to the camera rail's plane.
RIG_CAMERA_X = np.array([0.0, 1.0, 0.0])


class SimCamera:
    """``capture(exposure_s, path) -> RawFrame`` for an :class:`sim.emulators.EmulatedRig`."""

    def __init__(self, scene: Scene, emulated, kinematics, supersample: int = 2):
        self.scene = scene
        self.emulated = emulated
        self.kin = kinematics
        self.supersample = supersample
        self.maps = AlbedoMaps(scene)
        self._geom_key = None
        self._geom = None
        self._rad_key = None
        self._radiance = None
        self.captures = 0

    def state(self) -> tuple[Direction, list[tuple[Direction, float]], tuple]:
        """(true view, [(true light, level) for each lit LED], cache key) from the emulators."""
        from rig.kinematics import Led

        joints = self.emulated.joint_positions()
        Rt = self.kin.sample_rotation(joints).T
        cdir = Rt @ self.kin.camera_rig(joints)
        xax = Rt @ RIG_CAMERA_X
        lights = []
        for (arc, idx), level in sorted(self.emulated.lit().items()):
            if level > 0:
                lights.append((Direction.from_unit(Rt @ self.kin.light_rig(joints, Led(arc, idx))), float(level)))
        geom_key = tuple(np.round(np.r_[cdir, xax], 9))
        return Direction.from_unit(cdir), lights, geom_key

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        view, lights, geom_key = self.state()
        if geom_key != self._geom_key:
            joints_dir = np.array(geom_key[:3])
            pose = camera_pose_from_axes(joints_dir, np.array(geom_key[3:]), self.scene.camera.distance_mm)
            self._geom = view_geometry(self.scene, self.maps, pose, self.supersample)
            self._geom_key = geom_key
            self._rad_key = None
        rad_key = (geom_key, tuple((round(l.theta_deg, 7), round(l.phi_deg, 7), lv) for l, lv in lights))
        if rad_key != self._rad_key:
            w, h = self.scene.camera.resolution
            rad = np.zeros((h, w, 3), np.float32)
            for light, level in lights:
                if light.theta_deg < 90.0:
                    rad += shade(self.scene, self._geom, light, level)
            self._radiance, self._rad_key = rad, rad_key
        first = lights[0][0] if lights else None
        rounded = Direction(round(view.theta_deg, 6), round(view.phi_deg, 6))
        lr = Direction(round(first.theta_deg, 6), round(first.phi_deg, 6)) if first else None
        mosaic = expose(self.scene, self._radiance, exposure_s, capture_seed(self.scene.seed, rounded, lr, exposure_s))
        s = self.scene.sensor
        write_atomic(Path(path), dng_bytes(mosaic, s.bayer, s.black_level, s.white_level, exposure_s))
        self.captures += 1
        frame = decode_raw(path, exposure_s)
        frame.meta.update({"true_view": [view.theta_deg, view.phi_deg],
                           "true_lights": [[l.theta_deg, l.phi_deg, lv] for l, lv in lights]})
        return frame
