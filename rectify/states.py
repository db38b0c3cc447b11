"""Joint states: which images of a scan were taken with the camera in the same place.

The sample-plane pose of the camera changes whenever a joint that carries the camera or the sample
moves. On the default rig the planner turns the turntable between the lights of the view pole
(theta = 0, where the view's azimuth is free), so the images of one *view* can be rotated against
each other by any angle; only images taken in one *joint state* share a pose. Light-only joints
(a rotating LED arc) do not change the pose; a periodic joint (the turntable) is the same pose 360
degrees later.

The state of an image is found from the joint positions the rig measured (the journal's ``axes``)
through the rig's forward kinematics: the sample's rotation in the rig frame and the camera's
direction in the rig frame, its optical axes (its roll about its axis: a camera turned about the
vertical above the sample, KTH-TIPS' tripod at elevation 0, keeps its direction and rolls) and
its distance (a scale axis moves the camera along its axis). Two images are in one state when
those agree within ``tol_deg`` (default 0.01 degree: 3.5 um at the edge of a 40 mm sample, 0.02 px
at 4.7 px/mm; the distance to the same relative part). The in-process simulated rig has no joints: its
camera moves only with the view, so there a state is a view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class JointState:
    """Images taken with the camera and the sample in one place."""

    index: int
    view_index: int
    images: list[tuple[int, int]] = field(default_factory=list)   # (view, light), in capture order
    axes: dict[str, float] | None = None                           # the first image's joints

    def as_dict(self) -> dict:
        return {"state": self.index, "view_index": self.view_index, "images": [list(p) for p in self.images],
                "axes": self.axes}


def _pose_keys(kin, records: list) -> list[np.ndarray | None]:
    """Per record, the vector that fixes the camera pose in the sample frame (None: no kinematics,
    the state is the view)."""
    if kin is None:
        return [None] * len(records)      # no joints, or a dome's fixed cameras: a view is one pose
    keys = []
    for r in records:
        axes = r.axes or {}
        try:
            R = kin.sample_rotation(axes)
            c = kin.camera_rig(axes)
            C, A = kin.camera_axes(axes)
            _, t = kin.chain.sample_pose(kin._row(axes))
        except KeyError:
            keys.append(None)    # a record without the joints (older scan): fall back to the view
            continue
        keys.append(np.r_[R.ravel(), c, A.ravel(), math.log(max(float(np.linalg.norm(C - t[0])), 1e-9))])
    return keys


def joint_states(kinematics, records: list, tol_deg: float = 0.01) -> list[JointState]:
    """Group journal records (one per captured image) into joint states, in capture order.

    Parameters
    ----------
    kinematics : Kinematics or None
        The rig's kinematics (the measured joints give each image's pose); None: a rig without
        joints (the in-process simulated rig) or a dome's fixed cameras, where a state is a view.
    records : list of JournalRecord
        One per captured image (``view_index``, ``light_index``, ``axes``, ``t_end``).
    tol_deg : float
        Images of one view whose pose keys differ by less than this (as a rotation) share a state;
        images of different views never do (the schedule asked for different directions).

    Returns
    -------
    list of JointState
        In capture order.
    """
    records = sorted(records, key=lambda r: (r.t_end, r.step))
    keys = _pose_keys(kinematics, records)
    tol = 2.0 * math.sin(math.radians(tol_deg) / 2.0)        # chord of tol_deg on the unit sphere
    states: list[JointState] = []
    reps: list[np.ndarray | None] = []
    by_view: dict[int, list[int]] = {}
    for rec, key in zip(records, keys):
        v, l = rec.view_index, rec.light_index
        found = None
        for si in by_view.get(v, []):
            rk = reps[si]
            if (key is None) != (rk is None):
                continue
            if key is None or float(np.max(np.abs(key - rk))) <= tol:
                found = si
                break
        if found is None:
            found = len(states)
            states.append(JointState(found, v, axes=dict(rec.axes or {}) or None))
            reps.append(key)
            by_view.setdefault(v, []).append(found)
        states[found].images.append((v, l))
    return states
