"""The calibration captures of a rig, on the capture engine: what identifies the rig (its
fingerprint), the capture folder of a calibration (``raw/``, :mod:`btfrig.formats.capture`),
and one capture run (a plan of :mod:`btfrig.acquisition.shots` steps on the job's rig, through
the rig session, under the folder's and the rig's locks).

A capture killed part-way (kill -9, a power cut, SIGTERM, Ctrl-C) keeps every step it journaled;
the same command again resumes it: the frames journaled are read from their files, the rest are
taken, and the result is the one an uninterrupted run gives (every metered exposure starts from
a journaled one, the simulated rig renders a frame from its nominal state alone)."""

from __future__ import annotations

from pathlib import Path

from btfrig.core.errors import InputError

#: Bumped whenever what a calibration folder holds, or how it is solved, changes: an older folder is
#: then not reused for an unchanged rig.
CALIBRATION_RECIPE = 6

#: Effects that act on the sample's material or relief only: a calibration photographs its own
#: targets in the sample's place, so they do not change what it measures.
MATERIAL_EFFECTS = ("masking", "shadows", "interreflection", "specular", "sample_slip")


def rig_fingerprint(job) -> str:
    """What identifies "the rig is unchanged" for reusing a calibration: the rig config and, on the
    simulated rig, everything of the scene that a calibration measures (camera, lens, sensor,
    lights, the board, the sample's size, the rig's and the camera's effects, the rig's own
    errors) -- not the sample's material or relief, their effects, the schedule or the seed.

    Parameters
    ----------
    job : Job

    Returns
    -------
    str
        A sha256 (hex).
    """
    from btfrig.formats.calib import fingerprint

    rig = job.rig.model_dump(mode="json")
    scene = None
    if job.scene is not None:
        sc = job.scene
        doc = sc.model_dump(mode="json")
        scene = {k: doc[k] for k in ("camera", "sensor", "lights", "board", "positioning", "vibration")}
        scene["effects"] = sorted(e for e in sc.effects if e not in MATERIAL_EFFECTS)
        scene["sample_size_mm"] = list(sc.sample.size_mm)
        if "rig_errors" in type(sc).model_fields:
            scene["rig_errors"] = doc["rig_errors"]
    return fingerprint({"rig": rig, "scene": scene, "recipe": CALIBRATION_RECIPE})


def open_capture(out: Path, job):
    """The capture folder ``out/raw/`` of a calibration of ``job``'s rig: resumed when it holds a
    capture of this rig, started when it holds none; the capture of another rig (or of this rig
    before it changed) is refused."""
    from btfrig.formats.capture import CaptureFolder

    cf = CaptureFolder(Path(out) / "raw")
    fp = rig_fingerprint(job)
    if cf.header_path.exists() or cf.header_path.is_symlink():
        head = cf.header()
        if head["rig_fingerprint"] != fp:
            raise InputError(f"{cf.root}: holds the capture of another rig (or of this rig before it changed: its "
                             "fingerprint differs from the job's); calibrate into another folder")
    else:
        res = tuple(int(v) for v in job.scene.camera.image_size) if job.scene is not None else None
        cf.create(fp, str(job.path), res)
    return cf


def resumable(root: Path, job) -> Path | None:
    """The newest calibration folder under ``root`` whose capture of this rig did not finish (no
    calibration.json yet), to be resumed by ``btfrig calibrate rig``; None if there is none."""
    from btfrig.formats.calib import INDEX
    from btfrig.formats.capture import CaptureFolder, CaptureFolderError

    root = Path(root)
    if not root.is_dir():
        return None
    fp = rig_fingerprint(job)
    for p in sorted((q for q in root.iterdir() if q.is_dir() and not q.is_symlink()), reverse=True):
        if (p / INDEX).exists():
            continue
        try:
            if CaptureFolder(p / "raw").header()["rig_fingerprint"] == fp:
                return p
        except CaptureFolderError:
            continue
    return None


def capture_locks(job, capture) -> list:
    """The capture folder's lock, and the rig's when it has real device ports."""
    from btfrig.acquisition.lock import LockFile, rig_lock_path

    locks = [LockFile(capture.lock_path, f"calibration capture {capture.root}")]
    ports = [d.port for d in (job.rig.gantry, job.rig.servos, job.rig.light_controller) if d is not None]
    real = [p for p in ports if p != "sim"]
    if real:
        locks.append(LockFile(rig_lock_path(real), f"rig {job.rig.name!r} ({', '.join(real)})"))
    return locks


#: What a person does for each calibration target: (the instruction, what to check).
TARGET_ACTIONS = {
    "charuco": ("Place the ChArUco calibration board in the sample's place",
                "flat on the sample holder, its markers towards the camera; the lens uncapped"),
    "flat-field": ("Place the flat-field panel in front of the camera",
                   "it must fill the whole view and be lit evenly (its own light on, the rig's LEDs do not light it)"),
    "white": ("Place the white reference tile in the sample's place",
              "inside the fiducial board, clean and flat (the flat-field panel taken away)"),
    "glossy": ("Place the glossy tile in the sample's place", "inside the fiducial board, clean and flat"),
    "mirror-ball": ("Place the mirror ball in the sample's place", "on its plate at the centre of the fiducial board"),
}


def target_prompt(kind: str):
    """The prompt to put calibration target ``kind`` in the sample's place."""
    from btfrig.rig.operator import Prompt

    action, detail = TARGET_ACTIONS[kind]
    return Prompt(f"target/{kind}", action, "place_target", "target", detail, target=kind)


