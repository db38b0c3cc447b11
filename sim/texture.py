"""Procedural reflectance maps for simulated samples (seeded, deterministic)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from sim.scene import Texture


def sample_albedo_map(tex: Texture, width_mm: float, height_mm: float, mm_per_px: float,
                      seed: int) -> np.ndarray:
    """RGB albedo (rows from +y down, columns from -x) of the sample at ``mm_per_px``."""
    w = int(round(width_mm / mm_per_px))
    h = int(round(height_mm / mm_per_px))
    base = np.asarray(tex.base, np.float32)
    alt = np.asarray(tex.alt, np.float32)
    if tex.kind == "constant":
        t = np.zeros((h, w), np.float32)
    elif tex.kind == "blobs":
        rng = np.random.default_rng([seed, 1])
        # A smooth random field: white noise low-passed at the feature size, then a soft threshold.
        coarse = max(tex.scale_mm / mm_per_px / 4.0, 1.0)
        noise = rng.standard_normal((h, w)).astype(np.float32)
        field = ndimage.gaussian_filter(noise, coarse, mode="wrap")
        field /= field.std() + 1e-12
        t = 1.0 / (1.0 + np.exp(-3.0 * field))
    elif tex.kind == "stripes":
        x = (np.arange(w) + 0.5) * mm_per_px
        y = (np.arange(h) + 0.5) * mm_per_px
        sx = 0.5 + 0.5 * np.cos(2 * np.pi * x / tex.scale_mm)
        t = np.broadcast_to(sx[None, :], (h, w)).astype(np.float32)
        if tex.cross:
            sy = 0.5 + 0.5 * np.cos(2 * np.pi * y / tex.scale_mm)
            t = np.where((np.floor(x[None, :] / tex.scale_mm) + np.floor(y[:, None] / tex.scale_mm)) % 2 == 0,
                         t, sy[:, None] * np.ones((1, w))).astype(np.float32)
    elif tex.kind == "checker":
        x = np.floor((np.arange(w) + 0.5) * mm_per_px / tex.scale_mm)
        y = np.floor((np.arange(h) + 0.5) * mm_per_px / tex.scale_mm)
        t = ((x[None, :] + y[:, None]) % 2).astype(np.float32)
    else:  # pragma: no cover - the schema admits no other kind
        raise ValueError(f"unknown texture kind {tex.kind!r}")
    return (base * (1 - t[..., None]) + alt * t[..., None]).astype(np.float32)
