"""What the workflow's stages share at run time: progress bars on stderr, the device rig of a rig
config (its ``"sim"`` ports served by the device emulators, a simulated camera rendering a scene),
and the simulated scene a scan folder was made with."""

from __future__ import annotations

from contextlib import ExitStack, contextmanager
from functools import cache
from typing import TYPE_CHECKING, Iterator

from btfrig.formats.scan import Manifest, ScanFolder, ScanFolderError, TimingSpec

if TYPE_CHECKING:
    from btfrig.acquisition.schedule import Schedule
    from btfrig.rig.config import RigConfig
    from btfrig.sim.scene import Scene

    ScanManifest = Manifest[RigConfig, Schedule, Scene]


@contextmanager
def progress_bar(total: int, description: str, enabled: bool = True) -> Iterator:
    """A rich progress bar with ETA; yields a callable that advances it by one."""
    if not enabled:
        yield lambda *a, **k: None
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    # on stderr: with --json, stdout carries one JSON document and nothing else
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), transient=False,
                  console=Console(stderr=True)) as prog:
        task = prog.add_task(description, total=total)
        yield lambda *a, advance=1, **k: prog.advance(task, advance)


@contextmanager
def device_rig(cfg, scene: "Scene | None", time_scale: float = 1.0, where: str = "rig",
               timing: "TimingSpec | None" = None, camera: bool = True) -> Iterator:
    """A :class:`~btfrig.rig.hardware.DeviceRig` for rig config ``cfg``: its ``"sim"`` ports served
    by device emulators on pseudo-terminals (started and stopped around the block, emulated time
    ``time_scale`` times faster), a ``"sim"`` camera rendering ``scene`` from the emulated axes
    (spending ``timing``'s ``readout_s`` and ``transfer_s`` on the emulators' clock); no camera
    with ``camera=False`` (a dry run). The rig's ``move_timer`` tells how long its moves take
    (the wall clock on a real rig, the emulators' records on an emulated one)."""
    from btfrig.rig.hardware import DeviceRig

    with ExitStack() as stack:
        emulated = settle_wait = None
        ports = [d.port for d in (cfg.gantry, cfg.servos, cfg.light_controller) if d is not None]
        if "sim" in ports or (cfg.camera.backend == "sim" and any(j.driver == "manual" for j in cfg.chain.joints)):
            from btfrig.sim.emulators import start_emulators

            emulated = stack.enter_context(start_emulators(cfg, time_scale=time_scale,
                                                           seed=scene.seed if scene else 0))
            # Emulated time runs `time_scale` times faster, settling included: the drivers' settle
            # waits go through the emulators' clock, which shortens them by the same factor and
            # lets the simulated camera count them at their full length.
            cfg, settle_wait = emulated.config, emulated.waits
        cam = stack.enter_context(rig_camera(cfg, emulated, scene, timing, time_scale, where)) if camera else None
        from btfrig.rig.motion import WallClock, WallMoveTimer
        from btfrig.rig.pylon import wire_trigger

        # a simulated rig's manual joints: their emulated readings and the simulated operator, who
        # sets them at once when the scene is attended, else when a person confirms the prompt
        operator = emulated.operator if emulated is not None and cfg.camera.backend == "sim" else None
        if operator is not None:
            operator.attended = scene.attended if scene is not None else True
        rig = DeviceRig(cfg, camera=cam, settle_wait=settle_wait or WallClock(), operator=operator)
        if cam is not None:
            wire_trigger(cam, rig)
        rig.move_timer = emulated.move_timer() if emulated is not None else WallMoveTimer()
        yield rig


