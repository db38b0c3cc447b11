"""The geometry of any chain from board poses (calibration/chain_geometry.py): deliberate errors of
a simulated rig's chain (axis tips, zero offsets, a link length) recovered within three standard
deviations on the default, a Bonn03-like, a Yale03-like and a CUReT-like chain, the aim through
the calibrated chain within 0.05 deg, what the poses cannot separate named and held, and the
parameterisation's three evaluations agreeing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import btfrig
from btfrig.calibration import chain_geometry as CG
from btfrig.calibration import geometry as G
from btfrig.rig.chain import Chain, sph
from btfrig.rig.chain_geometry import ChainGeometry, chain_parameters, perturbed_chain

DATA = Path(__file__).resolve().parents[1] / "data" / "rigs"
RIGS = {
    "default": btfrig.config_path("sim-rig.toml"),
    "bonn03": btfrig.config_path("bonn03-rig.toml"),
    "yale03": btfrig.config_path("yale03-rig.toml"),
    "curet": DATA / "curet-like-rig.toml",
    "curet99": btfrig.config_path("seed/curet99-rig.toml"),
}
# the simulated rig's truth: axis tips of 0.3-1 deg, zero offsets of ~0.5 deg, one link 1 mm off
TRUTH = {
    "default": {"camera.zero": 5.0, "turntable.zero": 0.5, "turntable.tip_x_deg": 0.6, "camera.tip_z_deg": 0.3,
                "camera:camera.z_mm": 1.0},
    "bonn03": {"camera.zero": 8.0, "tilt.zero": 0.5, "tilt.tip_z_deg": 0.7, "spin.tip_x_deg": 0.4,
               "yaw.zero": -0.5, "spin.z_mm": 1.0},
    "yale03": {"tilt.zero": 0.5, "tilt.tip_z_deg": 0.8, "pan.tip_y_deg": -0.4, "pan.zero": 0.5, "pan.z_mm": 1.0},
    "curet": {"base.zero": 0.5, "shoulder.zero": -0.5, "elbow.tip_x_deg": 0.5, "wrist.zero": 0.5,
              "wrist.tip_z_deg": 1.0, "roll.tip_x_deg": 0.3, "camera_arm.zero": 0.5, "elbow.z_mm": 1.0},
    "curet99": {"camera.zero": 0.5, "tilt.zero": -0.5, "tilt.tip_z_deg": 0.6, "spin.tip_y_deg": 0.4, "yaw.zero": 0.5,
                "spin.z_mm": 1.0},
}
# a ChArUco pose fit at a few hundred mm: 0.002 deg, 0.01 mm across, 0.1 mm in depth
SD = np.r_[[3e-5] * 3, 0.01, 0.01, 0.1]


def _cfg(name):
    return btfrig.load_rig(RIGS[name])


def _rows(chain: Chain, n: int, seed: int) -> np.ndarray:
    """Joint rows in the joints' ranges at which the camera sees the board (view elevation below
    the rig's limit): rejection sampling on the nominal chain. A robot's joints stay near home and
    its base follows the camera (CUReT: the sample faces the camera)."""
    rng = np.random.default_rng(seed)
    cam = CG.camera_index(chain)
    limit = chain.limits.max_view_theta_deg
    out = np.zeros((0, len(chain.joints)))
    while len(out) < n:
        q = np.stack([rng.choice(j.settings, 400) if j.settings else rng.uniform(max(j.min, -180.0), min(j.max, 180.0), 400)
                      for j in chain.joints], axis=1)
        if chain.name.startswith("curet-like"):
            i = chain.index
            q[:, i["camera_arm"]] = rng.choice(chain.joints[i["camera_arm"]].settings, 400)
            q[:, i["base"]] = q[:, i["camera_arm"]] + rng.normal(0.0, 15.0, 400)
            q[:, i["shoulder"]], q[:, i["elbow"]] = rng.normal(0.0, 5.0, (2, 400))
            q[:, i["wrist"]] = rng.uniform(15.0, 75.0, 400)
        v = CG.view_directions(chain, q, cam)
        out = np.concatenate([out, q[np.degrees(np.arccos(np.clip(v[:, 2], -1, 1))) < limit]])
    return out[:n]


def _views(truth: Chain, Q: np.ndarray, seed: int, cov: bool = True) -> list:
    rng = np.random.default_rng(seed)
    R, t = CG.board_poses(truth, Q, CG.camera_index(truth))
    out = []
    for i in range(len(Q)):
        rt = np.r_[G._rotvec(R[i]), t[i]] + rng.normal(0.0, SD)
        joints = {n: float(q) for n, q in zip(truth.names, Q[i])}
        out.append(G.ViewPose(f"v{i}", joints, rt, np.diag(SD ** 2) if cov else None))
    return out


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_the_batched_model_the_perturbed_chain_and_the_applied_spec_agree(rig):
    cfg = _cfg(rig)
    chain = Chain(cfg.chain)
    params = chain_parameters(chain)
    rng = np.random.default_rng(3)
    values = {p.name: float(rng.normal(0.0, 0.7)) for p in params}
    Q = _rows(chain, 6, 1)
    cam = CG.camera_index(chain)
    R1, t1 = CG.board_poses(perturbed_chain(chain, values), Q, cam)
    R2, t2 = CG.board_poses(Chain(ChainGeometry(values).apply(cfg.chain)), Q, cam)
    P = np.repeat(np.array([[values[p.name] for p in params]]), len(Q), axis=0)
    R3, t3 = CG._BatchModel(chain, params, cam).board_poses(P, Q)
    R0, t0 = CG.board_poses(chain, Q, cam)
    assert np.abs(R1 - R0).max() > 1e-3                       # the corrections move the poses
    for R, t in ((R2, t2), (R3, t3)):
        assert np.abs(R - R1).max() < 1e-12 and np.abs(t - t1).max() < 1e-9


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_deliberate_errors_are_recovered_within_three_sd_and_the_aim_within_0_05_deg(rig):
    cfg = _cfg(rig)
    nominal = Chain(cfg.chain)
    truth = perturbed_chain(nominal, TRUTH[rig])
    Q = _rows(nominal, 40, 0)
    views = _views(truth, Q, seed=1)
    sol = CG.solve_chain_geometry(cfg, views)
    # every injected error is fitted (none of them held) ...
    assert not set(TRUTH[rig]) & set(sol.held), {n: sol.held[n] for n in set(TRUTH[rig]) & set(sol.held)}
    # ... and every fitted parameter is within three of its standard deviations of the truth
    for name, sd in sol.stdev.items():
        err = sol.values[name] - TRUTH[rig].get(name, 0.0)
        assert np.isfinite(sd) and sd > 0 and abs(err) < 3.0 * sd, (name, err, sd)
    # the conditioning is stated: the fitted set's singular values and their ratio
    assert len(sol.singular_values) == len(sol.stdev) and sol.condition < CG.DEGENERATE_CONDITION
    assert sol.condition == pytest.approx(sol.singular_values[0] / sol.singular_values[-1])
    # the aim: views of fresh joint rows through the calibrated chain against the truth
    held_out = _rows(nominal, 200, 7)
    cal = perturbed_chain(nominal, sol.values)
    before = CG.aim_error_deg(truth, nominal, held_out)
    after = CG.aim_error_deg(truth, cal, held_out)
    assert before.max() > 0.3
    assert after.max() <= 0.05, after.max()
    # residuals per joint: every moving joint's before above after, after at the noise
    for j, b in sol.per_joint_before.items():
        assert sol.per_joint_after[j] < b
        assert sol.per_joint_after[j] < 0.01, (j, sol.per_joint_after[j])
    # the poses' own view directions: after the fit as far from the model as their noise puts them
    noise = CG.angle_deg(np.stack([G.view_direction(v.rt) for v in views]), CG.view_directions(truth, Q, 0))
    assert sol.view_after["rms"] < 1.2 * np.sqrt(np.mean(noise ** 2)) and sol.view_before["rms"] > 0.3


def test_a_camera_much_nearer_than_its_config_says_starts_the_solve_there():
    """The board 300 mm nearer than the rig config's camera leaf (a simulated scene's camera
    distance): the solve starts from the median distance and still recovers the errors."""
    cfg = _cfg("bonn03")
    nominal = Chain(cfg.chain)
    truth_values = {**TRUTH["bonn03"], "camera:camera.z_mm": 300.0}
    truth = perturbed_chain(nominal, truth_values)
    sol = CG.solve_chain_geometry(cfg, _views(truth, _rows(nominal, 40, 0), seed=1))
    assert any("nearer the camera" in n for n in sol.notes)
    assert abs(sol.values["camera:camera.z_mm"] - 300.0) < 3.0 * sol.stdev["camera:camera.z_mm"]
    for name in TRUTH["bonn03"]:
        assert abs(sol.values[name] - TRUTH["bonn03"][name]) < 3.0 * sol.stdev[name], name
    assert CG.aim_error_deg(truth, perturbed_chain(nominal, sol.values), _rows(nominal, 100, 9)).max() <= 0.05


def test_without_pose_covariances_the_scatter_weights_the_solve():
    cfg = _cfg("yale03")
    nominal = Chain(cfg.chain)
    truth = perturbed_chain(nominal, TRUTH["yale03"])
    sol = CG.solve_chain_geometry(cfg, _views(truth, _rows(nominal, 40, 0), seed=2, cov=False))
    for name in TRUTH["yale03"]:
        err = sol.values[name] - TRUTH["yale03"][name]
        assert abs(err) < 3.0 * sol.stdev[name], (name, err, sol.stdev[name])
    assert any("no pose covariances" in n for n in sol.notes)


@pytest.mark.parametrize("rig", ["default", "bonn03"])
def test_the_calibrated_chain_aims_the_rig(rig):
    """Kinematics through the solved ChainGeometry (what the planner and the executor use): the
    inverse's joints, put through the true chain, look where they were asked to."""
    from btfrig.core.directions import Direction
    from btfrig.rig.kinematics import Kinematics

    cfg = _cfg(rig)
    nominal = Chain(cfg.chain)
    truth = perturbed_chain(nominal, TRUTH[rig])
    sol = CG.solve_chain_geometry(cfg, _views(truth, _rows(nominal, 40, 0), seed=1))
    kin_cal, kin_nom = Kinematics(cfg, sol.geometry), Kinematics(cfg)
    errs = {"nominal": [], "calibrated": []}
    for theta, phi in ((10.0, 30.0), (30.0, 200.0), (45.0, 90.0), (60.0, 300.0)):
        view = Direction(theta, phi)
        light = Direction(40.0, (phi + 150.0) % 360.0)
        for key, kin in (("nominal", kin_nom), ("calibrated", kin_cal)):
            pose = kin.inverse(view, light)
            q = np.array([[pose.joints[n] for n in nominal.names]])
            true_view = CG.view_directions(truth, q, CG.camera_index(truth))[0]
            errs[key].append(float(np.degrees(np.arccos(np.clip(true_view @ sph(theta, phi), -1, 1)))))
    assert max(errs["calibrated"]) <= 0.05, errs
    assert max(errs["nominal"]) > 0.3, errs


