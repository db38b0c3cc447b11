"""NewYork03's views rectified out of the one kaleidoscope image through their virtual cameras
(rectify/kaleidoscope.py), compared with the sample's truth."""

import numpy as np
import pytest
from conftest import kaleidoscope_camera

from btfrig.calibration.camera import CameraModel
from btfrig.core.directions import Direction
from btfrig.rectify.kaleidoscope import rectify_view, view_camera
from btfrig.rectify.uncertainty import texel_points

LIGHT = [(Direction(30.0, 40.0), 1.0)]
N_X = 20                   # 2 mm texels on the 40 mm sample


@pytest.fixture(scope="module")
def shot():
    cam = kaleidoscope_camera(240, 600.0, supersample=2)
    scene = cam.scene
    model = CameraModel.from_opencv(scene.camera.K(), [], scene.camera.resolution, source="scene truth")
    # the truth: each texel's mean albedo (8 x 8 points over its square) times the irradiance
    # (Lambertian: the same in every view)
    pts = texel_points(scene.sample.size_mm, N_X)[..., :2]
    pitch = scene.sample.size_mm[0] / N_X
    off = ((np.arange(8) + 0.5) / 8 - 0.5) * pitch
    sub = pts[:, :, None, None, :] + np.stack(np.meshgrid(off, -off), -1)[None, None]
    rgb, _ = cam.maps.lookup(sub.reshape(pts.shape[0], -1, 2).astype(np.float32))
    rgb = rgb.reshape(pts.shape[:2] + (64, 3)).mean(axis=2)
    truth = scene.lights.intensity * np.cos(np.radians(30.0)) * rgb
    return cam, cam.radiance(LIGHT), model, truth


@pytest.mark.parametrize("seq", [(), (0,), (1, 2), (0, 1, 0)])
def test_a_view_cut_out_of_the_one_image_rectifies_to_the_sample(shot, seq):
    cam, img, model, truth = shot
    k = cam.sequences.index(seq)
    texels, ok = rectify_view(cam.image, k, img, model, cam.scene.sample.size_mm, N_X)
    assert texels.shape == truth.shape and ok.sum() >= 25, ok.sum()       # the floor triangle's part of the sample
    rel = np.abs(texels[ok] - truth[ok]) / truth[ok]
    # measured: median 0.4 % (direct, one reflection), 0.8 % (two), 1.1 % (three: 55 deg, the most
    # foreshortened, fewest pixels per texel); 95th percentile 1.9-3.8 %
    assert np.median(rel) < 0.015 and np.percentile(rel, 95) < 0.05, (np.median(rel), np.percentile(rel, 95))


def test_a_mirrored_view_needs_its_mirrored_camera(shot):
    """The one-bounce view's camera is the real one mirrored (principal point cx' = W - 1 - cx); a
    camera off by 5 px reads the wrong texels (measured: 20 % median error)."""
    import cv2

    from btfrig.rectify.warp import apply_map, texel_map

    cam, img, model, truth = shot
    k = cam.sequences.index((0,))
    pv = cam.image.proper_view(k, img)
    assert pv.flipped and view_camera(model, True).intrinsics[2] == pytest.approx(239 - model.intrinsics[2])
    rt = np.r_[cv2.Rodrigues(pv.R)[0].ravel(), pv.t]
    W = model.resolution[0]
    shifted = CameraModel.from_opencv(model.K + np.array([[0, 0, 5.0], [0, 0, 0], [0, 0, 0]]), [], (W, W))
    texels, ok = apply_map(texel_map(shifted, rt, cam.scene.sample.size_mm, N_X), pv.image, pv.valid)
    rel = np.abs(texels[ok] - truth[ok]) / truth[ok]
    assert np.median(rel) > 0.02


def test_the_mirrored_camera_model_is_the_mirror_image_of_the_lens():
    """view_camera(flipped): the real lens (radial, tangential, thin prism) seen in a mirror: a point
    mirrored across the optical axis's vertical plane projects to the mirrored pixel."""
    K = np.array([[800.0, 0, 310.0], [0, 790.0, 245.0], [0, 0, 1]])
    dist = [-0.2, 0.05, 0.003, -0.004, 0.01, 0.0, 0.0, 0.0, 0.002, 0.001, -0.001, 0.0005]   # + s1..s4
    real = CameraModel.from_opencv(K, dist, (640, 480))
    mirror = view_camera(real, True)
    assert view_camera(real, False) is real
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(-0.3, 0.3, (50, 2)), np.ones(50)]
    q, qm = real.project(p), mirror.project(p * [-1.0, 1.0, 1.0])
    assert np.abs(qm - np.c_[639.0 - q[:, 0], q[:, 1]]).max() < 1e-9
