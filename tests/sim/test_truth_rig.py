"""Ground truth, the simulated rig's captures and their determinism: the truth agrees with what
the camera renders (rectified with the true pose), DNG frames decode to the sensor model's values,
a scene plus a seed gives the same files bit for bit, and positioning error is recorded."""

import hashlib
import json

import numpy as np
import pytest
from btfrig.rectify.warp import rectify_image
from btfrig.rig.camera import decode_raw, demosaic_linear
from btfrig.sim.render import SceneRenderer, camera_pose
from btfrig.sim.rig import SimulatedRig, capture_seed
from btfrig.sim.scene import Scene
from btfrig.sim.sensor import expose
from btfrig.sim.truth import hdr_unit_scale, truth_btf, write_truth

from btfrig.core.directions import Direction

FABRIC = {
    "name": "mini-fabric", "seed": 4, "effects": ["masking", "shadows", "interreflection", "specular"],
    "sample": {"size_mm": [40.0, 40.0],
               "height": {"kind": "procedural", "pattern": "weave", "amplitude_mm": 0.5, "scale_mm": 4.0,
                          "pitch_mm": 0.2},
               "material": {"specular": 0.05, "roughness": 0.5,
                            "diffuse": {"kind": "stripes", "cross": True, "base": [0.7, 0.3, 0.2],
                                        "alt": [0.8, 0.8, 0.6], "scale_mm": 4.0}}},
    "camera": {"resolution": [320, 320], "focal_px": 933.0, "distance_mm": 300.0}}


def _rt(pose):
    import cv2

    return np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t]


def test_truth_matches_the_rendered_camera_image_on_a_relief():
    """Noise-free render, rectified with the true pose and camera: its texels agree with the
    truth BTF (the same shading, orthographic, texel means) up to the camera's perspective."""
    from btfrig.calibration.camera import CameraModel

    scene = Scene.model_validate(FABRIC)
    r = SceneRenderer(scene)
    cam = CameraModel.from_opencv(scene.camera.K(), np.zeros(0), scene.camera.resolution)
    views = [Direction(0, 0), Direction(35, 90)]
    lights = [Direction(20, 0), Direction(72, 200)]
    truth = truth_btf(scene, views, lights, 8, maps=r.maps, raster=r.raster)
    unit = hdr_unit_scale(scene)
    for vi, v in enumerate(views):
        pose = camera_pose(v, 300.0)
        g = r.geometry(pose)
        for li, l in enumerate(lights):
            img = r.radiance(g, [(l, 1.0)]) * unit
            rect, ok = rectify_image(img, None, _rt(pose), cam, (40.0, 40.0), 8, border_px=0.0)
            assert ok.all()
            rel = np.abs(rect - truth[vi, li]) / truth[vi, li].mean()
            assert abs(rect.mean() / truth[vi, li].mean() - 1) < 0.01, (v, l)
            assert np.median(rel) < 0.02 and rel.max() < 0.08, (v, l, np.median(rel), rel.max())
    # the relief's effects are in the truth: its shadows darken the oblique light
    lit = truth_btf(Scene.model_validate({**FABRIC, "effects": ["masking", "interreflection", "specular"]}),
                    views, lights, 8)
    assert truth[0, 1].mean() < 0.97 * lit[0, 1].mean()
    assert truth[0, 0].mean() > 0.97 * lit[0, 0].mean()        # the light from 20 degrees casts little


