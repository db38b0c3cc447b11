"""Kinematics round trips (inverse then forward) for the three rig topologies."""

from pathlib import Path

import numpy as np
import pytest
from btfrig.rig.config import load_rig_config, rig_config_from_dict
from btfrig.rig.errors import UnreachableError
from btfrig.rig.kinematics import Kinematics

from btfrig.core.config import ConfigError
from btfrig.core.directions import Direction, angle_between

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
TOPOLOGIES = ["default", "bonn03", "yale03"]


def kin(name):
    return Kinematics(load_rig_config(CONFIGS / f"{'sim' if name == 'default' else name}-rig.toml"))


def _check(k, view, light, cur=None):
    pose = k.inverse(view, light, cur)
    v, l_ = k.forward(pose.joints, pose.led)
    assert angle_between(v.unit(), view.unit()) < 1e-6
    assert angle_between(l_.unit(), light.unit()) <= k.k.light_tolerance_deg + 1e-9
    for name, spec in k.specs.items():
        assert spec.min - 1e-9 <= pose.joints[name] <= spec.max + 1e-9
    return pose


@pytest.mark.parametrize("name", TOPOLOGIES)
def test_round_trip_random(name):
    k = kin(name)
    rng = np.random.default_rng(1234)
    cur = k.home_joints()
    ok = 0
    for _ in range(200):
        view = Direction(rng.uniform(0, k.k.max_view_theta_deg), rng.uniform(0, 360))
        light = Direction(rng.uniform(0, k.k.max_light_theta_deg), rng.uniform(0, 360))
        try:
            pose = _check(k, view, light, cur)
        except UnreachableError as e:
            assert "min_separation" in e.reason  # the only legitimate failure for these rigs
            continue
        ok += 1
        cur = pose.joints  # walk: next solution chosen near this one
    assert ok >= 180


@pytest.mark.parametrize("name", TOPOLOGIES)
def test_view_pole_keeps_free_axis(name):
    k = kin(name)
    cur = k.home_joints()
    free = {"default": "turntable", "bonn03": "yaw", "yale03": "pan"}[name]
    cur[free] = 37.0
    for phi in (0.0, 123.0, 359.9):
        pose = _check(k, Direction(0.0, phi), Direction(45.0, 200.0), cur)
        if name == "yale03":
            # phi_v undefined: pan and the arm's azimuth move together (phi_l = arm_azimuth - pan);
            # one of them stays, whichever is faster: here the arm (123 deg at 45 deg/s) against the
            # pan (123 deg at 60 deg/s), so the pan turns to 200 deg before the lamp's azimuth
            m = k.motion
            q0 = m.vec(cur)
            stay_pan = dict(cur, pan=37.0, arm_azimuth=237.0 - 360.0)
            stay_arm = dict(cur, pan=160.0 - 360.0 if cur["arm_azimuth"] < 0 else 160.0)
            t = [float(m.cost(q0, m.vec(j))) for j in (stay_pan, stay_arm)]
            assert t[1] < t[0]
            assert (pose.joints["arm_azimuth"] - pose.joints["pan"] - 200.0) % 360.0 == pytest.approx(0.0, abs=1e-6)
            assert pose.joints["arm_azimuth"] == pytest.approx(cur["arm_azimuth"])
            assert pose.move_time_s == pytest.approx(min(t), abs=1e-6)
        elif name == "default":
            # either the turntable stays or the arc does: whichever is faster
            assert pose.joints["turntable"] == pytest.approx(37.0) or pose.joints["arc"] == pytest.approx(0.0)


def test_default_azimuth_wrap_chooses_nearest_turn():
    k = kin("default")
    cur = k.home_joints()
    cur["turntable"] = 355.0
    # phi_v = -psi: psi = -1 (mod 360) = 359 is nearest to 355, not -1
    pose = _check(k, Direction(30.0, 1.0), Direction(45.0, 90.0), cur)
    assert pose.joints["turntable"] == pytest.approx(359.0)
    cur["turntable"] = -3.0
    pose = _check(k, Direction(30.0, 1.0), Direction(45.0, 90.0), cur)
    assert pose.joints["turntable"] == pytest.approx(-1.0)
    # azimuth 359.99 vs 0.01 are neighbours
    cur = pose.joints
    pose2 = _check(k, Direction(30.0, 359.99), Direction(45.0, 90.0), cur)
    assert abs(pose2.joints["turntable"] - pose.joints["turntable"]) < 2.0


def test_default_camera_side_choice():
    k = kin("default")
    cur = k.home_joints()
    cur["camera"] = -500.0
    cur["turntable"] = 180.0
    pose = _check(k, Direction(40.0, 0.0), Direction(30.0, 10.0), cur)
    # from the negative side of the rail, staying there (psi 180) is faster than crossing
    assert pose.joints["camera"] < 0
    assert pose.joints["camera"] == pytest.approx(-np.radians(40.0) * 600.0)


