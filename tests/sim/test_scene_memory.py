"""The render memory estimate that refuses oversized jobs stays an upper bound of what a render
really allocates (tracemalloc peak; numpy reports its buffers to tracemalloc)."""

import tracemalloc

import pytest

from btfrig.core.directions import Direction
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.scene import Scene, render_memory_bytes


@pytest.mark.parametrize("res", [128, 320])
def test_render_memory_estimate_is_an_upper_bound(res):
    scene = Scene.model_validate({
        "name": "mem", "effects": ["specular", "sensor_noise", "saturation", "vignetting", "lens_distortion"],
        "camera": {"resolution": [res, res], "focal_px": 3.0 * res, "distance_mm": 600.0,
                   "distortion": [-0.1, 0.01, 0.0, 0.0]}})
    tracemalloc.start()
    try:
        r = SceneRenderer(scene, 2)
        rad = r.radiance(r.geometry(camera_pose(Direction(30.0, 20.0), 600.0)), [(Direction(40.0, 200.0), 1.0)])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert rad.shape == (res, res, 3)
    est = render_memory_bytes(scene, 2)
    assert peak <= est < 4 * peak, (peak, est)
