"""Schedules from what the rig reaches: ``[lights] kind = "rig"``.

A rig whose light sources are fixed (an LED dome, fixed LED arcs, a lamp: no joint between the
world and the source) can light a view only from where its sources are. With a uniform light table
most (view, light) pairs of such a rig are unreachable (KULETH05's 13 x 13 lamps against 264
views: 8 % of a uniform product). ``kind = "rig"`` makes the lights of each view the rig's own
sources as the sample sees them at that view's pose: :func:`expand_rig_lights` poses the rig for
each view (the inverse kinematics of the view alone, the pose nearest home), turns every source
into the sample frame, keeps those above the horizon of the rig's ``max_light_theta_deg`` and at
least ``min_separation_deg`` from the camera, and writes the schedule as a light table and the
(view, light) pairs. Equal directions of different views share one entry of the table (to 1e-6
deg). The job loader expands it (:func:`btfrig.job.load_job`), so a scan's manifest holds the
expanded schedule and every later stage sees a plain pairs schedule.
"""

from __future__ import annotations

import numpy as np

from btfrig.core.directions import Direction


class RigScheduleError(ValueError):
    """A ``kind = "rig"`` light set this rig cannot give (moving sources, unreachable views)."""


def moving_sources(kin) -> list[str]:
    """The light leaves of ``kin``'s chain that a joint moves (kind "rig" needs none)."""
    ch = kin.chain
    return sorted({s.leaf for s in ch.sources if ch.path_joints(s.frame)})


def expand_rig_lights(schedule, kin):
    """``schedule`` (lights of kind "rig") with its lights written out for rig ``kin``.

    Parameters
    ----------
    schedule : acquisition.schedule.Schedule
        Its ``lights.kind`` is ``"rig"``; the views any direction set.
    kin : rig.kinematics.Kinematics

    Returns
    -------
    Schedule
        The same schedule with ``lights`` a list and ``pairs`` the reachable (view, light) pairs.

    Raises
    ------
    RigScheduleError
        The rig's sources move (no fixed set to take), a view the rig cannot reach, or a view
        with no source the camera does not occlude.
    """
    from btfrig.acquisition.schedule import Schedule
    from btfrig.core.config import validate_config
    from btfrig.rig.chain import angle_deg, sph
    from btfrig.rig.ik import solve_candidates
    from btfrig.rig.kinematics import Kinematics

    moving = moving_sources(kin)
    if moving:
        raise RigScheduleError(f"lights kind 'rig' takes the rig's fixed light sources; on rig {kin.chain.name!r} "
                               f"a joint moves {', '.join(moving)}: give the lights as a direction set")
    views = schedule.views.resolve()
    V = np.array([[d.theta_deg, d.phi_deg] for d in views], float)
    lim = kin.chain.limits
    # the view's poses, whatever the light: the light request is the view itself, any source is
    # accepted and none occludes (the limits relaxed on a copy, validation bypassed on purpose)
    loose = lim.model_copy(update={"light_tolerance_deg": 180.0, "min_separation_deg": 0.0,
                                   "max_light_theta_deg": 180.0})
    probe = Kinematics(kin.spec.model_copy(update={"limits": loose}), kin.geometry)
    C = solve_candidates(probe, V, V, probe.motion)
    first = np.full(len(views), -1)
    if len(C.step):
        # per view the candidate nearest home (each joint's distance at its speed)
        m = kin.motion
        q = np.where(np.isnan(C.joints), m.home[None, :], C.joints)
        cost = np.sum(np.abs(q - m.home[None, :]) / m.v[None, :], axis=1)
        order = np.lexsort((cost, C.step))
        steps = C.step[order]
        keep = np.r_[True, steps[1:] != steps[:-1]]
        first[steps[keep]] = order[keep]
    missing = np.flatnonzero(first < 0)
    if len(missing):
        bad = ", ".join(f"({views[i].theta_deg:g}, {views[i].phi_deg:g})" for i in missing[:5])
        raise RigScheduleError(f"lights kind 'rig': {len(missing)} of the {len(views)} views are not reachable on "
                               f"rig {kin.chain.name!r} (the first: {bad}); remove them from the views")
    Q = np.where(np.isnan(C.joints[first]), kin.motion.home[None, :], C.joints[first])
    _, L = kin.chain.all_directions(Q)                     # (views, sources, 3), the sample frame
    vs = sph(V[:, 0], V[:, 1])
    theta_l = np.degrees(np.arccos(np.clip(L[..., 2], -1.0, 1.0)))
    sep = angle_deg(np.broadcast_to(vs[:, None, :], L.shape), L)
    ok = (theta_l <= lim.max_light_theta_deg + 1e-9) & (sep >= lim.min_separation_deg)
    table: dict[tuple[float, float], int] = {}
    lights: list[list[float]] = []
    pairs: list[list[int]] = []
    for v, s in zip(*np.nonzero(ok)):
        d = Direction.from_unit(L[v, s])
        t = min(round(d.theta_deg, 6), 90.0)
        key = (t, 0.0 if t == 0.0 else round(d.phi_deg, 6) % 360.0)
        if key not in table:
            table[key] = len(lights)
            lights.append([key[0], key[1]])
        pairs.append([int(v), table[key]])
    empty = sorted(set(range(len(views))) - {p[0] for p in pairs})
    if empty:
        raise RigScheduleError(f"lights kind 'rig': view ({views[empty[0]].theta_deg:g}, {views[empty[0]].phi_deg:g}) "
                               f"has no light source above {lim.max_light_theta_deg:g} deg outside the camera's "
                               f"{lim.min_separation_deg:g} deg (and {len(empty) - 1} more views)")
    pairs = sorted(set(map(tuple, pairs)))
    doc = schedule.model_dump(mode="json", exclude_none=True)
    doc["lights"] = {"kind": "list", "directions": lights}
    doc["pairs"] = [list(p) for p in pairs]
    return validate_config(doc, Schedule, f"schedule {schedule.name!r} with the lights of rig {kin.chain.name!r}")


