"""The simulator's effects: each runs only when the scene lists it, and each does what its model
says (values computed and checked, not just "it ran")."""

import subprocess
import sys

import numpy as np
import pytest
from btfrig.sim import effects as fx
from btfrig.sim.render import AlbedoMaps, SceneRenderer, camera_pose, view_geometry
from btfrig.sim.scene import EFFECTS, Scene
from conftest import ROOT

from btfrig.core.directions import Direction


def tiny(effects=(), res=96, **upd) -> Scene:
    data = {"name": "tiny", "seed": 1, "effects": list(effects),
            "sample": {"size_mm": [40.0, 40.0], "material": {"specular": 0.2, "roughness": 0.3,
                       "diffuse": {"kind": "checker", "base": [0.6, 0.5, 0.4], "alt": [0.2, 0.3, 0.4],
                                   "scale_mm": 5.0}}},
            "camera": {"resolution": [res, res], "focal_px": 280.0 * res / 96, "distance_mm": 300.0}}
    for k, v in upd.items():
        data[k] = v
    return Scene.model_validate(data)


def _boom(*a, **k):
    raise AssertionError("an effect the scene did not ask for was run")


def test_unrequested_effect_code_is_not_run(monkeypatch):
    """Every effect function (and the rasteriser) raises: a scene listing none of them still renders."""
    import btfrig.sim.gl as gl
    import btfrig.sim.heightfield as heightfield
    for name in ("undistort_normalized", "depth_along_rays", "anisotropic_lobe", "led_falloff", "indirect_radiance",
                 "indirect_grid", "vignetting_map", "vibration_kernel", "apply_kernel", "perturb_joints",
                 "perturb_direction"):
        monkeypatch.setattr(fx, name, _boom)
    monkeypatch.setattr(gl, "Rasterizer", _boom)
    monkeypatch.setattr(heightfield, "sky_visibility", _boom)
    scene = tiny(["specular", "sensor_noise", "saturation", "lens_distortion"], camera={
        "resolution": [64, 64], "focal_px": 190.0, "distance_mm": 300.0, "distortion": [-0.1, 0.0, 0.0, 0.0]}
                 ).with_effects(["specular", "sensor_noise", "saturation"])   # coefficients present, effect off
    from btfrig.sim.rig import SimulatedRig

    rig = SimulatedRig(scene)
    rig.connect()
    rig.move_to(Direction(30, 0), Direction(40, 180))
    rig.light_on(Direction(40, 180))
    img = rig.renderer.render(rig.pose(Direction(30, 0)), [(Direction(40, 180), 1.0)])
    assert img.mean() > 0.05 and rig.renderer.path == "analytic"
    # ... and asking for one of them does run it
    with pytest.raises(AssertionError, match="did not ask for"):
        SceneRenderer(scene.with_effects(["vignetting"])).render(rig.pose(Direction(30, 0)), [(Direction(40, 180), 1.0)])