def test_poses_that_cannot_separate_two_parameters_name_and_hold_them():
    """A Yale03 pan stage at one angle for every capture: its zero and the sample's rotation on it
    move every pose alike. One is held at nominal, named with the other; the rest is fitted, finite."""
    cfg = _cfg("yale03")
    nominal = Chain(cfg.chain)
    Q = _rows(nominal, 40, 0)
    Q[:, nominal.index["pan"]] = 30.0
    truth = perturbed_chain(nominal, {"tilt.zero": 0.5, "tilt.tip_z_deg": 0.8})
    sol = CG.solve_chain_geometry(cfg, _views(truth, Q, seed=1))
    pair = {"pan.zero", "sample.rz_deg"}
    held = pair & set(sol.held)
    assert len(held) == 1, sol.held
    (name,) = held
    (other,) = pair - held
    assert "not separable from" in sol.held[name] and other in sol.held[name]
    assert sol.values[name] == 0.0 and name not in sol.stdev
    assert all(np.isfinite(v) for v in sol.values.values()) and all(np.isfinite(s) for s in sol.stdev.values())
    for n in ("tilt.zero", "tilt.tip_z_deg"):
        assert abs(sol.values[n] - {"tilt.zero": 0.5, "tilt.tip_z_deg": 0.8}[n]) < 3.0 * sol.stdev[n]
    # the poses at that pan angle are aimed right
    assert CG.aim_error_deg(truth, perturbed_chain(nominal, sol.values), Q).max() < 0.01


