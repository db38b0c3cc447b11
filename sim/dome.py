"""The simulated cameras of a dome rig (:mod:`rig.dome`): every camera renders the sample from its
fixed direction, lit by whichever flashes the emulated light controller has on.

Like :class:`sim.camera.SimCamera`, the cameras never hear of directions: at each capture they ask
the light-controller emulator which LEDs the driver switched on (what really went over the pty),
map them to flashes with the dome's kinematics and render; a driver that lights the wrong flash
shows up in the images. Each frame is exposed by the simulated sensor (noise drawn from a
generator seeded by the scene seed and the capture's nominal state, so a resumed scan draws the
same noise) and written as a DNG, as for every simulated camera.

View geometry (rays, visible points, materials: the part of a render that does not depend on the
light) is cached per camera up to ``cache_mb``; beyond that it is recomputed per shot. The views
of a kaleidoscope are one real camera's (:attr:`rig.dome.DomeKinematics.physical`): its one image
holds every view in its region (:class:`sim.kaleidoscope.KaleidoscopeCamera`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from btfrig.rig.base import RawFrame
from btfrig.rig.camera import decode_raw
from btfrig.rig.dng import dng_bytes
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.rig import capture_seed
from btfrig.sim.scene import Scene
from btfrig.sim.sensor import expose

from btfrig.core.errors import DeviceFault
from btfrig.core.io import write_bytes_atomic


class SimDomeCameras:
    """The camera array of an emulated dome: ``capture(cameras, exposure_s, paths)``."""

    def __init__(self, scene: Scene, emulated, kinematics, supersample: int = 2, cache_mb: float = 512.0):
        self.scene = scene
        self.emulated = emulated
        self.kin = kinematics
        self.renderer = SceneRenderer(scene, supersample)
        w, h = scene.camera.image_size
        # rays, points, albedo, masks and view vectors at the supersampled resolution, float64
        per_view = w * h * supersample * supersample * 8 * 16
        self.cache_views = int(cache_mb * 2**20 // per_view)
        self._geom: dict[int, object] = {}
        self.exposure_s: float | None = None
        self.captures = 0
        # a kaleidoscope leaf's real camera (its first camera's index) renders the one image
        self._kaleido: dict[int, object] = {}
        self._kaleido_leaf: dict[int, str] = {}
        for c, (leaf, _) in enumerate(getattr(kinematics, "camera_leaf", [])):
            if leaf in getattr(kinematics, "kaleidoscopes", {}) and leaf not in self._kaleido_leaf.values():
                self._kaleido_leaf[c] = leaf

    def connect(self) -> str:
        w, h = self.scene.camera.image_size
        return f"{len(self.kin.cameras)} simulated cameras {w} x {h} px (scene {self.scene.name!r})"

    def set_exposure(self, exposure_s: float) -> None:
        self.exposure_s = float(exposure_s)

    def close(self) -> None:
        """Nothing to release."""

    def geometry(self, camera: int):
        g = self._geom.get(camera)
        if g is None:
            g = self.renderer.geometry(camera_pose(self.kin.cameras[camera], self.scene.camera.distance_mm))
            if len(self._geom) < self.cache_views:
                self._geom[camera] = g
        return g

    def kaleidoscope(self, camera: int):
        """The :class:`~btfrig.sim.kaleidoscope.KaleidoscopeCamera` of the real camera ``camera`` of a
        kaleidoscope leaf (made once, its sample maps this dome's)."""
        k = self._kaleido.get(camera)
        if k is None:
            from btfrig.sim.kaleidoscope import KaleidoscopeCamera

            k = self._kaleido[camera] = KaleidoscopeCamera(self.scene, self.kin.kaleidoscopes[self._kaleido_leaf[camera]],
                                                           self.renderer.supersample, maps=self.renderer.maps)
        return k

    def lit_flashes(self) -> list[tuple[int, float]]:
        """(flash index, level) of every LED the emulated controller has on."""
        from btfrig.rig.kinematics import Led

        return [(self.kin.flash_of_led(Led(arc, idx)), float(level))
                for (arc, idx), level in sorted(self.emulated.lit().items()) if level > 0]

    def mosaic(self, camera: int, exposure_s: float, lit: list[tuple[int, float]] | None = None
               ) -> tuple[np.ndarray, dict]:
        """The raw mosaic camera ``camera`` records at ``exposure_s`` under the flashes ``lit``
        ((flash, level); default: what the emulated controller has on now), and its truth."""
        lit = self.lit_flashes() if lit is None else lit
        lights = [(self.kin.flashes[f], level) for f, level in lit]
        nominal = self.kin.flashes[lit[0][0]] if lit else None
        if camera in self._kaleido_leaf:
            radiance = self.kaleidoscope(camera).radiance(lights)       # the one image of every view
        else:
            radiance = self.renderer.radiance(self.geometry(camera), lights)
        rng = capture_seed(self.scene.seed, self.kin.cameras[camera], nominal, exposure_s)
        mosaic = expose(self.scene, radiance, exposure_s, rng)
        self.captures += 1
        return mosaic, {"camera": camera,
                        "true_view": [self.kin.cameras[camera].theta_deg, self.kin.cameras[camera].phi_deg],
                        "true_lights": [[self.kin.flashes[f].theta_deg, self.kin.flashes[f].phi_deg, lv]
                                        for f, lv in lit]}

    def capture(self, cameras: list[int], exposure_s: float, paths: dict[int, Path]) -> dict[int, RawFrame]:
        if self.exposure_s is None or abs(self.exposure_s - exposure_s) > 1e-12:
            raise DeviceFault(f"simulated dome: cameras are set to {self.exposure_s} s, not {exposure_s} s")
        lit = self.lit_flashes()
        s = self.scene.sensor
        out = {}
        for c in cameras:
            mosaic, meta = self.mosaic(c, exposure_s, lit)
            write_bytes_atomic(Path(paths[c]), dng_bytes(mosaic, s.bayer, s.black_level, s.white_level, exposure_s))
            frame = decode_raw(paths[c], exposure_s)
            frame.meta.update(meta)
            out[c] = frame
        return out


class DomeCameraView:
    """One camera of a :class:`SimDomeCameras` as the renderer of an emulated pylon camera
    (:class:`sim.pylon.EmulatedPylonCamera`'s ``sim``): at each trigger, what that camera sees
    under the flashes the emulated controller has on."""

    readout_s = 0.0

    def __init__(self, dome: SimDomeCameras, camera: int):
        self.dome, self.camera = dome, camera

    def pending(self, exposure_s: float, path):
        return exposure_s

    def mosaic(self, exposure_s: float):
        mosaic, meta = self.dome.mosaic(self.camera, exposure_s)
        return mosaic, meta, None

    def _sleep(self, seconds: float) -> None:
        """The dome's shots keep their own time (rig.dome.DomeRig)."""
