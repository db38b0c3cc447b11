"""The simulated kaleidoscope camera (sim/kaleidoscope.py): NewYork03's one image, each virtual view
in the region its facets give it ([FH09] ref. [39])."""

from pathlib import Path

import numpy as np
import pytest
from conftest import kaleidoscope_camera

from btfrig.core.directions import Direction
from btfrig.rig.config import load_rig_config
from btfrig.rig.kaleidoscope import NO_VIEW
from btfrig.sim.kaleidoscope import KaleidoscopeCamera
from btfrig.sim.scene import Scene

ROOT = Path(__file__).resolve().parents[2]
LIGHT = [(Direction(30.0, 40.0), 1.0)]


@pytest.fixture(scope="module")
def kaleido():
    cam = kaleidoscope_camera(160, 400.0, supersample=1)     # one ray per pixel: its centre's, as the labels
    return cam, cam.radiance(LIGHT)


def test_the_one_image_shows_each_virtual_cameras_render_in_its_region(kaleido):
    cam, img = kaleido
    labels = cam.image.labels
    assert img.shape == (160, 160, 3) and (img[labels == NO_VIEW] == 0).all()
    assert (cam.image.pixels() > 0).sum() >= 18            # at 160 px some 3-bounce slivers are below a pixel
    seqs = cam.sequences
    for s in [(), (0,), (1, 2), (0, 1, 0)]:                # direct, mirrored once, twice, three times
        k = seqs.index(s)
        m = cam.image.mask(k)
        own = cam.view_radiance(k, LIGHT)                  # the virtual camera's whole image
        assert m.sum() > 20 and np.allclose(img[m], own[m], rtol=1e-5, atol=1e-7), s


def test_each_region_shows_the_sample_point_its_ray_lands_on(kaleido):
    """Independent of the renderer's camera: at every region pixel the diffuse radiance is the
    light's irradiance times the albedo where the traced ray (rig/kaleidoscope.py) meets the sample
    plane; a view placed or mirrored wrongly shows another point's albedo."""
    cam, img = kaleido
    labels, landing = cam.image.labels, cam.image.landing
    on = labels != NO_VIEW
    rgb, _ = cam.maps.lookup(landing[on][:, :2].astype(np.float32)[None])
    expect = cam.scene.lights.intensity * np.cos(np.radians(30.0)) * rgb[0]
    rel = np.abs(img[on] - expect) / expect
    assert on.sum() > 4000 and rel.max() < 1e-3, rel.max()        # measured 1.1e-4 (float32 lookups)
    # a mirrored view flipped the wrong way round would not: compare the one-bounce view mirrored back
    k = cam.sequences.index((0,))
    m = cam.image.mask(k)
    wrong = cam.view_radiance(k, LIGHT)[:, ::-1]
    assert np.median(np.abs(wrong[m] - img[m]) / img[m]) > 0.05


def test_a_mirrored_views_camera_has_the_mirrored_lens():
    """camera_scene(flipped): the scene camera's pixel rays through its distorted lens, mirrored
    (x -> -x and column j -> W - 1 - j): the renderer draws a mirror image through the real lens."""
    from btfrig.sim.render import pixel_rays

    scene = Scene.model_validate({"name": "lens", "effects": ["lens_distortion"],
                                  "camera": {"resolution": [64, 48], "focal_px": 90.0,
                                             "intrinsics": {"fx": 90.0, "fy": 88.0, "cx": 30.0, "cy": 25.0},
                                             "distortion": [-0.2, 0.05, 0.004, -0.006, 0.01]}})
    d = load_rig_config(ROOT / "configs" / "seed" / "newyork03-rig.toml").chain.camera_arrays[0].directions
    cam = KaleidoscopeCamera(scene, d, supersample=1)
    real, mirrored = pixel_rays(scene, 1), pixel_rays(cam.camera_scene(True, None), 1)
    assert np.abs(mirrored[:, ::-1] * [-1.0, 1.0, 1.0] - real).max() < 1e-9
    assert np.abs(pixel_rays(cam.camera_scene(False, None), 1) - real).max() < 1e-12


def test_the_regions_of_a_distorted_lens_are_its_own(kaleido):
    """With lens distortion the regions are traced along each pixel's ray through the lens, as the
    renderer's: every region pixel still shows the albedo where its traced ray lands, and the lens
    moves the regions (a pinhole's would put the pixels' landing points elsewhere)."""
    cam0, _ = kaleido
    d = load_rig_config(ROOT / "configs" / "seed" / "newyork03-rig.toml").chain.camera_arrays[0].directions
    lens = cam0.scene.camera.model_copy(update={"distortion": (-2.5, 0.0, 0.004, -0.006)})   # 4 px at the tube's top
    scene = cam0.scene.model_copy(update={"effects": ["lens_distortion"], "camera": lens})
    cam = KaleidoscopeCamera(scene, d, supersample=1, maps=cam0.maps)
    pinhole = KaleidoscopeCamera(scene.model_copy(update={"effects": []}), d, supersample=1, maps=cam0.maps)
    img = cam.radiance(LIGHT)
    on = cam.image.labels != NO_VIEW
    rgb, _ = cam.maps.lookup(cam.image.landing[on][:, :2].astype(np.float32)[None])
    expect = scene.lights.intensity * np.cos(np.radians(30.0)) * rgb[0]
    rel = np.abs(img[on] - expect) / expect
    assert on.sum() > 1500 and rel.max() < 2e-3, rel.max()
    assert (cam.image.labels != pinhole.image.labels).sum() > 100, (cam.image.labels != pinhole.image.labels).sum()
