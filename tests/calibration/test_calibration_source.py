"""A scan's calibration is opened once: a calibration folder's checksums are checked once, each
part (camera, geometry, radiometry, lights) is read once, and the rig config is validated once,
with the manifest, however many stages use them (they used to check the folder three times, read
geometry.json four times and rebuild the rig config six times per rectify). Each part has one
writer: lights.json's two sections are merged by formats.calib.write_lights in either order.

The calibration folder here is the simulator's truth written through the formats layer's writers
(the demo rig and scene: the true camera, rig geometry, vignetting, LED intensities and mounting),
so what the source reads back can be compared with the oracle's."""

from __future__ import annotations

import ast
import collections
import hashlib
from pathlib import Path

import numpy as np
import pytest

from btfrig import scanning
from btfrig.acquisition.schedule import Schedule
from btfrig.calibrating import CalibrationSource
from btfrig.calibrating.camera import oracle_camera
from btfrig.calibrating.geometry import oracle_geometry
from btfrig.calibrating.lights import oracle_light_directions
from btfrig.calibrating.radiometry import oracle_radiometry
from btfrig.core.resources import config_path
from btfrig.formats import calib
from btfrig.formats.scan import FileEntry, JournalRecord
from btfrig.rig.config import load_rig_config
from btfrig.rig.kinematics import Kinematics
from btfrig.runtime import scan_manifest
from btfrig.sim.scene import load_scene

ROOT = Path(__file__).resolve().parents[2]


def write_truth_calibration(folder: Path, rig, scene) -> Path:
    """A calibration folder holding ``scene``'s truth for ``rig``, written part by part."""
    folder.mkdir(parents=True)
    oracle_camera(scene).save(folder / calib.CAMERA_MODEL)
    calib.write_part(folder, "camera", {"source": "the scene's truth", "n_frames": 0})
    calib.write_part(folder, "geometry", {"geometry": oracle_geometry(scene, rig).as_dict()})
    kin = Kinematics(rig)
    rad = oracle_radiometry(scene, [(led.arc, led.index) for led in kin.leds()])
    calib.write_flat_field(folder, rad.flat.map, rad.flat.centre)
    calib.write_part(folder, "radiometry", {"flat_field": {"degree": 0, "residual_rms": 0.0, "condition": 1.0,
                                                           "n_images": 0}, "white_albedo": 1.0})
    table = oracle_light_directions(scene)
    # two solves, two sections, either order: the directions first here
    calib.write_lights(folder, directions={"leds": [
        {"led": [a, i], "elevation_offset_deg": e, "azimuth_offset_deg": z, "stdev_deg": 0.0}
        for (a, i), (e, z) in table.offsets.items()]})
    calib.write_lights(folder, intensities={"leds": [r.as_dict() for r in rad.leds.values()], "skipped": []})
    calib.write_index(folder, "truth", {p: {} for p in ("camera", "geometry", "radiometry", "lights")})
    return folder


@pytest.fixture(scope="module")
def truth_calibration(tmp_path_factory):
    rig = load_rig_config(config_path("sim-rig.toml"))
    scene = load_scene(config_path("scenes/flat.toml"))
    return rig, scene, write_truth_calibration(tmp_path_factory.mktemp("calib") / "truth", rig, scene)


def planned_scan(out, rig, scene, source, schedule):
    plan = scanning.plan_schedule(rig, schedule, scene=scene, budget_s=0.05, geometry=source.geometry(rig),
                                  aim=source.aim(rig)[1])
    spec = scanning.ScanSpec(schedule=schedule, rig=rig, scene=scene).with_calibration(source)
    return scanning.create_scan(out, spec, plan), plan


def fake_records(plan, kin) -> list[JournalRecord]:
    """Journal records of the planned steps (no images): the planned joints as measured, the LED
    the executor lights there."""
    recs = []
    for p in plan.order:
        led, _ = kin.nearest_led(p.joints, p.step.light)
        files = [FileEntry(path=f"raw/v{p.step.view_index:03d}_l{p.step.light_index:03d}_e0.dng", sha256="0" * 64),
                 FileEntry(path=f"hdr/v{p.step.view_index:03d}_l{p.step.light_index:03d}.exr", sha256="0" * 64)]
        recs.append(JournalRecord(step=p.step.index, view_index=p.step.view_index, light_index=p.step.light_index,
                                  view=(p.step.view.theta_deg, p.step.view.phi_deg),
                                  light=(p.step.light.theta_deg, p.step.light.phi_deg), axes=p.joints,
                                  led=(led.arc, led.index), exposures_s=[0.04], valid_fraction=1.0, files=files,
                                  t_start=1.0, t_end=2.0))
    return recs


class Counts:
    """What the calibration stages read: the sha256 computed of each file, the opens of each
    calibration part, the rig configs validated (every RigConfig validation derives its device
    sections from its chain once: rig.config.device_sections)."""

    def __init__(self, monkeypatch, folder: Path):
        import btfrig.rig.config as rig_config

        self.sha = collections.Counter()
        self.reads = collections.Counter()
        self.rig_configs = 0
        real_sha, real_read = calib.sha256_inside, calib.read_inside

        def sha(root, rel, *a, **k):
            if Path(root) == folder:
                self.sha[rel] += 1
            return real_sha(root, rel, *a, **k)

        def read(root, rel, *a, **k):
            if Path(root) == folder:          # (the index is hashed from the bytes read)
                (self.sha if rel == calib.INDEX else self.reads)[rel] += 1
            return real_read(root, rel, *a, **k)

        counts = self

        real_sections = rig_config.device_sections

        def sections(spec):                 # what every validation of a RigConfig derives once
            counts.rig_configs += 1
            return real_sections(spec)

        monkeypatch.setattr(calib, "sha256_inside", sha)          # the listed files, once, at the open
        monkeypatch.setattr(calib, "read_inside", read)           # the index and the parts (hashed as read)
        monkeypatch.setattr(rig_config, "device_sections", sections)