def test_joints_that_move_only_lights_are_named_and_not_fitted():
    cfg = _cfg("yale03")
    nominal = Chain(cfg.chain)
    sol = CG.solve_chain_geometry(cfg, _views(nominal, _rows(nominal, 12, 0), seed=1))
    for j in ("arm_azimuth", "arm_elevation"):
        assert "moves no camera" in sol.held[j]
        assert not any(k.startswith(j + ".") for k in sol.values)


def test_a_rig_outside_the_search_range_is_an_error_naming_the_parameter():
    cfg = _cfg("bonn03")
    nominal = Chain(cfg.chain)
    truth = perturbed_chain(nominal, {"tilt.zero": 25.0})
    with pytest.raises(G.GeometryError, match="outside the search range"):
        CG.solve_chain_geometry(cfg, _views(truth, _rows(nominal, 30, 0), seed=1))
    with pytest.raises(G.GeometryError, match="at least 3"):
        CG.solve_chain_geometry(cfg, _views(nominal, _rows(nominal, 2, 0), seed=1))


def test_a_chain_geometry_part_reads_back_and_bad_values_are_refused(tmp_path):
    from btfrig.calibrating.geometry import geometry_from_part
    from btfrig.core.errors import BtfrigError, InputError

    g = ChainGeometry({"tilt.zero": 0.5, "spin.tip_x_deg": -0.25})
    back = geometry_from_part({"geometry": g.as_dict()})
    assert back == g and not back.nominal
    for bad in ({"kind": "chain", "values": {"tilt.zero": "x"}}, {"kind": "chain", "values": [1]},
                {"kind": "chain", "values": {"tilt.zero": float("nan")}}, {"kind": "chain"}):
        with pytest.raises(BtfrigError, match="geometry.json"):
            geometry_from_part({"geometry": bad})
    with pytest.raises(InputError, match="not parameters of chain"):
        ChainGeometry({"nonesuch.zero": 1.0}).apply(_cfg("bonn03").chain)


