"""The rig geometry solve on synthetic target poses: known offsets recovered within their reported
uncertainty, unobservable parameters reported (not fitted), a rig outside the search range refused
with the cause, and the solve's model agreeing with the kinematics it calibrates."""

from __future__ import annotations

import numpy as np
import pytest

import btfrig
from btfrig.calibration import geometry as G
from btfrig.calibration.capture import plan_poses, view_rings
from btfrig.rig.kinematics import Kinematics, RigGeometry

CFG = btfrig.load_rig(btfrig.config_path("sim-rig.toml"))
KIN = Kinematics(CFG)
PLAN = plan_poses(KIN, view_rings(max_elevation_deg=80.0))

TRUE = dict(rail_radius_mm=604.0, camera_zero_mm=1.5, turntable_zero_deg=0.4, tilt_x_deg=0.25,
            camera_distance_mm=300.0, mount_x_deg=0.05, mount_y_deg=-0.03, mount_z_deg=0.02, camera_offset_y_mm=0.0,
            axis_x_mm=0.3, axis_z_mm=-0.2, target_x_mm=0.4, target_y_mm=-0.3)
# pose noise of a ChArUco fit at 300 mm: 0.002 deg, 0.01 mm lateral, 0.1 mm in depth
NOISE = (3e-5, 0.01, 0.1)


def _views(joints_list, true=TRUE, seed=0, with_cov=True):
    """Poses of the model at ``true`` plus noise; with ``with_cov`` the noise is drawn in (r, t)
    with a covariance each pose reports (the oblique views' rotation better determined than the
    near-pole ones', as a board fit's are), else without one."""
    rng = np.random.default_rng(seed)
    X = np.array([j["camera"] for j in joints_list])
    psi = np.array([j["turntable"] for j in joints_list])
    R, t = G.predict_all(true, X, psi)
    out = []
    for i, j in enumerate(joints_list):
        rt = np.r_[G._rotvec(R[i]), t[i]]
        if with_cov:
            near_pole = abs(j["camera"]) < 100.0
            sd = np.r_[[NOISE[0] * (5.0 if near_pole else 1.0)] * 3, NOISE[1], NOISE[1], NOISE[2]]
            out.append(G.ViewPose(f"v{i}", dict(j), rt + rng.normal(0.0, sd), np.diag(sd ** 2)))
        else:
            Ri = G._rot(rng.normal(0.0, NOISE[0], 3)) @ R[i]
            ti = t[i] + rng.normal(0.0, [NOISE[1], NOISE[1], NOISE[2]])
            out.append(G.ViewPose(f"v{i}", dict(j), np.r_[G._rotvec(Ri), ti]))
    return out


def test_known_offsets_are_recovered_within_their_uncertainty():
    sol = G.solve_geometry(KIN, _views([p.joints for p in PLAN.poses]))
    for name in ("rail_radius_mm", "camera_zero_mm", "turntable_zero_deg", "tilt_x_deg"):
        err = sol.values[name] - TRUE[name]
        assert abs(err) < 4.0 * sol.stdev[name], (name, err, sol.stdev[name])
        assert sol.stdev[name] < {"rail_radius_mm": 0.1, "camera_zero_mm": 0.1}.get(name, 0.005)
    assert set(sol.fixed) == {"tilt_y_deg", "arc_azimuth_deg"}           # never seen from the camera
    # the nominal kinematics are a quarter of a degree off; the calibrated ones a few thousandths
    assert sol.before["view_deg"]["rms"] > 0.2
    assert sol.after["view_deg"]["max"] < 0.02
    assert sol.before["per_joint"]["camera (elevation)"]["rms"] > 0.1
    assert np.isfinite(sol.condition) and sol.condition < G.DEGENERATE_CONDITION


def test_one_turntable_angle_reports_what_it_cannot_separate():
    joints = [{"camera": x, "turntable": 30.0, "arc": 0.0} for x in (-500.0, -250.0, 0.0, 250.0, 500.0)]
    sol = G.solve_geometry(KIN, _views(joints, with_cov=False))
    unseen = {n: why for n, why in sol.fixed.items() if "one turntable angle" in why}
    # the target's offset from the turntable axis is the axis's offset when the turntable stays put
    assert unseen and set(unseen) & {"target_x_mm", "target_y_mm", "axis_x_mm"}
    assert not set(unseen) & set(sol.stdev)                      # held, not fitted
    assert abs(sol.values["turntable_zero_deg"] - TRUE["turntable_zero_deg"]) < 4 * sol.stdev["turntable_zero_deg"]


def test_one_rail_position_cannot_tell_the_rail_radius_from_its_zero():
    joints = [{"camera": 300.0, "turntable": a, "arc": 0.0} for a in (0.0, 90.0, 180.0, 270.0)]
    sol = G.solve_geometry(KIN, _views(joints))
    unseen = {n for n, why in sol.fixed.items() if "one camera rail position" in why}
    assert unseen & {"rail_radius_mm", "camera_zero_mm"}


def test_a_geometry_outside_the_search_range_is_an_error_naming_it():
    far = dict(TRUE, turntable_zero_deg=90.0)
    with pytest.raises(G.GeometryError, match=r"turntable_zero_deg at its search bound .*turntable stands \+(89\.[5-9]|90\.[0-4]) deg"):
        G.solve_geometry(KIN, _views([p.joints for p in PLAN.poses], far))
    with pytest.raises(G.GeometryError, match="at least 3 views"):
        G.solve_geometry(KIN, _views([p.joints for p in PLAN.poses[:2]]))


def test_the_solve_model_is_the_kinematics_it_calibrates():
    """The camera centre of the solve's pose model, seen from the sample centre, is the calibrated
    kinematics' view direction (offsets included); without the offsets the sample centre is on the
    rail's axis."""
    true = dict(TRUE, mount_x_deg=0.3, camera_offset_y_mm=0.5)
    kin = Kinematics(CFG, G.geometry_from_values(true))
    for p in PLAN.poses[::5]:
        R, t = G.predict(true, p.joints)
        d = G.view_direction(np.r_[G._rotvec(R), t])
        v, _ = kin.forward(p.joints)
        assert np.degrees(np.arccos(min(1.0, d @ v.unit()))) < 1e-5
    g = RigGeometry(true["rail_radius_mm"], true["camera_zero_mm"], true["turntable_zero_deg"], true["tilt_x_deg"])
    centred = dict(true, camera_offset_y_mm=0.0, axis_x_mm=0.0, axis_z_mm=0.0, target_x_mm=0.0, target_y_mm=0.0)
    R, t = G.predict(centred, PLAN.poses[3].joints)
    v, _ = Kinematics(CFG, g).forward(PLAN.poses[3].joints)
    assert np.degrees(np.arccos(min(1.0, G.view_direction(np.r_[G._rotvec(R), t]) @ v.unit()))) < 1e-5


def test_calibrate_geometry_command_refuses_a_folder_without_board_poses(tmp_path, capsys):
    from btfrig.cli import main
    from conftest import ROOT

    job = str(ROOT / "configs" / "demo-scan.toml")
    assert main(["calibrate", "geometry", job, "--out", str(tmp_path)]) == 2
    assert "btfrig calibrate camera JOB --out DIR" in capsys.readouterr().err
    (tmp_path / "calibration.json").write_text("{}")
    assert main(["calibrate", "geometry", job, "--out", str(tmp_path)]) == 2
    assert "btfrig calibrate rig solves its geometry" in capsys.readouterr().err
