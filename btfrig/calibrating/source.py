"""The calibration a scan is aimed and rectified with, opened once.

A :class:`CalibrationSource` is one of three things a scan's manifest records as its
``calibration`` (a :class:`~btfrig.formats.calib.CalibrationRef`):

- a calibration folder (``btfrig calibrate rig``): opened with
  :func:`~btfrig.formats.calib.open_calibration`, which checks its ``calibration.json`` against the
  sha256 the scan recorded and every file it lists, once; each part (camera, geometry, radiometry,
  LED directions) is then read once, when first asked for;
- the simulator's truth (an oracle scan, for comparisons): the scene's true camera, rig geometry,
  radiometry and LED mounting;
- a camera model file (a job's ``camera_model``): a camera and nothing else.

Everything a stage needs from the calibration comes from here: the camera model, the rig as
built (:meth:`CalibrationSource.kinematics`), the joint targets' aim (:meth:`CalibrationSource.aim`),
and for rectification the per-image directions and radiometry of a scan's journal records
(:meth:`CalibrationSource.for_images`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from btfrig.core.errors import InputError
from btfrig.formats.calib import ORACLE, PARTS, CalibrationFolder, CalibrationRef, open_calibration

if TYPE_CHECKING:
    from btfrig.calibration.camera import CameraModel
    from btfrig.calibration.lightdirs import LightDirections
    from btfrig.calibration.radiometry import ImageRadiometry, Radiometry
    from btfrig.formats.scan import JournalRecord, Manifest
    from btfrig.rig.config import RigConfig
    from btfrig.rig.kinematics import Kinematics, RigGeometry
    from btfrig.sim.scene import Scene


@dataclass
class ImageCalibration:
    """What rectification takes from a calibration for a scan's images.

    ``directions`` maps a journal record to one with the calibrated rig's view and light directions
    at its measured joints (None: no calibrated geometry; the records keep what the rig reported);
    ``light_dirs`` is every image's calibrated light direction (theta, phi) from its LED's
    calibrated mounting (empty without one); ``radiometry`` the per-image radiometric correction
    (None without a radiometric calibration) and ``led_distance_mm`` the LEDs' distance (None:
    distant lights)."""

    directions: Callable[["JournalRecord"], "JournalRecord"] | None
    light_dirs: dict[tuple[int, int], tuple[float, float]]
    radiometry: "ImageRadiometry | None"
    led_distance_mm: float | None


class CalibrationSource:
    """A scan's calibration, opened once (see the module docstring).

    Parameters
    ----------
    ref : CalibrationRef
        What the manifest records (:attr:`ref`).
    folder : CalibrationFolder, optional
        The verified calibration folder (``ref.kind == "folder"``).
    scene : Scene, optional
        The simulated scene whose truth an oracle source gives.
    camera : CameraModel, optional
        The camera of a camera-file source.
    """

    def __init__(self, ref: CalibrationRef, *, folder: CalibrationFolder | None = None,
                 scene: "Scene | None" = None, camera: "CameraModel | None" = None):
        if ref.kind == "folder" and folder is None:
            raise ValueError("a calibration folder's source needs the opened folder")
        if ref.kind == "oracle" and scene is None:
            raise InputError("an oracle calibration needs the simulated scene (the truth)")
        if ref.kind == "camera" and camera is None:
            raise ValueError("a camera file's source needs the camera model")
        self.ref = ref
        self.folder = folder
        self.scene = scene
        self._camera = camera
        self._kin: tuple | None = None

    # -- opening ---------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: Path, where: str | None = None) -> "CalibrationSource":
        """A calibration folder, verified once (every listed file's sha256).

        Parameters
        ----------
        path : path
            The calibration folder (``calib/<date>``).
        where : str, optional
            Who asks (named in errors).

        Returns
        -------
        CalibrationSource
            Its :attr:`ref` is what a new scan's manifest records.
        """
        folder = open_calibration(Path(path).resolve(), where=where)
        return cls(folder.reference(), folder=folder)

    @classmethod
    def for_job(cls, job, path: Path) -> "CalibrationSource":
        """A calibration folder a scan or plan of ``job`` is made with (``--calib``, or the job's
        ``calibration``), verified once and checked to be a calibration of the job's rig as it is.

        Parameters
        ----------
        job : Job
        path : path
            The calibration folder.

        Returns
        -------
        CalibrationSource

        Raises
        ------
        InputError
            A calibration of another rig, or of this rig before it changed: its ``rig_fingerprint``
            is not the job's (:func:`btfrig.calibrating.captures.rig_fingerprint`), as ``btfrig
            tradeoff`` refuses it.
        btfrig.formats.calib.CalibrationFolderError
            The folder is not intact (:meth:`open`).
        """
        from btfrig.calibrating.captures import rig_fingerprint

        source = cls.open(path, str(job.path))
        if source.ref.rig_fingerprint != rig_fingerprint(job):
            raise InputError(f"{path}: a calibration of another rig (or of this rig before it changed): its "
                             f"fingerprint differs from the job's {job.path}; calibrate this rig (`btfrig calibrate "
                             "rig`) or pass its own calibration")
        return source

    @classmethod
    def oracle(cls, scene: "Scene") -> "CalibrationSource":
        """The simulator's truth for ``scene`` (comparisons only).

        Parameters
        ----------
        scene : Scene
            The simulated scene (its camera, ``rig_errors``, lights).

        Returns
        -------
        CalibrationSource
        """
        return cls(ORACLE, scene=scene)

    @classmethod
    def camera_file(cls, path: Path) -> "CalibrationSource":
        """A camera model file (``.cameramodel`` or JSON): a camera, no radiometry or geometry.

        Parameters
        ----------
        path : path

        Returns
        -------
        CalibrationSource
        """
        from btfrig.calibration.camera import CameraModel

        return cls(CalibrationRef(camera_model=str(path)), camera=CameraModel.load(Path(path)))

    @classmethod
    def of_manifest(cls, man: "Manifest", where: str) -> "CalibrationSource | None":
        """The calibration a scan's manifest records, opened and verified once (None when it
        records none; a camera-file entry gives the manifest's camera model).

        Parameters
        ----------
        man : Manifest[RigConfig, Schedule, Scene]
            The typed manifest (:func:`btfrig.runtime.scan_manifest`).
        where : str
            The manifest's path (named in errors).

        Returns
        -------
        CalibrationSource or None

        Raises
        ------
        btfrig.formats.calib.CalibrationFolderError
            The folder is gone, is another calibration, or a file of it changed.
        """
        return cls.of_ref(man.calibration, scene=man.scene, camera_model=man.camera_model, where=where)

    @classmethod
    def of_ref(cls, ref: CalibrationRef | None, *, scene: "Scene | None" = None, camera_model=None,
               where: str = "") -> "CalibrationSource | None":
        """The calibration ``ref`` names, opened and verified once (see :meth:`of_manifest`).

        Parameters
        ----------
        ref : CalibrationRef or None
        scene : Scene, optional
            The simulated scene (an oracle's truth).
        camera_model : CameraModelRecord, optional
            The camera model recorded with a camera-file entry.
        where : str
            Who records ``ref`` (named in errors).

        Returns
        -------
        CalibrationSource or None
        """
        if ref is None:
            return None
        if ref.kind == "folder":
            return cls(ref, folder=open_calibration(Path(ref.path), ref, where))
        if ref.kind == "oracle":
            if scene is None:
                raise InputError(f"{where}: an oracle calibration needs the simulated scene")
            return cls(ref, scene=scene)
        if camera_model is None:
            raise InputError(f"{where}: the calibration names a camera model file, but no camera model is recorded")
        from btfrig.calibration.camera import CameraModel

        return cls(ref, camera=CameraModel.from_dict(camera_model.as_json()))

    @property
    def kind(self) -> str:
        """``"folder"``, ``"oracle"`` or ``"camera"``."""
        return self.ref.kind

    # -- the parts ------------------------------------------------------------------------------
    @cached_property
    def camera(self) -> "CameraModel":
        """The camera model (a folder's ``camera.cameramodel``, with its uncertainty inputs)."""
        if self._camera is not None:
            return self._camera
        if self.kind == "oracle":
            from btfrig.calibrating.camera import oracle_camera

            return oracle_camera(self.scene)
        from btfrig.calibrating.camera import load_camera

        return load_camera(self.folder)

    def radiometry(self, leds=None) -> "Radiometry | None":
        """The flat field and the LEDs' intensities (None for a camera file, or a folder without a
        radiometric part). ``leds``: the (arc, index) an oracle gives the truth for (None: the
        in-process rig's one light)."""
        if self.kind == "oracle":
            from btfrig.calibrating.radiometry import oracle_radiometry

            return oracle_radiometry(self.scene, leds)
        return self._folder_radiometry

    @cached_property
    def _folder_radiometry(self):
        if self.folder is None:
            return None
        from btfrig.calibrating.radiometry import radiometry_from_parts

        f = self.folder
        return radiometry_from_parts(f.part("radiometry"), f.flat_field(), f.part("lights"), str(f.root))

    @cached_property
    def light_directions(self) -> "LightDirections | None":
        """The LEDs' calibrated mounting offsets (None without them)."""
        if self.kind == "oracle":
            from btfrig.calibrating.lights import oracle_light_directions

            return oracle_light_directions(self.scene)
        if self.folder is None:
            return None
        from btfrig.calibrating.lights import light_directions_from_part

        return light_directions_from_part(self.folder.part("lights"), str(self.folder.path(PARTS["lights"])))

    def geometry(self, rig: "RigConfig") -> "RigGeometry | None":
        """The rig as built, for ``rig``'s chain (None: no geometry calibrated for it): a chain's
        calibrated parameters (:class:`~btfrig.rig.chain_geometry.ChainGeometry`, any chain with a
        single camera; a parameter ``rig``'s chain does not have is an InputError naming it) or the
        gantry-turntable-arcs solve's :class:`~btfrig.rig.kinematics.RigGeometry`."""
        from btfrig.calibrating.geometry import chain_geometry_applies, geometry_applies
        from btfrig.rig.chain_geometry import ChainGeometry

        if not chain_geometry_applies(rig):
            return None
        if self.kind == "oracle":
            from btfrig.calibrating.geometry import oracle_geometry

            return oracle_geometry(self.scene, rig)
        g = self._folder_geometry
        if isinstance(g, ChainGeometry):
            g.check(rig.chain)
            return g
        return g if geometry_applies(rig) else None

    @cached_property
    def _folder_geometry(self):
        if self.folder is None:
            return None
        from btfrig.calibrating.geometry import geometry_from_part

        return geometry_from_part(self.folder.part("geometry"), str(self.folder.path(PARTS["geometry"])))

    def kinematics(self, rig: "RigConfig") -> "Kinematics":
        """``rig``'s kinematics through the calibrated geometry (the nominal model without one);
        built once per source."""
        if self._kin is None or self._kin[0] is not rig:
            from btfrig.rig.kinematics import Kinematics

            self._kin = (rig, Kinematics(rig, self.geometry(rig)))
        return self._kin[1]

    def aim(self, rig: "RigConfig") -> tuple["RigGeometry | None", dict]:
        """(geometry, record) a scan's joint targets are planned through (:func:`aim_geometry`)."""
        return aim_geometry(rig, self)

    # -- a scan's images --------------------------------------------------------------------------
    def for_images(self, man: "Manifest", records: list["JournalRecord"], resolution_px: int) -> ImageCalibration:
        """The calibrated directions and radiometry of a scan's journaled images.

        Parameters
        ----------
        man : Manifest[RigConfig, Schedule, Scene]
            The scan's typed manifest.
        records : list of JournalRecord
            Its journal's records (one per image).
        resolution_px : int
            Texels across the rectified sample (the radiometry's texel grid).

        Returns
        -------
        ImageCalibration
        """
        rig = man.rig.config if man.devices else None
        kin = self.kinematics(rig) if rig is not None and not rig.is_array else None
        fix = calibrated_directions(kin) if kin is not None and kin.geometry is not None else None
        light_dirs = {}
        table = self.light_directions
        if kin is not None and table is not None and table.offsets:
            from btfrig.core.directions import Direction

            # (a dome's flashes are fixed points of its own geometry, not LEDs on arcs: kin is None there)
            for rec in records:
                if rec.led is not None and rec.axes:
                    d = Direction.from_unit(table.direction(kin, dict(rec.axes), tuple(rec.led)))
                    light_dirs[(rec.view_index, rec.light_index)] = (d.theta_deg, d.phi_deg)
        leds = sorted({tuple(r.led) for r in records if r.led is not None}) or None
        radiometry = self.radiometry(leds)
        if radiometry is None:
            return ImageCalibration(fix, light_dirs, None, None)
        from btfrig.calibration.radiometry import ImageRadiometry
        from btfrig.core.directions import Direction
        from btfrig.formats.btfzarr import texel_grid

        lights = {}
        for rec in map(fix or (lambda r: r), records):
            v, l = rec.view_index, rec.light_index
            d = light_dirs.get((v, l)) or rec.light_actual or man.light_dirs[l]
            led = tuple(rec.led) if rec.led is not None else None
            lights[(v, l)] = (led, tuple(float(x) for x in Direction(*d).unit()))
        grid, _ = texel_grid(tuple(man.sample_size_mm), resolution_px, 1)
        points = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
        finite = [r.distance_mm for r in radiometry.leds.values() if np.isfinite(r.distance_mm)]
        led_mm = float(np.median(finite)) if finite else None
        source = str(self.folder.root) if self.folder is not None else "oracle"
        return ImageCalibration(fix, light_dirs, ImageRadiometry(radiometry, lights, points, source), led_mm)


def aim_geometry(rig: "RigConfig", source: CalibrationSource | None) -> tuple["RigGeometry | None", dict]:
    """(geometry, record) a scan's joint targets are planned through: the calibrated geometry with
    where it came from, or None and why the nominal model is used.

    Parameters
    ----------
    rig : RigConfig
    source : CalibrationSource or None
        The scan's calibration (None: none).

    Returns
    -------
    (RigGeometry or None, dict)
        The record goes into the plan's ``kinematics`` (:class:`~btfrig.formats.scan.AimRecord`).
    """
    from btfrig.calibrating.geometry import chain_geometry_applies

    if not chain_geometry_applies(rig):
        return None, {"model": "nominal", "reason": f"no calibrated geometry for the chain of {rig.name!r}"}
    if source is None or source.kind == "camera":
        return None, {"model": "nominal", "reason": "no rig calibration"}
    g = source.geometry(rig)
    if source.kind == "oracle":
        return g, {"source": "oracle: the scene's true rig geometry"}
    if g is None:
        return None, {"model": "nominal", "reason": f"the calibration {source.ref.path} has no geometry.json"}
    return g, {"calibration": source.ref.path, "calibration_sha256": source.ref.sha256}


def calibrated_directions(kin: "Kinematics") -> Callable[["JournalRecord"], "JournalRecord"]:
    """A function ``record -> record`` giving a journal record the view and light directions of
    the calibrated kinematics ``kin`` at its measured joints (``axes``) and its LED (a record
    without them is returned as it is)."""
    from btfrig.rig.kinematics import Led

    def apply(rec):
        if rec.led is None or not rec.axes:
            return rec
        v, l_ = kin.forward(dict(rec.axes), Led(*[int(x) for x in rec.led]))
        return rec.model_copy(update={"view_actual": (v.theta_deg, v.phi_deg),
                                      "light_actual": (l_.theta_deg, l_.phi_deg)})

    return apply


def scan_calibration(job, calib: Path | None = None, oracle: bool = False) -> CalibrationSource | None:
    """The calibration a new scan of ``job`` is made with: the calibration folder ``calib`` (or the
    job's ``calibration``), the job's ``camera_model`` file, or with ``oracle`` the scene's truth.

    Parameters
    ----------
    job : Job
    calib : path, optional
        A calibration folder (``btfrig scan --calib``).
    oracle : bool
        The simulator's truth instead (``--oracle-calibration``).

    Returns
    -------
    CalibrationSource or None
        None for a real camera without a calibration (``btfrig rectify --camera`` takes one later).

    Raises
    ------
    InputError
        A simulated job with none of them (its scans must not use the simulator's truth unasked),
        two of them at once, or a calibration folder of another rig (:meth:`CalibrationSource.for_job`).
    """
    calib = calib or getattr(job, "calibration_path", None)
    if calib is not None and oracle:
        raise InputError(f"{job.path}: choose a calibration folder or --oracle-calibration, not both")
    if calib is not None:
        return CalibrationSource.for_job(job, calib)
    if oracle and job.camera_model_path is not None:
        raise InputError(f"{job.path}: the job names a camera_model; --oracle-calibration would ignore it")
    if job.camera_model_path is not None:
        return CalibrationSource.camera_file(job.camera_model_path)
    if oracle:
        if job.scene is None:
            raise InputError(f"{job.path}: --oracle-calibration needs a simulated scene (the truth)")
        return CalibrationSource.oracle(job.scene)
    if job.scene is not None:
        raise InputError(f"{job.path}: a simulated scan needs a calibration of its rig: run `btfrig calibrate rig "
                         f"{job.path} --out CALIB` and pass --calib CALIB/<date> (or set calibration in the job), "
                         "or pass --oracle-calibration to compare against the simulator's truth")
    return None