def test_a_scene_gives_any_chain_its_errors_by_parameter_name():
    from pydantic import ValidationError

    from btfrig.core.errors import InputError
    from btfrig.sim.scene import RigErrors

    cfg = _cfg("bonn03")
    g = RigErrors(chain={"tilt.zero": 0.5}).geometry(cfg)
    assert isinstance(g, ChainGeometry) and g.values == {"tilt.zero": 0.5}
    with pytest.raises(InputError, match="nonesuch"):
        RigErrors(chain={"nonesuch.zero": 0.5}).geometry(cfg)
    with pytest.raises(ValidationError, match="not both"):
        RigErrors(chain={"tilt.zero": 0.5}, turntable_zero_deg=1.0)
    # the gantry-turntable-arcs errors by name are the same chain's parameters (one form for the
    # simulator), and no error on a chain they do not describe
    sim = _cfg("default")
    named = RigErrors(rail_radius_mm=4.0, camera_zero_mm=1.5, turntable_zero_deg=0.4, tilt_x_deg=0.25)
    g = named.geometry(sim)
    assert isinstance(g, ChainGeometry)
    assert g.values["camera.radius_mm"] == 4.0 and g.values["camera.zero"] == 1.5 and g.values["turntable.zero"] == 0.4
    assert g.values["turntable.tip_y_deg"] == pytest.approx(-0.25) and g.values["sample.rx_deg"] == pytest.approx(0.25)
    assert named.geometry(cfg) is None


