"""Radiometry on synthetic observations: the flat field, the linearity check and each LED's
intensity, distance and cone, with the hard cases (saturated white, grazing LED, a distant light,
too few exposures) giving a clear error or an honest note."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.calibration.radiometry import (
    Radiometry,
    RadiometryError,
    fit_led_falloff,
    flat_field,
    led_gain,
    linearity,
)


def _vignetting(h=120, w=160, cx=82.0, cy=57.0):
    Y, X = np.mgrid[0:h, 0:w]
    r2 = ((X - cx) ** 2 + (Y - cy) ** 2) / (w * w / 4 + h * h / 4)
    return 1 - 0.3 * r2 + 0.05 * r2 ** 2, (cx, cy)


def test_flat_field_recovers_the_vignetting_from_noisy_panels(rng):
    V, c = _vignetting()
    imgs = [np.repeat((V * lvl * (1 + 0.005 * rng.standard_normal(V.shape)))[..., None], 3, axis=2)
            for lvl in (0.2, 0.35, 0.5)]
    ff = flat_field(imgs, c)
    assert ff.map[57, 82] == pytest.approx(1.0, abs=1e-6)
    assert np.max(np.abs(ff.map / V - 1)) < 0.003
    assert ff.residual_rms == pytest.approx(0.005 / np.sqrt(3), rel=0.2)   # the panels' noise, not a misfit
    with pytest.raises(RadiometryError, match="saturated"):
        flat_field([np.full_like(imgs[0], 0.99)], c)
    with pytest.raises(RadiometryError, match="mostly dark"):
        flat_field([np.zeros_like(imgs[0])], c)


def test_linearity_check_and_too_few_exposures():
    t = np.array([0.01, 0.02, 0.04, 0.08, 0.16])
    v = 5.0 * t * (1 + np.array([0.0, 0.002, -0.001, 0.0, 0.003]))
    lin = linearity(t, v)
    assert lin["slope_per_s"] == pytest.approx(5.0, rel=3e-3) and lin["max_deviation"] < 0.005
    with pytest.raises(RadiometryError, match="3 needed"):
        linearity(t[:2], v[:2])


def _white(direction, distance, m, K=(0.8, 0.7, 0.6), albedo=0.95, n=24, noise=0.002, rng=None):
    xs = np.linspace(-20, 20, n)
    X, Y = np.meshgrid(xs, xs)
    pts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    g, cos_i = led_gain(pts, direction, distance, m)
    vals = np.asarray(K)[None] * (albedo * g * cos_i)[:, None]
    if rng is not None:
        vals = vals * (1 + noise * rng.standard_normal(vals.shape))
    return vals, pts


def test_led_distance_cone_and_intensity_are_recovered(rng):
    d = np.array([np.sin(np.radians(40)), 0.0, np.cos(np.radians(40))])
    vals, pts = _white(d, 500.0, 4.8, rng=rng)
    fit = fit_led_falloff(vals, np.ones(len(vals), bool), pts, d, 0.95, (0, 5))
    assert fit.distance_mm == pytest.approx(500.0, rel=0.02) and fit.cone_m == pytest.approx(4.8, abs=0.5)
    assert 0 < fit.distance_stdev_mm < 20
    assert np.allclose(fit.intensity, [0.8, 0.7, 0.6], rtol=2e-3)
    # the calibrated LED turns the white reference back into its albedo, texel by texel
    rad = Radiometry(None, {(0, 5): fit}, 0.95)
    refl = rad.reflectance(vals.reshape(24, 24, 3), pts.reshape(24, 24, 3), (0, 5), d)
    assert np.abs(refl - 0.95).max() < 0.01
    with pytest.raises(RadiometryError, match=r"LED \(0, 6\) has no radiometric calibration"):
        rad.led((0, 6))


def test_a_distant_light_is_reported_as_distant(rng):
    d = np.array([0.3, 0.2, np.sqrt(1 - 0.13)])
    vals, pts = _white(d, np.inf, 0.0, rng=rng)
    fit = fit_led_falloff(vals, np.ones(len(vals), bool), pts, d, 0.95, (0, 1))
    assert not np.isfinite(fit.distance_mm) and fit.cone_m == 0.0
    assert any("distant" in n for n in fit.notes)


def test_saturated_white_and_grazing_led_are_refused(rng):
    d = np.array([np.sin(np.radians(40)), 0.0, np.cos(np.radians(40))])
    vals, pts = _white(d, 500.0, 4.8, rng=rng)
    with pytest.raises(RadiometryError, match="saturated, dark or not in view"):
        fit_led_falloff(vals, np.zeros(len(vals), bool), pts, d, 0.95, (0, 5))
    g = np.array([np.sin(np.radians(87)), 0.0, np.cos(np.radians(87))])
    with pytest.raises(RadiometryError, match="grazing"):
        fit_led_falloff(vals, np.ones(len(vals), bool), pts, g, 0.95, (0, 11))
