"""Atomic file I/O: every file btfrig writes is written whole or not at all.

A file is written to a temporary name beside its destination (``.NAME.tmp-PID...``), flushed and
fsynced, renamed over the destination, and the directory is fsynced, so a power cut or a kill -9
leaves either the old file or the new one, never a torn one. Temporary names match
:data:`TEMP_GLOB`; a later run removes those a killed run left behind.
"""

from __future__ import annotations

import hashlib
import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from btfrig.core.errors import InputError

#: Glob of the temporary files the atomic writers create (to clean up after a killed run).
TEMP_GLOB = ".*.tmp-*"


class FileFormatError(InputError):
    """A data file (EXR, raw, JSON) that cannot be read or does not hold what it should."""


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    """fsync a directory, so a rename in it is durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a clean exit the file written there is fsynced
    and renamed to ``path`` (and the directory fsynced); on an exception it is removed.

    ``suffix`` is appended to the temporary name for writers that choose a format by extension."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}{suffix}")
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_json_atomic(path: Path, doc, indent: int | None = 2) -> None:
    """Write a JSON document (strict JSON: NaN and infinity are refused) whole or not at all."""
    text = json.dumps(doc, indent=indent, allow_nan=False)
    write_bytes_atomic(path, (text + "\n").encode())


def write_exr_atomic(path: Path, rgb: np.ndarray, valid: np.ndarray | None = None) -> None:
    """OpenEXR, half float, ZIP compression, channels R, G, B (scene-linear) and ``valid``.

    Non-finite radiance and radiance beyond the half-float range are refused (a ValueError naming
    the file), not clipped: an HDR image must not silently lose its highlights."""
    import OpenEXR

    rgb32 = np.asarray(rgb, dtype=np.float32)
    if not np.all(np.isfinite(rgb32)):
        raise ValueError(f"{path}: refusing to write non-finite radiance")
    half_max = float(np.finfo(np.float16).max)
    if float(np.abs(rgb32).max(initial=0.0)) > half_max:
        raise ValueError(f"{path}: radiance {np.abs(rgb32).max():.4g} exceeds the half-float range ({half_max}); "
                         "shorten the exposures")
    channels = {"RGB": np.ascontiguousarray(rgb32.astype(np.float16))}
    if valid is not None:
        channels["valid"] = np.ascontiguousarray(np.asarray(valid, dtype=np.float16))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path, ".exr") as tmp:
        OpenEXR.File(header, channels).write(str(tmp))


def read_exr(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(rgb float32 (H, W, 3), valid bool (H, W) or None) of an EXR written by
    :func:`write_exr_atomic` (or any EXR with an RGB layer)."""
    import OpenEXR

    try:
        f = OpenEXR.File(str(path))
        ch = f.channels()
    except Exception as exc:  # noqa: BLE001 - OpenEXR raises several types for an unreadable file
        raise FileFormatError(f"{path}: not a readable OpenEXR file ({exc})") from None
    if "RGB" not in ch:
        raise FileFormatError(f"{path}: no RGB channels (has {sorted(ch)})")
    rgb = np.asarray(ch["RGB"].pixels, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise FileFormatError(f"{path}: RGB layer has shape {rgb.shape}, expected (H, W, 3)")
    valid = np.asarray(ch["valid"].pixels) > 0.5 if "valid" in ch else None
    return rgb, valid
