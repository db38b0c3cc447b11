"""The rig's radiometry: black levels, linearity and the flat field, and every LED's intensity and
falloff from a white reference tile in the sample's place (:mod:`btfrig.calibration.radiometry`
has the estimators); the per-image radiometric correction a scan is rectified with."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from btfrig.calibrating.camera import (
    target_scene,
)
from btfrig.calibration.intrinsics import (
    CalibrationError,
)
from btfrig.formats.calib import PARTS, read_flat_field, read_part, write_flat_field, write_lights, write_part

WHITE_ALBEDO = 0.95          # the white reference tile's albedo (a Spectralon-like tile's certificate)


FALLOFF_TEXELS = 32          # texels per side the white reference is rectified to for the falloff fit


def _led_poses(kin, leds=None):
    """A pose per LED for the white reference: camera at (or near) the view pole, the LED lit.
    Returns [(led, joints, light Direction)] and the LEDs the rig cannot light from near the pole."""
    from btfrig.calibration.capture import pose_lighting
    from btfrig.core.directions import Direction

    out, skipped = [], []
    for led in leds or kin.leds():
        elev, az = kin.light_rig_angles(kin.home_joints(), led)     # where the chain puts it at home
        light = Direction(min(elev, 89.9), az % 360.0)
        pose, _ = pose_lighting(kin, led, [(view, light) for view in (
            Direction(0.0, 0.0), Direction(10.0, (az + 180.0) % 360.0), Direction(10.0, (az + 90.0) % 360.0))])
        if pose is not None:
            out.append((led, pose.joints, pose.light))
        else:
            skipped.append(led)
    return out, skipped


#: The flat-field panel's exposure series, as fractions of its metered exposure.
PANEL_FACTORS = (0.125, 0.25, 0.5, 0.8, 0.9, 1.0, 1.1, 1.6)


def radiometry_steps(kin) -> tuple[list, list, list, list]:
    """The capture plans of the radiometry (dark frame, flat-field panel, white reference; one per
    target) and the LEDs the white reference cannot have: the dark frame at 0.04 s; the panel
    metered, then exposed at :data:`PANEL_FACTORS` of that; the white tile under every LED the rig
    can light near the view pole, each metered from the previous LED's exposure."""
    from btfrig.acquisition.shots import Frame, shots_step

    dark = [shots_step("radiometry/dark", None, [Frame("radiometry/dark.dng", "dark", start_s=0.04)])]
    meter = "radiometry/panel-meter.dng"
    panel = [shots_step("radiometry/panel", None, [Frame(meter, "meter", start_s=0.04, meter="level")] +
                        [Frame(f"radiometry/panel-{i:02d}.dng", "panel", after=(meter,), factor=f)
                         for i, f in enumerate(PANEL_FACTORS)])]
    poses, skipped = _led_poses(kin)
    white, prev = [], ()
    for led, joints, light in poses:
        name = f"radiometry/white-{led.arc}-{led.index:02d}"
        white.append(shots_step(name, joints, [Frame(name + ".dng", "white", light=(light.theta_deg, light.phi_deg),
                                                     after=prev, meter="level")]))
        prev = (name + ".dng",)
    return dark, panel, white, skipped


def capture_radiometry(job, out: Path, progress: bool = True) -> dict:
    """On the job's rig: a dark frame and an exposure series of a flat-field panel filling the view
    (black level, linearity, vignetting), then the white reference in the sample's place under every
    LED the rig can light near the view pole (:func:`radiometry_steps`, on the capture engine: a
    capture killed part-way resumes). Returns the frames in memory (the raw files are kept under
    ``out/raw/radiometry/``)."""
    from btfrig.calibrating.captures import frame_of, lens_prompt, open_capture, run_shots, target_prompt
    from btfrig.core.targets import FlatFieldTarget, WhiteTarget
    from btfrig.rig.camera import demosaic_linear, normalized_mosaic, saturated_mask
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = Kinematics(job.rig)
    capture = open_capture(out, job)
    dark, panel, white, skipped = radiometry_steps(kin)
    res: dict = {"panel": [], "white": [], "skipped_leds": [[led.arc, led.index] for led in skipped]}
    # the flat-field panel (and its dark frame: the panel off, the lens capped)
    shots, recs = run_shots(job, capture, target_scene(job, FlatFieldTarget(radiance=0.0)), dark, "dark frame", False,
                            prompts=(lens_prompt(True),))
    res["dark"] = frame_of(shots, recs["radiometry/dark"])[0]
    shots, recs = run_shots(job, capture, target_scene(job, FlatFieldTarget()), panel, "flat-field panel", False,
                            prompts=(lens_prompt(False), target_prompt("flat-field")))
    for i in range(len(PANEL_FACTORS)):
        fr, t = frame_of(shots, recs["radiometry/panel"], "panel", i)
        res["panel"].append({"exposure_s": t, "image": demosaic_linear(fr), "valid": ~saturated_mask(fr),
                             "level": float(np.mean(normalized_mosaic(fr)))})
    shots, recs = run_shots(job, capture, target_scene(job, WhiteTarget(albedo=WHITE_ALBEDO)), white,
                            "white reference", progress, prompts=(target_prompt("white"),))
    for (led, joints, _), step in zip(_led_poses(kin)[0], white):
        fr, t = frame_of(shots, recs[step.keys[0]])
        res["white"].append({"led": led, "joints": joints, "exposure_s": t, "image": demosaic_linear(fr) / t,
                             "valid": ~saturated_mask(fr)})
    return res


