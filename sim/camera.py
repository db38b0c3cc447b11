"""The simulated camera of an emulated rig: it renders what the camera would see with the rig's
*actual* (emulated) axis positions and LEDs, then exposes the simulated sensor and writes a DNG.

The camera never hears of directions: it reads the GRBL, DYNAMIXEL and light-controller
emulators' state (what the drivers really did over their ptys), applies the rig's forward
kinematics, and renders. A driver bug that moves the wrong axis shows up in the images.

With ``positioning_error`` the joints are taken to have landed off the reported positions by a
seeded error (:func:`sim.effects.perturb_joints`); the scene's ``rig_errors`` (corrections of the
chain's geometry parameters: a joint's zero, a tipped axis, a link's length, an arc's azimuth)
make the rig's true geometry differ from its config, which is all the rig's software knows; with ``vibration_blur`` an exposure that starts
less than ``vibration.settle_s`` after the last move ended is blurred. That interval is rig time:
the emulators compress motion and the drivers' settle waits by the time scale, but not the
software in between (polls, serial round trips), so the camera counts the wall time since the move
with the compressed settle waits at their full length (:class:`sim.emulators.base.CompressedWaits`,
``EmulatedRig.waits``): the settle time the rig config asks for is what decides the blur. The true
state of every capture (joints, camera pose, lit LEDs, blur) is in the frame's ``meta`` and, for a
scan, in ``truth/captures.jsonl``.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from btfrig.rig.base import RawFrame
from btfrig.rig.camera import decode_raw
from btfrig.rig.dng import dng_bytes
from btfrig.sim.render import CameraPose, SceneRenderer
from btfrig.sim.rig import blur_if_unsettled, capture_seed, record_true_pose
from btfrig.sim.scene import Scene
from btfrig.sim.sensor import expose

from btfrig.core.directions import Direction
from btfrig.core.io import write_bytes_atomic

# view geometries kept (a scan order comes back to a view after moving the light arc round)
GEOMETRY_CACHE = 3


def scene_camera_values(scene: Scene, kinematics) -> dict[str, float]:
    """The chain's camera moved along its optical axis to the scene's ``camera.distance_mm`` from
    the sample (at the joints' home readings), as corrections of the camera leaf's offsets
    (``camera:<name>.x_mm/y_mm/z_mm``, in its mounting frame): the scene's lens and sensor were
    chosen for that distance, and the joints' angles are unchanged by it (a rail's degrees per mm
    are the rail's). Empty when the chain already puts the camera there, and on a rig whose
    camera distance is a joint's reading (a prismatic scale axis, ``schedule_axis``: KTH-TIPS'
    slide), where the camera is where the chain puts it at that reading."""
    chain = kinematics.nominal
    if any(j.schedule_axis is not None and not j.revolute for j in chain.joints):
        return {}
    cam = chain.cameras[0]
    if cam.leaf != cam.name:          # a virtual camera (a mirror's image of a real one) moves with it
        return {}
    Q = kinematics._row(kinematics.home_joints())
    C, A = chain.camera_world(Q, np.array([0]))
    _, t = chain.sample_pose(Q)
    s = float(np.linalg.norm(t[0] - C[0])) - float(scene.camera.distance_mm)
    if abs(s) < 1e-9:
        return {}
    step = s * np.asarray(cam.R, float)[:, 2]          # along the lens, in the leaf's mounting frame
    return {f"camera:{cam.name}.{a}_mm": float(v) for a, v in zip("xyz", step) if abs(v) > 1e-12}


def truth_kinematics(scene: Scene, kinematics):
    """The rig as built for the simulated camera: ``kinematics``' chain with the scene's geometry
    errors (``rig_errors``) and its camera at the scene's distance (:func:`scene_camera_values`)."""
    from btfrig.rig.chain_geometry import ChainGeometry

    errors = scene.rig_errors.geometry(kinematics.cfg)  # (its names checked against the chain)
    values = dict(errors.values) if errors is not None else {}
    for k, v in scene_camera_values(scene, kinematics).items():
        values[k] = values.get(k, 0.0) + v
    if not any(values.values()):
        return kinematics
    return type(kinematics)(kinematics.cfg, ChainGeometry(values))


