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
