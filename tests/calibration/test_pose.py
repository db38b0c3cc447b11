"""solve_pose: a target's pose through any lens model, with its covariance; degenerate input refused."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from btfrig.calibration.camera import CameraModel
from btfrig.calibration.pose import PoseError, solve_pose

K = np.array([[2400.0, 0, 1223.5], [0, 2400.0, 1023.5], [0, 0, 1]])
DIST = np.array([-0.21, 0.09, 4e-4, -3e-4, 0.02])


def board_points(n=6, pitch=10.0):
    x, y = np.meshgrid((np.arange(n) - (n - 1) / 2) * pitch, (np.arange(n) - (n - 1) / 2) * pitch)
    return np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]


def observe(cam, rt, pts, noise=0.0, seed=0):
    R = cv2.Rodrigues(rt[:3])[0]
    q = cam.project(pts @ R.T + rt[3:])
    return q + np.random.default_rng(seed).normal(0, noise, q.shape)


def test_recovers_the_pose_through_a_distorted_model():
    cam = CameraModel.from_opencv(K, DIST, (2448, 2048))
    rt = np.array([0.4, -0.2, 0.1, 5.0, -3.0, 320.0])
    pts = board_points()
    fit = solve_pose(cam, pts, observe(cam, rt, pts))
    np.testing.assert_allclose(fit.rt, rt, atol=1e-8)
    assert fit.rms_px < 1e-6


def test_covariance_matches_the_scatter_of_noisy_solves():
    cam = CameraModel.from_opencv(K, DIST, (2448, 2048))
    rt = np.array([0.3, 0.1, 0.0, 0.0, 0.0, 300.0])
    pts = board_points()
    fits = [solve_pose(cam, pts, observe(cam, rt, pts, 0.3, seed), sigma_px=0.3) for seed in range(60)]
    scatter = np.std([f.rt for f in fits], axis=0)
    predicted = np.sqrt(np.diag(fits[0].cov_rt))
    np.testing.assert_allclose(scatter, predicted, rtol=0.35)
    est = np.mean([f.sigma_px for f in [solve_pose(cam, pts, observe(cam, rt, pts, 0.3, s)) for s in range(10)]])
    assert 0.25 < est < 0.35
    assert 0 < fits[0].direction_stdev_deg() < 0.5


def test_too_few_or_collinear_points_are_refused():
    cam = CameraModel.from_opencv(K, DIST, (2448, 2048))
    pts = board_points()
    q = observe(cam, np.array([0.1, 0, 0, 0, 0, 300.0]), pts)
    with pytest.raises(PoseError, match="3 points observed"):
        solve_pose(cam, pts[:3], q[:3])
    line = np.c_[np.linspace(-20, 20, 8), np.zeros(8), np.zeros(8)]
    with pytest.raises(PoseError, match="lie on a line"):
        solve_pose(cam, line, observe(cam, np.array([0.1, 0, 0, 0, 0, 300.0]), line))
