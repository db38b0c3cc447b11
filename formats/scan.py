"""The scan folder (format in docs/formats.md): manifest, journal, raw/ and hdr/ files.

Every file is written whole or not at all (temp file, fsync, rename) and its sha256 goes into the
journal, whose records are appended and fsynced one complete step at a time. A record is the proof
that its step is done; a step without a record (or whose files no longer match their checksums)
is captured again on resume.

A scan folder is untrusted input: it may have been copied from elsewhere, edited, damaged or
crafted. Reading one therefore

- validates the manifest and every journal record against a typed model (:class:`Manifest`,
  :class:`JournalRecord`: strict types, finite numbers, bounded sizes, no unknown keys), and
  reports a bad record with its line number and field instead of failing on it;
- refuses records of steps outside the manifest's schedule (a step index past ``n_steps``, a
  (view, light) pair that is not that step's) and records whose files are not the ones the step
  writes (``raw/v..._l..._eK.dng`` then ``hdr/v..._l....exr``), so a record cannot name an
  arbitrary path;
- resolves every path inside the folder (:meth:`ScanFolder.path_of`): no absolute paths, no
  ``..``, no symbolic links, nothing but regular files (a FIFO would block a reader), so nothing
  outside the folder is ever opened;
- never writes: :meth:`ScanFolder.read_journal` and :func:`verify_scan` only read; repairing a
  torn journal line is the executor's explicit step before it appends (:meth:`repair_journal`).
"""

from __future__ import annotations

import json
import os
import platform
import stat
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Generic, Literal, TypeVar as _TypeVar

from pydantic import ConfigDict, Field, JsonValue, ValidationError, field_validator, model_validator
from typing_extensions import TypeVar

from btfrig.core.board import FiducialBoard
from btfrig.core.config import StrictModel, format_validation_error
from btfrig.core.errors import InputError
from btfrig.core.outputs import OutputKind, json_marker
from btfrig.core.io import (
    FileFormatError,
    parse_json,
    read_regular_file,
    write_json_atomic,
)
from btfrig.formats.calib import CalibrationRef
from btfrig.formats.journal import (
    JournalFolder,
    JournalState,
    Problem,
    plain_relative,
    validation_problems,
)
from btfrig.core.limits import (
    MAX_BRACKET,
    MAX_DIRECTIONS,
    MAX_DOCUMENT_BYTES,
    MAX_LISTED_PROBLEMS,
    MAX_STEPS,
)

SCAN_FORMAT = "btfrig-scan"
SCAN_FORMAT_VERSION = 1

#: What ``--force`` may replace with a new scan folder: a scan folder (core's output rule).
SCAN_OUTPUT = OutputKind("scan folder", lambda p: json_marker(p, "manifest.json", ("format",), SCAN_FORMAT))
#: Tolerance (degrees) between a record's nominal directions and the manifest's tables.
DIRECTION_MATCH_DEG = 1e-6


class ScanFolderError(InputError):
    """A scan folder that is missing, of another format, or damaged."""


class ChecksumMismatch(ScanFolderError):
    """A file of the scan folder is missing or does not match the sha256 its record gives."""


def step_bytes_upper_bound(width: int, height: int, n_frames: int) -> int:
    """Bytes one step writes at most: ``n_frames`` raw frames as uncompressed 16-bit DNG (mosaic
    plus headers) and the merged image as half-float RGB + valid EXR (before its ZIP compression)."""
    return int(n_frames * (width * height * 2 + 16384) + width * height * 8 + 4096)