def test_a_calibration_plan_that_varies_moves_every_joint():
    from btfrig.calibration.capture import plan_poses, view_rings
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(_cfg("bonn03"))
    views = view_rings(elevations_deg=(20.0, 50.0), n_azimuth=4, max_elevation_deg=75.0)
    first, varied = plan_poses(kin, views), plan_poses(kin, views, vary=True)
    spread = {n: np.ptp([p.joints[n] for p in varied.poses]) for n in kin.nominal.names}
    assert len({p.joints["tilt"] for p in first.poses}) == 1           # the first light's poses leave tilt still
    assert all(s > 10.0 for s in spread.values()), spread


def test_the_planner_aims_through_a_chain_geometry():
    """A Bonn03-like night's steps planned through the chain as built (a ChainGeometry of tips and
    zeros): every step the nominal plan reaches is reached, and the planned joints put through the
    calibrated chain look and light where the schedule asks, within the chain's tolerances; the
    plan records the geometry it aimed through."""
    from btfrig.acquisition.planner import CaptureTiming, plan_scan
    from btfrig.acquisition.schedule import load_schedule
    from btfrig.core.directions import angle_between
    from btfrig.rig.kinematics import Kinematics

    cfg = _cfg("bonn03")
    g = ChainGeometry(TRUTH["bonn03"])
    kin, nominal = Kinematics(cfg, g), Kinematics(cfg)
    steps = load_schedule(btfrig.config_path("schedules/demo-9x9.toml")).steps()
    plan = plan_scan(kin, steps, [0.01], CaptureTiming(), budget_s=0.2)
    plan_nom = plan_scan(nominal, steps, [0.01], CaptureTiming(), budget_s=0.2)
    assert len(plan.order) == len(plan_nom.order) > 0
    rec = plan.summary()["kinematics"]
    assert rec["model"] == "calibrated" and rec["geometry"] == g.as_dict()
    lim = cfg.chain.limits
    off = []
    for p in plan.order:
        led, el = kin.nearest_led(p.joints, p.step.light)
        v, _ = kin.forward(p.joints, led)
        assert angle_between(v.unit(), p.step.view.unit()) <= kin.view_tolerance_deg + 1e-6
        assert el <= lim.light_tolerance_deg + kin.positioning_slack_deg + 1e-6
        off.append(angle_between(nominal.forward(p.joints, led)[0].unit(), p.step.view.unit()))
    assert max(off) > 0.3                # joints the nominal chain would not have chosen


def test_a_chain_rigs_calibration_source_aims_and_rectifies_through_its_geometry():
    """The calibration a scan of a Bonn03-like rig is made with (the oracle of a scene whose
    rig_errors name the chain's parameters): the aim record is the calibrated one, the kinematics
    carry the ChainGeometry, and a journal record's directions are recomputed through it at its
    measured joints (what rectification does)."""
    from btfrig.calibrating.source import CalibrationSource, aim_geometry, calibrated_directions
    from btfrig.core.directions import Direction, angle_between
    from btfrig.formats.scan import JournalRecord
    from btfrig.rig.kinematics import Kinematics, Led
    from btfrig.sim.scene import Scene

    cfg = _cfg("bonn03")
    scene = Scene.model_validate({"name": "s", "rig_errors": {"chain": TRUTH["bonn03"]}})
    source = CalibrationSource.oracle(scene)
    g, rec = aim_geometry(cfg, source)
    assert isinstance(g, ChainGeometry) and g.values == TRUTH["bonn03"] and rec["source"].startswith("oracle")
    kin = source.kinematics(cfg)
    assert kin.geometry == g
    joints = {"camera": 500.0, "tilt": 30.0, "spin": 40.0, "yaw": 10.0}
    nominal = Kinematics(cfg)
    v_nom, l_nom = nominal.forward(joints, Led(0, 0))
    r = JournalRecord.model_construct(view_index=0, light_index=0, axes=joints, led=(0, 0),
                                      view_actual=(v_nom.theta_deg, v_nom.phi_deg),
                                      light_actual=(l_nom.theta_deg, l_nom.phi_deg))
    fixed = calibrated_directions(kin)(r)
    v_true, _ = Kinematics(cfg, ChainGeometry(TRUTH["bonn03"])).forward(joints, Led(0, 0))
    assert angle_between(Direction(*fixed.view_actual).unit(), v_true.unit()) < 1e-9
    assert angle_between(v_nom.unit(), v_true.unit()) > 0.3


