"""Scene files: the shipped scenes load, render on the path their effects call for, and carry
what each is for; bad scene files name the field; ``btfrig sim cost / render / info``."""

import json

import cv2
import numpy as np
import pytest
from btfrig.sim.cost import at_resolution
from btfrig.sim.render import AlbedoMaps, SceneRenderer, camera_pose
from btfrig.sim.scene import load_scene
from conftest import ROOT

from btfrig.cli import main
from btfrig.core.config import ConfigError
from btfrig.core.directions import Direction

SCENES = ROOT / "configs" / "scenes"


def _render(scene, k=0, side=64):
    s = at_resolution(scene, side)
    vt, vp, lt, lp = s.preview[k]
    r = SceneRenderer(s)
    return r, r.render(camera_pose(Direction(vt, vp), s.camera.distance_mm), [(Direction(lt, lp), 1.0)])


def test_shipped_scenes_cover_the_required_cases():
    names = {p.stem: load_scene(p) for p in SCENES.glob("*.toml")}
    assert {"flat", "fabric", "lacquered-wood", "hard"} <= set(names)
    flat, fabric, wood, hard = names["flat"], names["fabric"], names["lacquered-wood"], names["hard"]
    assert not flat.geometric and flat.sample.height.kind == "flat"
    assert {"masking", "shadows"} <= set(fabric.effects) and fabric.sample.height.kind == "procedural"
    assert not wood.geometric and wood.sample.material.roughness <= 0.1
    assert any(80 <= p[0] <= 85 and 80 <= p[2] <= 85 for p in hard.preview)
    assert any(p.value == (0.003, 0.003, 0.003) for p in hard.sample.material.diffuse.patches)


def test_hard_scene_has_a_saturated_highlight_and_a_black_region():
    hard = load_scene(SCENES / "hard.toml")
    r, img = _render(hard, 2, 96)
    s = hard.sensor
    # the shortest exposure of the demo bracket still clips the highlight
    assert img.max() * 0.01 * s.dn_per_radiance_s > s.white_level - s.black_level
    maps = r.maps
    black = maps.lookup(np.array([[[-12.0, -12.0]]]))[0]
    assert np.all(black < 0.004)


@pytest.mark.slow
def test_glossy_wood_is_strongly_specular_and_fabric_is_shadowed():
    wood = load_scene(SCENES / "lacquered-wood.toml")
    _, spec = _render(wood)
    _, diff = _render(wood.with_effects([]))
    assert spec.max() > 10 * diff.max()
    fabric = load_scene(SCENES / "fabric.toml")
    r, img = _render(fabric, 1)
    r0, img0 = _render(fabric.with_effects(["masking", "specular"]), 1)
    assert r.path == "pyrender"
    assert img.mean() < 0.95 * img0.mean()           # 75 degree light: the weave shadows itself


def test_image_maps_and_relative_paths(tmp_path):
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, :20] = (0, 0, 255)                        # BGR: red on the left (-x) half
    cv2.imwrite(str(tmp_path / "albedo.png"), img)
    h = np.zeros((40, 40), np.uint16)
    h[10:30, 10:30] = 65535
    cv2.imwrite(str(tmp_path / "height.png"), h)
    (tmp_path / "s.toml").write_text(
        'name = "img"\neffects = []\n[sample.material.diffuse]\nkind = "image"\nimage = "albedo.png"\n'
        '[sample.height]\nkind = "image"\nimage = "height.png"\namplitude_mm = 2.0\nborder_mm = 0.0\n')
    s = load_scene(tmp_path / "s.toml")
    maps = AlbedoMaps(s)
    rgb = maps.lookup(np.array([[[-10.0, 0.0], [10.0, 0.0]]]))[0][0]      # points as a 1 x 2 image
    assert rgb[0, 0] > 0.9 and rgb[0, 1] < 0.01 and rgb[1].max() < 0.01
    assert np.allclose(maps.height.height_at(np.array([[[0.0, 0.0], [15.0, 15.0]]])).ravel(), [2.0, 0.0], atol=1e-3)
    (tmp_path / "bad.toml").write_text('name = "x"\n[sample.height]\nkind = "image"\nimage = "nope.png"\n')
    with pytest.raises(ConfigError, match=r"sample.height.image: image file .*nope.png does not exist"):
        load_scene(tmp_path / "bad.toml")
    (tmp_path / "bad2.toml").write_text('name = "x"\neffects = ["shadow"]\n[sample.material]\nroughness = 0\n')
    with pytest.raises(ConfigError) as ei:
        load_scene(tmp_path / "bad2.toml")
    assert "effects[0]" in str(ei.value) and "sample.material.roughness" in str(ei.value)
    (tmp_path / "bad3.toml").write_text('name = "x"\neffects = []\n[camera]\ndistortion = [-0.1, 0.0, 0.0, 0.0]\n')
    with pytest.raises(ConfigError, match="camera.distortion is set but effects does not list 'lens_distortion'"):
        load_scene(tmp_path / "bad3.toml")


@pytest.mark.slow
def test_sim_cost_render_info_cli(tmp_path, capsys):
    assert main(["sim", "cost", str(SCENES / "flat.toml"), "--size", "48", "--repeat", "1", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["set"] for r in rows] == ["none", "specular", "lens_distortion", "vignetting", "sensor_noise",
                                        "saturation", "scene"]
    assert all(r["path"] == "analytic" and r["render_s"] > 0 and r["resolution"] == 48 for r in rows)
    assert main(["sim", "cost", str(SCENES / "hard.toml"), "--size", "32", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert "masking" in out and "pyrender" in out and "analytic" in out
    assert main(["sim", "render", str(SCENES / "flat.toml"), "--size", "64", "--out", str(tmp_path / "r")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["dng_round_trip_exact"] and (tmp_path / "r.png").exists()
    assert np.load(tmp_path / "r.npy").shape == (64, 64, 3)
    assert main(["sim", "info", str(SCENES / "fabric.toml")]) == 0
    assert json.loads(capsys.readouterr().out)["render_path"] == "pyrender"
    (tmp_path / "b.toml").write_text('name = "x"\n[camera]\nfocal_px = -1\n')
    assert main(["sim", "info", str(tmp_path / "b.toml")]) == 2
    assert "camera.focal_px" in capsys.readouterr().err
