"""Calibrating a rig, as a lab would: the camera from a ChArUco board, the rig geometry from the
board's poses, the radiometry and the LEDs' intensities from a white tile, their directions from a
glossy tile and a mirror ball, every result with its uncertainty, into a versioned calibration
folder (:mod:`btfrig.formats.calib`); reused while the rig is unchanged (its fingerprint)."""

from __future__ import annotations

from pathlib import Path

from btfrig.calibrating.camera import (
    CAMERA_FILE,
    calibrate_camera,
    load_camera,
)
from btfrig.calibrating.geometry import (
    chain_geometry_applies,
    calibrate_geometry,
    load_geometry,
)
from btfrig.calibrating.radiometry import (
    capture_radiometry,
    load_radiometry,
    solve_radiometry,
)
from btfrig.calibration.intrinsics import (
    DEFAULT_LENSMODEL,
)
from btfrig.calibrating.captures import (  # noqa: F401 - what identifies the rig, kept here as before
    CALIBRATION_RECIPE,
    MATERIAL_EFFECTS,
    resumable,
    rig_fingerprint,
)


def calibrate_rig(job, root: Path, *, progress: bool = True, lensmodel: str = DEFAULT_LENSMODEL,
                  focal_px: float | None = None) -> Path:
    """A full calibration of the job's rig into a new folder ``root/<date>/``.

    The camera from a ChArUco board, the rig geometry from the board's poses, the radiometry and
    the LEDs' intensities from a white tile, their directions from a glossy tile and a mirror ball
    (:mod:`btfrig.formats.calib` describes the folder). Its captures run on the capture engine
    with a journal in ``raw/``: when ``root`` holds a calibration of this rig whose capture did
    not finish (killed, interrupted, a fault), that folder is resumed instead, capturing only what
    is missing (:func:`btfrig.calibrating.captures.resumable`).

    Parameters
    ----------
    job : Job
    root : path
        The calibration root.
    progress : bool
        Progress bars on stderr.
    lensmodel : str
        The mrcal lens model solved.
    focal_px : float, optional
        The focal length's starting guess.

    Returns
    -------
    Path
        The calibration folder (new, or the resumed one).
    """
    from btfrig.formats.calib import new_folder, write_index

    folder = resumable(Path(root), job) or new_folder(Path(root))
    parts = {}
    cam = calibrate_camera(job, folder, lensmodel=lensmodel, focal_px=focal_px, progress=progress)
    parts["camera"] = {"file": CAMERA_FILE, "rms_px": cam["rms_px"], "worst_px": cam["worst_px"],
                       "uncertainty_px": cam["uncertainty_px"], "lensmodel": cam["lensmodel"]}
    if chain_geometry_applies(job.rig):
        parts["geometry"] = calibrate_geometry(job, folder)
    # the lights' directions and incidences through the calibrated geometry (the rig as built)
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(job.rig, load_geometry(folder))
    captures = capture_radiometry(job, folder, progress)
    parts.update(solve_radiometry(job, captures, load_camera(folder), folder, kinematics=kin))
    from btfrig.calibrating.lights import (
        capture_highlights,
        load_light_directions,
        solve_highlights,
    )

    white_s = {(w["led"].arc, w["led"].index): w["exposure_s"] for w in captures["white"]}
    highlights = capture_highlights(job, folder, white_s, progress)
    camera = load_camera(folder)       # one model: its intrinsics covariance is computed once
    directions = solve_highlights(job, highlights, camera, load_radiometry(folder), folder, kinematics=kin)
    table = load_light_directions(folder)
    needed = [led for led in kin.leds() if table is None or (led.arc, led.index) not in table.offsets]
    if needed and table is not None:
        # the LEDs the tile cannot give (the zenith LED, LEDs near grazing), from a mirror ball
        from btfrig.calibrating.lights import capture_ball, solve_ball

        ball = capture_ball(job, folder, needed, set(table.offsets), white_s, progress)
        directions = solve_ball(job, ball, camera, load_radiometry(folder), folder, kinematics=kin)
        table = load_light_directions(folder)
    if table is not None:      # the LEDs' intensities again, at their calibrated incidence
        parts.update(solve_radiometry(job, captures, load_camera(folder), folder, light_dirs=table, kinematics=kin))
    parts["lights"].update(directions)
    write_index(folder, rig_fingerprint(job), parts, {"job": str(job.path), "rig": job.rig.name})
    return folder


def ensure_calibration(job, root: Path, progress: bool = True) -> tuple[Path, bool]:
    """The newest intact calibration of this rig under ``root`` if its fingerprint matches (the rig
    is unchanged), else a new one (:func:`calibrate_rig`).

    Parameters
    ----------
    job : Job
    root : path
        The calibration root.
    progress : bool
        Progress bars on stderr (a new calibration).

    Returns
    -------
    (Path, bool)
        The calibration folder, and whether it was reused.
    """
    from btfrig.formats.calib import latest

    found = latest(Path(root), rig_fingerprint(job))
    if found is not None:
        return found, True
    return calibrate_rig(job, root, progress=progress), False
