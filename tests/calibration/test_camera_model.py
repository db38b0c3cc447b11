"""CameraModel: mrcal lens models behind one projection interface, the OpenCV model as one case."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from btfrig.calibration.camera import CameraModel, CameraModelError

K = np.array([[2400.0, 0, 1223.5], [0, 2400.0, 1023.5], [0, 0, 1]])
DIST8 = np.array([-0.21, 0.09, 4e-4, -3e-4, 0.02, 0.01, -0.02, 0.03])
RES = (2448, 2048)
SPLINED = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=6_fov_x_deg=100"


def grid_pixels(res=RES, n=15):
    u, v = np.meshgrid(np.linspace(0, res[0] - 1, n), np.linspace(0, res[1] - 1, n))
    return np.stack([u, v], axis=-1)


def splined_model():
    import mrcal

    n = mrcal.lensmodel_num_params(SPLINED)
    rng = np.random.default_rng(3)
    intr = np.r_[1500.0, 1500.0, 1223.5, 1023.5, rng.normal(0, 0.003, n - 4)]
    return CameraModel(SPLINED, intr, RES, "test")


def test_opencv_model_projects_like_opencv():
    cam = CameraModel.from_opencv(K, DIST8, RES)
    assert cam.lensmodel == "LENSMODEL_OPENCV8" and cam.is_opencv and cam.distorted
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-40, 40, (200, 2)), rng.uniform(250, 350, 200)]
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, DIST8)
    np.testing.assert_allclose(cam.project(p), ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(cam.K, K)
    np.testing.assert_allclose(cam.dist, DIST8)


@pytest.mark.parametrize("which", ["opencv5", "opencv8", "splined"])
def test_unproject_inverts_project_over_the_imager(which):
    cam = {"opencv5": CameraModel.from_opencv(K, DIST8[:5], RES), "opencv8": CameraModel.from_opencv(K, DIST8, RES),
           "splined": splined_model()}[which]
    q = grid_pixels()
    v = cam.unproject(q)
    assert v.shape == q.shape[:-1] + (3,)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(cam.project(v * 300.0), q, atol=1e-6)
    vz = cam.unproject(q, normalize=False)
    np.testing.assert_allclose(vz[..., 2], 1.0)
    np.testing.assert_allclose(cam.normalized(q), vz[..., :2])


@pytest.mark.parametrize("which", ["opencv8", "splined"])
def test_distort_and_undistort_pixels_are_inverse(which):
    cam = CameraModel.from_opencv(K, DIST8, RES) if which == "opencv8" else splined_model()
    q = grid_pixels(n=9)
    ideal = cam.undistort_pixels(q)
    assert np.abs(ideal - q).max() > 1.0          # the lens really distorts
    np.testing.assert_allclose(cam.distort_pixels(ideal), q, atol=1e-6)


def test_pinhole_is_undistorted_and_analytic():
    cam = CameraModel.from_opencv(K, [], RES)
    assert cam.lensmodel == "LENSMODEL_PINHOLE" and not cam.distorted
    q = grid_pixels(n=5)
    np.testing.assert_array_equal(cam.undistort_pixels(q), q)
    v = cam.unproject(q, normalize=False)
    np.testing.assert_allclose(v[..., 0], (q[..., 0] - K[0, 2]) / K[0, 0])


def test_json_round_trip_and_the_older_opencv_form(tmp_path):
    cam = CameraModel.from_opencv(K, DIST8[:5], RES, source="scene nominal")
    d = cam.as_dict()
    assert d["lensmodel"] == "LENSMODEL_OPENCV5" and d["dist"] == DIST8[:5].tolist()
    assert CameraModel.from_dict(json.loads(json.dumps(d))) == cam
    old = {"K": K.tolist(), "dist": DIST8[:4].tolist(), "resolution": list(RES)}
    assert CameraModel.from_dict(old).lensmodel == "LENSMODEL_OPENCV4"
    sp = splined_model()
    assert "dist" not in sp.as_dict()
    assert CameraModel.from_dict(sp.as_dict()) == sp
    p = sp.save(tmp_path / "cam.json")
    assert CameraModel.load(p) == sp


def test_cameramodel_file_round_trip(tmp_path):
    sp = splined_model()
    p = sp.save(tmp_path / "cam.cameramodel")
    back = CameraModel.load(p)
    assert back.lensmodel == SPLINED and back.resolution == RES
    np.testing.assert_allclose(back.intrinsics, sp.intrinsics, rtol=1e-9)
    assert not back.has_uncertainty
    with pytest.raises(CameraModelError, match="no optimisation inputs"):
        back.projection_uncertainty(np.array([0.0, 0.0, 1.0]))


def test_bad_models_are_errors_naming_what(tmp_path):
    with pytest.raises(CameraModelError, match="unknown lens model"):
        CameraModel("LENSMODEL_NOPE", [1, 2, 3, 4], RES)
    with pytest.raises(CameraModelError, match="has 12 intrinsics, got 11"):
        CameraModel("LENSMODEL_OPENCV8", np.ones(11), RES)
    with pytest.raises(CameraModelError, match="dist must have"):
        CameraModel.from_opencv(K, [0.1, 0.2, 0.3], RES)
    with pytest.raises(CameraModelError, match="missing field 'resolution'"):
        CameraModel.from_dict({"K": K.tolist()})
    with pytest.raises(CameraModelError, match="no OpenCV distortion"):
        splined_model().dist
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CameraModelError, match="bad.json: camera model is not valid JSON"):
        CameraModel.load(bad)
    with pytest.raises(CameraModelError, match="missing.cameramodel: camera model file not found"):
        CameraModel.load(tmp_path / "missing.cameramodel")
    junk = tmp_path / "junk.cameramodel"
    junk.write_text("this is not a model")
    with pytest.raises(CameraModelError, match="junk.cameramodel: not a readable"):
        CameraModel.load(junk)