def software_versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("btfrig", "numpy", "scipy", "rawpy", "opencv-contrib-python-headless", "zarr",
                "openexr", "pupil-apriltags", "mrcal", "pyrender", "dynamixel-sdk", "pyserial"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


# -- typed records -----------------------------------------------------------------------------
class _Record(StrictModel):
    """A typed record read from (or written into) a scan folder; its fields are attributes."""

    def as_json(self) -> dict:
        """The record as the JSON object it is stored as (absent fields left out)."""
        return self.model_dump(mode="json", exclude_none=True)


Angle2 = tuple[float, float]
#: A config section as JSON, as the formats layer sees it (the models that read it live above
#: this layer: :class:`Manifest` is generic in them).
JsonObject = dict[str, JsonValue]
M = _TypeVar("M", bound="Manifest")


class FileEntry(_Record):
    path: str = Field(min_length=1, max_length=255)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class FrameRecord(_Record):
    """What a camera that reports per-frame data said about one frame of a step's bracket."""

    exposure_s: float = Field(gt=0, le=3600, description="the camera's exposure (read back), s")
    t_host: float = Field(ge=0.0, le=1e10, description="Unix time of the trigger, host clock (s)")
    timestamp_source: Literal["camera", "host"] = Field(
        description="camera: camera_timestamp is the camera's own clock; host: the camera gives none")
    camera_timestamp: int | None = Field(None, ge=0, description="the camera's tick count at the frame")
    serial: str | None = Field(None, max_length=64)
    image_number: int | None = Field(None, ge=0)


#: Settings of a scan's scale dimension (a schedule's ``[scale]``).
MAX_SCALES = 1000


class _Step(_Record):
    """A step of the schedule: its index, its (view, light) indices and nominal directions, and
    its scale's index in a scan with a scale dimension (absent otherwise)."""

    step: int = Field(ge=0, lt=MAX_STEPS)
    view_index: int = Field(ge=0, lt=MAX_DIRECTIONS)
    light_index: int = Field(ge=0, lt=MAX_DIRECTIONS)
    scale_index: int | None = Field(None, ge=0, lt=MAX_SCALES)
    view: Angle2
    light: Angle2


class JournalRecord(_Step):
    """One line of journal.jsonl: the proof that a step's files are complete."""

    axes: dict[str, float] = Field(max_length=16)
    view_actual: Angle2 | None = None
    light_actual: Angle2 | None = None
    led: tuple[int, int] | None = None
    exposures_s: list[float] = Field(min_length=1, max_length=MAX_BRACKET)
    valid_fraction: float = Field(ge=0.0, le=1.0)
    exposure_notes: list[str] | None = Field(None, max_length=2 * MAX_BRACKET)
    files: list[FileEntry] = Field(min_length=2, max_length=MAX_BRACKET + 1)
    t_start: float = Field(ge=0.0, le=1e10, description="Unix time (s)")
    t_end: float = Field(ge=0.0, le=1e10, description="Unix time (s)")
    t_exposed: float | None = Field(None, ge=0.0, le=1e10,
                                    description="Unix time (s) the last shutter closed and the light went off")
    frames: list[FrameRecord] | None = Field(None, max_length=MAX_BRACKET,
                                             description="per frame, from a camera that reports it (pylon)")

    @field_validator("exposures_s")
    @classmethod
    def _positive(cls, v):
        if any(not t > 0 for t in v):
            raise ValueError("exposure times must be positive seconds")
        return v

    @model_validator(mode="after")
    def _check(self):
        if self.t_end < self.t_start:
            raise ValueError(f"t_end {self.t_end} is before t_start {self.t_start}")
        if self.frames is not None and len(self.frames) != len(self.exposures_s):
            raise ValueError(f"{len(self.frames)} frame records for {len(self.exposures_s)} exposures")
        if len(self.files) != len(self.exposures_s) + 1:
            raise ValueError(f"{len(self.files)} files for {len(self.exposures_s)} exposures "
                             "(expected one DNG per exposure and one EXR)")
        return self

    @property
    def hdr(self) -> FileEntry:
        """The step's merged image (its last file)."""
        return self.files[-1]


RigConfigT = TypeVar("RigConfigT", default=JsonObject)
ScheduleT = TypeVar("ScheduleT", default=JsonObject)
SceneT = TypeVar("SceneT", default=JsonObject)


class RigSection(_Record, Generic[RigConfigT]):
    """The rig a scan runs on: real or emulated devices (``config``: the rig config), or the
    in-process simulated rig."""

    backend: Literal["devices", "simulated"]
    description: str | None = Field(None, max_length=1000)
    config: RigConfigT | None = None
    config_path: str | None = Field(None, max_length=4096)
    time_scale: float | None = Field(None, gt=0, le=1e6)

    @model_validator(mode="after")
    def _check(self):
        if self.backend == "devices" and self.config is None:
            raise ValueError("a 'devices' rig needs its config")
        return self


class NoiseModelSpec(_Record):
    full_well_e: float = Field(gt=0, le=1e9)
    read_noise_e: float = Field(ge=0, le=1e6)


class TimingSpec(_Record):
    """The capture times a plan adds to motion (a job's ``[timing]``; the manifest keeps the ones
    its plan assumed)."""

    readout_s: float = Field(0.05, ge=0, le=600, description="sensor readout per frame (s), before the next exposure")
    transfer_s: float = Field(0.0, ge=0, le=600, description="camera to host per frame (s); overlaps the next "
                              "move when the camera buffers its frames")
    io_s: float = Field(0.02, ge=0, le=600, description="decode, merge, write and checksum per frame (s)")
    light_s: float = Field(0.01, ge=0, le=60, description="switching a light (s)")
    trigger_s: float = Field(0.0, ge=0, le=60, description="from the trigger to the start of the exposure, per frame "
                             "(s): the camera's trigger delay and latency, a wired output's round trip")
    camera_buffers: bool = True
    overlap: bool = True


class SentinelSpec(_Record):
    """The drift sentinel (:mod:`btfrig.scanning.sentinel`): a reference step re-measured while the
    scan runs, its rectified mean per channel and its position against the first measurement."""

    step: int | None = Field(None, ge=0, le=10_000_000, description="schedule step index of the reference "
                             "(default: the first step in capture order)")
    every_steps: int | None = Field(50, ge=1, le=10_000_000, description="a check every this many steps")
    every_min: float | None = Field(30.0, gt=0, le=7 * 1440.0, description="and every this many minutes")
    max_change: float = Field(0.02, gt=0, le=1.0, description="the largest relative change of a channel's mean")
    max_shift_texels: float = Field(0.25, gt=0, le=100.0, description="the largest move of the sample (scan texels)")
    action: Literal["pause", "mark"] = Field("pause", description="beyond a threshold: pause the scan, or mark the "
                                             "images since the last good check and go on")
    texels: int | None = Field(None, ge=8, le=4096, description="texels across the check's rectified image "
                               "(default: 4 x the scan's, at most one per camera pixel)")


class ExecutorSpec(_Record):
    """How a scan runs (a job's ``[executor]``; the manifest keeps it): retries, back-off, the disk
    reserve, the emulators' time scale, the planner's budget, the pause limit and how long a prompt
    waits without a terminal."""

    retries: int = Field(2, ge=0, le=20)
    backoff_s: float = Field(1.0, ge=0, le=600)
    min_free_mb: float = Field(200.0, ge=0, le=1e9, description="stop (resumable) below this free space (MB)")
    time_scale: float = Field(50.0, gt=0, le=10000)
    plan_budget_s: float = Field(3.0, ge=0, le=600)
    plan_seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of the ordering search (with plan_budget_s: the same plan every time)")
    skip_unreachable: bool = False   # capture the reachable steps only (the BTF is then sparse)
    pause_limit_s: float | None = Field(4 * 3600.0, gt=0, le=7 * 86400.0,
                                        description="a pause longer than this ends the capture (resumable, exit 6)")
    prompt_wait_s: float = Field(0.0, ge=0, le=7 * 86400.0,
                                 description="without a terminal, how long a prompt waits for `btfrig confirm` before "
                                             "the run stops (exit 7; 0: at once)")
    sentinel: SentinelSpec | None = None


#: What a manifest's missing executor settings mean: a folder created in code (or by an older
#: btfrig) that left them out runs without retries and without a disk reserve.
EXECUTOR_UNSET = {"retries": 0, "backoff_s": 1.0, "min_free_mb": 0.0}


def _raw_view(name: str) -> int:
    """The view index of a raw file's name (``raw/v012_l003_e0.dng`` -> 12; -1 if not one)."""
    stem = name.rpartition("/")[2]
    return int(stem[1:4]) if len(stem) > 4 and stem[0] == "v" and stem[1:4].isdigit() else -1


class CameraModelRecord(_Record):
    """A camera model as the manifest (and btf.zarr) store it
    (:meth:`btfrig.calibration.camera.CameraModel.as_dict`)."""

    lensmodel: str = Field(min_length=1, max_length=200)
    intrinsics: list[float] = Field(min_length=4, max_length=4096)
    resolution: tuple[int, int]
    source: str = Field("unknown", max_length=4096)
    K: list[list[float]] | None = Field(None, max_length=3)
    dist: list[float] | None = Field(None, max_length=16)


class AimRecord(_Record):
    """Which kinematics a plan's joint targets aim through: ``model`` "nominal" (with the
    ``reason`` when a calibration was given but holds no geometry) or "calibrated" (a calibration
    folder's geometry, with its path and ``calibration.json`` sha256, or the oracle's). The
    planner's figures of the calibrated geometry (its parameters, the view errors it cannot aim
    away) are kept as it wrote them."""

    model_config = ConfigDict(extra="allow")

    model: str = Field("nominal", max_length=64)
    reason: str | None = Field(None, max_length=4096)
    source: str | None = Field(None, max_length=4096)
    calibration: str | None = Field(None, max_length=4096)
    calibration_sha256: str | None = Field(None, pattern=r"^[0-9a-f]{64}$")


class DomePlanRecord(_Record):
    """A dome plan's flash groups (each fired together, bracket by bracket)."""

    model_config = ConfigDict(extra="allow")

    groups: list[list[int]] = Field(max_length=MAX_STEPS)


class ScalesRecord(_Record):
    """A scan's scale dimension (the schedule's ``[scale]``): the joint the schedule sets and its
    settings, in scan order (a step's ``scale_index`` indexes them)."""

    joint: str = Field(min_length=1, max_length=64)
    units: Literal["mm", "deg"]
    settings: list[float] = Field(min_length=1, max_length=MAX_SCALES)

    @model_validator(mode="after")
    def _distinct(self):
        if len(set(self.settings)) != len(self.settings):
            raise ValueError(f"settings lists a setting twice: {self.settings}")
        return self


class UnreachableStep(_Step):
    """A step the rig cannot reach, with the reason (a plan's ``unreachable``)."""

    reason: str = Field(max_length=4096)


class PlanRecord(_Record):
    """The plan a scan was made with (:meth:`btfrig.acquisition.planner.Plan.summary`): the
    estimate, what was unreachable, the aim and a dome's flash groups; the planner's further
    figures (breakdowns, bounds, the solver's statistics) are kept as it wrote them."""

    model_config = ConfigDict(extra="allow")

    steps: int | None = Field(None, ge=0, le=MAX_STEPS)
    estimated_s: float | None = Field(None, ge=0)
    unreachable: list[UnreachableStep] = Field(default_factory=list, max_length=MAX_STEPS)
    kinematics: AimRecord = Field(default_factory=AimRecord)
    dome: DomePlanRecord | None = None


class Manifest(_Record, Generic[RigConfigT, ScheduleT, SceneT]):
    """manifest.json, typed. It is generic in the three config models it embeds, which live above
    the formats layer: read as ``Manifest`` (what :class:`ScanFolder` needs for the journal and
    verification) the rig config, the schedule and the scene are JSON objects; the workflow
    reads it as ``Manifest[RigConfig, Schedule, Scene]`` (:func:`btfrig.runtime.scan_manifest`),
    where they are those models, validated once with the rest."""

    format: Literal["btfrig-scan"]
    version: int = Field(ge=1, le=SCAN_FORMAT_VERSION)
    created: str = Field(max_length=64)
    software: dict[str, str | None] = Field(max_length=64)
    rig: RigSection[RigConfigT]
    scene: SceneT | None = None
    scene_path: str | None = Field(None, max_length=4096)
    schedule: ScheduleT
    schedule_path: str | None = Field(None, max_length=4096)
    order: Literal["planned", "view-major"]
    step_order: list[int] = Field(max_length=MAX_STEPS)
    plan: PlanRecord | None = None
    step_joints: dict[str, dict[str, float]] | None = None
    executor: ExecutorSpec = Field(default_factory=lambda: ExecutorSpec(**EXECUTOR_UNSET))
    timing: TimingSpec | None = None        # the capture timing the plan assumed (job [timing])
    n_steps: int = Field(ge=1, le=MAX_STEPS)
    pairs: list[tuple[int, int]] = Field(max_length=MAX_STEPS)
    # a scan with a scale dimension: the joint and its settings, and each step's scale index
    # (absent: one scale, the scan as before)
    scales: ScalesRecord | None = None
    step_scales: list[int] | None = Field(None, max_length=MAX_STEPS)
    view_dirs: list[Angle2] = Field(min_length=1, max_length=MAX_DIRECTIONS)
    light_dirs: list[Angle2] = Field(min_length=1, max_length=MAX_DIRECTIONS)
    exposure_bracket_s: list[float] | None = Field(None, max_length=MAX_BRACKET)
    exposure_mode: Literal["fixed", "auto"] = "fixed"
    camera_model: CameraModelRecord | None = None
    # the calibration the scan is rectified with: a calibration folder's path and the sha256 of its
    # calibration.json (btfrig.formats.calib.reference), the oracle (the simulator's truth), or a
    # camera model file
    calibration: CalibrationRef | None = None
    noise_model: NoiseModelSpec | None = None
    board: FiducialBoard
    sample_size_mm: tuple[float, float]

    @field_validator("executor", mode="before")
    @classmethod
    def _executor_unset(cls, value):
        # settings a manifest leaves out of its executor section (version 1 allows an empty one)
        if isinstance(value, dict):
            return ExecutorSpec.model_validate_json(json.dumps({**EXECUTOR_UNSET, **value}), strict=True)
        return value

    @model_validator(mode="after")
    def _consistent(self):
        n = self.n_steps
        if len(self.pairs) != n:
            raise ValueError(f"pairs has {len(self.pairs)} entries for n_steps = {n}")
        nv, nl = len(self.view_dirs), len(self.light_dirs)
        bad = [p for p in self.pairs if not (0 <= p[0] < nv and 0 <= p[1] < nl)]
        if bad:
            raise ValueError(f"pairs {bad[:3]} index outside the {nv} view x {nl} light tables")
        if (self.scales is None) != (self.step_scales is None):
            raise ValueError("scales and step_scales come together (a scan with a scale dimension has both)")
        if self.step_scales is not None:
            if len(self.step_scales) != n:
                raise ValueError(f"step_scales has {len(self.step_scales)} entries for n_steps = {n}")
            ns = len(self.scales.settings)
            bad = [k for k in self.step_scales if not 0 <= k < ns]
            if bad:
                raise ValueError(f"step_scales {bad[:3]} index outside the {ns} scales")
            if len(set(zip(self.pairs, self.step_scales))) != n:
                raise ValueError("pairs with step_scales lists a (view, light, scale) step twice")
        elif len(set(self.pairs)) != n:
            raise ValueError("pairs lists a (view, light) pair twice")
        if sorted(self.step_order) != list(range(n)):
            raise ValueError(f"step_order is not a permutation of the {n} steps")
        if self.step_joints is not None:
            keys = [k for k in self.step_joints if not (k.isdigit() and int(k) < n)]
            if keys:
                raise ValueError(f"step_joints has keys {keys[:3]} that are not step indices below {n}")
        for name in ("view_dirs", "light_dirs"):
            for t, _ in getattr(self, name):
                if not 0.0 <= t <= 90.0:
                    raise ValueError(f"{name}: theta {t} outside [0, 90] degrees")
        if any(not (0 < s <= 10_000) for s in self.sample_size_mm):
            raise ValueError(f"sample_size_mm {list(self.sample_size_mm)} must be in (0, 10000] mm")
        if self.exposure_bracket_s is not None and any(not (0 < t <= 3600) for t in self.exposure_bracket_s):
            raise ValueError("exposure_bracket_s: times must be in (0, 3600] s")
        return self

    @property
    def devices(self) -> bool:
        """Whether the scan runs through drivers (real or emulated devices)."""
        return self.rig.backend == "devices"

    @property
    def joints(self) -> dict[int, dict[str, float]]:
        """The plan's joint targets by step index (empty without a plan)."""
        return {int(k): v for k, v in (self.step_joints or {}).items()}


def manifest_header() -> dict:
    """The fields every new manifest starts with: format, version, creation time, software."""
    return {"format": SCAN_FORMAT, "version": SCAN_FORMAT_VERSION, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "software": software_versions()}


# -- problems (formats.journal: shared with the calibration captures) ------------------------
_validation_problems = validation_problems
_plain_relative = plain_relative


def _not_a_file(root: Path) -> None:
    """Refuse a scan folder path that is a file, or lies under one (a job file given for the
    folder, ``--out`` naming a file): a clear error instead of ENOTDIR deep in a reader. A path
    that does not exist yet is fine (a new scan)."""
    try:
        st = os.stat(root)
    except NotADirectoryError:
        raise ScanFolderError(f"{root}: not a scan folder (a part of the path is a file, not a folder)") from None
    except OSError:
        return
    if not stat.S_ISDIR(st.st_mode):
        hint = (" (this is a job file: status, verify, rectify, watch, report and scan --resume take the scan "
                "folder a scan made, e.g. the --out of `btfrig scan JOB --out DIR`)" if root.suffix == ".toml" else "")
        raise ScanFolderError(f"{root}: is a file, not a scan folder{hint}")


class ScanFolder(JournalFolder):
    """One scan on disk."""

    error = ScanFolderError
    record_type = JournalRecord
    link_refusal = ": it could point outside the scan folder"
    folder_kind = "scan folder"

    def __init__(self, root: Path):
        self.root = Path(root)
        self._manifest_cache: dict[type, tuple[tuple, Manifest]] = {}
        _not_a_file(self.root)

    # -- layout --------------------------------------------------------------------------------
    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def log_path(self) -> Path:
        return self.root / "scan.log"

    @property
    def btf_path(self) -> Path:
        return self.root / "btf.zarr"

    @staticmethod
    def _stem(view_index: int, light_index: int, scale_index: int | None) -> str:
        scale = "" if scale_index is None else f"_s{scale_index:03d}"
        return f"v{view_index:03d}_l{light_index:03d}{scale}"

    @staticmethod
    def raw_name(view_index: int, light_index: int, exposure_index: int, scale_index: int | None = None) -> str:
        return f"raw/{ScanFolder._stem(view_index, light_index, scale_index)}_e{exposure_index}.dng"

    @staticmethod
    def hdr_name(view_index: int, light_index: int, scale_index: int | None = None) -> str:
        return f"hdr/{ScanFolder._stem(view_index, light_index, scale_index)}.exr"

    def raw_path(self, view_index: int, light_index: int, exposure_index: int, scale_index: int | None = None) -> Path:
        return self.root / self.raw_name(view_index, light_index, exposure_index, scale_index)

    def hdr_path(self, view_index: int, light_index: int, scale_index: int | None = None) -> Path:
        return self.root / self.hdr_name(view_index, light_index, scale_index)

    # -- manifest ------------------------------------------------------------------------------
    def create(self, manifest: Manifest) -> None:
        """Write a new scan's manifest (refused where a scan exists, or if it would not read back)."""
        if self.manifest_path.exists():
            raise ScanFolderError(f"{self.root}: a scan already exists here (use --resume to continue it)")
        doc = manifest.as_json()
        try:
            Manifest.model_validate_json(json.dumps(doc, allow_nan=False), strict=True)
        except ValidationError as exc:
            raise ScanFolderError(f"{self.manifest_path}: refusing to write an invalid manifest\n"
                                  + "\n".join(f"  - {p}" for p in format_validation_error(exc))) from None
        for sub in ("raw", "hdr"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.manifest_path, doc)
        self._manifest_cache.clear()

    def manifest(self, model: type[M] = Manifest) -> M:
        """The validated manifest, read as ``model`` (cached, model by model, while the file does
        not change): :class:`Manifest` (the config sections as JSON objects) or the workflow's
        ``Manifest[RigConfig, Schedule, Scene]`` (:func:`btfrig.runtime.scan_manifest`)."""
        try:
            st = os.lstat(self.manifest_path)
        except FileNotFoundError:
            raise ScanFolderError(f"{self.root}: no manifest.json (not a scan folder)") from None
        key = (st.st_ino, st.st_size, st.st_mtime_ns)
        cached = self._manifest_cache.get(model)
        if cached is not None and cached[0] == key:
            return cached[1]
        man = self._read_manifest(model)
        self._manifest_cache[model] = (key, man)
        return man

    def _read_manifest(self, model: type[M] = Manifest) -> M:
        path = self.manifest_path
        try:
            data = read_regular_file(path, MAX_DOCUMENT_BYTES)
        except FileFormatError as exc:
            raise ScanFolderError(str(exc)) from None
        except OSError as exc:
            raise ScanFolderError(f"{path}: cannot read ({exc.strerror or exc})") from None
        try:
            doc = parse_json(data, path)
        except FileFormatError as exc:
            raise ScanFolderError(str(exc)) from None
        if not isinstance(doc, dict):
            raise ScanFolderError(f"{path}: must be a JSON object, not {type(doc).__name__}")
        if doc.get("format") != SCAN_FORMAT:
            raise ScanFolderError(f"{path}: format is {doc.get('format')!r}, expected {SCAN_FORMAT!r}")
        version = doc.get("version")
        if isinstance(version, int) and not isinstance(version, bool) and version > SCAN_FORMAT_VERSION:
            raise ScanFolderError(f"{path}: format version {version} is newer than this btfrig reads "
                                  f"({SCAN_FORMAT_VERSION})")
        try:
            return model.model_validate_json(data, strict=True)
        except ValidationError as exc:
            raise ScanFolderError(f"{path}: invalid manifest\n"
                                  + "\n".join(f"  - {p}" for p in format_validation_error(exc))) from None

    # -- journal -------------------------------------------------------------------------------
    def expected_files(self, view_index: int, light_index: int, n_exposures: int,
                       scale_index: int | None = None) -> list[str]:
        """The files a step writes, in record order: one DNG per exposure, then the EXR (a step of
        a scale dimension: its scale index in their names)."""
        return [self.raw_name(view_index, light_index, k, scale_index) for k in range(n_exposures)] + \
            [self.hdr_name(view_index, light_index, scale_index)]

    def check_record(self, rec: JournalRecord, man: Manifest) -> str | None:
        """Why a (typed) record does not belong to this scan's schedule, or None if it does."""
        if rec.step >= man.n_steps:
            return f"step {rec.step} is outside the schedule's {man.n_steps} steps"
        want = man.pairs[rec.step]
        if (rec.view_index, rec.light_index) != tuple(want):
            return (f"step {rec.step} is (view {want[0]}, light {want[1]}) in the manifest, "
                    f"not (view {rec.view_index}, light {rec.light_index})")
        want_scale = man.step_scales[rec.step] if man.step_scales is not None else None
        if rec.scale_index != want_scale:
            return (f"step {rec.step} is at scale {want_scale} in the manifest, not scale {rec.scale_index}"
                    if want_scale is not None else
                    f"step {rec.step} has scale_index {rec.scale_index}, but the scan has no scale dimension")
        for name, got, table, idx in (("view", rec.view, man.view_dirs, rec.view_index),
                                      ("light", rec.light, man.light_dirs, rec.light_index)):
            ref = table[idx]
            if abs(got[0] - ref[0]) > DIRECTION_MATCH_DEG or abs((got[1] - ref[1] + 180.0) % 360.0 - 180.0) > DIRECTION_MATCH_DEG:
                return f"{name} {list(got)} is not the manifest's direction {list(ref)} for index {idx}"
        want_files = self.expected_files(rec.view_index, rec.light_index, len(rec.exposures_s), rec.scale_index)
        got_files = [f.path for f in rec.files]
        if got_files != want_files and not (len(got_files) == len(want_files) and got_files[-1] == want_files[-1] and all(
                g == self.raw_name(v, rec.light_index, k, rec.scale_index)
                for k, g in enumerate(got_files[:-1]) for v in [_raw_view(g)])):
            # (a raw file another view's name at the same light and exposure: the one image of a
            # kaleidoscope's shot, which holds every view of its camera)
            return f"files {got_files[:3]}... are not the step's files {want_files[:3]}..."
        return None

    def read_journal(self, manifest: Manifest | None = None) -> JournalState:
        """Every valid record of a step of the schedule (the last one wins); bad lines are
        reported with their line number and field. Reads only; never changes the folder."""
        try:
            os.lstat(self.journal_path)
        except FileNotFoundError:
            return JournalState()
        man = manifest or self.manifest()
        return self.read_records(lambda rec: self.check_record(rec, man))

    def check_layout(self) -> None:
        """Before writing into the folder: raw/ and hdr/ are directories of the folder itself, and
        nothing btfrig writes (journal, log, lock, btf.zarr, truth/, models/, report/) is a
        symbolic link that would send the writes elsewhere."""
        self.real_dirs((self.root / "raw", self.root / "hdr"))
        self.regular_files((self.journal_path, self.log_path, self.manifest_path, self.root / ".lock"))
        for name in ("btf.zarr", "truth", "models", "report"):
            p = self.root / name
            if os.path.islink(p) or (os.path.lexists(p) and not p.is_dir()):
                raise ScanFolderError(f"{p}: not a directory of the scan folder (a symbolic link or a file; refused)")

    def append_record(self, record: dict | JournalRecord) -> JournalRecord:
        """Validate a record (typed, and of this scan's schedule), append it, fsynced; return it."""
        record = self.typed_record(record)
        why = self.check_record(record, self.manifest())
        if why is not None:
            raise ScanFolderError(f"{self.journal_path}: refusing to append a record: {why}")
        self.append_line(record.as_json())
        return record

    def verified_records(self, kinds: tuple[str, ...] = ("hdr",),
                         scale_index: int | None = None) -> dict[tuple[int, int], JournalRecord]:
        """The journal's records by (view, light), after checking the sha256 of each record's
        files of the given kinds (``"raw"``, ``"hdr"``); raises :class:`ChecksumMismatch` naming
        every file that is missing or altered. What rectification reads goes through this. A scan
        with a scale dimension: the records of the scale ``scale_index`` (which it must name)."""
        man = self.manifest()
        if (man.scales is None) != (scale_index is None):
            raise ScanFolderError(f"{self.root}: the scan has {len(man.scales.settings)} scales; its records are "
                                  "read one scale at a time" if man.scales is not None else
                                  f"{self.root}: the scan has no scale dimension (scale {scale_index} asked for)")
        st = self.read_journal(man)
        recs = [r for r in st.records.values() if r.scale_index == scale_index]
        bad = []
        for rec in recs:
            for f in rec.files:
                if f.path.split("/", 1)[0] in kinds:
                    why = self.file_problem(f)
                    if why is not None:
                        bad.append(f"step {rec.step}: {why}")
        if bad:
            more = f" (and {len(bad) - 10} more)" if len(bad) > 10 else ""
            raise ChecksumMismatch(f"{self.root}: {len(bad)} files do not match the journal: "
                                   + "; ".join(bad[:10]) + more + "; resume the scan to recapture them")
        return {(r.view_index, r.light_index): r for r in recs}


# -- verification ------------------------------------------------------------------------------
@dataclass
class ScanVerification:
    """What :func:`verify_scan` found. ``ok`` only when nothing is wrong and every step is there."""

    folder: str
    steps_total: int = 0
    steps_intact: int = 0
    missing_steps: list[int] = field(default_factory=list)
    corrupt_steps: list[int] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    n_problems: int = 0
    files_checked: int = 0
    bytes_checked: int = 0
    journal_torn_tail: bool = False
    btf: dict | None = None

    def add(self, problem: Problem) -> None:
        self.n_problems += 1
        if len(self.problems) < MAX_LISTED_PROBLEMS:
            self.problems.append(problem)

    @property
    def complete(self) -> bool:
        return self.steps_total > 0 and self.steps_intact == self.steps_total

    @property
    def ok(self) -> bool:
        return self.complete and self.n_problems == 0

    def as_dict(self) -> dict:
        return {
            "folder": self.folder, "ok": self.ok, "complete": self.complete,
            "steps_total": self.steps_total, "steps_intact": self.steps_intact,
            "missing_steps": self.missing_steps[:MAX_LISTED_PROBLEMS],
            "corrupt_steps": self.corrupt_steps[:MAX_LISTED_PROBLEMS],
            "files_checked": self.files_checked, "bytes_checked": self.bytes_checked,
            "journal_torn_tail": self.journal_torn_tail,
            "n_problems": self.n_problems, "problems": [str(p) for p in self.problems],
            "btf": self.btf,
        }


def verify_scan(folder: ScanFolder, check_files: bool = True) -> ScanVerification:
    """Check a scan folder without changing it: the manifest, every journal line, every file's
    checksum. Raises :class:`ScanFolderError` only when there is no valid manifest (nothing else
    can be judged without it); everything else is a :class:`Problem` in the result."""
    man = folder.manifest()
    out = ScanVerification(str(folder.root), steps_total=man.n_steps)
    st = folder.read_journal(man)
    out.journal_torn_tail = st.torn_tail
    if st.torn_tail:
        out.add(Problem(str(folder.journal_path), "last line is incomplete (a write was cut; resume drops it)"))
    for p in st.problems:
        out.add(p)
    out.n_problems += st.n_problems - len(st.problems)
    for step in range(man.n_steps):
        rec = st.records.get(step)
        if rec is None:
            out.missing_steps.append(step)
            continue
        if not check_files:
            out.steps_intact += 1
            continue
        bad = []
        for f in rec.files:
            why = folder.file_problem(f)
            out.files_checked += 1
            if why is None:
                out.bytes_checked += os.lstat(folder.root / f.path).st_size
            else:
                bad.append(why)
        if bad:
            out.corrupt_steps.append(step)
            for why in bad:
                out.add(Problem(str(folder.journal_path), why, line=st.line_of.get(step), step=step))
        else:
            out.steps_intact += 1
    return out


def record_sources(records: dict[tuple[int, int], JournalRecord] | list[JournalRecord]) -> list[dict]:
    """What a product (btf.zarr) was made from: ``[{"step", "path", "sha256"}, ...]`` of the HDR
    images, by step. Stored by rectification in btf.zarr's ``sources`` attribute and compared
    with the journal by ``btfrig verify``."""
    recs = records.values() if isinstance(records, dict) else records
    return [{"step": r.step, "path": r.files[-1].path, "sha256": r.files[-1].sha256}
            for r in sorted(recs, key=lambda r: r.step)]

