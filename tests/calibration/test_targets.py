"""ChArUco corners in a rendered image of the board (lens, vignetting): accurate, identified, and a
partly occluded or shadowed board gives fewer corners, never wrong ones."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.calibration.camera import CameraModel
from btfrig.calibration.targets import detect_corners
from btfrig.core.directions import Direction
from btfrig.core.targets import CharucoTarget
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.scene import Scene

TARGET = CharucoTarget()


@pytest.fixture(scope="module")
def rendered():
    scene = Scene.model_validate({
        "name": "charuco", "effects": ["lens_distortion", "vignetting"],
        "camera": {"resolution": [400, 336], "focal_px": 1185.0, "distance_mm": 300.0,
                   "distortion": [-0.36, 0.42, 4e-4, -2.5e-4, -0.9], "vignetting_poly": [-0.12]}})
    s = scene.for_target(TARGET)
    cam = CameraModel.from_opencv(s.camera.K(), s.camera.distortion, s.camera.image_size)
    view = Direction(35, 30)
    pose = camera_pose(view, 300.0)
    img = SceneRenderer(s, 2).render(pose, [(Direction(10, 200), 1.0)])
    W, H = TARGET.size_mm
    g = TARGET.corner_grid().reshape(-1, 3)
    truth = cam.project((pose.R @ (np.c_[g[:, 0] - W / 2, H / 2 - g[:, 1], np.zeros(len(g))] - pose.C).T).T)
    return img, truth


def errors(det, truth):
    return np.linalg.norm(det.px - truth[det.ids], axis=1)


def test_corners_are_found_identified_and_accurate(rendered):
    img, truth = rendered
    det = detect_corners(img, TARGET)
    assert len(det) > 40 and len(set(det.ids.tolist())) == len(det)
    e = errors(det, truth)
    assert np.sqrt(np.mean(e ** 2)) < 0.12 and e.max() < 0.4
    grid = det.grid(TARGET)
    assert grid.shape == (14, 14, 3) and int((grid[..., 2] > 0).sum()) == len(det)


def test_occluded_and_shadowed_board_gives_fewer_but_correct_corners(rendered):
    img, truth = rendered
    full = detect_corners(img, TARGET)
    occluded = img.copy()
    occluded[:, : img.shape[1] // 2] = 0.0            # half the board behind something
    shadowed = img.copy()
    shadowed[img.shape[0] // 2:] *= 0.2               # half of it in a deep shadow
    for im, fewer in ((occluded, True), (shadowed, False)):
        det = detect_corners(im, TARGET)
        assert 0 < len(det) <= len(full)
        if fewer:
            assert len(det) < 0.75 * len(full)
        e = errors(det, truth)
        # a corner within a few px of the shadow's edge sits on an intensity step that moves its
        # saddle point (about 0.5 px here); a misidentified corner would be a square off (> 20 px)
        far = np.abs(det.px[:, 1] - img.shape[0] // 2) > 3.0
        assert e.max() < 1.0 and e[far].max() < 0.5
    assert len(detect_corners(np.zeros_like(img), TARGET)) == 0


def _phase_amplitude(det, truth) -> np.ndarray:
    """Per axis, the amplitude of the corners' error that goes with sin(2 pi f), f the true
    corner's fractional position from its pixel's centre (a detector's pixel locking)."""
    q = truth[det.ids]
    s = np.sin(2 * np.pi * (q - np.round(q)))
    e = det.px - q
    return np.sum(e * s, axis=0) / np.sum(s * s, axis=0)


def test_corner_error_does_not_depend_on_where_the_corner_falls_in_its_pixel(rendered):
    """The edges' crossing (area sums across each edge) is free of cv2.cornerSubPix's pixel locking
    (about 0.035 sin(2 pi f) px on this sharp render, the same at every calibration of a rig that
    poses the board the same way), and closer to the true projections by far."""
    img, truth = rendered
    new = detect_corners(img, TARGET)
    old = detect_corners(img, TARGET, edges=False)
    assert len(new) >= len(old) - 2
    amp_new, amp_old = _phase_amplitude(new, truth), _phase_amplitude(old, truth)
    assert np.all(np.abs(amp_old) > 0.02), amp_old                # the saddle point's locking, measured
    assert np.all(np.abs(amp_new) < 0.004), amp_new
    rms = np.sqrt(np.mean((new.px - truth[new.ids]) ** 2, axis=0))
    assert np.all(rms < 0.01), rms
    assert np.all(np.sqrt(np.mean((old.px - truth[old.ids]) ** 2, axis=0)) > 2 * rms)


def test_a_raw_frame_read_as_its_balanced_mosaic_keeps_the_corners_exact(rendered, tmp_path):
    """A Bayer frame of the board (red and blue sites at half green's level): board_image gives
    every pixel a sample of the board, so the edges' crossings stay exact; the bilinear demosaic
    interpolates red and blue from a 2-pixel lattice and puts its aliasing back."""
    from btfrig.calibration.targets import board_image
    from btfrig.rig.camera import decode_raw, demosaic_linear
    from btfrig.rig.dng import dng_bytes

    img, truth = rendered
    tint = img * np.array([0.5, 1.0, 0.7], np.float32)
    scene = Scene.model_validate({"name": "raw", "effects": []})
    from btfrig.sim.sensor import expose

    t = 0.6 * (scene.sensor.white_level - scene.sensor.black_level) / (float(np.percentile(tint, 99.5))
                                                                        * scene.sensor.dn_per_radiance_s)
    mosaic = expose(scene, tint, t, np.random.default_rng(0))
    s = scene.sensor
    p = tmp_path / "board.dng"
    p.write_bytes(dng_bytes(mosaic, s.bayer, s.black_level, s.white_level, t))
    frame = decode_raw(p, t)
    grey = board_image(frame)
    assert grey.shape == mosaic.shape and grey.dtype == np.float32
    det = detect_corners(grey, TARGET)
    rms = np.sqrt(np.mean((det.px - truth[det.ids]) ** 2, axis=0))
    assert len(det) > 40 and np.all(rms < 0.015), rms
    rgb = detect_corners(demosaic_linear(frame), TARGET)
    assert np.sqrt(np.mean((rgb.px - truth[rgb.ids]) ** 2)) > 1.5 * np.sqrt(np.mean(rms ** 2))