def test_default_forward_matches_documented_frames():
    k = kin("default")
    j = {"camera": np.radians(30) * 600.0, "turntable": 40.0, "arc": 100.0}
    v, l_ = k.forward(j, k.leds()[4])
    assert v.theta_deg == pytest.approx(30.0)
    assert v.phi_deg == pytest.approx(320.0)          # phi_v = -psi
    assert l_.theta_deg == pytest.approx(30.0)        # LED 4 at 30 deg
    assert l_.phi_deg == pytest.approx(60.0)          # phi_i = alpha - psi


def test_unreachable_reasons():
    k = kin("default")
    with pytest.raises(UnreachableError, match="view theta 85.000 outside"):
        k.inverse(Direction(85.0, 0.0), Direction(30.0, 0.0))
    b = kin("bonn03")
    with pytest.raises(UnreachableError, match="min_separation"):
        b.inverse(Direction(30.0, 10.0), Direction(31.0, 10.0))


def test_turntable_limits_reported():
    from conftest import chain_doc, joint_of

    data = chain_doc(load_rig_config(CONFIGS / "sim-rig.toml"))
    joint_of(data, "turntable").update(range=[-10.0, 10.0])
    k = Kinematics(rig_config_from_dict(data))
    with pytest.raises(UnreachableError, match=r"turntable .* no equivalent inside \[-10.0, 10.0\]"):
        k.inverse(Direction(30.0, 90.0), Direction(30.0, 0.0))


def test_fixed_arc_led_choice():
    from conftest import chain_doc

    data = chain_doc(load_rig_config(CONFIGS / "sim-rig.toml"))
    data["joints"] = [j for j in data["joints"] if j["name"] != "arc"]
    data["led_arcs"] = [{"name": "a0", "azimuth_deg": 0.0, "elevations_deg": [0.0, 30.0, 60.0], "controller_arc": 0},
                        {"name": "a1", "azimuth_deg": 180.0, "elevations_deg": [30.0, 60.0], "controller_arc": 1}]
    k = Kinematics(rig_config_from_dict(data))
    # view pole: the turntable is free to put the light azimuth on a fixed arc
    pose = _check(k, Direction(0.0, 0.0), Direction(60.0, 75.0))
    assert pose.led.index in (1, 2)
    # off the pole the turntable is fixed by the view: only the light on the matching arc works
    pose = _check(k, Direction(20.0, 0.0), Direction(30.0, 180.0))
    assert (pose.led.arc, pose.led.index) == (1, 0)
    with pytest.raises(UnreachableError, match="nearest LED"):
        k.inverse(Direction(20.0, 0.0), Direction(30.0, 90.0))


def test_config_errors_name_file_and_field(tmp_path):
    text = (CONFIGS / "sim-rig.toml").read_text().replace("speed = 100.0", "speed = -1.0")
    p = tmp_path / "bad-rig.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_rig_config(p)
    assert "bad-rig.toml" in str(ei.value) and "joints[0].speed" in str(ei.value)
    p.write_text(text.replace("speed = -1.0", "speed = 100.0").replace('channel = 2', 'channel = 1'))
    with pytest.raises(ConfigError, match=r"joint 'arc': channel 1 of driver 'servos' already drives joint 'turntable'"):
        load_rig_config(p)
    p.write_text(text.replace("speed = -1.0", "speed = 100.0").replace('parent = "turntable"', 'parent = "table"'))
    with pytest.raises(ConfigError, match=r"frame 'sample': parent frame 'table' is not defined"):
        load_rig_config(p)
    # a rig file in the topology form: the same checks, its own field names
    old = (ROOT / "tests/data/rigs/sim-rig-topology.toml").read_text()
    p.write_text(old.replace("max_velocity = 100.0", "max_velocity = -1.0"))
    with pytest.raises(ConfigError) as ei:
        load_rig_config(p)
    assert "gantry.axes[0].max_velocity" in str(ei.value)
    p.write_text(old.replace('joint = "arc"\nid = 2', 'joint = "arcx"\nid = 2'))
    with pytest.raises(ConfigError, match=r"not driven by any device: \['arc'\]"):
        load_rig_config(p)


def test_light_pole_keeps_arc():
    k = kin("default")
    cur = k.home_joints()
    cur["arc"] = 123.0
    pose = _check(k, Direction(40.0, 30.0), Direction(0.0, 0.0), cur)
    assert pose.led.index == 0 and pose.joints["arc"] == pytest.approx(123.0)


def test_both_poles():
    for name in TOPOLOGIES:
        k = kin(name)
        try:
            _check(k, Direction(0.0, 0.0), Direction(0.0, 0.0))
        except UnreachableError as e:
            assert "min_separation" in e.reason     # camera and lamp cannot coincide on these rigs