@pytest.mark.slow
def test_analytic_scene_never_imports_pyrender():
    code = ("import sys\nfrom btfrig.sim.scene import load_scene\nfrom btfrig.sim.rig import SimulatedRig\n"
            "from btfrig.core.directions import Direction\n"
            f"s = load_scene(r'{ROOT / 'configs/scenes/flat.toml'}')\n"
            "from btfrig.sim.cost import at_resolution\n"
            # the material effects only: the lens and vignetting stages live in sim/effects.py
            "s = at_resolution(s, 64).with_effects(['specular', 'sensor_noise', 'saturation'])\n"
            "r = SimulatedRig(s); r.connect(); r.move_to(Direction(30, 0), Direction(30, 180))\n"
            "r.light_on(Direction(30, 180)); img = r.renderer.render(r.pose(Direction(30, 0)), [(Direction(30, 180), 1.0)])\n"
            "assert img.mean() > 0\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pyrender', 'OpenGL', 'trimesh') "
            "or m.startswith('btfrig.sim')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    mods = eval(out.stdout.strip())
    assert not [m for m in mods if m.split(".")[0] in ("pyrender", "OpenGL", "trimesh")]
    assert "btfrig.sim.render" in mods        # the listing does see the simulator's modules
    assert "btfrig.sim.gl" not in mods and "btfrig.sim.effects" not in mods


@pytest.mark.slow
def test_every_effect_changes_the_image_where_it_applies():
    """With each effect switched on alone the render differs from the effect-free one (on a scene
    built so that every effect has something to act on)."""
    base = tiny(["lens_distortion"], res=64, sample={"size_mm": [40.0, 40.0], "height": {"kind": "procedural", "pattern": "ridges",
                                    "amplitude_mm": 0.8, "scale_mm": 3.0, "pitch_mm": 0.2},
                                    "material": {"specular": 0.3, "roughness": 0.2}},
                camera={"resolution": [64, 64], "focal_px": 190.0, "distance_mm": 300.0,
                        "distortion": [-0.2, 0.05, 0.0, 0.0]}).with_effects([])
    view, light = Direction(40, 0), Direction(70, 180)
    ref = SceneRenderer(base).render(camera_pose(view, 300.0), [(light, 1.0)])
    image_effects = ["masking", "shadows", "specular", "interreflection", "lens_distortion", "vignetting",
                     "light_falloff"]
    for e in image_effects:
        img = SceneRenderer(base.with_effects([e])).render(camera_pose(view, 300.0), [(light, 1.0)])
        rel = np.abs(img - ref).mean() / ref.mean()
        assert rel > 2e-3, (e, rel)
    assert set(image_effects) | {"sensor_noise", "saturation", "positioning_error", "vibration_blur", "led_drift",
                                 "sample_slip"} == set(EFFECTS)


def test_light_falloff_inverse_square_and_cone():
    s = tiny(["light_falloff"], lights={"intensity": 1.0, "distance_mm": 400.0, "cone_half_angle_deg": 20.0})
    l = Direction(0, 0).unit()
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 100.0], [400 * np.tan(np.radians(20)), 0.0, 0.0]])
    lv, gain = fx.led_falloff(s, l, pts, np.ones(3, bool))
    assert gain[0] == pytest.approx(1.0)
    assert gain[1] == pytest.approx((400 / 300) ** 2, rel=1e-6)       # inverse square, on the axis
    r2 = 400 ** 2 / np.cos(np.radians(20)) ** 2
    assert gain[2] == pytest.approx(400 ** 2 / r2 * 0.5, rel=1e-5)   # half power at the cone's half-angle
    assert np.allclose(np.linalg.norm(lv, axis=1), 1)
    assert lv[2, 0] < 0                                              # direction towards the LED


def test_vignetting_is_cos4_times_polynomial():
    s = tiny(["vignetting"], camera={"resolution": [64, 48], "focal_px": 50.0, "distance_mm": 300.0,
                                     "vignetting_poly": [-0.2]})
    v = fx.vignetting_map(s)
    K = s.camera.K()
    assert v.shape == (48, 64)
    assert v[int(K[1, 2]), int(K[0, 2])] == pytest.approx(1.0, abs=1e-3)
    u, w = 0, 0
    xn, yn = (u - K[0, 2]) / 50.0, (w - K[1, 2]) / 50.0
    r2 = ((u - K[0, 2]) ** 2 + (w - K[1, 2]) ** 2) / (32 ** 2 + 24 ** 2)
    assert v[0, 0] == pytest.approx((1 + xn ** 2 + yn ** 2) ** -2 * (1 - 0.2 * r2), rel=1e-5)


def test_vibration_blur_only_before_settle_and_conserves_energy():
    s = tiny(["vibration_blur"], vibration={"amplitude_px": 4.0, "frequency_hz": 10.0, "settle_s": 0.3,
                                            "direction_deg": 0.0})
    k = fx.vibration_kernel(s.vibration, 0.01, 0.05)
    assert k is not None and k.sum() == pytest.approx(1.0, abs=1e-6)
    assert k.shape[0] >= 5 and np.count_nonzero(k.sum(axis=1)) <= 2   # a line along image x
    assert fx.vibration_kernel(s.vibration, 0.31, 0.05) is None      # settled: no blur, no cost
    img = np.zeros((32, 32, 3), np.float32)
    img[16, 16] = 1.0
    out = fx.apply_kernel(img, k)
    assert out.sum() == pytest.approx(3.0, rel=1e-5) and out[16].max() < 0.9


