"""The sensor model's in-place arithmetic gives the plain formulas' raw values bit for bit (and
draws the same noise), for every CFA pattern, odd image sizes, dark and saturated pixels."""

import numpy as np
import pytest
from btfrig.sim.scene import Scene
from btfrig.sim.sensor import cfa_index, expose


def plain_expose(scene, radiance, exposure_s, rng):
    """The sensor model written as its docstring's formulas (sim/sensor.py), one expression each."""
    s = scene.sensor
    h, w = radiance.shape[:2]
    idx = cfa_index(s.bayer, h, w)
    L = np.take_along_axis(radiance, idx[..., None].astype(np.intp), axis=2)[..., 0].astype(np.float64)
    e_per_dn = s.full_well_e / (s.white_level - s.black_level)
    electrons = np.maximum(L, 0.0) * exposure_s * s.dn_per_radiance_s * e_per_dn
    if scene.has("sensor_noise"):
        small = electrons < 50
        noisy = electrons + np.sqrt(electrons) * rng.standard_normal(electrons.shape)
        if small.any():
            noisy[small] = rng.poisson(electrons[small])
        electrons = noisy + s.read_noise_e * rng.standard_normal(electrons.shape)
    dn = s.black_level + electrons * (s.gain / e_per_dn)
    hi = s.white_level if scene.has("saturation") else 65535
    return np.clip(np.rint(dn), 0, hi).astype(np.uint16)


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
@pytest.mark.parametrize("effects", [[], ["sensor_noise"], ["sensor_noise", "saturation"]])
def test_expose_matches_the_plain_formulas_bit_for_bit(pattern, effects):
    scene = Scene.model_validate({"name": "sensor", "effects": effects, "sensor": {"bayer": pattern}})
    rng = np.random.default_rng(5)
    rad = rng.gamma(0.6, 0.08, size=(37, 52, 3)).astype(np.float32)    # many dark, some bright pixels
    rad[3, 4] = -0.01                                                     # a negative value is clipped
    rad[10:12, 10:20] = 50.0                                              # saturating
    for t in (1e-4, 0.02, 0.3):
        a = expose(scene, rad, t, np.random.default_rng(9))
        b = plain_expose(scene, rad, t, np.random.default_rng(9))
        assert a.dtype == np.uint16 and np.array_equal(a, b), (pattern, effects, t)