@contextmanager
def rig_camera(cfg, emulated, scene: "Scene | None", timing: "TimingSpec | None" = None, time_scale: float = 1.0,
               where: str = "rig", need_scene: bool = True, config_name: str = "RIG.toml") -> Iterator:
    """The camera of rig config ``cfg`` (``[camera] backend``), released after the block: the
    simulated camera rendering ``scene`` from the emulated devices (``emulated``, the running
    emulators), gphoto2, or pylon (an emulated pylon camera, ``serial = "sim"``, fed with the
    frames the simulator renders: :mod:`sim.pylon`). ``need_scene`` False: an emulated pylon
    camera without a scene delivers the emulator's test image (``btfrig devices``)."""
    backend = cfg.camera.backend
    if backend == "sim":
        if emulated is None or scene is None:
            raise ScanFolderError(f"{where}: a simulated camera needs a scene and emulated devices")
        from btfrig.rig.kinematics import Kinematics
        from btfrig.sim.camera import SimCamera

        yield SimCamera(scene, emulated, Kinematics(cfg), readout_s=timing.readout_s if timing else 0.0,
                        transfer_s=timing.transfer_s if timing else 0.0, time_scale=time_scale)
    elif backend == "pylon" and cfg.camera.pylon.emulated:
        if emulated is None or (scene is None and need_scene):
            raise ScanFolderError(f"{where}: an emulated pylon camera ([drivers.camera.pylon] serial = \"sim\") needs a scene "
                                  "and emulated devices")
        from btfrig.sim.pylon import emulated_pylon_camera

        with emulated_pylon_camera(cfg, emulated, scene, timing.model_dump() if timing else None, time_scale,
                                   config_name=config_name) as cam:
            yield cam
    elif backend == "pylon":
        from btfrig.rig.pylon import PylonCamera

        cam = PylonCamera(cfg.camera.pylon, config_name=config_name)
        try:
            yield cam
        finally:
            cam.close()
    else:
        from btfrig.rig.gphoto import GphotoCamera

        yield GphotoCamera(cfg.camera.model, cfg.camera.timeout_s)


@contextmanager
def dome_cameras(cfg, emulated, scene: "Scene | None", where: str = "rig") -> Iterator:
    """The camera array of dome rig ``cfg``, released after the block: the simulated dome's
    cameras (``"sim"``), emulated pylon cameras fed by the simulated dome (``[drivers.camera.pylon]
    serial = "sim"``: :func:`sim.pylon.emulated_dome_cameras`), or the pylon cameras of
    ``[drivers.camera.pylon] serials`` (:class:`rig.pylon.PylonCameraArray`)."""
    backend = cfg.camera.backend
    simulated = backend == "sim" or (backend == "pylon" and cfg.camera.pylon.emulated)
    if simulated and (emulated is None or scene is None):
        raise ScanFolderError(f"{where}: a simulated dome needs a scene and an emulated light controller")
    if backend == "sim":
        from btfrig.rig.dome import DomeKinematics
        from btfrig.sim.dome import SimDomeCameras

        yield SimDomeCameras(scene, emulated, DomeKinematics(cfg))
    elif backend == "pylon" and simulated:
        from btfrig.sim.pylon import emulated_dome_cameras

        with emulated_dome_cameras(cfg, emulated, scene) as cams:
            yield cams
    elif backend == "pylon":
        from btfrig.rig.pylon import PylonCamera, PylonCameraArray

        pc = cfg.camera.pylon
        cams = PylonCameraArray({k: PylonCamera(pc, serial=s) for k, s in enumerate(pc.serials)})
        try:
            yield cams
        finally:
            cams.close()
    else:
        raise ScanFolderError(f"{where}: a dome of {backend} cameras is not supported (its cameras: \"sim\" or "
                              "\"pylon\")")


@cache
def scan_manifest_model() -> type[Manifest]:
    """``Manifest[RigConfig, Schedule, Scene]``: the manifest with its config sections as the
    models they were made from (imported on first use)."""
    from btfrig.acquisition.schedule import Schedule
    from btfrig.rig.config import AnyFormRigConfig
    from btfrig.sim.scene import Scene

    return Manifest[AnyFormRigConfig, Schedule, Scene]


def scan_manifest(folder: ScanFolder) -> "ScanManifest":
    """The scan folder's manifest, typed: its rig config, schedule and scene validated once (and
    cached by the folder while the file is unchanged), every other section a typed record.

    Parameters
    ----------
    folder : ScanFolder

    Returns
    -------
    Manifest[RigConfig, Schedule, Scene]
        ``rig.config`` a :class:`~btfrig.rig.config.RigConfig` (None on the in-process rig),
        ``schedule`` a :class:`~btfrig.acquisition.schedule.Schedule`, ``scene`` a
        :class:`~btfrig.sim.scene.Scene` (None for a real camera).
    """
    return folder.manifest(scan_manifest_model())


def manifest_scene(folder: ScanFolder) -> "Scene | None":
    """The simulated scene a scan folder was made with.

    Parameters
    ----------
    folder : ScanFolder

    Returns
    -------
    Scene or None
        None for a real camera.
    """
    return scan_manifest(folder).scene
