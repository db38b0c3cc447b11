"""Calibration captures: which poses the rig takes a target at (a plan, data), and how a frame of
a target is exposed (metered on its bright level or on a highlight's peak). The captures run on
the capture engine (:mod:`btfrig.acquisition.shots`: a calibration plan's steps, journaled, resumed
like a scan), on any :class:`~btfrig.rig.base.RigBackend` (the device rig, real or emulated).

The camera is calibrated from what the rig can do: for each requested view direction (rings of
elevation x azimuth in the sample frame), the rig's own inverse kinematics chooses the joints --
camera rail position x turntable angle on the default rig; on a rig with a tilting sample stage
(Bonn03 yaw / tilt / spin, Yale03 pan / tilt) the same view directions come out as board tilts.
Each pose also names a light the rig can reach from there (the first of a few candidates that the
kinematics accept), so the board is lit from above and the camera does not shadow it. On a chain
whose view directions reach fewer poses than asked for (CUReT99's camera at seven hand-set
angles), :func:`top_up_poses` adds poses drawn in joint space, the farthest from those taken.

Each image is exposed by metering: the frame's bright level (the 99th percentile of the
normalised raw values) is brought to ``target_level`` of full scale in at most ``max_tries``
frames; only the last frame is kept. A pose the rig cannot reach is left out of the plan with its
reason (the plan's ``skipped``), never silently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from btfrig.core.directions import Direction
from btfrig.rig.camera import normalized_mosaic
from btfrig.rig.errors import UnreachableError
from btfrig.rig.kinematics import Led


@dataclass
class CalibrationPose:
    """One pose of a calibration plan: the joints, the light to switch on, the nominal directions."""

    index: int
    joints: dict[str, float]
    view: tuple[float, float]
    light: tuple[float, float]

    def as_dict(self) -> dict:
        return {"index": self.index, "joints": self.joints, "view": list(self.view), "light": list(self.light)}


@dataclass
class CalibrationPlan:
    poses: list[CalibrationPose]
    skipped: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"poses": [p.as_dict() for p in self.poses], "skipped": self.skipped}


def view_rings(elevations_deg=(0.0, 20.0, 35.0, 50.0), n_azimuth: int = 8, n_pole: int = 2,
               max_elevation_deg: float = 90.0) -> list[Direction]:
    """View directions: ``n_pole`` turntable angles at the pole, ``n_azimuth`` azimuths on every
    other ring (each ring offset by half a step from the previous, so the board turns between them)."""
    out = []
    k = 0
    for e in elevations_deg:
        if e > max_elevation_deg:
            continue
        if e < 1e-9:
            out += [Direction(0.0, 360.0 * i / max(n_pole, 1)) for i in range(n_pole)]
        else:
            off = 0.5 * 360.0 / n_azimuth * (k % 2)
            out += [Direction(float(e), (off + 360.0 * i / n_azimuth) % 360.0) for i in range(n_azimuth)]
            k += 1
    return out


def _light_candidates(view: Direction) -> list[Direction]:
    phi = view.phi_deg
    return [Direction(10.0, (phi + 180.0) % 360.0), Direction(30.0, (phi + 180.0) % 360.0),
            Direction(30.0, (phi + 90.0) % 360.0), Direction(45.0, (phi + 180.0) % 360.0),
            Direction(60.0, (phi + 180.0) % 360.0), Direction(20.0, (phi + 90.0) % 360.0)]


def plan_poses(kinematics, views: list[Direction], lights: Callable[[Direction], list[Direction]] | None = None,
               vary: bool = False) -> CalibrationPlan:
    """A pose per view direction the rig can reach (the calibration board photographed there).

    Parameters
    ----------
    kinematics : Kinematics
        The rig's kinematics (its inverse gives each pose's joints).
    views : list of Direction
        The view directions wanted (e.g. :func:`view_rings`).
    lights : callable, optional
        ``lights(view)``: the light directions to try for a view, the first reachable one taken
        (default: a few around the view).
    vary : bool
        Of the lights' poses for a view, take the one whose joints are farthest from the poses
        taken so far (each joint's difference over its range, the smallest over the poses), not
        the first: a chain whose joints the first poses leave still (a Bonn03 tilt and yaw) then
        moves every joint, so that the geometry calibration from these poses can separate each
        joint's zero and axis (:mod:`btfrig.calibration.chain_geometry`).

    Returns
    -------
    CalibrationPlan
        The reachable poses in order (each from the last, for short moves) and the ``skipped``
        views with the kinematics' reasons.
    """
    lights = lights or _light_candidates
    poses, skipped = [], []
    current = None
    span = {j.name: max(j.max - j.min, 1e-9) for j in kinematics.nominal.joints}

    def distance(joints: dict[str, float]) -> float:
        if not poses:
            return 0.0
        return min(sum(abs(joints[n] - p.joints.get(n, joints[n])) / span.get(n, 1.0) for n in joints) for p in poses)

    for v in views:
        reasons, found = [], []
        for light in lights(v):
            try:
                pose = kinematics.inverse(v, light, current)
            except UnreachableError as exc:
                reasons.append(str(exc))
                continue
            found.append(pose)
            if not vary:
                break
        if not found:
            skipped.append({"view": [v.theta_deg, v.phi_deg], "reasons": reasons[:2]})
            continue
        pose = max(found, key=lambda p: distance(p.joints)) if vary else found[0]
        current = pose.joints
        # at the pole the view azimuth is the turntable's to choose: keep the requested one
        poses.append(CalibrationPose(len(poses), dict(pose.joints), (v.theta_deg, v.phi_deg),
                                     (pose.light.theta_deg, pose.light.phi_deg)))
    return CalibrationPlan(poses, skipped)


def top_up_poses(kinematics, plan: CalibrationPlan, n: int, seed: int = 0, candidates: int = 4000,
                 view_max_deg: float = 60.0, light_max_deg: float = 70.0) -> CalibrationPlan:
    """``plan`` with poses added in joint space until it has ``n``: for a chain whose view
    directions reach few poses (a camera at a few hand-set angles to a fixed lamp, CUReT99: 10 of
    26 views), board poses are wanted that move every joint, wherever the views fall, so that the
    geometry calibration can tell each joint's zero and axis apart (a tilt's zero from a camera's
    when the yaw between them turns).

    ``candidates`` joint rows are drawn in the joints' ranges (a manual joint at its ``settings``,
    or at the values ``plan`` already sets it to: every new value would be one more prompt); a
    row is kept when the camera sees the board well enough to find its corners (view elevation
    at most ``view_max_deg`` and within the rig's limit), one of
    its lights lights it (elevation at most ``light_max_deg`` and the rig's ``min_separation_deg``
    from the view: the camera does not shadow it); then the kept row farthest from every pose
    so far (each joint's difference over its range, summed) is added, ``n - len(plan.poses)``
    times. The poses are ordered by the manual joints' values (each hand setting asked once),
    stably, and numbered again. Deterministic for ``seed``."""
    poses = list(plan.poses)
    if len(poses) >= n:
        return plan
    ch = kinematics.nominal
    S = len(ch.sources)
    if S == 0:
        return plan
    lim = ch.limits
    names = [j.name for j in ch.joints]
    rng = np.random.default_rng(seed)
    cols, span = [], []
    for j in ch.joints:
        lo, hi = max(j.min, -360.0), min(j.max, 360.0)
        span.append(max(hi - lo, 1e-9))
        if j.manual:
            vals = list(j.settings or ()) or sorted({p.joints[j.name] for p in poses if j.name in p.joints}) or [j.home]
            cols.append(rng.choice(np.asarray(vals, float), candidates))
        else:
            cols.append(rng.uniform(lo, hi, candidates))
    Q = np.stack(cols, axis=1)
    span = np.asarray(span)
    Qs = np.repeat(Q, S, axis=0)
    v, l_, _, _ = ch.directions(Qs, np.zeros(len(Qs), int), np.tile(np.arange(S), len(Q)))
    vt = np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0)))
    lt = np.degrees(np.arccos(np.clip(l_[:, 2], -1.0, 1.0)))
    sep = np.degrees(np.arccos(np.clip(np.sum(v * l_, axis=1), -1.0, 1.0)))
    ok = (vt <= min(view_max_deg, lim.max_view_theta_deg)) & (lt <= min(light_max_deg, lim.max_light_theta_deg)) & \
         (sep >= lim.min_separation_deg)
    ok = ok.reshape(len(Q), S)
    # the highest light that lights the board, per row
    lt = np.where(ok, lt.reshape(len(Q), S), np.inf)
    best = np.argmin(lt, axis=1)
    keep = np.isfinite(lt[np.arange(len(Q)), best])
    Q, best = Q[keep], best[keep]
    if len(Q) == 0:
        return plan

    def row(p):
        return np.array([p.joints.get(nm, np.nan) for nm in names], float)

    taken = np.array([row(p) for p in poses]) if poses else np.zeros((0, len(names)))
    d = (np.min(np.nansum(np.abs(Q[:, None, :] - taken[None]) / span, axis=2), axis=1)
         if len(taken) else np.full(len(Q), np.inf))
    added = []
    for _ in range(n - len(poses)):
        i = int(np.argmax(d))
        if d[i] <= 1e-9:
            break
        q = Q[i]
        joints = {nm: float(x) for nm, x in zip(names, q)}
        vdir, ldir = kinematics.forward(joints, Led(*ch.sources[int(best[i])].address), 0)
        added.append(CalibrationPose(0, joints, (vdir.theta_deg, vdir.phi_deg), (ldir.theta_deg, ldir.phi_deg)))
        d = np.minimum(d, np.sum(np.abs(Q - q) / span, axis=1))
    manual = [j.name for j in ch.joints if j.manual]
    out = poses + added
    if manual:
        out = sorted(out, key=lambda p: tuple(round(p.joints.get(m, 0.0), 6) for m in manual))
    return CalibrationPlan([CalibrationPose(k, p.joints, p.view, p.light) for k, p in enumerate(out)], plan.skipped)


def pose_lighting(kinematics, led, candidates) -> tuple[object | None, list[str]]:
    """The first pose of ``candidates`` ((view, light) Directions) the rig reaches with ``led``
    lit (None if none), and why the others failed."""
    reasons = []
    for view, light in candidates:
        try:
            pose = kinematics.inverse(view, light)
        except UnreachableError as exc:
            reasons.append(str(exc))
            continue
        if pose.led == led:
            return pose, reasons
        reasons.append(f"LED {pose.led.arc}/{pose.led.index} is nearer")
    return None, reasons


@dataclass
class CapturedImage:
    pose: CalibrationPose
    path: Path
    exposure_s: float
    image: np.ndarray          # (H, W) float32 linear grey, normalised to full scale (targets.board_image)
    bright_level: float        # 99th percentile of the normalised raw values
    saturated_fraction: float
    joints_measured: dict[str, float] | None = None   # what the rig reported after the move


def metered_capture(rig, path: Path, exposure_s: float, target_level: float = 0.6, max_tries: int = 4,
                    min_s: float = 1e-4, max_s: float = 30.0):
    """Expose so the frame's 99th percentile sits near ``target_level`` of full scale: (frame,
    exposure, bright level, saturated fraction) of the last frame taken."""
    t = float(exposure_s)
    for _ in range(max(1, max_tries)):
        frame = rig.capture(t, path)
        v = normalized_mosaic(frame)
        level = float(np.percentile(v, 99))
        sat = float(np.mean(v >= 0.999))
        if 0.35 * target_level <= level <= min(0.95, 1.5 * target_level) and sat < 1e-3:
            break
        new = t / 4.0 if level >= 0.95 else t * target_level / max(level, 1e-4)
        new = min(max(new, min_s), max_s)
        if math.isclose(new, t):
            break
        t = new
    return frame, t, level, sat


def peak_metered_capture(rig, path: Path, exposure_s: float, level: float = 0.7, max_tries: int = 4,
                         min_s: float = 1e-5):
    """Expose so the frame's brightest raw value sits near ``level`` of full scale (a specular
    highlight): (frame, exposure) of the last frame taken."""
    t = float(exposure_s)
    for _ in range(max_tries):
        frame = rig.capture(t, path)
        peak = float(np.max(normalized_mosaic(frame)))
        if 0.4 * level <= peak <= min(0.95, 1.25 * level):
            break
        new = max(t / 8.0 if peak >= 0.999 else t * level / max(peak, 1e-4), min_s)
        if np.isclose(new, t):
            break
        t = new
    return frame, t


def ball_highlight_ratio(ball, directions, white_albedo: float = 0.95) -> float:
    """A mirror ball's highlight peak over the white reference's level under the same LED (a
    highlight exposure's first guess): the lobe's peak ``k_s (n + 2) / 2`` at the incidence on the
    bisecting normal, over the white tile's albedo at the incidence on the sample plane.
    ``directions``: (view, light) :class:`~btfrig.core.directions.Direction`."""
    view, light = (d.unit() for d in directions)
    cos_half = np.sqrt(max((1.0 + float(view @ light)) / 2.0, 1e-6))
    return ball.specular * (ball.exponent + 2.0) / 2.0 * cos_half / (white_albedo * max(float(light[2]), 0.05))
