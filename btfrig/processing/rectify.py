"""Rectifying a scan folder: its HDR images, through its calibration (camera, radiometry, rig
geometry, LED directions) or the camera model it records, into ``btf.zarr``
(:mod:`btfrig.rectify.scan` does the work); the cube resampled to the nominal directions."""

from __future__ import annotations

from btfrig.calibration.camera import CameraModel
from btfrig.formats.btfzarr import BTFFormatError
from btfrig.formats.scan import (
    ScanFolder,
    ScanFolderError,
)
from btfrig.rectify.scan import RectifyOptions, RectifySummary, rectify_scan, scales_summary
from btfrig.runtime import device_rig, manifest_scene, progress_bar, scan_manifest  # noqa: F401 - part of this facade


def rectify(folder: ScanFolder, camera: CameraModel | None = None, progress: bool = True,
            options: RectifyOptions | None = None, workers: int | None = None, mapper=None) -> RectifySummary:
    """Rectify the scan's complete images into ``btf.zarr`` (see :mod:`btfrig.rectify.scan`).

    The calibration the manifest records is opened and verified once
    (:meth:`~btfrig.calibrating.source.CalibrationSource.of_manifest`) and gives the camera, the
    radiometry, the rig as built and the LEDs' calibrated directions, image by image. An earlier
    call's results are kept where the images did not change.

    Parameters
    ----------
    folder : ScanFolder
    camera : CameraModel, optional
        Overrides the calibration's (or the manifest's) camera model.
    progress : bool
        A progress bar on stderr.
    options : RectifyOptions, optional
        Registration and resampling options (default: the accurate path).
    workers : int, optional
        Processes (default one per core).
    mapper : callable, optional
        Runs the joint states through it instead of the process pool (``btfrig rectify
        --scheduler``: a Dask cluster).

    Returns
    -------
    RectifySummary
    """
    from btfrig.calibrating.source import CalibrationSource

    folder.check_layout()                # writes go into the folder itself, never through a link
    man = scan_manifest(folder)
    source = CalibrationSource.of_manifest(man, str(folder.manifest_path))
    if man.scales is None:
        return _rectify(folder, man, source, camera, progress, options, workers, mapper)
    # a scan with a scale dimension: one store per scale in the btf.zarr of scales, each the cube of
    # that scale's steps on the same sample-frame texel grid (docs/formats.md)
    from btfrig.core.outputs import claim_output
    from btfrig.formats.btfzarr import BTF_OUTPUT, BTF_SCALES_OUTPUT, scale_group, scales_attr, scales_of, \
        write_scales_root

    sc = man.scales
    want = scales_attr(sc.joint, sc.units, sc.settings)
    out = folder.btf_path
    try:
        have = scales_of(out)
    except BTFFormatError:
        have = None
    if have != want:
        # a btf.zarr of other scales (or of one scale) is replaced whole; nothing else is
        claim_output(out, BTF_SCALES_OUTPUT if BTF_SCALES_OUTPUT.recognise(out) else BTF_OUTPUT, replace=True)
        write_scales_root(out, want)
    per_scale = [_rectify(folder, man, source, camera, progress, options, workers, mapper, scale_index=k,
                          out=out / scale_group(k)) for k in range(len(sc.settings))]
    return scales_summary(out, per_scale)