def test_calibrated_geometry_forward_and_inverse():
    """A calibrated geometry moves the forward model (rail radius and zero, turntable zero and tilt,
    arc azimuth) and the inverse still hits the target exactly with the corrected joints."""
    from btfrig.rig.kinematics import RigGeometry

    cfg = load_rig_config(CONFIGS / "sim-rig.toml")
    nominal = Kinematics(cfg)
    g = RigGeometry(604.0, 1.5, 0.4, 0.25, -0.1, {0: 0.3})
    kin = Kinematics(cfg, g)
    assert Kinematics(cfg, RigGeometry()).geometry is None and not RigGeometry.from_dict(g.as_dict()).nominal
    assert RigGeometry.from_dict(g.as_dict()) == g
    for view, light in (((30.0, 20.0), (45.0, 200.0)), ((60.0, 300.0), (7.5, 10.0)), ((12.0, 95.0), (60.0, 0.0))):
        p0 = nominal.inverse(Direction(*view), Direction(*light))
        v_off, _ = kin.forward(p0.joints, p0.led)
        assert angle_between(v_off.unit(), Direction(*view).unit()) > 0.2       # the nominal joints miss
        p = kin.inverse(Direction(*view), Direction(*light))
        v, l_ = kin.forward(p.joints, p.led)
        assert angle_between(v.unit(), Direction(*view).unit()) < 1e-6
        assert angle_between(l_.unit(), Direction(*light).unit()) < cfg.chain.limits.light_tolerance_deg
    with pytest.raises(Exception, match="gantry-turntable-arcs"):
        Kinematics(load_rig_config(CONFIGS / "bonn03-rig.toml"), g)


def test_positioning_slack_sums_the_revolute_windows():
    """The light check at the measured pose allows the light tolerance plus this: bonn03's rail
    window 0.05 mm at R = 1000 mm, the tilt 0.01 deg, spin and yaw 0.5 deg each."""
    import math

    assert kin("bonn03").positioning_slack_deg == pytest.approx(math.degrees(0.05 / 1000.0) + 0.01 + 0.5 + 0.5)
    assert kin("default").positioning_slack_deg == pytest.approx(math.degrees(0.05 / 600.0) + 0.3 + 0.3)


@pytest.mark.parametrize("g", [
    dict(rail_radius_mm=604.0, camera_zero_mm=1.5, turntable_zero_deg=0.4, tilt_x_deg=0.25, tilt_y_deg=-0.1,
         arc_azimuth_deg={0: 0.3}),
    dict(rail_radius_mm=603.0, camera_zero_mm=-2.0, turntable_zero_deg=1.0, tilt_x_deg=0.5, tilt_y_deg=0.2,
         arc_azimuth_deg={0: -0.7}, camera_distance_mm=612.0, camera_offset_y_mm=3.0, axis_offset_mm=(2.0, -1.5),
         sample_offset_mm=(1.0, 2.5)),
])
def test_named_gantry_errors_are_the_chain_parameters_of_the_same_rig(g):
    """RigGeometry.chain_values: the gantry-turntable-arcs corrections as chain geometry parameters
    pose camera, sample and every LED as RigGeometry.apply does (the applied spec and the runtime
    perturbed chain alike), at joint readings all over the rig's range."""
    from btfrig.rig.chain import Chain
    from btfrig.rig.chain_geometry import ChainGeometry, perturbed_chain
    from btfrig.rig.kinematics import Led, RigGeometry

    cfg = load_rig_config(CONFIGS / "sim-rig.toml")
    rg = RigGeometry(**g)
    values = rg.chain_values(cfg.chain)
    assert {"turntable.tip_x_deg", "sample.rx_deg", "arc:arc0.azimuth_deg", "camera.radius_mm"} <= set(values)
    old, new = Kinematics(cfg, rg), Kinematics(cfg, ChainGeometry(values))
    runtime = perturbed_chain(Chain(cfg.chain), values)
    rng = np.random.default_rng(3)
    for _ in range(20):
        j = {"camera": rng.uniform(-800, 800), "turntable": rng.uniform(-360, 360), "arc": rng.uniform(-180, 180)}
        assert np.allclose(new.sample_rotation(j), old.sample_rotation(j), atol=1e-12)
        c_old, a_old = old.camera_axes(j)
        c_new, a_new = new.camera_axes(j)
        assert np.allclose(c_new, c_old, atol=1e-9) and np.allclose(a_new, a_old, atol=1e-12)
        for led in (Led(0, 0), Led(0, 5), Led(0, 11)):
            assert np.allclose(new.light_rig(j, led), old.light_rig(j, led), atol=1e-12)
            s = np.array([old._source(led)])
            for a, b in zip(runtime.directions(old._row(j), np.array([0]), s),
                            old.chain.directions(old._row(j), np.array([0]), s)):
                assert np.allclose(a, b, atol=1e-12)
    with pytest.raises(Exception, match="gantry-turntable-arcs"):
        rg.chain_values(load_rig_config(CONFIGS / "bonn03-rig.toml").chain)