def lens_prompt(capped: bool):
    """The prompt to cap the lens (a dark frame) or to take the cap off."""
    from btfrig.rig.operator import Prompt

    if capped:
        return Prompt("lens/capped", "Cap the camera's lens", "cap_lens", "lens",
                      "for the dark frame: no light may reach the sensor")
    return Prompt("lens/open", "Take the cap off the camera's lens", "uncap_lens", "lens")


def run_shots(job, capture, scene, steps: list, what: str, progress: bool = True, ball=None, prompts: tuple = (),
              prompter=None):
    """Capture ``steps`` (:func:`btfrig.acquisition.shots.shots_step`) of ``capture`` on the job's
    rig with ``scene`` in the sample's place (None: a real camera): the engine's run
    (:func:`btfrig.acquisition.engine.run_capture`: locks, the rig session, the journal, retries
    as the job's executor says, pause and continue). ``prompts`` are what a person does before the
    first step (:func:`target_prompt`, :func:`lens_prompt`): on a real rig ``prompter`` asks them
    (default: the terminal, ``btfrig confirm CALIB/<date>`` and a notification, waiting the
    executor's ``prompt_wait_s`` without a terminal, then exit 7); the simulated rig confirms them
    itself, its scene holding the target (:mod:`btfrig.sim.operator`). Returns the
    :class:`~btfrig.acquisition.shots.ShotCapture` (the frames it took) and the capture's records
    (key -> record)."""
    from dataclasses import replace

    from btfrig.acquisition.control import OperatorPrompter, RunControl
    from btfrig.acquisition.engine import CapturePlan, ScanLog, run_capture
    from btfrig.acquisition.shots import ShotCapture
    from btfrig.rig.session import rig_session
    from btfrig.runtime import device_rig, progress_bar

    steps = list(steps)
    if prompts and steps:
        steps[0] = replace(steps[0], prompts=tuple(prompts) + steps[0].prompts)
    plan = CapturePlan(steps, ShotCapture(capture, ball),
                       interrupted=f"calibration capture interrupted; the rig was made safe and the frames taken are "
                                   f"kept in {capture.root}: the same command again resumes it")
    timing = job.timing
    ex = job.executor
    log = ScanLog(capture.log_path)
    if prompter is None:
        from btfrig.notify import user_notifier

        notifier = user_notifier(log)
        prompter = OperatorPrompter(capture.root, resume="the same `btfrig calibrate` command", wait_s=ex.prompt_wait_s,
                                    notify=lambda title, body: notifier.send("prompt", title, body),
                                    name=f"calibration {capture.root.parent.name}")

    def session():
        return rig_session(lambda: device_rig(job.rig, scene, ex.time_scale, str(job.path), timing), on_phase=log)

    with progress_bar(len(plan.steps), what, progress) as advance:
        run_capture(session, capture, plan, locks=capture_locks(job, capture), on_record=lambda key, rec: advance(),
                    retries=ex.retries, backoff_s=ex.backoff_s, min_free_mb=ex.min_free_mb,
                    control=RunControl(capture.root, pause_limit_s=ex.pause_limit_s), prompter=prompter)
    recs = capture.read_journal().records
    missing = [k for k in plan.keys() if k not in recs]
    if missing:            # the engine journals every key or raises: this is a bug
        raise RuntimeError(f"{capture.root}: the capture ended without {missing[:3]}")
    return plan.capture, recs


def frame_of(shots, rec, role: str | None = None, index: int = 0):
    """(RawFrame, exposure) of frame ``index`` of a record's frames of ``role`` (all frames when
    None): the one this run took, else decoded from its file."""
    from btfrig.rig.camera import decode_raw

    picks = [(f, t) for f, t, r in zip(rec.files, rec.exposures_s, rec.roles) if role is None or r == role]
    f, t = picks[index]
    frame = shots.frames.get(f.path)
    if frame is None:
        frame = decode_raw(shots.folder.root / f.path, t)
    return frame, float(t)


def capture_state(job, root: Path) -> str:
    """What an interrupted ``btfrig calibrate rig JOB --out ROOT`` left, in words: the folder it
    was filling, the capture steps journaled per part, the parts already solved, and how to go on."""
    from collections import Counter

    from btfrig.formats.capture import CaptureFolder, CaptureFolderError

    root = Path(root)
    folder = resumable(root, job)
    if folder is None:
        return (f"no unfinished calibration of this rig in {root}: nothing was captured yet (or the last one "
                "finished); the same command starts one")
    try:
        recs = CaptureFolder(folder / "raw").read_journal().records
    except CaptureFolderError as exc:
        return f"{folder}: its capture cannot be read ({exc})"
    parts = Counter(str(k).split("/")[0] for k in recs)
    got = ", ".join(f"{p} {n}" for p, n in sorted(parts.items())) or "none yet"
    from btfrig.formats.calib import CAMERA_MODEL, PARTS

    solved = [name for name, f in (("camera", CAMERA_MODEL), *((p, PARTS[p]) for p in ("geometry", "radiometry",
                                                                                       "lights")))
              if (folder / f).is_file()]
    return (f"{folder} holds {len(recs)} capture steps ({got})"
            + (f" and the solved {', '.join(solved)}" if solved else "")
            + "; it has no calibration.json yet, so no scan can use it; the same command again resumes it "
            f"(`btfrig calibrate rig {job.path} --out {root}`), capturing only what is missing")
