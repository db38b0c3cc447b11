"""Noise-free renders of the standard board for the fiducial, pose and refinement tests
(imported by those test modules; a module of its own, not a conftest, whose name pytest's
default import mode would clash with tests/conftest.py)."""

import numpy as np
import pytest
from btfrig.calibration.camera import CameraModel
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.scene import Scene

from btfrig.core.directions import Direction

BOARD_SCENE = {
    "name": "board", "seed": 2, "effects": ["specular"],
    "sample": {"size_mm": [40.0, 40.0], "material": {
        "specular": 0.0, "roughness": 0.3,
        "diffuse": {"kind": "blobs", "base": [0.6, 0.45, 0.3], "alt": [0.2, 0.3, 0.5], "scale_mm": 3.0}}},
    "camera": {"resolution": [400, 400], "focal_px": 1167.0, "distance_mm": 300.0},
}


class Board:
    """A renderer of the board scene with the true camera, for images and their true poses."""

    def __init__(self, upd=None):
        self.scene = Scene.model_validate({**BOARD_SCENE, **(upd or {})})
        self.renderer = SceneRenderer(self.scene)
        self.camera = CameraModel.from_opencv(self.scene.camera.K(), list(self.scene.camera.distortion),
                                              self.scene.camera.resolution)

    def pose(self, theta, phi):
        return camera_pose(Direction(theta, phi), self.scene.camera.distance_mm)

    def render(self, theta, phi, light=(30.0, 200.0)):
        pose = self.pose(theta, phi)
        img = self.renderer.radiance(self.renderer.geometry(pose), [(Direction(*light), 1.0)])
        return img, pose

    def true_px(self, pose, board_mm):
        p = np.c_[board_mm, np.zeros(len(board_mm))]
        return self.camera.project((pose.R @ (p - pose.C).T).T)


@pytest.fixture(scope="module")
def board():
    return Board()


def rt_of(pose):
    import cv2

    return np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t]
