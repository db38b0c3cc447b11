"""LED directions from a mirror ball: the estimator on balls rendered by the simulator's own
renderer (sim/render.py, a chrome ball on the sample plane, its shadow and its mirror image of
the board), the ball's centre placed from LEDs of known direction, and the refusals."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from btfrig.calibration.camera import CameraModel
from btfrig.calibration.lightdirs import LightDirectionError, fit_ball_highlight, locate_ball
from btfrig.core.directions import Direction, angle_between
from btfrig.core.targets import MirrorBallTarget
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.scene import CameraSpec, Scene

PLACED = (0.4, -0.3)          # where the ball really rests (the calibration starts from the centre)
BALL = MirrorBallTarget()


@pytest.fixture(scope="module")
def rig():
    """A small simulated camera (220 x 200 px, f = 1400 px: 0.21 mm per pixel, the ball 47 px
    across its radius) 300 mm from the sample at 40 degrees, the ball off centre."""
    sc = Scene(name="ball", effects=["specular", "sensor_noise"], camera=CameraSpec(resolution=(220, 200)))
    sc = sc.model_copy(update={"placement": sc.placement.model_copy(update={"mirror_ball_mm": PLACED})})
    sc = sc.for_target(BALL)
    renderer = SceneRenderer(sc)
    pose = camera_pose(Direction(40.0, 0.0), 300.0)
    geom = renderer.geometry(pose)
    cam = CameraModel.from_opencv(sc.camera.K(), [], sc.camera.image_size, source="test pinhole")
    rt = np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t]

    def shoot(light: Direction, seed: int = 0, scale: float = 1.0):
        img = renderer.radiance(geom, [(light, 1.0)]) * scale
        rng = np.random.default_rng(seed)
        peak = float(img.max())
        img = img + rng.standard_normal(img.shape) * (0.01 * np.sqrt(np.clip(img, 0, None) * peak) + 1e-4 * peak)
        return img.astype(np.float32)

    return shoot, cam, rt


def fit(rig, light: Direction, ball=None, **kw):
    shoot, cam, rt = rig
    img = shoot(light)
    return fit_ball_highlight(img, np.ones(img.shape[:2], bool), cam, rt, ball or BALL.model_copy(
        update={"centre_mm": PLACED}), light.unit(), (0, 1), exponent_hint=1000.0, **kw)


@pytest.mark.parametrize("light", [Direction(0.35, 0.0), Direction(82.8, 89.6)], ids=["zenith", "grazing"])
def test_the_zenith_and_a_grazing_led_are_found_on_the_ball(rig, light):
    """The two LEDs a flat tile cannot give: from one view at 40 degrees, within 0.02 deg."""
    f = fit(rig, light)
    err = angle_between(f.direction, light.unit())
    assert err < 0.02, (err, f.stdev_deg)
    assert 0 < f.stdev_deg < 0.02 and err < 3 * f.stdev_deg, (err, f.stdev_deg)
    assert f.exponent == pytest.approx(BALL.exponent, rel=0.1)


def test_the_ball_is_placed_from_leds_of_known_direction(rig):
    """The ball rests 0.5 mm off the centre: assumed at the centre, the grazing LED is off by
    degrees (twice the normal's error, 2 d / r); placed by three LEDs of known direction, the
    centre is found within a few micrometres and the LED within 0.02 deg."""
    shoot, cam, rt = rig
    grazing = Direction(82.8, 89.6)
    assert angle_between(fit(rig, grazing, BALL).direction, grazing.unit()) > 2.0
    refs = [Direction(15.2, 90.3), Direction(37.3, 89.8), Direction(60.4, 90.2)]
    shots = {d: shoot(d, seed=k + 1) for k, d in enumerate(refs)}

    def fit_one(light, ball):
        img = shots[light]
        return fit_ball_highlight(img, np.ones(img.shape[:2], bool), cam, rt, ball, light.unit(), (0, 2),
                                  exponent_hint=1000.0)

    ball, cov, chi, fits = locate_ball(fit_one, [(d, d.unit(), 0.01) for d in refs], BALL)
    assert np.hypot(ball.centre_mm[0] - PLACED[0], ball.centre_mm[1] - PLACED[1]) < 0.005, ball.centre_mm
    assert 0 < np.sqrt(np.linalg.eigvalsh(cov).max()) < 0.01 and chi < 3
    assert len(fits) == 3
    assert angle_between(fit(rig, grazing, ball).direction, grazing.unit()) < 0.02


def test_a_highlight_at_the_limb_and_an_led_below_the_horizon_are_refused(rig):
    # the LED across from the camera (40 deg): its bisecting normal is 62.5 deg off the view,
    # beyond a limit of 60
    with pytest.raises(LightDirectionError, match=r"LED 0/1: the highlight sits 2\d deg from the ball's limb"):
        fit(rig, Direction(85.0, 180.0), max_limb_deg=60.0)
    assert fit(rig, Direction(85.0, 180.0)).n_texels > 20          # within the default 70 deg
    shoot, cam, rt = rig
    img = shoot(Direction(30.0, 90.0))
    with pytest.raises(LightDirectionError, match="LED 0/3: below the sample's horizon"):
        fit_ball_highlight(img, np.ones(img.shape[:2], bool), cam, rt, BALL, Direction(95.0, 90.0).unit(), (0, 3))


def test_a_saturated_highlight_is_refused(rig):
    shoot, cam, rt = rig
    light = Direction(30.0, 90.0)
    img = shoot(light)
    sat = img.mean(axis=-1) > 0.2 * float(img.max())
    with pytest.raises(LightDirectionError, match="LED 0/4: the highlight is saturated"):
        fit_ball_highlight(np.minimum(img, 0.2 * img.max()), ~sat, cam, rt, BALL.model_copy(
            update={"centre_mm": PLACED}), light.unit(), (0, 4), saturated=sat)


def test_the_simulated_ball_shadows_the_plate_and_mirrors_the_lit_board():
    """The renderer's ball: the plane behind it (from the LED) is dark, the plane beside it lit;
    the ball's lower part mirrors the lit plate, its upper part the dark room (the highlight
    aside)."""
    sc = Scene(name="ball", effects=["specular"], camera=CameraSpec(resolution=(220, 200))).for_target(BALL)
    r = SceneRenderer(sc, supersample=1)
    geom = r.geometry(camera_pose(Direction(40.0, 0.0), 300.0))
    light = Direction(60.0, 90.0)                     # from +y, 60 deg off the zenith
    img = r.radiance(geom, [(light, 1.0)]).mean(axis=-1)
    p = geom.points3
    plane = geom.hit & ~geom.ball
    behind = plane & (np.abs(p[..., 0]) < 5.0) & (p[..., 1] < -8.0) & (p[..., 1] > -20.0)   # the shadow, -y
    beside = plane & (np.abs(p[..., 0]) > 14.0) & (np.abs(p[..., 0]) < 18.0) & (np.abs(p[..., 1]) < 5.0)
    assert behind.sum() > 20 and beside.sum() > 20
    assert np.all(img[behind] == 0.0) and np.all(img[beside] > 0.0)
    n = geom.normals
    lower = geom.ball & (n[..., 2] < -0.2)            # facing down: mirrors the plate
    upper = geom.ball & (n[..., 2] > 0.9)             # facing up, the highlight aside
    assert lower.sum() > 100 and upper.sum() > 100
    # the plate (albedo 0.01, lit at 60 deg) mirrored at 0.6: about 0.003; the room: black
    assert 1e-3 < img[lower].mean() < 0.05 and np.median(img[upper]) == 0.0
