"""The camera readout (binning, region of interest) renders what the full sensor would, binned
or cropped: the same rays, the same lens, the same vignetting."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.core.directions import Direction
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.scene import Scene


def scene(**camera) -> Scene:
    cam = {"resolution": (160, 128), "focal_px": 420.0, "distance_mm": 300.0,
           "distortion": (-0.3, 0.1, 1e-3, -5e-4, 0.0), "vignetting_poly": (-0.2,)}
    cam.update(camera)
    return Scene.model_validate({"name": "readout", "camera": cam,
                                 "effects": ["lens_distortion", "vignetting"]})


def render(s: Scene, supersample: int) -> np.ndarray:
    r = SceneRenderer(s, supersample)
    return r.render(camera_pose(Direction(20, 30), 300.0), [(Direction(35, 200), 1.0)])


def test_binned_image_is_the_box_mean_of_the_full_sensor():
    full = render(scene(), 1)
    binned = render(scene(binning=2), 2)          # the same sub-pixel sample positions
    assert binned.shape == (64, 80, 3)
    ref = full.reshape(64, 2, 80, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(binned, ref, rtol=1e-4, atol=1e-6)


def test_roi_is_a_crop_of_the_full_sensor():
    full = render(scene(), 1)
    roi = render(scene(roi=(32, 16, 96, 64)), 1)
    assert roi.shape == (64, 96, 3)
    np.testing.assert_allclose(roi, full[16:80, 32:128], rtol=1e-5, atol=1e-7)


def test_readout_intrinsics_and_bad_readouts():
    s = scene(roi=(32, 16, 96, 64), binning=2)
    K = s.camera.K()
    assert s.camera.image_size == (48, 32)
    assert K[0, 0] == 210.0 and K[0, 2] == pytest.approx((79.5 - 32 + 0.5) / 2 - 0.5)
    with pytest.raises(ValueError, match="not a multiple of the binning"):
        scene(binning=3)
    with pytest.raises(ValueError, match="does not lie on the 160 x 128 sensor"):
        scene(roi=(100, 0, 96, 64))
