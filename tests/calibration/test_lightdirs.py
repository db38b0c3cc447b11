"""LED directions from a glossy tile's highlight: the estimator on tiles shaded by the simulator's
own code (sim/render.py brdf_cos, sim/effects.py led_falloff) with noise, its refusals, and the
mounting offsets it hands the kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.calibration.lightdirs import LightDirectionError, LightDirections, fit_highlight, mounting_offset
from btfrig.core.directions import Direction, angle_between
from btfrig.core.targets import GlossyTarget
from btfrig.formats.btfzarr import texel_grid
from btfrig.sim.effects import led_falloff
from btfrig.sim.render import brdf_cos
from btfrig.sim.scene import Scene

TILE = GlossyTarget()


def tile(light: Direction, view: Direction, distance_mm: float | None, n: int = 160, noise: float = 0.01, seed=0,
         shift_mm=(0.0, 0.0)):
    """Texels (n, n, 3) of the glossy tile 300 mm from the camera at ``view`` under an LED along
    ``light`` (a point at ``distance_mm`` with its cone, or distant), with shot-like noise; each
    texel shows the tile ``shift_mm`` from its centre (a rectification that maps it elsewhere)."""
    sc = Scene(name="tile", effects=["specular"] + (["light_falloff"] if distance_mm else [])).for_target(TILE)
    if distance_mm:
        sc = sc.model_copy(update={"lights": sc.lights.model_copy(update={"distance_mm": distance_mm})})
    grid, _ = texel_grid((40.0, 40.0), n, 1)
    pts = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
    flat = pts.reshape(-1, 3) + np.array([shift_mm[0], shift_mm[1], 0.0])
    C = 300.0 * view.unit()
    l = light.unit()
    if distance_mm:
        lv, gain = led_falloff(sc, l, flat, np.ones(len(flat), bool))
    else:
        lv, gain = np.broadcast_to(l, flat.shape), np.ones(len(flat))
    vv = (C - flat) / np.linalg.norm(C - flat, axis=1)[:, None]
    L = brdf_cos(sc, np.full((len(flat), 3), TILE.albedo), np.ones(len(flat)), lv, vv) * gain[:, None]
    L = L.reshape(pts.shape[:-1] + (3,))
    peak = float(L.max())
    rng = np.random.default_rng(seed)
    L = L + rng.standard_normal(L.shape) * (noise * np.sqrt(np.clip(L, 0, None) * peak) + 1e-4 * peak)
    return L, pts, C


@pytest.mark.parametrize("distance_mm", [500.0, None])
def test_a_mounting_offset_is_found_to_a_hundredth_of_a_degree(distance_mm):
    nominal = Direction(30.0, 45.0)
    true = Direction(30.4, 45.6)                     # the LED as mounted
    L, pts, C = tile(true, Direction(30.0, 225.0), distance_mm)
    fit = fit_highlight(L, np.ones(L.shape[:2], bool), pts, C, nominal.unit(), (0, 4),
                        distance_mm=distance_mm or float("inf"), distance_stdev_mm=2.0,
                        exponent_hint=TILE.exponent, cone_m=4.8 if distance_mm else 0.0)
    err = angle_between(fit.direction, true.unit())
    assert err < 0.01, err
    assert abs(fit.correction_deg - angle_between(nominal.unit(), true.unit())) < 0.01
    assert 0 < fit.stdev_deg < 0.02 and err < 5 * fit.stdev_deg + 1e-3
    assert fit.exponent == pytest.approx(TILE.exponent, rel=0.05)


@pytest.mark.parametrize("distance_mm", [500.0, None])
def test_the_linearised_refit_follows_the_camera_centre_and_the_tiles_mapping(distance_mm):
    """``HighlightFit.delta``: the direction's change when the camera centre moves 0.06 mm and
    the rectification maps every texel 0.006 mm elsewhere on the tile (its pixels the same),
    against a full fit of the texels so resampled: within 1 % of the change (0.013 deg, the size
    of a pose's part; the difference grows as the change squared: 3 % at ten times it)."""
    true, view = Direction(30.4, 45.6), Direction(30.0, 225.0)
    kw = dict(distance_mm=distance_mm or float("inf"), exponent_hint=TILE.exponent, cone_m=4.8 if distance_mm else 0.0)
    L, pts, C = tile(true, view, distance_mm, noise=1e-3)
    ok = np.ones(L.shape[:2], bool)
    fit = fit_highlight(L, ok, pts, C, Direction(30.0, 45.0).unit(), (0, 4), **kw)
    shift, C2 = np.array([0.005, -0.003, 0.0]), C + np.array([0.05, -0.03, 0.02])
    L2, _, _ = tile(true, view, distance_mm, noise=1e-3, shift_mm=shift[:2])
    moved = fit_highlight(L2, ok, pts, C2, Direction(30.0, 45.0).unit(), (0, 4), **kw)
    want = moved.direction - fit.direction
    got = fit.delta(C2, lambda x: x + shift)
    assert np.degrees(np.linalg.norm(want)) > 0.01
    assert np.linalg.norm(got - want) < 0.01 * np.linalg.norm(want), (got, want)
    # nothing moved, nothing changes; the mapping alone moves it too
    assert np.linalg.norm(fit.delta(C)) < 1e-12
    assert np.degrees(np.linalg.norm(fit.delta(C, lambda x: x + shift))) > 5e-4


def test_the_pose_part_counts_the_frames_rotation_once():
    """A board pose uncertain only in its rotation about the sample's x axis (sd 0.02 deg): a
    distant LED's direction, the highlight placed through the pose and seen from its camera
    centre, moves by that rotation applied to the view ray (|e_x x v| sd, per axis its 1/sqrt 2),
    once; the old sum (the centre's part, then the rotation in quadrature) counted it twice.
    A camera model without optimisation inputs has no part of its own."""
    import cv2

    from btfrig.calibration.camera import CameraModel
    from btfrig.calibration.lightdirs import tile_stdev_deg
    from btfrig.sim.render import camera_pose

    true, view = Direction(30.4, 45.6), Direction(30.0, 225.0)
    L, pts, C = tile(true, view, None, noise=1e-3)
    fit = fit_highlight(L, np.ones(L.shape[:2], bool), pts, C, Direction(30.0, 45.0).unit(), (0, 4),
                        exponent_hint=TILE.exponent)
    pose = camera_pose(view, 300.0)
    rt = np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t]
    cam = CameraModel("LENSMODEL_PINHOLE", [1800.0, 1800.0, 306.0, 256.0], (612, 512))

    def turned(a):                            # the frame turned by a about its x axis: x_cam = R Rx(a) x + t
        Rx = cv2.Rodrigues(np.array([a, 0.0, 0.0]))[0]
        return np.r_[cv2.Rodrigues(pose.R @ Rx)[0].ravel(), pose.t]

    Jr = (turned(1e-6) - turned(-1e-6)) / 2e-6
    sd = np.radians(0.02)
    corners, camera_part = tile_stdev_deg(fit, cam, rt, np.zeros((4, 3)), np.zeros((4, 2)), sd ** 2 * np.outer(Jr, Jr))
    x = np.array([*fit.peak_mm, 0.0])
    v = (C - x) / np.linalg.norm(C - x)
    want = 0.02 * np.linalg.norm(np.cross([1.0, 0.0, 0.0], v)) / np.sqrt(2.0)
    assert corners == pytest.approx(want, rel=0.02), (corners, want)
    assert camera_part == 0.0
    with pytest.raises(LightDirectionError, match=r"LED 0/4: the board pose or its covariance is not finite"):
        tile_stdev_deg(fit, cam, rt, np.zeros((4, 3)), np.zeros((4, 2)), np.full((6, 6), np.nan))