def test_one_source_verifies_once_and_reads_each_part_once(truth_calibration, tmp_path, monkeypatch):
    rig, scene, folder = truth_calibration
    schedule = Schedule.model_validate({
        "name": "src-4", "views": {"kind": "rings", "theta_deg": [0.0, 40.0], "n_phi": [1, 1]},
        "lights": {"kind": "list", "directions": [[30.0, 45.0], [50.0, 200.0]]},
        "exposure": {"bracket_s": [0.04]}, "output": {"resolution_px": 8, "dtype": "float32"}})
    scan, plan = planned_scan(tmp_path / "scan", rig, scene, CalibrationSource.open(folder), schedule)
    counts = Counts(monkeypatch, folder)
    man = scan_manifest(scan)                                   # the rig config validated here, once
    source = CalibrationSource.of_manifest(man, str(scan.manifest_path))
    records = fake_records(plan, Kinematics(man.rig.config, source.geometry(man.rig.config)))
    images = source.for_images(man, records, 8)
    again = source.for_images(man, records, 8)                  # a second stage asks again: nothing re-read
    _ = source.camera, source.camera, source.aim(man.rig.config)
    hashed = dict(counts.sha)
    listed = set(calib.read_index(folder, verify=False)["files"])
    assert set(hashed) == listed | {calib.INDEX}
    assert all(n == 1 for n in hashed.values()), hashed               # one checksum pass
    for part in ("geometry.json", "radiometry.json", "lights.json", "flatfield.npz"):
        assert counts.reads[part] == 1, (part, counts.reads)             # each part read once
    assert counts.rig_configs == 1
    # and what it read is the truth
    assert images.directions is not None and again.light_dirs == images.light_dirs
    oracle = CalibrationSource.oracle(scene).for_images(man, records, 8)
    assert images.light_dirs.keys() == oracle.light_dirs.keys() == {(r.view_index, r.light_index) for r in records}
    for k, d in images.light_dirs.items():
        assert np.allclose(d, oracle.light_dirs[k], atol=1e-9)
    for r in records:
        a, b = images.directions(r), oracle.directions(r)
        assert np.allclose(a.view_actual, b.view_actual, atol=1e-9) and np.allclose(a.light_actual, b.light_actual)
    assert images.radiometry.lights.keys() == oracle.radiometry.lights.keys()
    assert images.led_distance_mm == pytest.approx(oracle.led_distance_mm)


def test_a_changed_calibration_is_refused_before_anything_is_read(truth_calibration, tmp_path):
    rig, scene, folder = truth_calibration
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    source = CalibrationSource.open(copy)
    assert source.ref.sha256 == hashlib.sha256((copy / calib.INDEX).read_bytes()).hexdigest()
    geo = calib.read_part(copy, "geometry")
    geo["geometry"]["values"]["turntable.zero"] += 0.1        # the scene's errors as the chain's parameters
    calib.write_part(copy, "geometry", geo)
    with pytest.raises(calib.CalibrationFolderError, match="geometry.json changed"):
        CalibrationSource.open(copy)
    with pytest.raises(calib.CalibrationFolderError, match="not the one the scan recorded"):
        calib.write_index(copy, "truth", {})
        CalibrationSource.of_ref(source.ref, where="manifest.json")


def test_lights_json_keeps_the_other_section(tmp_path):
    calib.write_lights(tmp_path, intensities={"leds": [{"led": [0, 1]}], "skipped": []})
    calib.write_lights(tmp_path, directions={"leds": [{"led": [0, 1], "stdev_deg": 0.1}]})
    calib.write_lights(tmp_path, intensities={"leds": [{"led": [0, 2]}], "skipped": [[0, 3]], "fitted_with": "x"})
    doc = calib.read_part(tmp_path, "lights")
    assert doc == {"leds": [{"led": [0, 2]}], "skipped": [[0, 3]], "fitted_with": "x",
                   "directions": {"leds": [{"led": [0, 1], "stdev_deg": 0.1}]}}
    with pytest.raises(ValueError, match="not intensity keys"):
        calib.write_lights(tmp_path, intensities={"directions": {}})


def test_only_the_formats_layer_names_the_calibration_files():
    """One writer and one reader per part: no module but formats/calib.py names a part's file."""
    names = set(calib.PARTS.values()) | {calib.FLAT_FIELD, calib.CAMERA_MODEL}
    found = []
    layers = ("core", "formats", "rig", "acquisition", "calibration", "rectify", "models", "sim")
    for top in ("btfrig", *layers):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if (top == "btfrig" and rel.parts[1] in layers) or rel == Path("formats/calib.py"):
                continue                    # (btfrig/<layer> is a link to the layer's folder)
            text = path.read_text()
            if not any(n in text for n in names):
                continue
            for node in ast.walk(ast.parse(text)):
                # a file name as a path (prose that mentions one is not a file access)
                if isinstance(node, ast.Constant) and node.value in names:
                    found.append(f"{rel}:{node.lineno}: {node.value}")
    assert not found, found
