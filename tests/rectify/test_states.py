"""Joint states from the journal: the images that share a camera pose."""

from types import SimpleNamespace

import numpy as np
from btfrig.rectify.states import joint_states
from btfrig.rig.config import load_rig_config
from btfrig.rig.kinematics import Kinematics

from btfrig import demo


def _kinematics():
    return Kinematics(load_rig_config(demo.DEMO_RIG))


def _rec(step, v, l, **axes):
    """A journal record's fields that joint states read."""
    return SimpleNamespace(step=step, view_index=v, light_index=l, t_end=float(step),
                           axes={"camera": 0.0, "turntable": 0.0, "arc": 0.0, **axes})


def test_turntable_turns_split_a_view_arc_moves_and_full_turns_do_not():
    recs = [
        _rec(0, 0, 0, turntable=-45.0), _rec(1, 0, 1, turntable=-45.0, arc=30.0),     # arc only: same pose
        _rec(2, 0, 2, turntable=-135.0), _rec(3, 0, 3, turntable=-315.0),
        _rec(4, 0, 4, turntable=-45.0 + 360.0),                                          # a full turn later
        _rec(5, 1, 0, camera=314.159, turntable=-360.0), _rec(6, 1, 1, camera=314.159, turntable=-720.0),
        _rec(7, 1, 2, camera=314.159, turntable=-719.995),                               # 0.005 deg: one state
        _rec(8, 1, 3, camera=314.159, turntable=-719.9),                                 # 0.1 deg: its own
        _rec(9, 2, 0, camera=-314.159, turntable=359.996), _rec(10, 2, 1, camera=-314.159, turntable=-0.003),
    ]
    states = joint_states(_kinematics(), recs)
    got = sorted(sorted(s.images) for s in states)
    assert got == [[(0, 0), (0, 1), (0, 4)], [(0, 2)], [(0, 3)], [(1, 0), (1, 1), (1, 2)], [(1, 3)],
                   [(2, 0), (2, 1)]]                  # 359.996 and -0.003: across the wrap, 0.007 deg
    assert all(s.view_index == s.images[0][0] for s in states)
    assert [s.index for s in states] == list(range(len(states)))


def test_states_never_span_views_and_follow_capture_order():
    recs = [_rec(1, 1, 0), _rec(0, 0, 0)]            # same joints, different views (a schedule duplicate)
    states = joint_states(_kinematics(), recs)
    assert [s.images for s in states] == [[(0, 0)], [(1, 0)]]


def test_in_process_rig_state_is_the_view():
    recs = [SimpleNamespace(step=i, view_index=i // 2, light_index=i % 2, t_end=float(i),
                            axes={"view_theta_deg": 10.0 * (i // 2), "view_phi_deg": 0.0}) for i in range(6)]
    states = joint_states(None, recs)                # no kinematics: a state is a view
    assert [s.images for s in states] == [[(0, 0), (0, 1)], [(1, 0), (1, 1)], [(2, 0), (2, 1)]]
    assert np.all([s.axes is not None for s in states])


def test_a_camera_that_rolls_or_slides_along_its_axis_is_another_state():
    # KTH-TIPS' tripod at elevation 0 (straight above the sample): turning its azimuth keeps the
    # camera's direction and rolls the image, and its scale axis moves it along its axis; both are
    # other poses (they were one state: the image registered with the other's pose, no tags found).
    # The lamp's joints move no camera: one state.
    from pathlib import Path

    kin = Kinematics(load_rig_config(Path(demo.__file__).resolve().parents[1] / "configs" / "seed" / "kth-tips-rig.toml"))

    def rec(step, light, az, scale=300.0, lamp=0.0):
        return SimpleNamespace(step=step, view_index=0, light_index=light, t_end=float(step),
                               axes={"camera_azimuth": az, "camera_elevation": 0.0, "scale": scale,
                                     "lamp_azimuth": lamp, "lamp_elevation": -45.0})

    states = joint_states(kin, [rec(0, 0, 0.0), rec(1, 1, 0.0, lamp=-90.0), rec(2, 2, -90.0),
                                rec(3, 3, -90.0, scale=424.3)])
    assert sorted(sorted(s.images) for s in states) == [[(0, 0), (0, 1)], [(0, 2)], [(0, 3)]]