def test_truth_files_hold_camera_poses_lights_and_true_captures(tmp_path):
    scene = Scene.model_validate({**FABRIC, "effects": ["specular", "positioning_error", "light_falloff"],
                                  "camera": {**FABRIC["camera"], "resolution": [64, 64], "focal_px": 187.0}})
    root = tmp_path / "scan"
    (root / "raw").mkdir(parents=True)
    rig = SimulatedRig(scene)
    rig.connect()
    v, l = Direction(30, 0), Direction(45, 180)
    rig.move_to(v, l)
    rig.light_on(l)
    frame = rig.capture(0.02, root / "raw" / "v000_l000_e0.dng")
    tv = frame.meta["true_view"]
    off = np.degrees(np.arccos(min(1.0, Direction(*tv).unit() @ v.unit())))
    assert 0 < off < 1.0                                          # landed off target, recorded
    tdir = write_truth(root, scene, [v], [l], 8)
    doc = json.loads((tdir / "truth.json").read_text())
    assert doc["view_dirs"] == [[30.0, 0.0]] and doc["light_dirs"] == [[45.0, 180.0]]
    assert np.allclose(doc["camera"]["K"], scene.camera.K())
    R = np.array(doc["nominal_poses"][0]["R"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert doc["light_model"]["distance_mm"] == scene.lights.distance_mm
    cap = doc["true_captures"][0]
    assert cap["file"] == "v000_l000_e0.dng" and cap["true_view"] == tv and cap["view"] == [30.0, 0.0]
    (img,) = doc["image_poses"]
    assert (img["view_index"], img["light_index"]) == (0, 0) and img["pose"] == cap["pose"]
    C = np.array(img["pose"]["center_mm"])
    assert np.allclose(C / np.linalg.norm(C), Direction(*tv).unit(), atol=1e-9)
    assert doc["hdr_unit_per_radiance"] == pytest.approx(hdr_unit_scale(scene))
    # the truth BTF is on the reflectance scale: the radiance over that of a perfect diffuse white
    # under the same light
    from btfrig.formats.btfzarr import open_btf

    ref = open_btf(tdir / "btf.zarr")
    white = scene.lights.intensity * hdr_unit_scale(scene) * np.cos(np.radians(45.0))
    assert ref.reflectance
    np.testing.assert_allclose(ref.btf, truth_btf(scene, [v], [l], 8) / white, rtol=1e-5)


def test_dng_round_trip_of_a_capture_is_exact_and_linear(tmp_path):
    scene = Scene.model_validate({**FABRIC, "effects": ["specular", "saturation"],
                                  "camera": {**FABRIC["camera"], "resolution": [96, 96], "focal_px": 280.0}})
    rig = SimulatedRig(scene)
    rig.connect()
    v, l = Direction(20, 0), Direction(30, 180)
    rig.move_to(v, l)
    rig.light_on(l)
    frame = rig.capture(0.05, tmp_path / "a.dng")
    rad = rig.current_radiance()
    mosaic = expose(scene, rad, 0.05, capture_seed(scene.seed, v, l, 0.05))
    assert np.array_equal(frame.mosaic, mosaic)                      # bit-exact through LibRaw
    # the decoded linear values are the sensor model's: radiance x exposure x unit, to 1/2 DN
    from btfrig.rig.camera import normalized_mosaic
    from btfrig.sim.sensor import cfa_index

    got = normalized_mosaic(decode_raw(tmp_path / "a.dng", 0.05))
    idx = cfa_index(scene.sensor.bayer, 96, 96)
    expect = np.take_along_axis(rad, idx[..., None].astype(np.intp), axis=2)[..., 0] * 0.05 * hdr_unit_scale(scene)
    span = scene.sensor.white_level - scene.sensor.black_level
    unclipped = expect < 1.0
    assert np.abs(got - expect)[unclipped].max() <= 0.5 / span + 1e-6
    assert np.all(got[~unclipped] == pytest.approx(1.0))
    assert demosaic_linear(frame).dtype == np.float32


def _capture_hashes(scene, tmp_path, tag):
    rig = SimulatedRig(scene)
    rig.connect()
    out = []
    for i, (v, l) in enumerate([(Direction(0, 0), Direction(40, 90)), (Direction(45, 180), Direction(60, 0))]):
        rig.move_to(v, l)
        rig.light_on(l)
        for e, t in enumerate((0.01, 0.04)):
            p = tmp_path / f"{tag}_{i}_{e}.dng"
            rig.capture(t, p)
            out.append(hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def test_scene_and_seed_give_the_same_images_bit_for_bit(tmp_path):
    data = {**FABRIC, "effects": FABRIC["effects"] + ["sensor_noise", "saturation", "positioning_error",
                                                      "vibration_blur", "light_falloff", "vignetting"],
            "camera": {**FABRIC["camera"], "resolution": [64, 64], "focal_px": 187.0}}
    scene = Scene.model_validate(data)
    a = _capture_hashes(scene, tmp_path, "a")
    b = _capture_hashes(Scene.model_validate(data), tmp_path, "b")
    assert a == b
    c = _capture_hashes(Scene.model_validate({**data, "seed": 5}), tmp_path, "c")
    assert not set(a) & set(c)


def test_vibration_blur_when_capturing_before_settle(tmp_path):
    base = {**FABRIC, "effects": ["specular"], "camera": {**FABRIC["camera"], "resolution": [96, 96], "focal_px": 280.0}}
    sharp = Scene.model_validate(base)
    shaky = Scene.model_validate({**base, "effects": ["specular", "vibration_blur"],
                                  "vibration": {"amplitude_px": 3.0, "settle_s": 0.3, "capture_delay_s": 0.0}})
    settled = Scene.model_validate({**base, "effects": ["specular", "vibration_blur"],
                                    "vibration": {"amplitude_px": 3.0, "settle_s": 0.3, "capture_delay_s": 0.5}})
    frames = {}
    for name, sc in (("sharp", sharp), ("shaky", shaky), ("settled", settled)):
        rig = SimulatedRig(sc)
        rig.connect()
        rig.move_to(Direction(0, 0), Direction(30, 0))
        rig.light_on(Direction(30, 0))
        f = rig.capture(0.05, tmp_path / f"{name}.dng")
        frames[name] = (f.meta["vibration_blur"], f.mosaic.astype(float))
    assert frames["shaky"][0] and not frames["settled"][0] and not frames["sharp"][0]
    assert np.array_equal(frames["sharp"][1], frames["settled"][1])
    # blur lowers the local contrast (board tags' edges) along the vibration direction
    grad = lambda m: np.abs(np.diff(m[0::2, 0::2], axis=0)).mean()
    assert grad(frames["shaky"][1]) < 0.85 * grad(frames["sharp"][1])


@pytest.mark.slow
def test_same_bits_in_separate_processes(tmp_path):
    """Determinism does not depend on the process: two fresh processes (each with its own GL
    worker) write the same DNG for the relief scene."""
    import subprocess
    import sys

    from conftest import ROOT

    outs = []
    for tag in ("a", "b"):
        code = ("import sys\nfrom btfrig.cli import main\n"
                f"sys.exit(main(['sim', 'render', r'{ROOT / 'configs/scenes/fabric.toml'}', '--size', '48', "
                f"'--out', r'{tmp_path / tag}']))\n")
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["path"] == "pyrender"
        outs.append(hashlib.sha256((tmp_path / f"{tag}.dng").read_bytes()).hexdigest())
    assert outs[0] == outs[1]