def _white_views(job, captures: dict, camera) -> dict:
    """What :func:`solve_radiometry` measures of the frames that does not depend on the LEDs'
    directions: the black levels, the linearity, the flat field and, per white-reference image,
    the board's pose and the image rectified to the sample's texels (or why not). Kept in
    ``captures`` for the camera it was made with, so solving again with the calibrated light
    directions detects and rectifies nothing twice."""
    from btfrig.calibration.pose import PoseError
    from btfrig.calibration.radiometry import black_levels, flat_field, linearity
    from btfrig.formats.btfzarr import texel_grid
    from btfrig.rectify.fiducials import detect_board
    from btfrig.rectify.pose import fit_pose
    from btfrig.rectify.warp import rectify_image

    kept = captures.get("_white_views")
    if kept is not None and kept["camera"] == camera:
        return kept
    dark = captures["dark"]
    blacks = black_levels(dark.mosaic, dark.colors, dark.black_level)
    lin = linearity([p["exposure_s"] for p in captures["panel"]], [p["level"] for p in captures["panel"]])
    K = camera.K
    panel = [p for p in captures["panel"] if 0.1 < p["level"] < 0.85]
    ff = flat_field([p["image"] for p in panel], (float(K[0, 2]), float(K[1, 2])),
                    valid=[p["valid"] for p in panel])
    board = job.scene.board if job.scene is not None else job.board
    sample = tuple(job.scene.sample.size_mm) if job.scene is not None else tuple(job.sample_size_mm)
    grid, _ = texel_grid(sample, FALLOFF_TEXELS, 1)
    pts = np.concatenate([grid.reshape(-1, 2), np.zeros((grid.shape[0] * grid.shape[1], 1))], axis=1)
    views = []                  # per white image: (rectified, valid) or the note why not
    for w in captures["white"]:
        led = w["led"]
        img = w["image"] / ff.map[..., None]
        det = detect_board(img, board, camera, w["valid"])
        try:
            pose = fit_pose(camera, {(0, 0): det}, pts[:, :2])
        except PoseError as exc:
            views.append(f"LED {led.arc}/{led.index}: no pose of the fiducial board in its white-reference image ({exc})")
            continue
        views.append(rectify_image(img, w["valid"], pose.fit.rt, camera, sample, FALLOFF_TEXELS))
    kept = {"camera": camera, "blacks": blacks, "linearity": lin, "flat_field": ff, "points": pts, "views": views}
    captures["_white_views"] = kept
    return kept


def solve_radiometry(job, captures: dict, camera, out: Path, kinematics=None, light_dirs=None) -> dict:
    """Black levels, linearity, the flat field and every LED's intensity and falloff from
    :func:`capture_radiometry`'s frames; writes ``flatfield.npz``, ``radiometry.json`` and
    ``lights.json`` into ``out``. Returns the parts' summaries. ``light_dirs`` (a
    :class:`~btfrig.calibration.lightdirs.LightDirections`): the LEDs' calibrated directions in
    place of the kinematics' (the incidence cosine of the fit; ``lights.json`` keeps them). The
    board's pose in each white-reference image and its rectification are made once per camera
    and kept in ``captures`` (:func:`_white_views`): solving again with the calibrated directions
    fits the falloff only."""
    from btfrig.calibration.radiometry import RadiometryError, fit_led_falloff
    from btfrig.rig.kinematics import Kinematics

    out = Path(out)
    kin = kinematics or Kinematics(job.rig)
    dark = captures["dark"]
    measured = _white_views(job, captures, camera)
    blacks, lin, ff, pts = measured["blacks"], measured["linearity"], measured["flat_field"], measured["points"]
    leds, notes = [], []
    for w, view in zip(captures["white"], measured["views"]):
        led = w["led"]
        if isinstance(view, str):
            notes.append(view)
            continue
        rect, ok = view
        light = kin.forward(w["joints"], led)[1].unit() if light_dirs is None else \
            light_dirs.direction(kin, w["joints"], led)
        try:
            fit = fit_led_falloff(rect.reshape(-1, 3), ok.ravel(), pts, light, WHITE_ALBEDO,
                                  (led.arc, led.index))
        except RadiometryError as exc:
            notes.append(str(exc))
            continue
        leds.append(fit)
    if not leds:
        raise CalibrationError(f"{job.path}: no LED could be calibrated on the white reference ({'; '.join(notes)})")
    write_flat_field(out, ff.map, ff.centre)
    radiometry = {"black_levels": blacks, "white_level": int(dark.white_level), "linearity": lin,
                  "flat_field": ff.summary(), "white_albedo": WHITE_ALBEDO, "notes": notes}
    write_part(out, "radiometry", radiometry)
    # the LEDs' intensities; their directions (the highlights' solve) stay as they are
    write_lights(out, intensities={
        "leds": [fit.as_dict() for fit in leds], "skipped": captures.get("skipped_leds", []),
        "model": "HDR = V(p) K g(x) cos(theta_i) f; g = (D / r)^2 cos(alpha)^m (calibration/radiometry.py)",
        "fitted_with": "the kinematics' LED directions" if light_dirs is None else
        "the calibrated LED directions (directions below)"})
    return {"radiometry": {"file": PARTS["radiometry"], "flat_field_residual_rms": ff.residual_rms,
                           "linearity_max_deviation": lin["max_deviation"],
                           "black_level_difference_dn": max(abs(v) for v in blacks["difference_dn"])},
            "lights": {"file": PARTS["lights"], "leds": len(leds), "skipped": len(captures.get("skipped_leds", []))}}