def test_positioning_error_is_seeded_and_sized():
    s = tiny(["positioning_error"], positioning={"sigma_deg": 0.5, "sigma_mm": 2.0})
    errs = []
    for k in range(400):
        j = {"turntable": float(k), "camera": 100.0 + k}
        p = fx.perturb_joints(s, j, {"camera"})
        assert p == fx.perturb_joints(s, j, {"camera"})                # same target, same landing
        errs.append((p["turntable"] - j["turntable"], p["camera"] - j["camera"]))
    e = np.array(errs)
    assert np.std(e[:, 0]) == pytest.approx(0.5, rel=0.15) and np.std(e[:, 1]) == pytest.approx(2.0, rel=0.15)
    d = fx.perturb_direction(s, Direction(40, 30), "view", (40, 30))
    ang = np.degrees(np.arccos(np.clip(d.unit() @ Direction(40, 30).unit(), -1, 1)))
    assert 0 < ang < 3


def test_lens_distortion_is_undone_by_the_true_camera_model():
    """Render a distorted image; warp it through the true model (what rectification does) and the
    board plane comes back where the pinhole model puts it."""
    import cv2
    from btfrig.calibration.camera import CameraModel

    dist = [-0.25, 0.08, 0.001, -0.001, 0.0]
    s = tiny(["lens_distortion"], res=128, camera={"resolution": [128, 128], "focal_px": 380.0, "distance_mm": 300.0,
                                                    "distortion": dist})
    s0 = s.with_effects([])
    pose = camera_pose(Direction(20, 0), 300.0)
    maps = AlbedoMaps(s)
    gd = view_geometry(s, maps, pose, 1)
    g0 = view_geometry(s0, maps, pose, 1)
    cam = CameraModel.from_opencv(s.camera.K(), np.array(dist), (128, 128))
    # the distorted image's sample at distort(p) sees the board point the pinhole image sees at p
    u, v = np.meshgrid(np.arange(20, 108, 4.0), np.arange(20, 108, 4.0))
    dpx = cam.distort_pixels(np.stack([u, v], axis=-1))
    mx, my = dpx[..., 0].astype(np.float32), dpx[..., 1].astype(np.float32)
    xs = cv2.remap(gd.points_mm[..., 0].astype(np.float32), mx, my, cv2.INTER_LINEAR)
    ys = cv2.remap(gd.points_mm[..., 1].astype(np.float32), mx, my, cv2.INTER_LINEAR)
    p0 = g0.points_mm[v.astype(int), u.astype(int)]
    assert np.abs(xs - p0[..., 0]).max() < 0.01 and np.abs(ys - p0[..., 1]).max() < 0.01
    assert np.abs(gd.points_mm - g0.points_mm)[np.isfinite(gd.points_mm)].max() > 0.5   # it is distorted


def test_anisotropic_lobe_reduces_to_blinn_phong_and_stretches():
    s_iso = tiny(["specular"])
    s_an = tiny(["specular"], sample={"size_mm": [40.0, 40.0], "material": {"specular": 0.5, "roughness": 0.2,
                                      "anisotropy": 0.5, "anisotropy_angle_deg": 0.0}})
    mat = s_an.sample.material
    hv = np.array([[0.0, 0.0, 1.0], [np.sin(0.1), 0, np.cos(0.1)], [0, np.sin(0.1), np.cos(0.1)]])
    lobe = fx.anisotropic_lobe(mat, hv, hv[:, 2], None, 0.2)
    n_u = 2 / 0.2 ** 2 - 2
    n_v = 2 / 0.4 ** 2 - 2
    assert lobe[0] == pytest.approx(np.sqrt((n_u + 2) * (n_v + 2)) / 2, rel=1e-6)
    assert lobe[1] == pytest.approx(np.sqrt((n_u + 2) * (n_v + 2)) / 2 * np.cos(0.1) ** n_u, rel=1e-6)
    assert lobe[2] == pytest.approx(np.sqrt((n_u + 2) * (n_v + 2)) / 2 * np.cos(0.1) ** n_v, rel=1e-6)
    assert lobe[2] > lobe[1]       # broader across the grain
    assert s_iso.sample.material.anisotropy == 0


