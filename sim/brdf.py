"""Shared BRDF pieces of the simulator's shading (render) and its optional effects."""

from __future__ import annotations

import numpy as np


def blinn_phong_exponent(roughness):
    """Blinn-Phong exponent n = 2 / r^2 - 2 of a roughness r (Walter et al.'s Beckmann match),
    clamped at 0; a float for a float, an array for an array."""
    return np.maximum(2.0 / np.asarray(roughness, np.float64) ** 2 - 2.0, 0.0) if not isinstance(roughness, float) \
        else max(2.0 / roughness ** 2 - 2.0, 0.0)