def pose_from_key(key: tuple) -> CameraPose:
    """The camera pose of a geometry key (centre, image x axis, optical axis in the sample frame)."""
    C = np.array(key[0:3], float)
    x, z = np.array(key[3:6], float), np.array(key[6:9], float)
    z = z / np.linalg.norm(z)
    x = x - np.dot(x, z) * z
    x = x / np.linalg.norm(x)
    return CameraPose(R=np.stack([x, np.cross(z, x), z]), C=C)


class SimCamera:
    """``capture(exposure_s, path) -> RawFrame`` for an :class:`sim.emulators.EmulatedRig`."""

    def __init__(self, scene: Scene, emulated, kinematics, supersample: int = 2, readout_s: float = 0.0,
                 transfer_s: float = 0.0, time_scale: float = 1.0):
        self.scene = scene
        # the camera's own time per frame (emulated seconds): sensor readout, transfer to the host
        self.readout_s, self.transfer_s, self.time_scale = float(readout_s), float(transfer_s), float(time_scale)
        self.emulated = emulated
        # the rig as built: the config's kinematics with the scene's fixed geometry errors, its
        # camera at the scene's distance (scene_camera_values)
        self.kin = truth_kinematics(scene, kinematics)
        self.supersample = supersample
        self.renderer = SceneRenderer(scene, supersample)
        self.maps = self.renderer.maps
        self._geoms: OrderedDict = OrderedDict()     # geometry key -> (ViewGeometry, pose), recent last
        self._geom_key = None
        self._geom = None
        self._rad_key = None
        self._radiance = None
        self._renders: ThreadPoolExecutor | None = None
        self.captures = 0
        #: (kind, wall start, wall end) of the camera's own time, ``time.monotonic()``: "expose" (the
        #: exposure and the readout), "transfer" (a frame off the camera). With the emulators' clock
        #: (``EmulatorClock.t0``, ``time_scale``) a test puts them on the rig's recorded timeline
        #: beside the moves the emulators logged, instead of timing the host
        self.timeline: deque[tuple[str, float, float]] = deque(maxlen=100_000)
        self.render_s = 0.0           # host seconds spent rendering (the simulator's cost, not a camera's)
        # the joints read in mm (a rail in mm of arc, a prismatic stage): positioning_error's sigma_mm
        self.linear_joints = {j.name for j in kinematics.nominal.joints if j.units == "mm"}

    def connect(self) -> str:
        """A simulated camera is always there (the Camera protocol)."""
        s = self.scene.camera
        return f"simulated camera {s.image_size[0]} x {s.image_size[1]} px (scene {self.scene.name!r})"

    def perform(self, prompt):
        """A prompt confirmed by the scene this camera renders (:func:`btfrig.sim.operator.perform_in_scene`)."""
        from btfrig.sim.operator import perform_in_scene

        return perform_in_scene(self.scene, prompt)

    def close(self) -> None:
        """Finish the renders still running (the Camera protocol); the next exposure starts a new
        render thread."""
        pool, self._renders = self._renders, None
        if pool is not None:
            pool.shutdown(wait=True)

    def true_joints(self) -> tuple[dict[str, float], dict[str, float]]:
        """(emulated joint positions, where the axes really are)."""
        joints = self.emulated.joint_positions()
        if not self.scene.has("positioning_error"):
            return joints, joints
        from btfrig.sim.effects import perturb_joints

        return joints, perturb_joints(self.scene, joints, self.linear_joints)

    def state(self) -> tuple[Direction, list[tuple[Direction, float]], tuple]:
        """(true view, [(true light, level) for each lit LED], cache key) from the emulators."""
        from btfrig.rig.kinematics import Led

        _, joints = self.true_joints()
        self._joints = joints
        Rs, ts = self.kin.chain.sample_pose(self.kin._row(joints))
        Rt = Rs[0].T
        C, A = self.kin.camera_axes(joints)
        # the camera's whole pose in the sample frame: its centre and its optical axes (the chain
        # leaf's x, y, z), so a link's length or a joint's offset moves the image as it moves the
        # camera, not only through the direction it views from
        centre = Rt @ (C - ts[0])
        axes = Rt @ A
        cdir = centre / np.linalg.norm(centre)
        lights = []
        for (arc, idx), level in sorted(self.emulated.lit().items()):
            if level > 0:
                # the LED where it is mounted, not where the rig config says (lights.mounting)
                off = self.scene.lights.mounting_offset(arc, idx)
                lights.append((Direction.from_unit(Rt @ self.kin.light_rig(joints, Led(arc, idx), off)),
                               float(level) * self.led_output(arc)))
        slip = (0.0, 0.0)
        if self.scene.has("sample_slip"):
            from btfrig.sim.effects import slip_offset

            slip = slip_offset(self.scene, self.rig_time())
        geom_key = tuple(np.round(np.r_[centre, axes[:, 0], axes[:, 2]], 9)) + slip
        return Direction.from_unit(cdir), lights, geom_key

    def rig_time(self) -> float:
        """Rig seconds since the light controller was powered on (its emulator's clock)."""
        lights = getattr(self.emulated, "lights", None)
        return float(lights.now()) if lights is not None else 0.0

    def led_output(self, arc: int) -> float:
        """With ``led_drift``: an LED's relative output now, from the light emulator's time and its
        arc's temperature (:func:`sim.effects.led_output`); else 1."""
        if not self.scene.has("led_drift"):
            return 1.0
        from btfrig.sim.effects import led_output

        lights = self.emulated.lights
        temp = lights.temperature(arc) if hasattr(lights, "temperature") else 25.0
        return led_output(self.scene, self.rig_time(), temp)

    def since_last_move(self) -> float | None:
        """Rig seconds since the last move of any emulated axis ended (0 while moving), None when
        no move is on record. Without the emulators' clock (``emulated.waits``) the emulated
        seconds are returned as they are."""
        ends, now, now_wall = [], None, None
        g = self.emulated.grbl
        if g is not None and g.moves_done:
            now = g.now()
            if hasattr(g, "clock"):
                now_wall = g.clock.t0 + now / g.time_scale      # the instant `now` was read
            ends.append(g.moves_done[-1]["t_end"])
        d = self.emulated.dynamixel
        if d is not None:
            try:
                t = d.get("[emu.now(), emu.clock.t0, emu.time_scale]"
                          " + [m['t_end'] for s in emu.servos.values() for m in s.moves[-1:]]")
                now_d, t0_d, scale_d, ends_d = t[0], t[1], t[2], t[3:]
                if ends_d and now is None:
                    ends, now, now_wall = ends_d, now_d, t0_d + now_d / scale_d
                elif ends_d:
                    # into the gantry emulator's time through the monotonic clock both processes
                    # share (the servo process answers a moment later than g.now() was read)
                    ends += [None if e is None else (t0_d + e / scale_d - g._t0) * g.time_scale for e in ends_d]
            except (RuntimeError, AttributeError, TypeError):
                pass
        if now is None or not ends:
            return None
        if any(e is None for e in ends):
            return 0.0
        since = max(0.0, now - max(ends))
        waits = getattr(self.emulated, "waits", None)
        if waits is not None:
            since = waits.rig_seconds_since(since / waits.time_scale, now=now_wall)
        return round(since, 3)

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        return self.expose(exposure_s, path).fetch()

    def expose(self, exposure_s: float, path: Path) -> "_SimPending":
        """The shutter: the emulated state (axes, LEDs, time since the last move) is taken now, and
        the camera's time passes (exposure + sensor readout, on the emulators' clock). The frame is
        rendered (with its DNG) by the camera's render thread from that state, starting now, while
        the exposure runs and the rig moves on: rendering stands in for what the sensor does at the
        shutter, so its host time is kept out of the rig's time where the machine allows (a real
        camera has no such cost; ``render_s`` counts it). The transfer time passes in
        :meth:`_SimPending.transfer`."""
        p = self.pending(exposure_s, path)
        if self._renders is None:
            self._renders = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-camera-render")
        p.rendered = self._renders.submit(self._render, p)
        t0 = time.monotonic()
        self._sleep(exposure_s + self.readout_s)
        self.timeline.append(("expose", t0, time.monotonic()))
        return p

    def _sleep(self, emulated_s: float) -> None:
        # on the emulators' clock: the time the camera takes is rig time for the vibration
        waits = getattr(self.emulated, "waits", None)
        if emulated_s > 0 and waits is not None and waits.time_scale == self.time_scale:
            waits(emulated_s)
        elif emulated_s > 0 and self.time_scale > 0:
            time.sleep(emulated_s / self.time_scale)

    def _render(self, p: "_SimPending") -> RawFrame:
        """The frame of exposure ``p`` (in the render thread: the caches are this thread's)."""
        t0 = time.perf_counter()
        try:
            return self._render_frame(p)
        finally:
            self.render_s += time.perf_counter() - t0

    def pending(self, exposure_s: float, path: Path | None) -> "_SimPending":
        """The shutter's state now (axes, LEDs, time since the last move), for a frame rendered later."""
        view, lights, geom_key = self.state()
        since = self.since_last_move() if self.scene.has("vibration_blur") else None
        return _SimPending(self, view, lights, geom_key, since, dict(self._joints), exposure_s,
                           None if path is None else Path(path))

    def mosaic(self, p: "_SimPending") -> tuple[np.ndarray, dict, dict]:
        """The raw mosaic the simulated sensor gives for exposure ``p`` (rendered in the calling
        thread), with the frame's truth for ``RawFrame.meta`` and for ``truth/captures.jsonl``."""
        view, lights, geom_key, since, exposure_s = p.view, p.lights, p.geom_key, p.since, p.exposure_s
        if geom_key != self._geom_key:
            if geom_key not in self._geoms:
                pose = pose_from_key(geom_key)
                self.maps.slip_mm = tuple(geom_key[9:11])      # sample_slip: where the sample is now
                self._geoms[geom_key] = (self.renderer.geometry(pose), pose)
                while len(self._geoms) > GEOMETRY_CACHE:
                    self._geoms.popitem(last=False)
            self._geoms.move_to_end(geom_key)
            self._geom, self._pose = self._geoms[geom_key]
            self._geom_key = geom_key
            self._rad_key = None
        rad_key = (geom_key, tuple((round(l.theta_deg, 7), round(l.phi_deg, 7), lv) for l, lv in lights))
        if rad_key != self._rad_key:
            self._radiance, self._rad_key = self.renderer.radiance(self._geom, lights), rad_key
        radiance, blurred = blur_if_unsettled(self.scene, self._radiance, since, exposure_s)
        first = lights[0][0] if lights else None
        rounded = Direction(round(view.theta_deg, 6), round(view.phi_deg, 6))
        lr = Direction(round(first.theta_deg, 6), round(first.phi_deg, 6)) if first else None
        mosaic = expose(self.scene, radiance, exposure_s, capture_seed(self.scene.seed, rounded, lr, exposure_s))
        self.captures += 1
        meta = {"true_view": [view.theta_deg, view.phi_deg],
                "true_lights": [[l.theta_deg, l.phi_deg, lv] for l, lv in lights],
                "vibration_blur": blurred, "since_move_s": since, "render_path": self.renderer.path}
        # every capture's true state: what the camera saw, whatever the rig reported
        truth = {"true_view": meta["true_view"], "true_lights": meta["true_lights"], "true_joints": p.joints,
                 "pose": self._pose.as_dict(), "vibration_blur": blurred, "since_move_s": since}
        return mosaic, meta, truth

    def _render_frame(self, p: "_SimPending") -> RawFrame:
        mosaic, meta, truth = self.mosaic(p)
        s = self.scene.sensor
        write_bytes_atomic(p.path, dng_bytes(mosaic, s.bayer, s.black_level, s.white_level, p.exposure_s))
        frame = decode_raw(p.path, p.exposure_s)
        frame.meta.update(meta)
        record_true_pose(p.path, truth)
        return frame


class _SimPending:
    """A simulated frame exposed but not yet transferred (the camera's buffer)."""

    def __init__(self, cam: SimCamera, view, lights, geom_key, since, joints, exposure_s: float, path: Path):
        self.cam, self.view, self.lights, self.geom_key = cam, view, lights, geom_key
        self.since, self.joints, self.exposure_s, self.path = since, joints, exposure_s, path
        self.rendered: Future | None = None
        self.transferred = False

    def transfer(self) -> None:
        """The camera's transfer time (on the emulators' clock); after it the camera is free."""
        if not self.transferred:
            t0 = time.monotonic()
            self.cam._sleep(self.cam.transfer_s)
            self.cam.timeline.append(("transfer", t0, time.monotonic()))
            self.transferred = True

    def fetch(self) -> RawFrame:
        self.transfer()
        if self.rendered is None:
            return self.cam._render(self)
        return self.rendered.result()