@pytest.mark.slow
def test_interreflection_adds_light_only_in_cavities():
    """The one-bounce approximation: nothing on a plane; on a relief only where the sky is hidden
    (1 - V > 0), never more than the local mean lit radiance times the hidden fraction."""
    from btfrig.sim.heightfield import height_map, sky_visibility

    flat = tiny(["interreflection"], res=48)
    pose, light = camera_pose(Direction(0, 0), 300.0), [(Direction(30, 0), 1.0)]
    assert np.array_equal(SceneRenderer(flat).render(pose, light), SceneRenderer(flat.with_effects([])).render(pose, light))
    relief = {"size_mm": [40.0, 40.0], "height": {"kind": "procedural", "pattern": "ridges", "amplitude_mm": 1.0,
                                                  "scale_mm": 2.0, "pitch_mm": 0.1, "border_mm": 0.0},
              "material": {"diffuse": {"kind": "constant", "base": [0.8, 0.8, 0.8]}}}
    s = tiny(["interreflection"], res=48, sample=relief)
    hm = height_map(s.sample.height, (40.0, 40.0), s.seed)
    V = sky_visibility(hm)
    xs, _ = hm.grid_xy()
    crest, groove = int(np.argmin(np.abs(xs - 0.0))), int(np.argmin(np.abs(xs - 1.0)))   # cos ridges: crest at 0
    assert V[200, crest] > 0.99 and V[200, groove] < 0.9
    maps = AlbedoMaps(s)
    grid = fx.indirect_grid(s, maps, None, Direction(0, 0).unit())
    assert grid[200, crest].max() < 1e-3 and grid[200, groove].min() > 0.01
    assert np.all(grid[..., 0] <= (1 - V) * 0.8 + 1e-6)     # rho E <= 0.8 x 1 under a light from the zenith


def test_led_drift_is_linear_in_time_and_temperature():
    s = tiny(["led_drift"], drift={"per_hour": -0.1, "per_degC": -0.004})
    assert fx.led_output(s, 0.0, 25.0) == 1.0
    assert fx.led_output(s, 1800.0, 25.0) == pytest.approx(0.95)
    assert fx.led_output(s, 0.0, 45.0) == pytest.approx(0.92)
    assert fx.led_output(s, 3600.0, 35.0) == pytest.approx(0.9 * 0.96)
    assert fx.led_output(s, 1e6, 25.0) == 0.0                        # never negative


def test_a_slipped_sample_moves_over_the_board_which_stays():
    from btfrig.sim.render import AlbedoMaps

    s = tiny([], sample={"size_mm": [40.0, 40.0], "material": {"diffuse": {"kind": "stripes", "scale_mm": 4.0}}},
             slip={"mm": 0.3, "direction_deg": 0.0, "at_s": 100.0})
    assert fx.slip_offset(s, 99.0) == (0.0, 0.0)
    assert fx.slip_offset(s, 100.0) == (0.3, 0.0)
    ramp = s.model_copy(update={"slip": s.slip.model_copy(update={"ramp_s": 50.0, "direction_deg": 90.0})})
    assert fx.slip_offset(ramp, 125.0) == pytest.approx((0.0, 0.15), abs=1e-6)
    maps = AlbedoMaps(s)
    xs = np.linspace(-15.0, 15.0, 301)
    inside = np.stack([xs, np.zeros_like(xs)], axis=-1)[None]
    board = np.array([[[s.board.ring_mm / 2 + 1.0, 0.0]]])
    before, _ = maps.lookup(inside)
    b0, _ = maps.lookup(board)
    maps.slip_mm = (0.3, 0.0)
    after, mask = maps.lookup(inside)
    b1, _ = maps.lookup(board)
    assert np.allclose(b0, b1)                                       # the board does not move
    # the texture at x is what was at x - 0.3 mm (3 samples of 0.1 mm)
    assert np.allclose(after[0, 3:], before[0, :-3], atol=1e-5)
    assert not np.allclose(after, before, atol=1e-3) and mask.min() == 1.0


def test_undistortion_split_over_the_cores_is_the_single_call():
    """A large grid is undistorted in parts on the machine's cores: every point as OpenCV gives
    it in one call (each point is iterated on its own)."""
    import cv2

    K = np.array([[400.0, 0.0, 201.3], [0.0, 400.0, 148.7], [0.0, 0.0, 1.0]])
    dist = np.array([-0.36, 0.42, 4.0e-4, -2.5e-4, -0.9])
    U, V = np.meshgrid(np.arange(400) + 0.25, np.arange(300) - 0.25)
    assert U.size >= fx.UNDISTORT_SPLIT_POINTS
    x, y = fx.undistort_normalized(U, V, K, dist)
    pts = np.stack([U.ravel(), V.ravel()], axis=-1).reshape(-1, 1, 2)
    one = cv2.undistortPoints(pts, K, dist, R=None, P=None,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)).reshape(-1, 2)
    assert np.array_equal(x.ravel(), one[:, 0]) and np.array_equal(y.ravel(), one[:, 1])
    assert x.shape == U.shape and np.all(np.isfinite(x))
