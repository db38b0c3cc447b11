"""The trade-off study and compare-rigs on a measured material: a UTIA-layout PNG set (folders
tv{tv}_pv{pv}, files tl{tl}_pl{pl}_tv{tv}_pv{pv}.png, integer degrees) imported with `btfrig
import` is the scene's material (``material = { btf = "mat.zarr" }``). The scene's document
validates again in the study's workers, the study's truth at a measured direction is the imported
image, a material replaced at the same path is measured again (not read from the cache), and both
commands run end to end on it. (The simulator's rendering of an imported UTIA or UBO2003 material
against the imported images: tests/sim/test_measured_material.py.)"""

import json
import math

import cv2
import numpy as np
import pytest
from conftest import ROOT, rings, schedule_doc, toml_text

from btfrig.cli import main
from btfrig.core.directions import Direction
from btfrig.formats.btfzarr import open_btf
from btfrig.sim.scene import Scene, load_scene

VIEWS = [(0, 0), (30, 0), (30, 90), (30, 180), (30, 270), (60, 45), (60, 225)]
LIGHTS = [(15, 30), (45, 30), (45, 210), (75, 120), (75, 300)]
NT = 16
# the study's schedule: its directions are measured directions of the material (the rig's LEDs
# at 15 and 45 deg light them)
SCHEDULE = schedule_doc("material-tiny", rings([0.0, 30.0], [1, 4]), rings([15.0, 45.0], [1, 2], 30.0),
                        bracket_s=(0.01, 0.04, 0.16), resolution_px=8)
SCENE = """name = "imported"
effects = ["sensor_noise"]
[sample]
size_mm = [40.0, 40.0]
material = { btf = "mat.zarr" }
[camera]
resolution = [240, 240]
focal_px = 1400.0
distance_mm = 600.0
"""


def pattern(v: int, l_: int, flip: bool = False) -> np.ndarray:
    """A smooth image per (view, light), 8-bit RGB: another direction, a flipped or transposed grid
    give another image."""
    y, x = np.mgrid[0:NT, 0:NT] / (NT - 1)
    lum = 0.2 + 0.08 * v + 0.1 * x * (1 + l_) + 0.15 * y * y
    if flip:
        lum = lum[::-1]
    rgb = np.stack([lum, 0.8 * lum + 0.03 * l_, 0.6 * lum], axis=-1)
    return np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def utia_set(folder, flip=False):
    for v, (tv, pv) in enumerate(VIEWS):
        d = folder / f"tv{tv:03d}_pv{pv:03d}"
        d.mkdir(parents=True)
        for l_, (tl, pl) in enumerate(LIGHTS):
            assert cv2.imwrite(str(d / f"tl{tl:03d}_pl{pl:03d}_tv{tv:03d}_pv{pv:03d}.png"),
                               np.ascontiguousarray(pattern(v, l_, flip)[..., ::-1]))
    return folder


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    """(scene file, schedule file, the imported btf.zarr), the material imported by the CLI."""
    d = tmp_path_factory.mktemp("material")
    assert main(["import", str(utia_set(d / "set")), "-o", str(d / "mat.zarr"), "--dtype", "float32",
                 "--quiet"]) == 0
    (d / "scene.toml").write_text(SCENE)
    (d / "schedule.toml").write_text(toml_text(SCHEDULE))
    (d / "job.toml").write_text(toml_text({"rig": str(ROOT / "configs" / "sim-rig.toml"), "schedule": "schedule.toml",
                                           "scene": "scene.toml",
                                           "executor": {"time_scale": 50.0, "plan_budget_s": 0.05}}))
    return d / "scene.toml", d / "schedule.toml", d / "mat.zarr"


def test_a_measured_material_s_scene_validates_again_from_its_document(material):
    scene = load_scene(material[0])
    doc = scene.model_dump(mode="json")
    assert doc["sample"]["material"] == {"btf": str(material[2])}          # the btf alone, absolute
    assert Scene.model_validate(doc) == scene
    assert Scene.model_validate(json.loads(json.dumps(doc))).model_dump(mode="json") == doc