def test_a_near_led_needs_its_distance():
    """The same highlight read as a distant light puts an LED 500 mm away at the wrong place."""
    true = Direction(45.4, 120.5)
    L, pts, C = tile(true, Direction(45.0, 300.0), 500.0)
    ok = np.ones(L.shape[:2], bool)
    near = fit_highlight(L, ok, pts, C, Direction(45.0, 120.0).unit(), (0, 6), distance_mm=500.0,
                         exponent_hint=TILE.exponent)
    far = fit_highlight(L, ok, pts, C, Direction(45.0, 120.0).unit(), (0, 6), exponent_hint=TILE.exponent)
    assert angle_between(near.direction, true.unit()) < 0.01
    assert angle_between(far.direction, true.unit()) > 0.1


def test_a_highlight_off_the_tile_is_refused_naming_the_led():
    # the zenith LED seen from 5.5 deg: a distant light's mirror point lies 29 mm from the centre
    L, pts, C = tile(Direction(0.2, 0.0), Direction(5.5, 180.0), None)
    with pytest.raises(LightDirectionError, match=r"LED 0/0: (no highlight|the highlight falls off)"):
        fit_highlight(L, np.ones(L.shape[:2], bool), pts, C, Direction(0.0, 0.0).unit(), (0, 0))


def test_a_saturated_highlight_is_refused():
    L, pts, C = tile(Direction(30.0, 45.0), Direction(30.0, 225.0), 500.0)
    clip = 0.2 * L.max()
    sat = L.max(axis=-1) >= clip
    with pytest.raises(LightDirectionError, match=r"LED 0/4: the highlight is saturated"):
        fit_highlight(np.minimum(L, clip), ~sat, pts, C, Direction(30.0, 45.0).unit(), (0, 4), distance_mm=500.0,
                      saturated=sat)


def test_an_led_near_grazing_is_refused():
    L, pts, C = tile(Direction(60.0, 45.0), Direction(60.0, 225.0), None)
    with pytest.raises(LightDirectionError, match=r"LED 0/11: incidence 82.5 deg .*\(near grazing\)"):
        fit_highlight(L, np.ones(L.shape[:2], bool), pts, C, Direction(82.5, 45.0).unit(), (0, 11))


def test_the_offset_moves_the_led_with_its_arc():
    """An offset measured at one pose gives the LED's direction at every pose, as the simulator
    places an LED mounted off its nominal place."""
    from btfrig.core.resources import config_path
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.kinematics import Kinematics, Led

    kin = Kinematics(load_rig_config(config_path("sim-rig.toml")))
    led, true_off = Led(0, 5), (0.3, -0.45)
    j0 = {"camera": 120.0, "turntable": 30.0, "arc": 100.0}
    measured = kin.sample_rotation(j0).T @ kin.light_rig(j0, led, true_off)
    off = mounting_offset(kin, j0, led, measured)
    assert off == pytest.approx(true_off, abs=1e-9)
    table = LightDirections({(0, 5): off})
    j1 = {"camera": -300.0, "turntable": -75.0, "arc": -40.0}
    want = kin.sample_rotation(j1).T @ kin.light_rig(j1, led, true_off)
    assert angle_between(table.direction(kin, j1, led), want) < 1e-9
    # an LED without an offset keeps the kinematics' direction
    assert angle_between(table.direction(kin, j1, Led(0, 2)), kin.forward(j1, Led(0, 2))[1].unit()) < 1e-9
