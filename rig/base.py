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
from typing import Protocol, runtime_checkable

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


@runtime_checkable
class RigBackend(Protocol):
    """What the executor needs from a rig. Every method either completes or raises.

    Implementations must make ``make_safe`` idempotent and callable from any state (after a fault,
    on Ctrl-C, twice in a row): lights off, motion stopped.
    """

    def connect(self) -> None: ...

    def home(self) -> None: ...

    def move_to(self, view: Direction, light: Direction) -> dict[str, float]:
        """Move every axis so the camera sees the sample from ``view`` and the light that will be
        switched on lights it from ``light``. Returns the axis positions actually reached."""
        ...

    def light_on(self, light: Direction, level: float = 1.0) -> None: ...

    def lights_off(self) -> None: ...

    def capture(self, exposure_s: float, path: Path) -> RawFrame:
        """Expose, write the raw file to ``path`` (whole or not at all) and return it decoded."""
        ...

    def make_safe(self) -> None: ...

    def close(self) -> None: ...
