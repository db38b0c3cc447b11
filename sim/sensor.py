"""The simulated Bayer sensor: scene radiance x exposure -> raw DN mosaic (uint16).

    signal_DN = L_c * t * dn_per_radiance_s                  (channel c of the site's CFA colour)
    electrons = signal_DN * full_well_e / (white - black)
    with ``sensor_noise``: electrons ~ Poisson(electrons) (normal approximation above 50 e-),
                           plus read noise N(0, read_noise_e^2)
    DN = black + gain * electrons * (white - black) / full_well_e, rounded;
    with ``saturation`` clipped to [0, white], otherwise to the uint16 range.

Random draws come from a Generator seeded by the caller, so a capture is reproducible bit for bit.
"""

from __future__ import annotations

import numpy as np
from btfrig.sim.scene import Scene

PATTERN_INDEX = {  # colour index (0 R, 1 G, 2 B) of the 2x2 CFA tile, row-major
    "RGGB": ((0, 1), (1, 2)), "BGGR": ((2, 1), (1, 0)), "GRBG": ((1, 0), (2, 1)), "GBRG": ((1, 2), (0, 1)),
}


def cfa_index(pattern: str, height: int, width: int) -> np.ndarray:
    tile = np.asarray(PATTERN_INDEX[pattern], dtype=np.uint8)
    return np.tile(tile, ((height + 1) // 2, (width + 1) // 2))[:height, :width]


def expose(scene: Scene, radiance: np.ndarray, exposure_s: float, rng: np.random.Generator) -> np.ndarray:
    """Raw mosaic (H, W) uint16 for scene radiance (H, W, 3) and an exposure time.

    The arithmetic is done in place, in the order of the formulas above (so the values, and the
    generator's draws, are those of the plain expressions bit for bit)."""
    if not (np.isfinite(exposure_s) and exposure_s > 0):
        raise ValueError(f"exposure must be a positive time in seconds, got {exposure_s!r}")
    s = scene.sensor
    h, w = radiance.shape[:2]
    tile = PATTERN_INDEX[s.bayer]
    L = np.empty((h, w), np.float64)
    for dy in range(2):
        for dx in range(2):                 # each CFA site's colour: a strided copy, widened exactly
            L[dy::2, dx::2] = radiance[dy::2, dx::2, tile[dy][dx]]
    span = s.white_level - s.black_level
    e_per_dn = s.full_well_e / span
    electrons = np.maximum(L, 0.0, out=L)
    electrons *= exposure_s
    electrons *= s.dn_per_radiance_s
    electrons *= e_per_dn                   # photo-electrons
    if scene.has("sensor_noise"):
        small = electrons < 50
        noisy = np.sqrt(electrons)
        noisy *= rng.standard_normal(electrons.shape)
        noisy += electrons
        if small.any():
            noisy[small] = rng.poisson(electrons[small])
        read = rng.standard_normal(electrons.shape)
        read *= s.read_noise_e
        read += noisy
        electrons = read
    electrons *= s.gain / e_per_dn
    electrons += s.black_level
    hi = s.white_level if scene.has("saturation") else 65535
    np.rint(electrons, out=electrons)
    np.clip(electrons, 0, hi, out=electrons)
    return electrons.astype(np.uint16)
