"""The device rig's simulated camera is posed by the chain: the rig as built (the scene's errors)
with its camera moved along the lens to the scene's distance. With no errors the camera sits on
the view direction at that distance, looking at the sample centre (the in-process rig's pose); a
link's length moves the camera centre by that length in the sample frame, so seen from the
scene's distance it turns the view as far as it does there."""

from __future__ import annotations

import numpy as np
from conftest import ROOT

from btfrig.rig.config import load_rig_config
from btfrig.rig.kinematics import Kinematics
from btfrig.sim.camera import pose_from_key, scene_camera_values, truth_kinematics
from btfrig.sim.render import camera_pose
from btfrig.sim.scene import load_scene

from btfrig.core.directions import Direction


def _pose(kin, joints):
    Rs, ts = kin.chain.sample_pose(kin._row(joints))
    C, A = kin.camera_axes(joints)
    Rt = Rs[0].T
    return Rt @ (C - ts[0]), Rt @ A


def test_the_camera_is_moved_along_its_lens_to_the_scenes_distance():
    kin = Kinematics(load_rig_config(ROOT / "configs" / "bonn03-rig.toml"))      # camera 1000 mm out
    scene = load_scene(ROOT / "configs" / "scenes" / "flat.toml")                 # 300 mm
    assert scene.camera.distance_mm == 300.0
    assert scene_camera_values(scene, kin) == {"camera:camera.z_mm": -700.0}
    flat = scene.model_copy(update={"rig_errors": type(scene.rig_errors)()})
    truth = truth_kinematics(flat, kin)
    rng = np.random.default_rng(1)
    for _ in range(10):
        j = {"camera": rng.uniform(-1500, 1400), "tilt": rng.uniform(-80, 80), "spin": rng.uniform(-300, 300),
             "yaw": rng.uniform(-300, 300)}
        C, A = _pose(truth, j)
        assert abs(np.linalg.norm(C) - 300.0) < 1e-9
        assert np.allclose(A[:, 2], -C / 300.0, atol=1e-12)              # aimed at the sample centre
        # the in-process rig's pose of the same view: the same centre and optical axis
        v = Direction.from_unit(C / 300.0)
        ref = camera_pose(v, 300.0)
        key = tuple(np.r_[C, A[:, 0], A[:, 2]])
        got = pose_from_key(key)
        assert np.allclose(got.C, ref.C, atol=1e-9) and np.allclose(got.R[2], ref.R[2], atol=1e-12)
        # directions are those of the rig's own chain (the angles do not depend on the distance)
        assert np.allclose(C / 300.0, kin.sample_rotation(j).T @ kin.camera_rig(j), atol=1e-12)


def test_a_links_length_moves_the_camera_centre_by_that_length():
    kin = Kinematics(load_rig_config(ROOT / "configs" / "bonn03-rig.toml"))
    base = load_scene(ROOT / "configs" / "scenes" / "flat.toml")
    nominal = truth_kinematics(base.model_copy(update={"rig_errors": type(base.rig_errors)()}), kin)
    lifted = truth_kinematics(base.model_copy(update={"rig_errors": type(base.rig_errors)(chain={"spin.z_mm": 1.0})}),
                              kin)
    j = {"camera": 400.0, "tilt": 30.0, "spin": 20.0, "yaw": 10.0}
    C0, A0 = _pose(nominal, j)
    C1, A1 = _pose(lifted, j)
    # the sample (on the spin stage) 1 mm higher along its own normal: the camera 1 mm lower in it
    assert np.allclose(C1 - C0, [0.0, 0.0, -1.0], atol=1e-9)
    assert np.allclose(A1, A0, atol=1e-12)                                  # no rotation

    def turn(a, b):
        return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))

    # seen from 300 mm, not from the chain's 1000: the view turns 10/3 times as far
    from btfrig.rig.chain_geometry import ChainGeometry

    far = Kinematics(kin.cfg, ChainGeometry({"spin.z_mm": 1.0}))
    assert turn(C0, C1) > 0.02
    assert abs(turn(C0, C1) / turn(_pose(kin, j)[0], _pose(far, j)[0]) - 1000 / 300) < 0.02


def test_a_scene_at_the_chains_own_distance_changes_nothing():
    kin = Kinematics(load_rig_config(ROOT / "configs" / "sim-rig.toml"))
    d = float(np.linalg.norm(kin.camera_axes(kin.home_joints())[0]))
    base = load_scene(ROOT / "configs" / "scenes" / "flat.toml")
    scene = base.model_copy(update={"camera": base.camera.model_copy(update={"distance_mm": d}),
                                    "rig_errors": type(base.rig_errors)()})
    assert scene_camera_values(scene, kin) == {} and truth_kinematics(scene, kin) is kin
