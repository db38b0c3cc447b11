"""An in-process simulated rig: a :class:`rig.base.RigBackend` that renders the scene for the
requested directions and writes DNG frames from the simulated sensor.

This backend positions the virtual camera and light at the requested directions (off by a seeded
error with ``positioning_error``; the true directions and camera pose of every capture are in the
frame's ``meta`` and in ``truth/captures.jsonl``); the device-level simulation (GRBL, DYNAMIXEL and the light controller
emulated on pseudo-terminals, driven by the real drivers, :mod:`sim.camera`) replaces the
positioning part without changing the camera side.

Stages of a capture, each run only when the scene lists its effect: geometry (analytic, or
pyrender for ``masking``/``shadows``) -> shading per light (``specular``, ``shadows``,
``interreflection``, ``light_falloff``) -> ``vignetting`` -> ``vibration_blur`` -> sensor
(``sensor_noise``, ``saturation``) -> DNG -> rawpy decode.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import time
from pathlib import Path

import numpy as np
from btfrig.rig.base import RawFrame, ReadyFrame
from btfrig.rig.camera import decode_raw
from btfrig.rig.dng import dng_bytes
from btfrig.sim.render import CameraPose, SceneRenderer, ViewGeometry, camera_pose
from btfrig.sim.scene import Scene
from btfrig.sim.sensor import expose

from btfrig.core.directions import Direction
from btfrig.core.errors import DeviceFault, InputError
from btfrig.core.io import write_bytes_atomic


def capture_seed(seed: int, view: Direction, light: Direction | None, exposure_s: float) -> np.random.Generator:
    """A Generator determined by the scene seed and the capture's nominal state (not by call order),
    so a resumed scan draws the same noise as an uninterrupted one."""
    lt = (light.theta_deg, light.phi_deg) if light else (-1.0, -1.0)
    key = struct.pack("<q5d", seed, view.theta_deg, view.phi_deg, lt[0], lt[1], exposure_s)
    words = np.frombuffer(hashlib.sha256(key).digest(), dtype=np.uint32)
    return np.random.default_rng(words)


def blur_if_unsettled(scene: Scene, radiance: np.ndarray, since_move_s: float | None, exposure_s: float
                      ) -> tuple[np.ndarray, bool]:
    """The ``vibration_blur`` stage: radiance integrated over the exposure while the camera rings
    after a move (``since_move_s``: time from the end of the move to the exposure)."""
    if not scene.has("vibration_blur") or since_move_s is None:
        return radiance, False
    from btfrig.sim.effects import apply_kernel, vibration_kernel

    k = vibration_kernel(scene.vibration, since_move_s, exposure_s)
    if k is None:
        return radiance, False
    return apply_kernel(radiance, k), True


def record_true_pose(path: Path, record: dict) -> None:
    """Append a capture's true state to ``<scan>/truth/captures.jsonl`` when ``path`` is a scan's
    ``raw/`` file (the simulator knows the truth; the rig's own records hold what it was told)."""
    path = Path(path)
    if path.parent.name != "raw":
        return
    tdir = path.parent.parent / "truth"
    tdir.mkdir(exist_ok=True)
    line = json.dumps({"file": path.name, **record}) + "\n"
    fd = os.open(tdir / "captures.jsonl", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


class SimulatedRig:
    """Simulated rig (camera, sample and lights reduced to their effect on the image: the requested
    directions themselves, no joints)."""

    def __init__(self, scene: Scene, supersample: int = 2):
        self.scene = scene
        self.supersample = supersample
        self.renderer: SceneRenderer | None = None
        self._view: Direction | None = None
        self._true_view: Direction | None = None
        self._geom: ViewGeometry | None = None
        self._light: Direction | None = None
        self._true_light: Direction | None = None
        self._level = 0.0
        self._radiance: np.ndarray | None = None
        self._rad_key: tuple | None = None     # what _radiance was rendered for (kept over lights off)
        self._target_light: Direction | None = None
        self._since_move: float | None = None
        self.connected = False
        self.captures = 0
        # wall seconds spent rendering (view geometry, radiance per light) and how often: what a
        # caller timing its captures needs to tell the rendering from the sensor and file work
        self.render_stats = {"geometry_s": 0.0, "geometries": 0, "radiance_s": 0.0, "radiances": 0}

    @property
    def maps(self):
        return self.renderer.maps if self.renderer else None

    def perform(self, prompt):
        """A prompt confirmed by the scene (:func:`btfrig.sim.operator.perform_in_scene`)."""
        from btfrig.sim.operator import perform_in_scene

        return perform_in_scene(self.scene, prompt)

    # -- RigBackend -------------------------------------------------------------------------
    def connect(self) -> None:
        if self.renderer is None:
            self.renderer = SceneRenderer(self.scene, self.supersample)
        self.connected = True

    def home(self) -> None:
        self._view = None
        self._geom = None

    def true_view(self, view: Direction) -> Direction:
        """Where the camera really is for a nominal ``view`` (``positioning_error``)."""
        if not self.scene.has("positioning_error"):
            return view
        from btfrig.sim.effects import perturb_direction

        return perturb_direction(self.scene, view, "view", (view.theta_deg, view.phi_deg))

    def true_light(self, view: Direction, light: Direction) -> Direction:
        if not self.scene.has("positioning_error"):
            return light
        from btfrig.sim.effects import perturb_direction

        return perturb_direction(self.scene, light, "light", (view.theta_deg, view.phi_deg,
                                                              light.theta_deg, light.phi_deg))

    def move_to(self, view: Direction, light: Direction) -> dict[str, float]:
        self._require()
        if self._view != view:
            self._view = view
            self._true_view = self.true_view(view)
            t0 = time.perf_counter()
            self._geom = self.renderer.geometry(self.pose(self._true_view))
            self.render_stats["geometry_s"] += time.perf_counter() - t0
            self.render_stats["geometries"] += 1
            self._radiance = None
            self._since_move = self.scene.vibration.capture_delay_s
        elif light != self._target_light:
            self._since_move = self.scene.vibration.capture_delay_s   # a light arc moved
        self._target_light = light
        return {"view_theta_deg": view.theta_deg, "view_phi_deg": view.phi_deg,
                "light_theta_deg": light.theta_deg, "light_phi_deg": light.phi_deg}

    def move_joints(self, targets: dict[str, float]) -> dict[str, float]:
        """The in-process rig's joints are the directions themselves (the keys :meth:`move_to`
        returns): ``view_theta_deg``, ``view_phi_deg``, ``light_theta_deg``, ``light_phi_deg``."""
        try:
            view = Direction(float(targets["view_theta_deg"]), float(targets["view_phi_deg"]))
            light = Direction(float(targets["light_theta_deg"]), float(targets["light_phi_deg"]))
        except KeyError as exc:
            raise InputError(f"simulated rig: joint target {exc} missing (has {sorted(targets)})") from None
        return self.move_to(view, light)

    def directions(self, source: object | None = None) -> tuple[Direction, Direction]:
        """(view, light) as commanded: the in-process rig reports no measured positions (the true,
        perturbed ones are what ``positioning_error`` hides from the stack)."""
        self._require()
        if self._view is None or self._target_light is None:
            raise DeviceFault("simulated rig: no move yet")
        return self._view, self._light if self._light is not None else self._target_light

    def light_on(self, light: Direction, level: float = 1.0) -> None:
        self._require()
        self._light, self._level = light, level
        if self._view is not None:
            self._true_light = self.true_light(self._view, light)

    def lights_off(self) -> None:
        self._light, self._level = None, 0.0

    def wait_after_move(self, seconds: float) -> None:
        """The rig time from the end of the last move to the next exposure is ``seconds`` plus
        ``vibration.capture_delay_s`` (instead of the delay alone): what a device rig waiting
        ``seconds`` to settle would give (``vibration_blur``). The in-process rig does not move or
        wait, so whoever drives it says how long the rig it stands for would have waited."""
        if not seconds >= 0:
            raise InputError(f"simulated rig: wait after a move must be >= 0 s, got {seconds!r}")
        self._since_move = float(seconds) + self.scene.vibration.capture_delay_s

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        self._require()
        if self._geom is None:
            raise DeviceFault("simulated rig: capture before any move")
        key = (id(self._geom), self._true_light if self._light is not None else None, self._level)
        if self._radiance is None or key != self._rad_key:
            # rendered once per pose and light (lights off and on again reuse it)
            lights = [] if self._light is None else [(self._true_light, self._level)]
            t0 = time.perf_counter()
            self._radiance, self._rad_key = self.renderer.radiance(self._geom, lights), key
            self.render_stats["radiance_s"] += time.perf_counter() - t0
            self.render_stats["radiances"] += 1
        # the in-process rig exposes vibration.capture_delay_s after a move, the exposures of a
        # bracket one after the other
        since = self._since_move
        radiance, blurred = blur_if_unsettled(self.scene, self._radiance, since, exposure_s)
        if since is not None:
            self._since_move = since + exposure_s
        rng = capture_seed(self.scene.seed, self._view, self._light, exposure_s)
        mosaic = expose(self.scene, radiance, exposure_s, rng)
        s = self.scene.sensor
        write_bytes_atomic(Path(path), dng_bytes(mosaic, s.bayer, s.black_level, s.white_level, exposure_s))
        self.captures += 1
        frame = decode_raw(path, exposure_s)
        tv = self._true_view
        tl = self._true_light if self._light is not None else None
        frame.meta.update({"true_view": [tv.theta_deg, tv.phi_deg],
                           "true_lights": [[tl.theta_deg, tl.phi_deg, self._level]] if tl else [],
                           "vibration_blur": blurred, "render_path": self.renderer.path})
        record_true_pose(path, {"view": [self._view.theta_deg, self._view.phi_deg],
                                "true_view": frame.meta["true_view"], "true_lights": frame.meta["true_lights"],
                                "pose": self.pose(tv).as_dict(), "vibration_blur": blurred})
        return frame

    def expose(self, exposure_s: float, path: Path) -> ReadyFrame:
        """The in-process rig renders at once (it has no camera buffer)."""
        return ReadyFrame(self.capture(exposure_s, path))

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
            raise DeviceFault("simulated rig: not connected")