def test_the_study_s_truth_at_a_measured_direction_is_the_imported_image(material):
    from btfrig.sim.truth import hdr_unit_scale, truth_btf

    scene = load_scene(material[0])
    btf = open_btf(material[2])
    cube = np.asarray(btf.btf)
    vd, ld = btf.view_dirs.tolist(), btf.light_dirs.tolist()
    unit = scene.lights.intensity * hdr_unit_scale(scene)
    for view, light in (((30, 90), (45, 210)), ((0, 0), (15, 30)), ((30, 270), (45, 30))):
        want = cube[vd.index(list(map(float, view))), ld.index(list(map(float, light)))]
        got = truth_btf(scene, [Direction(*view)], [Direction(*light)], 8)[0, 0]
        area = cv2.resize(want, (8, 8), interpolation=cv2.INTER_AREA) * unit      # 16 texels to the study's 8
        err = np.abs(got - area)
        assert err.max() < 0.02 * area.max(), (view, light, err.max() / area.max())
        for flipped in (area[::-1], area[:, ::-1]):
            assert np.abs(got - flipped).mean() > 5 * err.mean()


def test_a_material_replaced_at_the_same_path_is_a_new_scene_for_the_cache(material, tmp_path):
    import shutil

    from btfrig.job import job_from_files
    from btfrig.study.grid import StudyGrid
    from btfrig.study.study import StudyOptions

    for name in ("scene.toml", "schedule.toml"):
        shutil.copy(material[0].parent / name, tmp_path / name)
    shutil.copytree(material[2], tmp_path / "mat.zarr")
    opts = StudyOptions(quick=True, progress=False, skip=("calib",))

    def key():
        job = job_from_files(ROOT / "configs" / "sim-rig.toml", tmp_path / "schedule.toml", tmp_path / "scene.toml")
        return StudyGrid.build(job, opts).scene_key

    before = key()
    assert key() == before                                       # the same store: the same key
    shutil.rmtree(tmp_path / "mat.zarr")
    assert main(["import", str(utia_set(tmp_path / "set", flip=True)), "-o", str(tmp_path / "mat.zarr"),
                 "--dtype", "float32", "--quiet"]) == 0
    assert key() != before                                       # another material at the same path


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_tradeoff_runs_on_an_imported_material(material, tmp_path, capsys):
    job = material[0].parent / "job.toml"
    code = main(["tradeoff", str(job), "--out", str(tmp_path / "study"), "--quick", "--joint", "0",
                 "--skip", "sampling,bracket,settle,refine,calib,model,adaptive", "--settle-check-steps", "0",
                 "--eval-views", "2", "--eval-lights", "6", "--workers", "1", "--plan-budget", "0.05", "--json",
                 "--quiet"])
    res = json.loads(capsys.readouterr().out)
    assert code == 0
    assert res["scene"] == "imported"
    rows = {r["label"]: r for r in res["rows"]}
    job_row = rows["job's settings"]
    assert job_row["images"] == 15 and job_row["measured_images"] > 0         # 5 views x 3 lights
    for r in rows.values():
        assert len(r["mae_per_pair"]) == 12 and all(math.isfinite(x) for x in r["mae_per_pair"])
        assert r["mae_measured"] is not None and math.isfinite(r["mae_measured"])
    # at the measured directions the study's images are the imported ones through the camera;
    # between them (a sparse 7 x 5 material) the reconstruction adds its error
    assert job_row["mae_measured"] < job_row["mae"]
    assert set(rows) == {"job's settings", "4 px"}               # the resolution swept too


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_compare_rigs_runs_on_an_imported_material(material, tmp_path, capsys):
    rigs = [ROOT / "configs" / "sim-rig.toml", ROOT / "configs" / "bonn03-rig.toml"]
    code = main(["compare-rigs", str(material[1]), str(material[0]), *map(str, rigs), "--out", str(tmp_path / "cmp"),
                 "--eval-views", "2", "--eval-lights", "6", "--workers", "1", "--plan-budget", "0.05", "--json",
                 "--quiet"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0
    assert doc["scene_name"] == "imported" and [r["rig"] for r in doc["rows"]] == ["sim-rig", "bonn03-rig"]
    for r in doc["rows"]:
        assert r["images"] == 15 - r["unreachable"] and r["images"] > 0
        assert math.isfinite(r["mae"]) and r["mae_measured"] < r["mae"]
    # the material is one of the command's inputs: an output over it is refused
    assert main(["compare-rigs", str(material[1]), str(material[0]), str(rigs[0]), "--out", str(material[2]),
                 "--force"]) == 2
    assert "this command's input" in capsys.readouterr().err