def _rectify(folder: ScanFolder, man, source, camera: CameraModel | None, progress: bool,
             options: RectifyOptions | None, workers: int | None, mapper, *, scale_index: int | None = None,
             out=None) -> RectifySummary:
    """:func:`rectify` of one scale (``scale_index``, into ``out``), or of a scan without scales."""
    sch = man.schedule
    records = [r for r in folder.read_journal(man).records.values() if r.scale_index == scale_index]
    n_steps = man.n_steps if man.step_scales is None else man.step_scales.count(scale_index)
    images = None
    if source is not None and source.kind != "camera":
        images = source.for_images(man, records, sch.output.resolution_px)
        camera = camera or source.camera
    if camera is None:
        if man.camera_model is None:
            raise ScanFolderError(f"{folder.manifest_path}: no camera model recorded; pass one (btfrig rectify --camera)")
        camera = CameraModel.from_dict(man.camera_model.as_json())
    cfg = man.rig.config
    # the joint states (images taken in one pose) through the rig's nominal kinematics
    kin = None
    if cfg is not None and not cfg.is_array:
        from btfrig.rig.kinematics import Kinematics

        kin = Kinematics(cfg)
    # the LEDs' distance: the calibration's (None without its radiometry), else the scene's truth
    led_mm = images.led_distance_mm if images is not None else led_distance(man)
    unc = uncertainty_inputs(source, man, records, camera, images)
    # a kaleidoscope's views: each its virtual camera, known without fiducials
    from btfrig.rectify.kaleidoscope import known_views

    known = known_views(cfg, camera, records)
    with progress_bar(n_steps, "rectify", progress) as advance:
        return rectify_scan(folder, camera, man.board, tuple(man.sample_size_mm), sch.output.resolution_px,
                            sch.output.dtype, options=options, workers=workers, mapper=mapper,
                            led_distance_mm=led_mm, on_images=lambda k: advance(advance=k),
                            attrs={"calibration": man.calibration.as_json() if man.calibration else None,
                                   "light_directions": "calibrated" if images and images.light_dirs else
                                   "as the rig reported",
                                   **({"scale": {"joint": man.scales.joint, "index": scale_index,
                                                 "setting": man.scales.settings[scale_index],
                                                 "units": man.scales.units}} if scale_index is not None else {})},
                            radiometry=images.radiometry if images else None,
                            light_dirs_actual=(images.light_dirs or None) if images else None,
                            directions=images.directions if images else None, kinematics=kin,
                            uncertainty=unc, known_views=known or None, scale_index=scale_index, out=out)


#: The rig geometry's parameters that turn an LED's direction in the sample frame (the others move
#: the camera, which the registration measures image by image).
LIGHT_GEOMETRY_PARAMETERS = ("turntable_zero_deg", "tilt_x_deg", "tilt_y_deg")


