"""A dome rig: many fixed cameras and flashes, no moving parts (the survey's Bonn05).

Kinematics
    Every direction is a device index: view ``v`` is the camera nearest it, light ``l`` the
    flash nearest it (within the dome's tolerances, else :class:`~rig.errors.UnreachableError`).
    Flash ``f`` is LED ``(arc, index)`` of the light controller: its elevation ring and its place
    in the ring by increasing azimuth (:class:`DomeKinematics`).
Capture
    A *shot* fires one flash while a set of cameras expose together (every camera that has a
    step with that flash), so one flash lights up to n_cameras images at once. The views of a
    kaleidoscope (a camera array of ``sampling = "mirrors"`` with bounded facets) are one real
    camera's: one image per shot holds them all (:attr:`DomeKinematics.physical`). The cameras'
    exposure time is one setting for all of them (:meth:`DomeRig.set_exposure`); a flash can
    fire again only ``flash_recycle_s`` after it last fired (:meth:`DomeRig.fire` waits).

:class:`DomeRig` drives the flashes through the light controller driver (:mod:`rig.lights`: a
flash is an LED switched on alone for the shot and off after it) and a camera array (anything with
``connect()``, ``set_exposure(t)``, ``capture(cameras, exposure_s, paths) -> {camera: RawFrame}``
and ``close()``; the simulated one is :class:`btfrig.sim.dome.SimDomeCameras`). It has the
:class:`~rig.hardware.DeviceRig` safety contract (the one guard, :class:`rig.session.SafetyGuard`):
any exception (Ctrl-C included) inside a call that lights switches every light off before it
propagates; :meth:`make_safe` is idempotent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from btfrig.rig.base import RawFrame
from btfrig.rig.config import RigConfig
from btfrig.rig.errors import UnreachableError
from btfrig.rig.kinematics import Led
from btfrig.rig.lights import LightController
from btfrig.rig.session import SafetyGuard

from btfrig.core.directions import Direction, angle_between, dirs_to_vectors, direction_table


def flash_leds(flashes: list[Direction]) -> list[Led]:
    """The controller LED of every flash: ring r (by increasing elevation) is arc r, LEDs by
    increasing azimuth within the ring."""
    rings = sorted({d.theta_deg for d in flashes})
    out = []
    for d in flashes:
        ring = [e for e in flashes if e.theta_deg == d.theta_deg]
        order = sorted(ring, key=lambda e: e.phi_deg)
        out.append(Led(rings.index(d.theta_deg), order.index(d)))
    return out


def leds_per_arc_of(leds: list[Led]) -> list[int]:
    """LED count of each controller arc 0..max that the light sources ``leds`` need."""
    n = max((led.arc for led in leds), default=-1) + 1
    out = [0] * n
    for led in leds:
        out[led.arc] = max(out[led.arc], led.index + 1)
    return out


def leds_per_ring(flashes: list[Direction]) -> list[int]:
    """LED count of each controller arc 0..n_rings-1 (what the light controller must have)."""
    thetas = [d.theta_deg for d in flashes]
    return [thetas.count(t) for t in sorted(set(thetas))]


@dataclass(frozen=True)
class DomePose:
    """The devices for one (view, light): camera and flash indices, the flash's LED, the
    directions they really have and how far those are from the requested ones."""

    camera: int
    flash: int
    led: Led
    view: Direction
    light: Direction
    view_error_deg: float
    light_error_deg: float


@dataclass(frozen=True)
class DomeSettings:
    """What the dome's planner and rig take from its chain: the tolerances (``[limits]``) and
    the capture timings (``[capture]``)."""

    view_tolerance_deg: float
    light_tolerance_deg: float
    flash_recycle_s: float
    exposure_change_s: float
    max_group_flashes: int


def is_dome(spec) -> bool:
    """Whether a chain is a dome: a camera array and fixed lights, no joint."""
    return bool(spec.camera_arrays) and not spec.joints


class DomeKinematics:
    """Directions <-> device indices of a dome (a chain with a ``[[camera_arrays]]`` and fixed
    light sources, no joint): camera ``c`` is the array's c-th direction, flash ``f`` the f-th
    source direction of its ``[[led_domes]]`` (or lamps), each seen from the sample frame."""

    def __init__(self, cfg: RigConfig):
        spec = cfg.chain
        if not is_dome(spec):
            raise ValueError(f"rig {cfg.name!r} is not a dome (a camera array and fixed lights, no joint)")
        from btfrig.rig.chain import Chain

        self.cfg = cfg
        ch = Chain(spec)
        cap = spec.capture or type("C", (), {"flash_recycle_s": 3.0, "exposure_change_s": 0.5,
                                             "max_group_flashes": 16})()
        lim = spec.limits
        self.dome = DomeSettings(lim.view_tolerance_deg, lim.light_tolerance_deg, cap.flash_recycle_s,
                                 cap.exposure_change_s, cap.max_group_flashes)
        V, L = ch.all_directions(ch.home[None, :])
        plain = spec.sample.frame == "world" or np.allclose(ch.sample_pose(ch.home[None, :])[0][0], np.eye(3))

        # the directions as written where the sample frame is the world (no rounding), else measured
        arrays = {a.name: a.directions.resolve() for a in spec.camera_arrays}
        self.cameras = [arrays[c.leaf][c.index] if plain and c.leaf in arrays else Direction.from_unit(v)
                        for c, v in zip(ch.cameras, V[0])]
        # flashes in their leaf's listed order; the controller LED of each from the chain
        domes = {d.name: d.directions.resolve() for d in spec.led_domes}
        order = sorted(range(len(ch.sources)), key=lambda i: (ch.sources[i].leaf, ch.sources[i].index))
        self.flashes = [domes[ch.sources[i].leaf][ch.sources[i].index]
                        if plain and ch.sources[i].leaf in domes else Direction.from_unit(L[0][i]) for i in order]
        self.leds = [Led(*ch.sources[i].address) for i in order]
        # a kaleidoscope's views are one real camera's (its one image holds them all): every camera
        # of such a leaf is taken by the leaf's first camera, the physical one
        from btfrig.rig.kaleidoscope import is_kaleidoscope

        self.kaleidoscopes = {a.name: a.directions for a in spec.camera_arrays if is_kaleidoscope(a.directions)}
        first = {}
        for i, c in enumerate(ch.cameras):
            first.setdefault(c.leaf, i)
        self.physical = [first[c.leaf] if c.leaf in self.kaleidoscopes else i for i, c in enumerate(ch.cameras)]
        self.camera_leaf = [(c.leaf, c.index) for c in ch.cameras]
        self._led_flash = {led: i for i, led in enumerate(self.leds)}
        self._cam_vec = dirs_to_vectors(direction_table(self.cameras))
        self._flash_vec = dirs_to_vectors(direction_table(self.flashes))
        self._memo: dict[tuple[str, Direction], tuple[int, float]] = {}

    def _nearest(self, which: str, d: Direction) -> tuple[int, float]:
        key = (which, d)
        if key not in self._memo:        # a schedule asks the same few directions thousands of times
            table = self._cam_vec if which == "camera" else self._flash_vec
            i = int(np.argmax(table @ d.unit()))
            self._memo[key] = (i, angle_between(table[i], d.unit()))
        return self._memo[key]

    def camera_for(self, view: Direction) -> tuple[int, float]:
        """(index of the camera nearest ``view``, its angular distance in degrees)."""
        return self._nearest("camera", view)

    def flash_for(self, light: Direction) -> tuple[int, float]:
        """(index of the flash nearest ``light``, its angular distance in degrees)."""
        return self._nearest("flash", light)

    def flash_of_led(self, led: Led) -> int:
        try:
            return self._led_flash[Led(int(led.arc), int(led.index))]
        except KeyError:
            raise ValueError(f"LED (arc {led.arc}, index {led.index}) is not a flash of this dome") from None

    def forward(self, camera: int, flash: int) -> tuple[Direction, Direction]:
        return self.cameras[camera], self.flashes[flash]

    def inverse(self, view: Direction, light: Direction) -> DomePose:
        """The camera and flash for ``view`` / ``light``; UnreachableError when none is near enough."""
        c, ec = self.camera_for(view)
        f, ef = self.flash_for(light)
        what = (f"view (theta {view.theta_deg:.3f}, phi {view.phi_deg:.3f}) / light (theta {light.theta_deg:.3f}, "
                f"phi {light.phi_deg:.3f})")
        reasons = []
        if ec > self.dome.view_tolerance_deg:
            reasons.append(f"nearest camera {c} is {ec:.2f} deg off > view tolerance {self.dome.view_tolerance_deg}")
        if ef > self.dome.light_tolerance_deg:
            reasons.append(f"nearest flash {f} is {ef:.2f} deg off > light tolerance {self.dome.light_tolerance_deg}")
        if reasons:
            raise UnreachableError(what, "; ".join(reasons))
        return DomePose(c, f, self.leds[f], self.cameras[c], self.flashes[f], ec, ef)


class DomeRig(SafetyGuard):
    """The dome's devices: the flashes on the light controller, and a camera array.

    Parameters
    ----------
    cfg : RigConfig
        A dome config whose light controller port is a device path (for ``"sim"``, the config
        returned by :func:`sim.emulators.start_emulators`).
    cameras : camera array
        ``connect()``, ``set_exposure(t)``, ``capture(cameras, exposure_s, paths)``, ``close()``.
    time_scale : float
        Physical waits (flash recycle, exposure change) are divided by this (emulated rigs).
    """

    def __init__(self, cfg: RigConfig, cameras, time_scale: float = 1.0,
                 sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic):
        if cfg.light_controller.port == "sim":
            raise ValueError("light_controller.port is 'sim': start the emulators first")
        self.cfg = cfg
        self.kin = DomeKinematics(cfg)
        self.dome = self.kin.dome
        self.cameras = cameras
        self.lights = LightController(cfg.light_controller)
        self.time_scale = float(time_scale)
        self.sleep, self.clock = sleep, clock
        self.exposure_s: float | None = None
        self.last_fired: dict[int, float] = {}
        self.stats = {"shots": 0, "frames": 0, "recycle_wait_s": 0.0, "exposure_changes": 0}

    def _safe_actions(self):
        """Every flash off (make_safe, :class:`rig.session.SafetyGuard`: idempotent, never raises)."""
        return [self.lights.safe_off]

    def connect(self) -> dict[str, str]:
        return self._guard(self._connect)

    def _connect(self) -> dict[str, str]:
        ident = self.lights.connect()
        self.lights.off()
        want = leds_per_arc_of(self.kin.leds)
        have = list(self.lights.leds_per_arc[:len(want)])
        if have != want:
            raise ValueError(f"light controller {self.lights.port} has LEDs {self.lights.leds_per_arc} per arc; "
                             f"this dome's flash rings need {want}")
        return {"light_controller": f"{ident} on {self.lights.port}", "cameras": str(self.cameras.connect())}

    def home(self) -> dict[str, float]:
        """Nothing moves: every flash off, no exposure set yet."""
        self._guard(self.lights.off)
        self.exposure_s = None
        return {}

    def set_exposure(self, exposure_s: float) -> None:
        """Set every camera's exposure time (takes ``exposure_change_s``)."""
        if self.exposure_s == exposure_s:
            return
        self._guard(self.cameras.set_exposure, exposure_s)
        self.sleep(self.dome.exposure_change_s / self.time_scale)
        self.exposure_s = exposure_s
        self.stats["exposure_changes"] += 1

    def fire(self, flash: int, paths: dict[int, Path]) -> dict[int, RawFrame]:
        """One shot: wait until ``flash`` has recharged, switch it on alone, expose the cameras in
        ``paths`` (camera index -> raw file) at the set exposure, switch it off."""
        return self._guard(self._fire, flash, paths)

    def _fire(self, flash, paths):
        if self.exposure_s is None:
            raise RuntimeError("dome: set_exposure before the first shot")
        ready = self.last_fired.get(flash, -float("inf")) + self.dome.flash_recycle_s / self.time_scale
        wait = ready - self.clock()
        if wait > 0:
            self.sleep(wait)
            self.stats["recycle_wait_s"] += wait * self.time_scale
        led = self.kin.leds[flash]
        self.last_fired[flash] = self.clock()
        self.lights.solo(led.arc, led.index, 1.0)
        try:
            frames = self.cameras.capture(sorted(paths), self.exposure_s, paths)
        finally:
            self.lights.off()
        self.stats["shots"] += 1
        self.stats["frames"] += len(frames)
        return frames

    def directions(self, camera: int, flash: int) -> tuple[Direction, Direction]:
        return self.kin.forward(camera, flash)

    def close(self) -> None:
        self.make_safe()
        self.lights.close()
        self.cameras.close()