def radiometry_from_parts(meta: dict | None, flat, lights: dict | None, source: str):
    """The :class:`~btfrig.calibration.radiometry.Radiometry` of a calibration folder's parts
    (``radiometry.json``, ``flatfield.npz`` as (vignetting, centre), ``lights.json``); None when
    it has no radiometric part."""
    from btfrig.calibration.radiometry import FlatField, LedRadiometry, Radiometry
    from btfrig.formats.calib import part_error

    if meta is None:
        return None
    if flat is None or lights is None:
        raise CalibrationError(f"{source}: radiometry.json without its flatfield.npz and lights.json")
    v, centre = flat              # (a finite 2-D map with its centre: btfrig.formats.calib.read_flat_field)
    name = PARTS["radiometry"]
    try:
        ffm = meta["flat_field"]
        ff = FlatField(v, centre, int(ffm["degree"]), [], float(ffm["residual_rms"]), float(ffm["condition"]),
                       int(ffm["n_images"]))
        albedo = float(meta.get("white_albedo", 1.0))
        if not np.isfinite(albedo):
            raise ValueError("a white albedo that is not finite")
        name = PARTS["lights"]
        leds = {tuple(d["led"]): LedRadiometry.from_dict(d) for d in lights["leds"]}
        if not all(np.all(np.isfinite(np.asarray(r.intensity, float))) for r in leds.values()):
            raise ValueError("an LED intensity that is not finite")
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise part_error(Path(source) / name, exc) from None
    return Radiometry(ff, leds, albedo, source)


def load_radiometry(folder: Path):
    """The radiometry of a calibration folder.

    Parameters
    ----------
    folder : path

    Returns
    -------
    Radiometry or None
        The flat field and every calibrated LED; None when the folder has no radiometric part.
    """
    from btfrig.formats.calib import opened

    folder = opened(folder)              # (a versioned folder opened and verified once)
    meta = read_part(folder, "radiometry")
    if meta is None:
        return None
    return radiometry_from_parts(meta, read_flat_field(folder), read_part(folder, "lights"), str(folder))


def oracle_radiometry(scene, leds=None):
    """The simulated scene's true radiometry (comparisons only).

    Parameters
    ----------
    scene : Scene
    leds : iterable of (int, int), optional
        The LEDs (arc, index) to give; None: the in-process rig's one light.

    Returns
    -------
    Radiometry
        The scene's vignetting map, and every LED with the scene's intensity, distance and cone
        (the simulator gives every LED the same).
    """
    from btfrig.calibration.radiometry import FlatField, LedRadiometry, Radiometry
    from btfrig.sim.effects import led_cone_exponent, vignetting_map
    from btfrig.sim.truth import hdr_unit_scale

    flat = None
    if scene.has("vignetting"):
        K = scene.camera.K()
        flat = FlatField(vignetting_map(scene), (float(K[0, 2]), float(K[1, 2])), 0, [], 0.0, 1.0, 0)
    k = float(scene.lights.intensity * hdr_unit_scale(scene))
    falloff = scene.has("light_falloff")
    dist = float(scene.lights.distance_mm) if falloff else float("inf")
    m = float(led_cone_exponent(scene.lights.cone_half_angle_deg)) if falloff else 0.0
    keys = [None] if leds is None else [tuple(int(v) for v in key) for key in leds]
    table = {key: LedRadiometry(key, [k, k, k], dist, m, 0.0) for key in keys}
    return Radiometry(flat, table, 1.0, "the scene's true vignetting and lights (oracle calibration)")
