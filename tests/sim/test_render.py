"""The two render paths: the analytic numpy renderer and the pyrender visibility path agree on a
flat sample within the sensor noise; on a relief pyrender's masking and shadows have the right
geometry."""

import cv2
import numpy as np
import pytest
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.scene import Scene

from btfrig.core.directions import Direction

FLAT = {"name": "flat", "seed": 2, "effects": ["specular"],
        "sample": {"size_mm": [40.0, 40.0], "material": {"specular": 0.2, "roughness": 0.3,
                   "diffuse": {"kind": "blobs", "base": [0.6, 0.45, 0.3], "alt": [0.2, 0.3, 0.5], "scale_mm": 5.0}}},
        "camera": {"resolution": [128, 128], "focal_px": 373.0, "distance_mm": 300.0}}


def test_analytic_and_pyrender_agree_on_a_flat_sample_within_noise():
    flat = Scene.model_validate(FLAT)
    a = SceneRenderer(flat)
    g = SceneRenderer(flat.with_effects(["specular", "masking", "shadows"]))
    assert (a.path, g.path) == ("analytic", "pyrender")
    s = flat.sensor
    worst = []
    for v, l in [((0, 0), (45, 90)), ((30, 0), (30, 180)), ((60, 135), (70, 300)), ((75, 250), (85, 60))]:
        pose = camera_pose(Direction(*v), 300.0)
        ia = a.render(pose, [(Direction(*l), 1.0)])
        ig = g.render(pose, [(Direction(*l), 1.0)])
        # shot noise of a well-exposed frame (mean signal at half of full scale)
        t = 0.5 * (s.white_level - s.black_level) / s.dn_per_radiance_s / max(float(ia.mean()), 1e-6)
        electrons = ia * t * s.dn_per_radiance_s * s.full_well_e / (s.white_level - s.black_level)
        sigma = np.sqrt(electrons + s.read_noise_e ** 2) / np.maximum(electrons, 1e-9) * ia   # radiance units
        d = np.abs(ia - ig)
        lit = ia > 0.02 * ia.max()
        worst.append((float(np.mean(d[lit] / sigma[lit])), float(np.percentile(d[lit] / sigma[lit], 99.5))))
        assert abs(ig.mean() / ia.mean() - 1) < 1e-3, (v, l)
    assert max(w[0] for w in worst) < 0.05, worst     # mean difference: 5 % of one noise sigma
    assert max(w[1] for w in worst) < 1.0, worst      # nearly every pixel within one sigma


def _block_scene(tmp_path, effects, amp=1.0):
    img = np.zeros((400, 400), np.uint8)
    img[150:250, 150:250] = 255                      # a 10 x 10 mm block in the middle
    p = tmp_path / "block.png"
    cv2.imwrite(str(p), img)
    return Scene.model_validate({
        "name": "block", "effects": effects,
        "sample": {"size_mm": [40.0, 40.0], "height": {"kind": "image", "image": str(p), "amplitude_mm": amp,
                                                       "pitch_mm": 0.1, "border_mm": 0.0},
                   "material": {"diffuse": {"kind": "constant", "base": [0.5, 0.5, 0.5]}}},
        "camera": {"resolution": [200, 200], "focal_px": 1000.0, "distance_mm": 300.0}})


def test_shadow_of_a_block_has_the_length_of_its_height(tmp_path):
    scene = _block_scene(tmp_path, ["shadows", "masking"])
    r = SceneRenderer(scene)
    l = Direction(60, 0).unit()                # light from +x: the shadow falls towards -x
    x0 = -5.0                                  # the block's -x wall
    L = 1.0 * np.tan(np.radians(60))           # 1.73 mm
    xs = np.array([x0 - 0.3, x0 - L + 0.3, x0 - L - 0.3, x0 - 3.0, 5.5])
    pts = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=-1)
    sh = r.raster.shadowed(l, pts, None)
    assert sh.tolist() == [True, True, False, False, False]
    top = np.array([[0.0, 0.0, 1.0], [4.5, 4.5, 1.0]])
    assert not r.raster.shadowed(l, top, None).any()      # the block's top is lit
    # in the image: the shadow strip is black, the board beside it is not
    pose = camera_pose(Direction(0, 0), 300.0)
    g = r.geometry(pose)
    img = r.radiance(g, [(Direction(60, 0), 1.0)])
    K = scene.camera.K()
    pix = (pose.R @ (np.array([x0 - 0.9, 0.0, 0.0]) - pose.C))
    u, v = (K @ (pix / pix[2]))[:2]
    assert img[int(round(v)), int(round(u))].max() == 0.0
    pix = (pose.R @ (np.array([x0 - 3.0, 0.0, 0.0]) - pose.C))
    u, v = (K @ (pix / pix[2]))[:2]
    assert img[int(round(v)), int(round(u))].min() == pytest.approx(0.5 * 0.5, rel=0.02)


def test_masking_hides_what_is_behind_the_block(tmp_path):
    scene = _block_scene(tmp_path, ["masking"])
    r = SceneRenderer(scene, supersample=1)
    g = r.geometry(camera_pose(Direction(60, 180), 300.0))   # camera on the -x side, looking towards +x
    p = g.points3[g.hit]
    on_sample = (np.abs(p[:, 0]) < 19) & (np.abs(p[:, 1]) < 19)
    p = p[on_sample]
    h = scene.sample.height.amplitude_mm
    inside = (np.abs(p[:, 0]) < 4.8) & (np.abs(p[:, 1]) < 4.8)
    assert np.allclose(p[inside, 2], h, atol=0.02)                  # the block's top, at its height
    hidden = (p[:, 0] > 5.3) & (p[:, 0] < 5.0 + h * np.tan(np.radians(60)) - 0.3) & (np.abs(p[:, 1]) < 4)
    assert not hidden.any()                                          # the strip behind it is not seen
    visible_far = (p[:, 0] > 5.0 + h * np.tan(np.radians(60)) + 0.5) & (p[:, 0] < 9) & (np.abs(p[:, 1]) < 4)
    assert visible_far.sum() > 20
    # without masking the same rays meet the plane: the strip is "seen" (what masking removes)
    g0 = SceneRenderer(scene.with_effects([]), supersample=1).geometry(camera_pose(Direction(60, 180), 300.0))
    q = g0.points3[g0.hit]
    assert ((q[:, 0] > 5.3) & (q[:, 0] < 6.0) & (np.abs(q[:, 1]) < 4)).any()
