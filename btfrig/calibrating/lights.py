"""The LEDs' directions on the rig, from the specular highlight of a glossy tile (black glass) in the
sample's place, and of a mirror ball for the LEDs the tile cannot give (:mod:`btfrig.calibration.lightdirs`
has the estimators), and the scans' per-image light directions from them.

Capture (through the drivers and device emulators, like a scan): for each LED the rig moves the
camera to the view that mirrors the LED's kinematic direction in the tile (the highlight then
sits near the tile's centre), lights that LED alone and takes two frames: the fiducial board
exposed like the white reference under the same LED (the pose of the sample plane; the highlight
is clipped there), and the highlight metered on its peak (the board is dark there). An LED whose
mirror view the rig cannot take, or that lights the sample near grazing, is listed with the
reason; so is one whose highlight falls off the tile. Those LEDs are then taken on the mirror ball
(:func:`capture_ball`, :func:`solve_ball`): the ball placed by hand, its centre measured from LEDs
the tile gave, the LED's direction from its highlight on the ball. An LED neither gives keeps its
kinematic direction, with the reasons.

Solve: the board image gives the sample-plane pose (and the camera centre);
the highlight image, divided by the flat field and rectified onto the tile, gives the LED's
direction in the sample frame (near LEDs at the distance the white reference's falloff gave);
through the measured joints it becomes the LED's mounting offset in the rig frame (elevation,
azimuth), which ``lights.json`` keeps with its uncertainty (the pose's corners' noise and the
camera model's, :func:`btfrig.calibration.lightdirs.tile_stdev_deg`). A scan rectified with the
calibration then takes every image's light direction from its measured joints and its LED's
offset (:meth:`btfrig.calibrating.source.CalibrationSource.for_images`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from btfrig.calibration.lightdirs import (
    LightDirectionError,
    LightDirections,
    check_incidence,
)
from btfrig.core.directions import Direction
from btfrig.formats.calib import PARTS, read_part, write_lights

#: Texels per side the tile is rectified to for the highlight fit (0.17 mm on the demo's 40 mm
#: sample: about one camera pixel).
HIGHLIGHT_TEXELS = 240
#: The highlight's peak is exposed to this fraction of full scale.
HIGHLIGHT_LEVEL = 0.7
#: The tile's brightness ratio highlight / white reference (black glass: 4 % x (n + 2) / 2 over
#: an albedo of 0.95): the first highlight exposure's guess.
HIGHLIGHT_RATIO = 400.0


def highlight_poses(kin, leds=None, max_incidence_deg: float = 80.0):
    """Per LED the joints of the view mirroring its kinematic direction (or, for an LED too near
    the view pole for the camera to stand opposite, the nearest view the rig allows): returns
    ([(led, joints, light Direction)], [(led, reason)])."""
    from btfrig.calibration.capture import pose_lighting

    out, skipped = [], []
    home = kin.home_joints()
    sep = float(kin.k.min_separation_deg)
    for led in leds or kin.leds():
        light = kin.forward(home, led)[1]
        try:
            check_incidence(light.unit(), (led.arc, led.index), max_incidence_deg)
        except LightDirectionError as exc:
            skipped.append((led, str(exc)))
            continue
        e = light.theta_deg
        view_theta = e if 2 * e >= sep + 0.5 else sep + 0.5 - e
        pose, reasons = pose_lighting(kin, led, [(Direction(view_theta, phi), Direction(e, (phi + 180.0) % 360.0))
                                                 for phi in (0.0, 90.0, 180.0, 270.0)])
        if pose is not None:
            out.append((led, pose.joints, pose.light))
        else:
            skipped.append((led, f"LED {led.arc}/{led.index}: the rig cannot take its mirror view ("
                                 f"{reasons[0] if reasons else '-'})"))
    return out, skipped


def highlight_steps(kin, exposures: dict | None = None) -> tuple[list, list, list]:
    """The capture plan of the glossy tile (module docstring): per LED the rig can mirror, its
    mirror view's joints, the board frame (exposed as the white reference was under that LED, from
    ``exposures``; else metered, from the previous board's exposure) and the highlight frame
    metered on its peak from the board's exposure over :data:`HIGHLIGHT_RATIO`. Returns (steps,
    the poses [(led, joints, light)], the LEDs left out with their reasons)."""
    from btfrig.acquisition.shots import Frame, shots_step

    poses, skipped = highlight_poses(kin)
    exposures = exposures or {}
    steps, boards = [], []
    for led, joints, light in poses:
        key = (led.arc, led.index)
        name = f"{led.arc}-{led.index:02d}"
        lit = {"light": (light.theta_deg, light.phi_deg), "led": key, "at": "its mirror view"}
        board = f"lights/board-{name}.dng"
        if key in exposures:
            fb = Frame(board, "board", start_s=float(exposures[key]), **lit)
        else:
            fb = Frame(board, "board", start_s=0.04, after=tuple(reversed(boards)), meter="level", max_tries=2, **lit)
        fh = Frame(f"lights/highlight-{name}.dng", "highlight", after=(board,), divide=HIGHLIGHT_RATIO, meter="peak",
                   **lit)
        steps.append(shots_step(f"lights/highlight-{name}", joints, [fb, fh]))
        boards.append(board)
    return steps, poses, skipped


def capture_highlights(job, out: Path, exposures: dict | None = None, progress: bool = True) -> dict:
    """The glossy tile under every LED the rig can mirror (:func:`highlight_steps`, on the capture
    engine: a capture killed part-way resumes); ``exposures``: the white reference's exposure per
    (arc, index), the board frames' start. Returns the frames in memory (the raw files stay under
    ``out/raw/lights/``)."""
    from btfrig.calibrating.captures import frame_of, open_capture, run_shots, target_prompt
    from btfrig.core.targets import GlossyTarget
    from btfrig.rig.camera import demosaic_linear, saturated_mask
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = Kinematics(job.rig)
    target = GlossyTarget()
    steps, poses, skipped = highlight_steps(kin, exposures)
    res: dict = {"target": target, "shots": [], "skipped": [[[led.arc, led.index], why] for led, why in skipped]}
    scene = job.scene.for_target(target) if job.scene is not None else None      # None: a real camera
    capture = open_capture(out, job)
    shots, recs = run_shots(job, capture, scene, steps, "glossy tile", progress, prompts=(target_prompt("glossy"),))
    for (led, _, _), step in zip(poses, steps):
        rec = recs[step.keys[0]]
        if rec.skipped:
            res["skipped"].append([[led.arc, led.index], rec.skipped[0].reason])
            continue
        fb, tb = frame_of(shots, rec, "board")
        fh, th = frame_of(shots, rec, "highlight")
        res["shots"].append({"led": led, "joints": dict(rec.axes), "board": demosaic_linear(fb) / tb,
                             "board_valid": ~saturated_mask(fb), "highlight": demosaic_linear(fh) / th,
                             "saturated": saturated_mask(fh), "exposures_s": [tb, th]})
    return res


def solve_highlights(job, captures: dict, camera, radiometry, out: Path, kinematics=None) -> dict:
    """Every captured LED's direction (sample frame) and mounting offset (rig frame) from
    :func:`capture_highlights`' frames, added to ``out/lights.json`` under ``directions``.
    ``radiometry``: the calibration's :class:`~btfrig.calibration.radiometry.Radiometry` (flat
    field, LED distances) or None. Returns the part's summary."""
    import cv2

    from btfrig.calibration.lightdirs import fit_highlight, mounting_offset, tile_stdev_deg
    from btfrig.calibration.pose import PoseError
    from btfrig.formats.btfzarr import texel_grid
    from btfrig.rectify.fiducials import detect_board
    from btfrig.rectify.pose import board_points, fit_pose
    from btfrig.rectify.warp import apply_map, texel_map
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = kinematics or Kinematics(job.rig)
    board = job.scene.board if job.scene is not None else job.board
    sample = tuple(job.scene.sample.size_mm) if job.scene is not None else tuple(job.sample_size_mm)
    grid, _ = texel_grid(sample, HIGHLIGHT_TEXELS, 1)
    pts = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
    coarse = grid[::15, ::15].reshape(-1, 2)           # where the pose's mapping uncertainty is judged
    flat = (lambda img: radiometry.correct_image(img)) if radiometry is not None else (lambda img: img)
    target = captures["target"]
    leds, refused = [], [{"led": k, "reason": why} for k, why in captures.get("skipped", [])]
    for shot in captures["shots"]:
        led = shot["led"]
        key = (led.arc, led.index)
        try:
            det = detect_board(flat(shot["board"]), board, camera, shot["board_valid"])
            pose = fit_pose(camera, {(0, 0): det}, coarse)
        except PoseError as exc:
            refused.append({"led": list(key), "reason": f"LED {key[0]}/{key[1]}: no pose of the fiducial board "
                                                        f"in its highlight view ({exc})"})
            continue
        rt = pose.fit.rt
        R = cv2.Rodrigues(np.asarray(rt[:3], float))[0]
        C = -R.T @ np.asarray(rt[3:], float)
        hl = flat(shot["highlight"])
        tmap = texel_map(camera, rt, sample, HIGHLIGHT_TEXELS)
        rect, ok = apply_map(tmap, hl, ~shot["saturated"])
        sat_rect, _ = apply_map(tmap, np.repeat(shot["saturated"][..., None].astype(np.float32), 3, axis=2))
        lr = radiometry.leds.get(key) if radiometry is not None else None
        nominal = kin.forward(shot["joints"], led)[1].unit()
        try:
            fit = fit_highlight(rect, ok, pts, C, nominal, key,
                                distance_mm=lr.distance_mm if lr is not None else float("inf"),
                                distance_stdev_mm=lr.distance_stdev_mm if lr is not None else float("nan"),
                                cone_m=lr.cone_m if lr is not None and np.isfinite(lr.cone_m) else 0.0,
                                exponent_hint=target.exponent,
                                saturated=sat_rect[..., 0] > 0)
        except LightDirectionError as exc:
            refused.append({"led": list(key), "reason": str(exc)})
            continue
        # the pose's part: its corners' noise and the camera model's, each through the tile's
        # mapping and the camera centre together (calibration/lightdirs.py tile_stdev_deg)
        dropped = {tag for _, tag, _ in pose.rejected}
        used = [t for t in det.used if t.tag_id not in dropped]
        try:
            fit.pose_stdev_deg, camera_sd = tile_stdev_deg(
                fit, camera, rt, board_points(np.concatenate([t.board_mm for t in used])),
                np.concatenate([t.corners_px for t in used]), pose.fit.cov_rt)
        except (LightDirectionError, PoseError) as exc:
            refused.append({"led": list(key), "reason": str(exc)})
            continue
        fit.stdev_deg = float(np.sqrt(fit.fit_stdev_deg ** 2 + fit.distance_stdev_deg ** 2 + fit.pose_stdev_deg ** 2
                                      + camera_sd ** 2))
        de, da = mounting_offset(kin, shot["joints"], led, fit.direction)
        d = fit.as_dict()
        d.update({"camera_stdev_deg": camera_sd, "elevation_offset_deg": de, "azimuth_offset_deg": da,
                  "joints": shot["joints"],
                  "exposures_s": shot["exposures_s"], "camera_centre_mm": C.tolist(),
                  "distance_mm": None if lr is None or not np.isfinite(lr.distance_mm) else lr.distance_mm})
        if lr is None:
            d["notes"].append("no white-reference falloff for this LED: taken as a distant light")
        leds.append(d)
    section = {"target": target.model_dump(mode="json"), "leds": leds, "refused": refused,
               "model": "light(joints) = R_sample(joints)^T sph(elevation + elevation_offset, azimuth + "
                        "azimuth_offset), (elevation, azimuth) the rig kinematics' (rig/kinematics.py "
                        "light_rig); offsets from the glossy tile's highlights (calibration/lightdirs.py); "
                        "stdev_deg (per axis of the direction's tangent plane): the fit, the LED distance, the "
                        "fiducial pose's corners' noise (pose_stdev_deg) and the camera model's uncertainty with the "
                        "pose refitted through it (camera_stdev_deg), each through the tile's mapping and the camera "
                        "centre together"}
    write_lights(out, directions=section)        # the LEDs' intensities stay as they are
    sds = [e["stdev_deg"] for e in leds]
    return {"directions": len(leds), "directions_refused": len(refused),
            "direction_stdev_deg_max": max(sds) if sds else None}


