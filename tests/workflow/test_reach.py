"""The reachability map over the view x light hemisphere (btfrig.scanning.reach, `btfrig plan
--reach`): every pair's status from the rig's inverse kinematics, with the first reason."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from btfrig.cli import main
from btfrig.rig.chain import angle_deg, sph
from btfrig.rig.config import load_rig_config
from btfrig.scanning.reach import hemisphere_grid, reach_map

ROOT = Path(__file__).resolve().parents[2]


def test_the_grid_has_the_pole_once_and_reaches_90():
    g = hemisphere_grid(15.0, 30.0)
    assert len(g) == 1 + 6 * 12 and (g[:, 0] == 0).sum() == 1 and g[:, 0].max() == 90.0


def test_yale03_map_names_the_rigs_elevation_limits():
    m = reach_map(load_rig_config(ROOT / "configs" / "yale03-rig.toml"), 15.0, 20.0, 60.0, 40.0)
    s = m.summary()
    assert sum(s["by_reason"].values()) == s["pairs"] == len(m.views) * len(m.lights)
    # views above 75 deg and lights above 80: out of the rig's range; below, the arm reaches all
    # but the pairs where it is in front of the lens (8 deg)
    high_v = m.views[:, 0] > 75.0
    assert np.all(m.status[high_v] == m.labels.index("view theta out of range"))
    low = ~high_v[:, None] & (m.lights[:, 0] <= 80.0)[None, :]
    V = sph(m.views[:, 0], m.views[:, 1])[:, None, :]
    L = sph(m.lights[:, 0], m.lights[:, 1])[None, :, :]
    far = angle_deg(np.broadcast_to(V, low.shape + (3,)), np.broadcast_to(L, low.shape + (3,))) > 8.5
    assert np.all(m.reachable[low & far])
    assert s["max_view_theta_reached_deg"] == 75.0 and s["max_light_theta_reached_deg"] == 80.0


def test_kuleth05_reaches_theta_90_and_only_its_lamps():
    m = reach_map(load_rig_config(ROOT / "configs" / "seed" / "kuleth05-rig.toml"), 30.0, 15.0)
    assert m.summary()["max_view_theta_reached_deg"] == 90.0
    # off the pole, a reachable light is a lamp as the sample sees it: at turntable angle -phi_v
    # the lamps' elevations are 90 k / 13
    lamp_el = 90.0 * np.arange(1, 14) / 13.0
    off = m.views[:, 0] > 0
    vi, li = np.nonzero(m.reachable & off[:, None])
    assert len(vi)
    assert np.all(np.min(np.abs(m.lights[li, 0][:, None] - lamp_el[None, :]), axis=1) <= 2.0 + 1e-6)
    assert "no light near enough" in m.counts()


def test_a_dome_map_is_its_cameras_times_its_lights():
    m = reach_map(load_rig_config(ROOT / "configs" / "seed" / "light-stage-rig.toml"), 30.0, 11.25, 30.0, 5.0)
    # cameras at (0, 0), (30, 0), (30, 120), (30, 240), (60, 60); its lights' rings at 0, 22.5, 45,
    # 67.5 deg meet the grid at phi 5 + k 360 / n: the pole, and where 5 deg steps hit them
    vi, li = np.nonzero(m.reachable)
    cams = {(0.0, 0.0), (30.0, 0.0), (30.0, 120.0), (30.0, 240.0), (60.0, 60.0)}
    assert {tuple(v) for v in m.views[vi]} == cams
    assert set(m.counts()) <= {"reachable", "no camera near enough", "no light near enough"}
    assert m.reachable[:, 0].sum() == len(cams)          # the light at the pole, from every camera


@pytest.mark.slow
def test_plan_reach_writes_the_figure_and_its_numbers(tmp_path, capsys):
    png = tmp_path / "reach.png"
    job = ROOT / "configs" / "seed" / "rutgers-skin-scan.toml"
    chain = tmp_path / "chain.png"
    assert main(["plan", str(job), "--json", "--plan-budget", "0.2", "--reach", str(png),
                 "--reach-grid", "30", "15", "--chain-figure", str(chain)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert chain.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and d["chain_figure"] == str(chain)
    r = d["reach"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and r["figure"] == str(png)
    assert r["pairs"] == r["views"] * r["lights"] == sum(r["by_reason"].values())
    assert sum(v["reachable"] for v in r["per_view"]) == r["reachable"] > 0
    # the illuminator moves on one arc: off its plane no light is near enough
    assert r["by_reason"]["no light near enough"] > 0


def test_plan_reach_into_a_missing_folder_is_bad_input(tmp_path, capsys):
    job = ROOT / "configs" / "seed" / "rutgers-skin-scan.toml"
    assert main(["plan", str(job), "--reach", str(tmp_path / "no" / "reach.png")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_the_chain_figure_draws_every_joint_camera_and_light():
    from btfrig.scanning.chainfigure import chain_figure

    rig = load_rig_config(ROOT / "configs" / "seed" / "curet99-rig.toml")
    fig = chain_figure(rig, joints={"camera": 22.5, "tilt": 30.0})
    ax = fig.axes[0]
    labels = {t.get_text() for t in ax.texts}
    assert {"camera", "yaw", "tilt", "spin"} <= labels
    assert "4 joints at the first planned step" in ax.get_title()
    # the camera drawn where the chain puts it at camera = 22.5 deg: (sin, 0, cos) x 1000 mm
    pts = [np.asarray(c._offsets3d, float).ravel() for c in ax.collections if hasattr(c, "_offsets3d")]
    want = 1000.0 * np.array([np.sin(np.radians(22.5)), 0.0, np.cos(np.radians(22.5))])
    assert any(p.shape == (3,) and np.allclose(p, want, atol=1e-6) for p in pts)