def resolve_scale(schedule, rig):
    """``schedule`` with its ``[scale]`` checked against the rig config ``rig`` and its settings
    resolved (the joint's own ``settings`` when the schedule gives none); the schedule unchanged
    without a ``[scale]``.

    The joint must be in the rig's chain and marked ``schedule_axis`` there (the inverse kinematics
    then leaves it to the schedule instead of choosing it), and every setting must lie within its
    range and, for a joint with discrete ``settings``, be one of them (to its ``tolerance``).

    Raises
    ------
    RigScheduleError
        Naming the joint, the setting and the rig.
    """
    sc = schedule.scale
    if sc is None:
        return schedule
    chain = rig.chain
    where = f"scale.joint {sc.joint!r}"
    if chain.camera_arrays:
        raise RigScheduleError(f"{where}: rig {rig.name!r} is a camera array (a dome: no joints the schedule could set)")
    joints = {j.name: j for j in chain.joints}
    by_axis = {j.schedule_axis: j for j in chain.joints if j.schedule_axis is not None}
    j = joints.get(sc.joint) or by_axis.get(sc.joint)
    if j is None:
        names = ", ".join(sorted(joints)) or "none"
        axes = ", ".join(sorted(by_axis)) or "none"
        raise RigScheduleError(f"{where}: rig {rig.name!r} has no such joint (its joints: {names}; its schedule "
                               f"axes: {axes})")
    if j.schedule_axis is None:
        raise RigScheduleError(f"{where}: joint {j.name!r} of rig {rig.name!r} is not a schedule axis (the inverse "
                               "kinematics chooses it); mark it `schedule_axis = \"scale\"` in the rig's [[joints]]")
    values = list(sc.settings) if sc.settings is not None else list(j.settings or [])
    if not values:
        raise RigScheduleError(f"{where}: joint {j.name!r} of rig {rig.name!r} has no settings of its own; give "
                               "scale.settings = [...]")
    lo, hi = j.range
    bad = [v for v in values if not lo - 1e-9 <= v <= hi + 1e-9]
    if bad:
        raise RigScheduleError(f"scale.settings {bad} {j.unit}: outside joint {j.name!r}'s range [{lo:g}, {hi:g}] "
                               f"{j.unit} (rig {rig.name!r})")
    if j.settings is not None:
        tol = j.tolerance if j.tolerance is not None else 1e-6
        off = [v for v in values if min(abs(v - s) for s in j.settings) > tol]
        if off:
            raise RigScheduleError(f"scale.settings {off} {j.unit}: not settings of joint {j.name!r} (rig "
                                   f"{rig.name!r} has {list(j.settings)} {j.unit})")
    if len(set(values)) != len(values):
        raise RigScheduleError(f"scale.settings lists a setting twice: {values}")
    from btfrig.core.limits import MAX_STEPS

    n = len(schedule._base_steps()) * len(values)
    if n > MAX_STEPS:
        raise RigScheduleError(f"scale.settings: {len(values)} scales make {n} steps; at most {MAX_STEPS} per scan")
    scale = sc.model_copy(update={"joint": j.name, "settings": [float(v) for v in values]})
    return schedule.model_copy(update={"scale": scale})
