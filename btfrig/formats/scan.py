"""The scan folder (format in docs/formats.md): manifest, journal, raw/ and hdr/ files.

Every file is written whole or not at all (temp file, fsync, rename) and its sha256 goes into the
journal, whose records are appended and fsynced one complete step at a time. A record is the proof
that its step is done; a step without a record (or whose files no longer match their checksums)
is captured again on resume.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

from btfrig.core.errors import InputError
from btfrig.core.io import sha256_file, write_bytes_atomic, write_json_atomic

SCAN_FORMAT = "btfrig-scan"
SCAN_FORMAT_VERSION = 1


class ScanFolderError(InputError):
    """A scan folder that is missing, of another format, or damaged."""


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


@dataclass
class JournalState:
    records: dict[int, dict] = field(default_factory=dict)
    torn_tail: bool = False        # the last line was incomplete (power lost while writing)
    bad_lines: list[int] = field(default_factory=list)


class ScanFolder:
    """One scan on disk."""

    def __init__(self, root: Path):
        self.root = Path(root)

    # -- layout --------------------------------------------------------------------------------
    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def journal_path(self) -> Path:
        return self.root / "journal.jsonl"

    @property
    def log_path(self) -> Path:
        return self.root / "scan.log"

    @property
    def btf_path(self) -> Path:
        return self.root / "btf.zarr"

    def raw_path(self, view_index: int, light_index: int, exposure_index: int) -> Path:
        return self.root / "raw" / f"v{view_index:03d}_l{light_index:03d}_e{exposure_index}.dng"

    def hdr_path(self, view_index: int, light_index: int) -> Path:
        return self.root / "hdr" / f"v{view_index:03d}_l{light_index:03d}.exr"

    # -- manifest ------------------------------------------------------------------------------
    def create(self, manifest: dict) -> None:
        if self.manifest_path.exists():
            raise ScanFolderError(f"{self.root}: a scan already exists here (use --resume to continue it)")
        for sub in ("raw", "hdr"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        doc = {"format": SCAN_FORMAT, "version": SCAN_FORMAT_VERSION,
               "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "software": software_versions(), **manifest}
        write_json_atomic(self.manifest_path, doc)

    def manifest(self) -> dict:
        try:
            doc = json.loads(self.manifest_path.read_text())
        except FileNotFoundError:
            raise ScanFolderError(f"{self.root}: no manifest.json (not a scan folder)") from None
        except json.JSONDecodeError as exc:
            raise ScanFolderError(f"{self.manifest_path}: not valid JSON ({exc})") from None
        if doc.get("format") != SCAN_FORMAT:
            raise ScanFolderError(f"{self.manifest_path}: format is {doc.get('format')!r}, expected {SCAN_FORMAT!r}")
        if int(doc.get("version", 0)) > SCAN_FORMAT_VERSION:
            raise ScanFolderError(f"{self.manifest_path}: format version {doc['version']} is newer than this btfrig")
        return doc

    # -- journal -------------------------------------------------------------------------------
    def append_record(self, record: dict) -> None:
        line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
        fd = os.open(self.journal_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)

    def read_journal(self) -> JournalState:
        st = JournalState()
        if not self.journal_path.exists():
            return st
        data = self.journal_path.read_bytes()
        lines = data.split(b"\n")
        if lines and lines[-1] != b"":
            st.torn_tail = True        # no newline: the write of this record did not complete
            lines = lines[:-1]
        for no, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                st.records[int(rec["step"])] = rec
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                st.bad_lines.append(no)
        return st

    def repair_journal(self, st: JournalState) -> None:
        """Drop a torn last line so later appends start on a fresh line."""
        if st.torn_tail:
            data = self.journal_path.read_bytes()
            keep = data[: data.rfind(b"\n") + 1]
            write_bytes_atomic(self.journal_path, keep)

    def verify_record(self, rec: dict) -> list[str]:
        """Problems with a journaled step's files (empty when every file matches its checksum)."""
        problems = []
        for f in rec.get("files", []):
            p = self.root / f["path"]
            if not p.exists():
                problems.append(f"{f['path']}: missing")
            elif sha256_file(p) != f["sha256"]:
                problems.append(f"{f['path']}: checksum mismatch")
        return problems
