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


def test_component_wise_shading_is_numpys_broadcasting_bit_for_bit():
    """The renderer's sums and products over the three components of every point, done component
    by component, are numpy's broadcast expressions exactly (float32 and float64, a light of shape
    (3,) or per point, a last axis of 1 broadcast): no frame changes by a bit."""
    from btfrig.sim.render import _add_rows, _times_rows

    rng = np.random.default_rng(5)
    v32 = rng.normal(size=(7, 9, 3)).astype(np.float32)
    s32 = rng.random((7, 9)).astype(np.float32)
    l32 = np.broadcast_to(np.array([0.3, -0.2, 0.9], np.float32), v32.shape)
    for a, s in ((v32, s32), (v32.astype(np.float64), s32), (v32, s32.astype(np.float64))):
        got = _times_rows(a, s)
        assert got.dtype == (a * s[..., None]).dtype and np.array_equal(got, a * s[..., None])
    for a, b in ((l32, v32), (np.array([0.3, -0.2, 0.9]), v32), (v32, s32[..., None]),
                 (v32.astype(np.float64), l32)):
        want = a + b
        got = _add_rows(a, b)
        assert got.shape == want.shape and got.dtype == want.dtype and np.array_equal(got, want)


def test_view_geometry_and_shading_are_the_plain_formulas():
    """A view's surface points, view vectors and one light's radiance against the plain numpy
    expressions of the renderer's model (rays through the board plane z = 0, unit vectors to the
    camera, cos(theta_i) (albedo + Blinn-Phong lobe)): bit for bit."""
    from btfrig.sim.brdf import blinn_phong_exponent
    from btfrig.sim.render import pixel_rays

    flat = Scene.model_validate(FLAT)
    r = SceneRenderer(flat)
    pose = camera_pose(Direction(35.0, 120.0), 300.0)
    g = r.geometry(pose)
    rays = pixel_rays(flat, g.supersample) @ pose.R
    t = -pose.C[2] / rays[..., 2]
    hit = (rays[..., 2] < -1e-9) & (t > 0)
    p3 = pose.C + t[..., None] * rays
    p3[..., 2] = 0.0
    p3[~hit] = np.nan
    assert np.array_equal(g.hit, hit) and np.array_equal(g.points3, p3, equal_nan=True)
    vv = pose.C - np.where(hit[..., None], p3, 0.0)
    vv /= np.sqrt(np.einsum("...k,...k->...", vv, vv))[..., None]
    vv[~hit] = (0.0, 0.0, 1.0)
    assert np.array_equal(g.view_vec, vv.astype(np.float32))
    light = Direction(40.0, 10.0)
    lv = np.broadcast_to(light.unit().astype(np.float32), g.view_vec.shape)
    mat = flat.sample.material
    cos_i = np.clip(lv[..., 2], 0.0, None)
    hv = lv + g.view_vec
    hv = hv / np.maximum(np.sqrt(np.einsum("...k,...k->...", hv, hv)), 1e-12)[..., None]
    n_u = blinn_phong_exponent(mat.roughness)
    lobe = (n_u + 2.0) / 2.0 * np.clip(hv[..., 2], 0.0, 1.0) ** n_u
    L = g.albedo * cos_i[..., None] + (g.specular_mask * mat.specular * lobe * cos_i
                                       * (g.view_vec[..., 2] > 0).astype(np.float32))[..., None]
    L *= np.float32(flat.lights.intensity)
    L[~g.hit] = 0.0
    want = cv2.resize(np.ascontiguousarray(L, np.float32), (L.shape[1] // 2, L.shape[0] // 2),
                      interpolation=cv2.INTER_AREA)
    assert np.array_equal(r.radiance(g, [(light, 1.0)]), want)