def test_the_camera_plan_of_a_rig_its_views_barely_reach_is_topped_up_in_joint_space():
    """CUReT99's camera stands at 7 hand-set angles to a fixed lamp: of the 26 calibration views
    its inverse kinematics reaches 10, all at one camera setting with the yaw at 0, from which its
    tilt's zero cannot be told from the camera's. The plan is topped up in joint space to 26 board
    poses that the camera sees and the lamp lights; from those the geometry solve fits every
    injected error (none held) within 3 sd."""
    from btfrig.calibration.capture import plan_poses, top_up_poses, view_rings
    from btfrig.rig.kinematics import Kinematics

    cfg = _cfg("curet99")
    kin = Kinematics(cfg)
    views = view_rings(max_elevation_deg=cfg.chain.limits.max_view_theta_deg)
    first = plan_poses(kin, views, vary=True)
    assert len(first.poses) == 10 and {p.joints["camera"] for p in first.poses} == {45.0}
    plan = top_up_poses(kin, first, len(views))
    assert len(plan.poses) == 26 and [p.index for p in plan.poses] == list(range(26))
    assert top_up_poses(kin, first, len(views)).as_dict() == plan.as_dict()          # deterministic
    settings = cfg.chain.joints[0].settings
    cams = [p.joints["camera"] for p in plan.poses]
    assert set(cams) <= set(settings) and len(set(cams)) >= 5
    assert sum(a != b for a, b in zip(cams, cams[1:])) == len(set(cams)) - 1   # each hand setting once
    nominal = Chain(cfg.chain)
    for p in plan.poses:
        v, light = kin.forward(p.joints, kin.leds()[0])
        assert v.theta_deg <= 60.0 + 1e-9 and light.theta_deg <= 70.0 + 1e-9
        assert np.allclose([v.theta_deg, v.phi_deg], p.view, atol=1e-9) or v.theta_deg < 1e-6
    Q = np.array([[p.joints[n] for n in nominal.names] for p in plan.poses])
    sol = CG.solve_chain_geometry(cfg, _views(perturbed_chain(nominal, TRUTH["curet99"]), Q, seed=2))
    assert not set(TRUTH["curet99"]) & set(sol.held), {n: sol.held[n] for n in set(TRUTH["curet99"]) & set(sol.held)}
    for name, sd in sol.stdev.items():
        assert abs(sol.values[name] - TRUTH["curet99"].get(name, 0.0)) < 3.0 * sd, name
    # the views alone (what the top-up is for): the camera's zero is held and the tilt's absorbs it
    Q1 = np.array([[p.joints[n] for n in nominal.names] for p in first.poses])
    sol1 = CG.solve_chain_geometry(cfg, _views(perturbed_chain(nominal, TRUTH["curet99"]), Q1, seed=2))
    assert "camera.zero" in sol1.held
    assert abs(sol1.values["tilt.zero"] - TRUTH["curet99"]["tilt.zero"]) > 100 * sol1.stdev["tilt.zero"]


def test_a_plan_its_views_fill_is_left_as_it_is():
    from btfrig.calibration.capture import plan_poses, top_up_poses, view_rings
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(_cfg("bonn03"))
    plan = plan_poses(kin, view_rings(max_elevation_deg=75.0), vary=True)
    assert len(plan.poses) == 26 and top_up_poses(kin, plan, 26) is plan