def uncertainty_inputs(source, man, records: list, camera: CameraModel, images=None):
    """The calibration's covariances for the per-texel uncertainty
    (:class:`btfrig.rectify.scan.UncertaintyInputs`): the camera model's intrinsics covariance
    (mrcal's, when the model carries its optimisation inputs), and per image its LED's direction
    covariance -- the light calibration's standard deviation (isotropic about the direction) plus
    the rig geometry's part, the direction at the image's measured joints differentiated along
    each geometry parameter that turns it (central differences at +-1 sd, the geometry's standard
    deviations taken as independent) -- and the LED distance's standard deviation (radiometry).
    The oracle (the scene's truth) has none: only the measurement's own noise remains.

    Parameters
    ----------
    source : CalibrationSource or None
    man : Manifest[RigConfig, Schedule, Scene]
    records : list of JournalRecord
    camera : CameraModel
        The model the scan is rectified with.
    images : ImageCalibration, optional
        The source's :meth:`~CalibrationSource.for_images` (the LEDs' directions).

    Returns
    -------
    UncertaintyInputs
    """
    import dataclasses

    import numpy as np

    from btfrig.calibration.camera import CameraModelError
    from btfrig.calibration.radiometry import RadiometryError

    from btfrig.core.directions import dirs_to_vectors
    from btfrig.rectify.scan import UncertaintyInputs

    icov, sources = None, []
    if camera.has_uncertainty:
        try:
            icov = camera.intrinsics_covariance().tolist()
            sources.append(f"camera intrinsics covariance ({camera.lensmodel}, mrcal)")
        except CameraModelError as exc:                # intrinsics held fixed: no covariance, said so
            sources.append(f"camera intrinsics taken as exact ({exc})")
    else:
        sources.append("camera intrinsics taken as exact (no optimisation inputs)")
    light_cov: dict = {}
    if source is None or source.kind in ("oracle", "camera"):
        return UncertaintyInputs(None, icov, light_cov, sources + ["light directions taken as exact"])
    table = source.light_directions
    rig = man.rig.config if man.devices else None
    kin = source.kinematics(rig) if rig is not None and not rig.is_array else None
    geo = source.geometry(rig) if rig is not None else None
    gpart = source.folder.part("geometry") if source.folder is not None else None
    gsd = {k: float(v) for k, v in ((gpart or {}).get("stdev") or {}).items()
           if k in LIGHT_GEOMETRY_PARAMETERS and v is not None and np.isfinite(v)}
    rad = images.radiometry.radiometry if images is not None and images.radiometry is not None else None
    perturbed = {}
    if kin is not None and geo is not None:
        from btfrig.rig.kinematics import Kinematics

        for name, sd in gsd.items():
            perturbed[name] = tuple(Kinematics(rig, dataclasses.replace(geo, **{name: getattr(geo, name) + s * sd}))
                                    for s in (1.0, -1.0))
    ld = np.asarray(man.light_dirs, float)
    for rec in records:
        v, l = rec.view_index, rec.light_index
        d = (images.light_dirs.get((v, l)) if images is not None else None) or rec.light_actual or ld[l].tolist()
        u = dirs_to_vectors(np.asarray(d, float))
        sd_deg = 0.0
        if table is not None and rec.led is not None:
            sd_deg = float(table.stdev_deg.get(tuple(rec.led), 0.0))
        cov = np.radians(sd_deg) ** 2 * (np.eye(3) - np.outer(u, u))
        if table is not None and rec.led is not None and rec.axes and perturbed:
            for hi, lo in perturbed.values():
                du = 0.5 * (table.direction(hi, dict(rec.axes), tuple(rec.led))
                            - table.direction(lo, dict(rec.axes), tuple(rec.led)))
                cov = cov + np.outer(du, du)
        d_sd = float("nan")
        if rad is not None:
            try:
                d_sd = float(rad.led(tuple(rec.led) if rec.led is not None else None).distance_stdev_mm)
            except RadiometryError:                    # an LED without radiometry: no distance sd
                d_sd = float("nan")
        light_cov[(v, l)] = (cov.tolist(), d_sd)
    if table is not None:
        sources.append("LED directions: the light calibration's standard deviations")
    if perturbed:
        sources.append("rig geometry: " + ", ".join(f"{k} +-{v:.2g}" for k, v in gsd.items()))
    if rad is not None:
        sources.append("radiometry: flat-field residual, LED intensity and distance standard deviations")
    return UncertaintyInputs(None, icov, light_cov, sources)


def resample_directions(folder: ScanFolder):
    """``DIR/btf_nominal.zarr``: the rectified cube interpolated texel by texel from the directions
    each texel was measured at to the nominal table (:mod:`btfrig.rectify.directions`).

    Parameters
    ----------
    folder : ScanFolder
        A rectified scan folder (every image measured).

    Returns
    -------
    ResampleReport
        What was interpolated and how far (per image).
    """
    from btfrig.rectify.directions import resample_to_nominal

    return resample_to_nominal(folder.btf_path, folder.root / "btf_nominal.zarr")


def led_distance(man) -> float | None:
    """The LEDs' distance from the sample centre (mm) when the lights are points, else None
    (distant lights): a simulated scene's ``lights.distance_mm`` with ``light_falloff`` (the
    truth: a scan with a calibration takes the calibrated distances instead).

    Parameters
    ----------
    man : Manifest[RigConfig, Schedule, Scene] or ScanFolder
        A scan's typed manifest (or its folder).

    Returns
    -------
    float or None
    """
    scene = (scan_manifest(man) if isinstance(man, ScanFolder) else man).scene
    if scene is not None and scene.has("light_falloff"):
        return float(scene.lights.distance_mm)
    return None