# ------------------------------------------------------------------ the mirror ball

#: The camera's elevation for the mirror ball; the LEDs' arc stands across the camera's plane, so
#: no LED is within the camera head's shadow and every highlight lies within 45 degrees of the
#: ball's point facing the camera.
BALL_VIEW_DEG = 40.0
#: LEDs measured on the glossy tile that place the ball (its centre), spread over the arc.
BALL_REFERENCE_ELEVATIONS_DEG = (15.0, 37.5, 60.0)


def ball_plan(kin, needed, known) -> tuple[list[dict], list[tuple[object, str]]]:
    """Mirror-ball captures for the LEDs ``needed`` (those the tile could not give), per arc one
    pose: the camera at :data:`BALL_VIEW_DEG`, the arc 90 degrees round from it, and the LEDs
    of that arc in ``known`` (directions from the tile) nearest
    :data:`BALL_REFERENCE_ELEVATIONS_DEG` as references. Returns ([{joints, references,
    leds, board_led}], [(led, reason)])."""
    from btfrig.calibration.capture import pose_lighting

    plans, skipped = [], []
    home = kin.home_joints()
    for arc in sorted({led.arc for led in needed}):
        mine = [led for led in needed if led.arc == arc]
        on_arc = [led for led in kin.leds() if led.arc == arc]
        anchor = max(on_arc, key=lambda led: kin.forward(home, led)[1].theta_deg)
        e = kin.forward(home, anchor)[1].theta_deg
        pose, reasons = pose_lighting(kin, anchor, [(Direction(BALL_VIEW_DEG, phi), Direction(e, (phi + 90.0) % 360.0))
                                                    for phi in (0.0, 90.0, 180.0, 270.0)])
        refs = []
        cands = [led for led in on_arc if (led.arc, led.index) in known and led not in mine]
        for target in BALL_REFERENCE_ELEVATIONS_DEG:
            if cands:
                best = min(cands, key=lambda led: abs(kin.forward(home, led)[1].theta_deg - target))
                refs.append(best)
                cands.remove(best)
        if pose is None:
            skipped += [(led, f"LED {led.arc}/{led.index}: the rig cannot take the mirror ball's view "
                              f"({reasons[0] if reasons else '-'})") for led in mine]
        elif not refs:
            skipped += [(led, f"LED {led.arc}/{led.index}: no LED of its arc has a direction from the glossy "
                              "tile, so nothing places the mirror ball") for led in mine]
        else:
            plans.append({"joints": pose.joints, "references": refs, "leds": mine,
                          "board_led": refs[len(refs) // 2]})
    return plans, skipped


def ball_steps(kin, plans: list[dict], exposures: dict | None = None) -> list:
    """The capture plan of the mirror ball (:func:`ball_plan`'s poses): per pose its joints, the
    board frame under the pose's board LED (exposed as the white reference was under it), then
    one highlight frame per reference and measured LED, each metered on its peak from the white
    reference's exposure over the ball's highlight ratio at the measured pose."""
    from btfrig.acquisition.shots import Frame, shots_step

    exposures = exposures or {}
    steps = []
    for k, plan in enumerate(plans):
        bl = (plan["board_led"].arc, plan["board_led"].index)
        frames = [Frame(f"lights/ball{k}-board.dng", "board", led=bl, at="the mirror ball's view",
                        start_s=float(exposures.get(bl, 0.04)))]
        for led in plan["references"] + plan["leds"]:
            key = (led.arc, led.index)
            frames.append(Frame(f"lights/ball{k}-{led.arc}-{led.index:02d}.dng",
                                "reference" if led in plan["references"] else "measure", led=key,
                                at="the mirror ball's view", start_s=float(exposures.get(key, 0.04)), ball=True,
                                meter="peak"))
        steps.append(shots_step(f"lights/ball-{k}", plan["joints"], frames))
    return steps


def capture_ball(job, out: Path, needed, known, exposures: dict | None = None, progress: bool = True) -> dict:
    """The mirror ball (:class:`~btfrig.core.targets.MirrorBallTarget`) in the sample's place under
    the LEDs ``needed`` and the reference LEDs (:func:`ball_plan`, :func:`ball_steps`, on the
    capture engine: a capture killed part-way resumes): per pose one board frame (under a
    reference LED, exposed like the white reference) and one highlight frame per LED, metered on
    its peak. Frames in memory; raw files under ``out/raw/lights/``. A pose whose board LED the
    rig cannot light there has no board frame (its LEDs are refused when solved)."""
    from btfrig.calibrating.captures import frame_of, open_capture, run_shots, target_prompt
    from btfrig.core.targets import MirrorBallTarget
    from btfrig.rig.camera import demosaic_linear, saturated_mask
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = Kinematics(job.rig)
    target = MirrorBallTarget()
    plans, skipped = ball_plan(kin, needed, known)
    res: dict = {"target": target, "poses": [], "skipped": [[[led.arc, led.index], why] for led, why in skipped]}
    if not plans:
        return res
    exposures = exposures or {}
    scene = job.scene.for_target(target) if job.scene is not None else None
    steps = ball_steps(kin, plans, exposures)
    capture = open_capture(out, job)
    shots, recs = run_shots(job, capture, scene, steps, "mirror ball", progress, ball=target,
                            prompts=(target_prompt("mirror-ball"),))
    for plan, step in zip(plans, steps):
        rec = recs[step.keys[0]]
        entry = {"joints": dict(rec.axes), "shots": []}
        leds = {(led.arc, led.index): led for led in plan["references"] + plan["leds"]}
        led_of = {fr.name: fr.led for fr in step.what.frames}        # the LED each frame is to be lit by
        for sk in rec.skipped:
            item = [list(led_of[sk.name]), sk.reason]
            if item not in res["skipped"]:
                res["skipped"].append(item)
        if "board" in rec.roles:
            fb, tb = frame_of(shots, rec, "board")
            entry.update(board=demosaic_linear(fb) / tb, board_valid=~saturated_mask(fb))
        for i, (f, role) in enumerate(zip(rec.files, rec.roles)):
            if role == "board":
                continue
            fh, th = frame_of(shots, rec, None, i)
            key = tuple(led_of[f.path])
            entry["shots"].append({"led": leds[key], "role": role, "highlight": demosaic_linear(fh) / th,
                                   "saturated": saturated_mask(fh), "exposures_s": [float(exposures.get(key, 0.04)), th]})
        res["poses"].append(entry)
    return res


def solve_ball(job, captures: dict, camera, radiometry, out: Path, kinematics=None) -> dict:
    """The directions of the LEDs captured on the mirror ball (:func:`capture_ball`): per pose the
    board's pose, the ball's centre from the reference LEDs (their directions from the tile at the
    pose's joints, :func:`~btfrig.calibration.lightdirs.locate_ball`), then each LED's direction
    (:func:`~btfrig.calibration.lightdirs.fit_ball_highlight`) and mounting offset, added to
    ``out/lights.json`` ``directions`` (the LED leaves ``refused``; the tile's reason stays in its
    notes). Returns the part's summary."""
    from btfrig.calibration.lightdirs import (
        ball_stdev_deg,
        fit_ball_highlight,
        locate_ball,
        mounting_offset,
    )
    from btfrig.calibration.pose import PoseError
    from btfrig.rectify.fiducials import detect_board
    from btfrig.rectify.pose import board_points, fit_pose
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = kinematics or Kinematics(job.rig)
    board = job.scene.board if job.scene is not None else job.board
    doc = read_part(out, "lights")
    if doc is None or not isinstance(doc.get("directions"), dict):
        from btfrig.formats.calib import CalibrationFolderError

        raise CalibrationFolderError(f"{out / PARTS['lights']}: no light directions to refine")
    table = light_directions_from_part(doc, str(out / PARTS["lights"]))
    section = doc["directions"]
    refused = {tuple(r["led"]): r["reason"] for r in section["refused"]}
    flat = (lambda img: radiometry.correct_image(img)) if radiometry is not None else (lambda img: img)
    target = captures["target"]
    new_refusals = {tuple(k): why for k, why in captures.get("skipped", [])}
    found, centres = [], []
    coarse = np.array([[0.0, 0.0]])
    for entry in captures["poses"]:
        measure = [sh for sh in entry["shots"] if sh["role"] == "measure"]
        if "board" not in entry:
            for sh in measure:
                new_refusals[(sh["led"].arc, sh["led"].index)] = (
                    f"LED {sh['led'].arc}/{sh['led'].index}: no board frame at the mirror ball's view (its board "
                    "LED did not light there)")
            continue
        try:
            det = detect_board(flat(entry["board"]), board, camera, entry["board_valid"])
            pose = fit_pose(camera, {(0, 0): det}, coarse)
        except PoseError as exc:
            for sh in measure:
                new_refusals[(sh["led"].arc, sh["led"].index)] = (
                    f"LED {sh['led'].arc}/{sh['led'].index}: no pose of the fiducial board in the mirror ball's "
                    f"view ({exc})")
            continue
        rt, cov = pose.fit.rt, pose.fit.cov_rt           # the corners' noise; the camera's part below
        dropped = {tag for _, tag, _ in pose.rejected}
        used = [t for t in det.used if t.tag_id not in dropped]
        board_pts = board_points(np.concatenate([t.board_mm for t in used]))
        corners = np.concatenate([t.corners_px for t in used])
        joints = entry["joints"]

        def fit(shot, ball, **kw):
            led = shot["led"]
            lr = radiometry.leds.get((led.arc, led.index)) if radiometry is not None else None
            return fit_ball_highlight(
                flat(shot["highlight"]), ~shot["saturated"], camera, rt, ball, kin.forward(joints, led)[1].unit(),
                (led.arc, led.index), distance_mm=lr.distance_mm if lr is not None else float("inf"),
                distance_stdev_mm=lr.distance_stdev_mm if lr is not None else float("nan"),
                cone_m=lr.cone_m if lr is not None and np.isfinite(lr.cone_m) else 0.0,
                exponent_hint=target.exponent, saturated=shot["saturated"], **kw)

        refs = [(sh, table.direction(kin, joints, sh["led"]), table.stdev_deg.get((sh["led"].arc, sh["led"].index), 0.05))
                for sh in entry["shots"] if sh["role"] == "reference"]
        try:
            ball, ccov, chi, fits = locate_ball(fit, refs, target)
        except LightDirectionError as exc:
            for sh in measure:
                new_refusals[(sh["led"].arc, sh["led"].index)] = f"LED {sh['led'].arc}/{sh['led'].index}: {exc}"
            continue
        ccov = ccov * max(chi, 1.0) ** 2
        ref_fits = [(f, sd) for f, (_, _, sd) in zip(fits, refs)]
        centres.append({"centre_mm": list(ball.centre_mm), "stdev_mm": np.sqrt(np.diag(ccov)).tolist(),
                        "references": [[sh["led"].arc, sh["led"].index] for sh, _, _ in refs], "chi": chi})
        for sh in measure:
            led = sh["led"]
            key = (led.arc, led.index)
            try:
                f = fit(sh, ball)
                f.pose_stdev_deg, centre_sd, camera_sd = ball_stdev_deg(f, ref_fits, ball, rt, cov, ccov,
                                                                       camera=camera, board_points=board_pts,
                                                                       corners_px=corners)
            except (LightDirectionError, PoseError) as exc:
                new_refusals[key] = str(exc)
                continue
            f.stdev_deg = float(np.sqrt(f.fit_stdev_deg ** 2 + f.distance_stdev_deg ** 2 + f.pose_stdev_deg ** 2 +
                                        centre_sd ** 2 + camera_sd ** 2))
            f.notes.append(f"uncertainty: pose {f.pose_stdev_deg:.4f} deg (through the ball's centre), the centre's "
                           f"own {centre_sd:.4f} deg, the camera model's {camera_sd:.4f} deg")
            de, da = mounting_offset(kin, joints, led, f.direction)
            d = f.as_dict()
            if key in refused:
                d["notes"].append(f"glossy tile: {refused.pop(key)}")
            d.update({"target": "mirror ball", "camera_stdev_deg": camera_sd, "centre_stdev_deg": centre_sd,
                      "elevation_offset_deg": de, "azimuth_offset_deg": da,
                      "joints": joints, "exposures_s": sh["exposures_s"]})
            found.append(d)
    section["leds"] = [e for e in section["leds"] if tuple(e["led"]) not in {tuple(d["led"]) for d in found}] + found
    for key, why in new_refusals.items():
        prev = refused.get(key)
        refused[key] = why if prev is None else f"{prev}; mirror ball: {why}"
    section["refused"] = [{"led": list(k), "reason": why} for k, why in refused.items()]
    section["mirror_ball"] = {"target": target.model_dump(mode="json"), "poses": centres}
    write_lights(out, directions=section)
    sds = [e["stdev_deg"] for e in section["leds"]]
    return {"directions": len(section["leds"]), "directions_refused": len(section["refused"]),
            "directions_from_mirror_ball": len(found), "direction_stdev_deg_max": max(sds) if sds else None}


def light_directions_from_part(doc: dict | None, source: str) -> LightDirections | None:
    """The calibrated LED offsets of a ``lights.json`` document (None when it has none).

    Parameters
    ----------
    doc : dict or None
        The part (:meth:`btfrig.formats.calib.CalibrationFolder.part`).
    source : str
        Its file (the table's source, named in errors).

    Returns
    -------
    LightDirections or None

    Raises
    ------
    CalibrationFolderError
        A field missing, of the wrong type, or an offset that is not finite.
    """
    from btfrig.formats.calib import part_error

    try:
        d = (doc or {}).get("directions")
        if not d or not d.get("leds"):
            return None
        table = LightDirections.from_dict(d, source)
        if not all(np.all(np.isfinite(v)) for v in table.offsets.values()):
            raise ValueError("an LED offset that is not finite")
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise part_error(source, exc) from None
    return table


def load_light_directions(folder: Path) -> LightDirections | None:
    """The calibrated LED offsets of a calibration folder (None when its lights.json has none)."""
    return light_directions_from_part(read_part(folder, "lights"), str(Path(folder) / PARTS["lights"]))


def oracle_light_directions(scene) -> LightDirections:
    """The simulated scene's true LED mounting (comparisons only)."""
    offs = {}
    for m in scene.lights.mounting:
        for i in range(max(len(m.elevation_deg), len(m.azimuth_deg))):
            offs[(m.arc, i)] = scene.lights.mounting_offset(m.arc, i)
    return LightDirections(offs, {}, "the scene's true LED mounting (oracle calibration)")
