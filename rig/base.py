"""The interface between the acquisition engine and a rig.

A rig backend is whatever turns "look at the sample from this view direction, light it from that
light direction, take a frame of this exposure" into device commands. The executor in
`acquisition.executor` only ever talks to a :class:`RigBackend`; the real rig and the simulated
rig differ only in the ports and the camera backend behind it.

Directions are in the sample frame (z = surface normal, x = the sample's reference edge, azimuth
counter-clockwise from +x), in degrees at this interface, as in configs and on the command line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from btfrig.core.directions import Direction


@dataclass
class RawFrame:
    """One raw camera frame as decoded from its file (DNG or the camera's RAW) by rawpy.

    ``mosaic`` is the visible Bayer mosaic (uint16, H x W) and ``colors`` the per-pixel colour
    index (0 = R, 1 = G, 2 = B, 3 = second G) as LibRaw reports them; ``black_level`` has one
    entry per colour index and ``white_level`` is the sensor's clipping level in raw units.
    """

    mosaic: np.ndarray
    colors: np.ndarray
    black_level: np.ndarray
    white_level: int
    exposure_s: float
    path: Path
    meta: dict = field(default_factory=dict)


class PendingFrame(Protocol):
    """A frame whose exposure is over (shutter closed, sensor read out) but which may still sit in
    the camera's buffer: :meth:`fetch` transfers it, writes the raw file and decodes it. A capture
    pipeline fetches it in a worker while the rig moves on; the camera must not be triggered
    again before the transfer has returned.

    A camera whose transfer is separate from the host's decoding also has ``transfer()``: it
    moves the frame off the camera (after it the camera may expose again) and :meth:`fetch` then
    only does host work. Without it, the whole :meth:`fetch` is the transfer."""

    def fetch(self) -> RawFrame: ...


class ReadyFrame:
    """A :class:`PendingFrame` that is already fetched (cameras that do not buffer)."""

    def __init__(self, frame: RawFrame):
        self.frame = frame

    def fetch(self) -> RawFrame:
        return self.frame


class RigBackend(Protocol):
    """What the executor needs from a rig. Every method either completes or raises.

    Implementations: :class:`btfrig.rig.hardware.DeviceRig` (real or emulated devices) and
    :class:`btfrig.sim.rig.SimulatedRig` (the in-process simulated rig, whose "joints" are the four
    direction angles). ``make_safe`` must be idempotent and callable from any state (after a fault,
    on Ctrl-C, twice in a row): lights off, motion stopped.
    """

    def connect(self) -> object:
        """Open and identify the devices; returns a description of what was found."""
        ...

    def home(self) -> object: ...

    def move_to(self, view: Direction, light: Direction) -> dict[str, float]:
        """Move every axis so the camera sees the sample from ``view`` and the light that will be
        switched on lights it from ``light``. Returns the axis positions actually reached."""
        ...

    def move_joints(self, targets: dict[str, float]) -> dict[str, float]:
        """Move to planned joint targets (the plan's exact positions, so a resumed scan repeats an
        uninterrupted one). Returns the positions reached. A rig with joints a person sets
        raises :class:`~btfrig.rig.errors.ManualSettingNeeded` before anything moves when such a
        target is not confirmed; it then has ``perform(prompt)`` and ``confirm_manual(prompt,
        confirmation)`` (:class:`btfrig.rig.hardware.DeviceRig`, :mod:`btfrig.rig.manual`)."""
        ...

    def light_on(self, light: Direction, level: float = 1.0) -> object | None:
        """Switch on (alone) the source nearest ``light``; returns which one (None if the rig
        has no notion of individual sources)."""
        ...

    def lights_off(self) -> None: ...

    def directions(self, source: object | None = None) -> tuple[Direction, Direction]:
        """(view, light) the rig produces now, from its measured positions and the lit ``source``
        (what :meth:`light_on` returned)."""
        ...

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        """Expose, write the raw file to ``path`` (whole or not at all) and return it decoded."""
        ...

    def expose(self, exposure_s: float, path: Path) -> PendingFrame:
        """Expose and return once the shutter has closed; the frame for ``path`` is fetched later
        (:meth:`PendingFrame.fetch`, whole or not at all)."""
        ...

    def make_safe(self) -> None: ...

    def close(self) -> None: ...
