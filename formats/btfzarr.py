"""The BTF cube on disk: a Zarr v3 group ``btf.zarr`` (format described in docs/formats.md).

Arrays
    ``btf``         (n_views, n_lights, H, W, 3) float16 or float32, scene-linear RGB, one image per chunk
    ``view_dirs``   (n_views, 2) float64, (theta, phi) in degrees in the sample frame
    ``light_dirs``  (n_lights, 2) float64, same convention
    ``valid``       optional (n_views, n_lights, H, W) bool, pixels that had a valid HDR value
    ``measured``    optional (n_views, n_lights) bool, images the schedule captured (a sparse
                    schedule leaves the others NaN)
    ``camera_pose_rt``, ``light_position``, ``state``, ... written by the rectifier: the pose and
                    the LED of every image (:func:`texel_directions` turns them into per-texel
                    directions); see docs/formats.md
Attributes
    ``format`` = "btfrig-btf", ``version`` = 1, ``frame`` (the sample-frame convention),
    ``pixel_pitch_mm`` (size of one rectified texel on the sample), ``units``, ``chunking`` (below)
    and free provenance.

Chunking: two layouts serve the two access patterns of the stack. ``images`` (one chunk per
image, (1, 1, H, W, 3)) is what rectification writes; ``pixelwise`` (every direction of a square
texel block per chunk, (n_views, n_lights, b, b, 3)) is what the per-texel and out-of-core model
fits read. ``btfrig rechunk`` converts between them, streaming (btfrig.scale.rechunk). The
attribute ``chunking`` = {"layout": ..., "btf": [chunk shape], "valid": [chunk shape]} records
which one a store has; a store without it (written before it existed) is one image per chunk.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

from btfrig.core.errors import InputError
from btfrig.core.limits import MAX_DIRECTIONS, MAX_DOCUMENT_BYTES, MAX_IMAGE_SIDE_PX
from btfrig.core.outputs import OutputKind, json_marker

from btfrig.formats.zarrchunks import PlainArray

if TYPE_CHECKING:
    import zarr

FORMAT_NAME = "btfrig-btf"
FORMAT_VERSION = 1
LAYOUTS = ("images", "lights", "pixelwise")
FRAME_CONVENTION = (
    "sample frame: z = surface normal, x = sample reference edge, "
    "phi counter-clockwise from +x seen from above; theta from +z; degrees"
)


class BTFFormatError(InputError):
    """A btf.zarr that is missing, of another format, or inconsistent."""


#: The root attributes that seal a store (:func:`seal_btf`): not themselves covered by a digest.
SEAL_ATTRS = ("content_sha256", "values_sha256", "attrs_sha256")


#: Bytes of one metadata document (``zarr.json``) and of one chunk file of a store read.
MAX_METADATA_BYTES = MAX_DOCUMENT_BYTES
MAX_CHUNK_BYTES = 1 << 30
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def zstd_content_size(data: bytes) -> int | None:
    """The decoded size a Zstandard frame's header declares (None when it records none):
    :func:`btfrig.formats.zarrchunks.zstd_content_size`."""
    from btfrig.formats.zarrchunks import zstd_content_size as size

    return size(data)


def _fast_read(arr, where, region=None, file_digests: dict | None = None) -> np.ndarray:
    """:func:`btfrig.formats.zarrchunks.read_region` (chunk files read directly, through the
    checked open), its refusals as a :class:`BTFFormatError` naming the chunk."""
    from btfrig.core.io import FileFormatError
    from btfrig.formats.zarrchunks import ChunkFileError, read_region as fast

    try:
        return fast(arr, region, file_digests=file_digests)
    except (ChunkFileError, FileFormatError) as exc:
        raise BTFFormatError(f"{exc}" if str(where) in str(exc) else f"{where}: {exc}") from None


def _read_key(root: Path, key: str, byte_range) -> bytes | None:
    """The bytes of one key of a store, read with the checked open (no link anywhere inside the
    store, regular files only, a FIFO refused without blocking), bounded: a document at most
    MAX_METADATA_BYTES, a chunk at most MAX_CHUNK_BYTES, and a Zstandard chunk must declare a
    decoded size of at most MAX_CHUNK_BYTES (the decoder allocates what the frame declares)."""
    from zarr.abc.store import OffsetByteRequest, RangeByteRequest, SuffixByteRequest

    from btfrig.core.io import FileFormatError, open_inside

    what = f"the store {root}"
    try:
        fd = open_inside(root, key, what, directory_is_missing=True)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        return None
    except FileFormatError as exc:
        raise BTFFormatError(str(exc)) from None
    with os.fdopen(fd, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        limit = MAX_METADATA_BYTES if key.rsplit("/", 1)[-1] == "zarr.json" else MAX_CHUNK_BYTES
        if size > limit:
            raise BTFFormatError(f"{root / key}: {size} bytes; at most {limit} are read (refused)")
        # (reads of the file's size: a read of the bound would allocate the bound)
        if byte_range is None:
            data = f.read(size + 1)
        elif isinstance(byte_range, RangeByteRequest):
            f.seek(byte_range.start)
            data = f.read(max(0, min(byte_range.end, size + 1) - byte_range.start))
        elif isinstance(byte_range, OffsetByteRequest):
            f.seek(byte_range.offset)
            data = f.read(max(0, size + 1 - byte_range.offset))
        elif isinstance(byte_range, SuffixByteRequest):
            f.seek(max(0, size - byte_range.suffix))
            data = f.read(min(size, byte_range.suffix) + 1)
        else:
            raise TypeError(f"unexpected byte range {byte_range!r}")
    if len(data) > limit or (byte_range is None and len(data) > size):
        raise BTFFormatError(f"{root / key}: grew while it was read (refused)")
    if byte_range is None and data.startswith(_ZSTD_MAGIC):
        declared = zstd_content_size(data)
        if declared is None or declared > MAX_CHUNK_BYTES:
            raise BTFFormatError(f"{root / key}: a Zstandard chunk declaring "
                                 f"{'no' if declared is None else declared} decoded bytes (refused before decoding)")
    return data


def _checked_store_class():
    import asyncio

    from zarr.core.buffer.core import default_buffer_prototype
    from zarr.storage import LocalStore

    class CheckedStore(LocalStore):
        """A read-only local Zarr store whose every read goes through :func:`_read_key`."""

        def get_sync(self, key, *, prototype=None, byte_range=None):
            prototype = prototype or default_buffer_prototype()
            self._ensure_open_sync()
            data = _read_key(self.root, key, byte_range)
            return None if data is None else prototype.buffer.from_bytes(data)

        async def get(self, key, prototype=None, byte_range=None):
            prototype = prototype or default_buffer_prototype()
            await self._ensure_open()
            data = await asyncio.to_thread(_read_key, self.root, key, byte_range)
            return None if data is None else prototype.buffer.from_bytes(data)

        async def get_partial_values(self, prototype, key_ranges):
            out = []
            for key, byte_range in key_ranges:
                data = await asyncio.to_thread(_read_key, self.root, key, byte_range)
                out.append(None if data is None else prototype.buffer.from_bytes(data))
            return out

        async def exists(self, key):
            return await asyncio.to_thread(_key_size, self.root, key) is not None

        async def getsize(self, key):
            size = await asyncio.to_thread(_key_size, self.root, key)
            if size is None:
                raise FileNotFoundError(key)
            return size

        async def list(self):
            for key in await asyncio.to_thread(_keys, self.root, ""):
                yield key

        async def list_prefix(self, prefix):
            for key in await asyncio.to_thread(_keys, self.root, prefix.rstrip("/")):
                yield key

    return CheckedStore


def _key_size(root: Path, key: str) -> int | None:
    """The size of a key's file (None when there is none), looked up with the checked open."""
    from btfrig.core.io import FileFormatError, open_inside

    try:
        fd = open_inside(root, key, f"the store {root}", directory_is_missing=True)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        return None
    except FileFormatError as exc:
        raise BTFFormatError(str(exc)) from None
    try:
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


def _keys(root: Path, prefix: str) -> list[str]:
    """Every key under ``prefix``, listed without following a link (one refused)."""
    from btfrig.core.io import FileFormatError, walk_inside

    try:
        names = walk_inside(root, f"the store {root}")
    except FileFormatError as exc:
        raise BTFFormatError(str(exc)) from None
    return [n for n in names if not prefix or n.startswith(prefix + "/")]


_STORE_CLASS: list = []


def checked_store(path: Path):
    """A read-only Zarr store of the btf.zarr at ``path`` read with the checked open."""
    if not _STORE_CLASS:
        _STORE_CLASS.append(_checked_store_class())
    return _STORE_CLASS[0](Path(path), read_only=True)


#: Chunks tried one by one to name the one that cannot be decoded.
_MAX_CHUNKS_LOCATED = 100_000


def _bad_chunk(arr, region) -> str | None:
    """The key of the first chunk of ``region`` that cannot be decoded (None if each reads)."""
    sel = region if isinstance(region, tuple) else (region,)
    sel = sel + (slice(None),) * (arr.ndim - len(sel))
    ranges = []
    for s_, n, c in zip(sel, arr.shape, arr.chunks):
        if isinstance(s_, (int, np.integer)):
            i = int(s_) % n if n else 0
            ranges.append(range(i // c, i // c + 1))
        elif isinstance(s_, slice) and s_.step in (None, 1):
            a, b, _ = s_.indices(n)
            ranges.append(range(a // c, max(a // c, (b - 1) // c) + 1) if b > a else range(0))
        else:
            ranges.append(range(0, -(-n // c)))
    for k, idx in enumerate(product(*ranges)):
        if k >= _MAX_CHUNKS_LOCATED:
            return None
        try:
            arr[tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(idx, arr.chunks, arr.shape))]
        except BTFFormatError:
            raise
        except Exception:  # noqa: BLE001 - the decoder's error, reported by the caller
            return "c/" + "/".join(map(str, idx))
    return None


def read_region(arr, region, where) -> np.ndarray:
    """``arr[region]``, with a chunk that cannot be decoded (truncated, garbage: the codec's
    error) reported as a :class:`BTFFormatError` naming the array and the chunk, not a
    traceback."""
    try:
        return arr[region]
    except (BTFFormatError, MemoryError):
        raise
    except (RuntimeError, ValueError, TypeError, OSError, IndexError, KeyError, EOFError) as exc:
        try:
            bad = _bad_chunk(arr, region)
        except BTFFormatError:
            raise
        except Exception:  # noqa: BLE001 - locating the chunk is best effort
            bad = None
        raise BTFFormatError(f"{where}{'/' + bad if bad else ''}: a chunk cannot be decoded ({type(exc).__name__}: "
                             f"{str(exc)[:200]}); the store is damaged (write it again: rectify, import or "
                             "rechunk from a good copy)") from None


class CheckedArray:
    """A Zarr array of a btf.zarr whose reads (``arr[...]``) report an undecodable chunk as a
    :class:`BTFFormatError` (:func:`read_region`); everything else is the array's."""

    def __init__(self, arr, where):
        self._arr = arr
        self._where = str(where)

    def __getitem__(self, region):
        return read_region(self._arr, region, self._where)

    def __getattr__(self, name):
        return getattr(self._arr, name)

    def __len__(self):
        return len(self._arr)

    def __array__(self, dtype=None, copy=None):
        a = np.asarray(self[...])
        return a if dtype is None else a.astype(dtype)

    def __repr__(self):
        return f"CheckedArray({self._arr!r})"


def open_store(path: Path, mode: str = "r") -> zarr.Group:
    """The Zarr group of a btf.zarr (after finishing an interrupted swap of it); read-only
    (``mode`` "r") through the checked open (:func:`_read_key`)."""
    import zarr

    from btfrig.core.io import recover_swap

    path = Path(path)
    recover_swap(path)
    if os.path.islink(path):
        raise BTFFormatError(f"{path}: a symbolic link, not a btf.zarr of its own (refused)")
    try:
        if mode == "r":
            return zarr.open_group(store=checked_store(path), mode="r")
        return zarr.open_group(str(path), mode=mode)
    except BTFFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - zarr raises several types for a non-group
        raise BTFFormatError(f"{path}: not a Zarr group ({exc})") from None


def store_attributes(path: Path, max_bytes: int = 256 << 20) -> dict:
    """The root attributes of a btf.zarr, read from its ``zarr.json`` as untrusted input (the
    checked open: no link, a regular file of at most ``max_bytes``; strict JSON) without opening
    the store. Raises :class:`BTFFormatError` naming the file (``FileNotFoundError`` when there
    is no store)."""
    from btfrig.core.io import FileFormatError, parse_json, read_regular_file

    meta = Path(path) / "zarr.json"
    try:
        doc = parse_json(read_regular_file(meta, max_bytes), meta)
    except FileNotFoundError:
        raise
    except (OSError, FileFormatError) as exc:
        raise BTFFormatError(f"{meta}: {exc}") from None
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    if not isinstance(attrs, dict):
        raise BTFFormatError(f"{meta}: no attributes (not a Zarr v3 group)")
    return attrs


#: What ``--force`` may replace with a new btf.zarr: a btf.zarr (core's output rule).
BTF_OUTPUT = OutputKind("btf.zarr", lambda p: json_marker(p, "zarr.json", ("attributes", "format"), FORMAT_NAME))


#: The root of a btf.zarr of a scan with a scale dimension (a schedule's ``[scale]``): a group
#: whose ``scales`` attribute names the joint, its units and settings and the group of each scale,
#: each of them a btf.zarr of its own (``btf.zarr/s0``, ``btf.zarr/s1``, ...; docs/formats.md).
SCALES_FORMAT = "btfrig-btf-scales"
SCALES_VERSION = 1
#: What a rectification may replace with a new btf.zarr of scales.
BTF_SCALES_OUTPUT = OutputKind("btf.zarr of scales",
                               lambda p: json_marker(p, "zarr.json", ("attributes", "format"), SCALES_FORMAT))


def scale_group(index: int) -> str:
    """The name of scale ``index``'s group in a btf.zarr of scales."""
    return f"s{int(index)}"


def scales_attr(joint: str, units: str, settings: list[float]) -> dict:
    """The ``scales`` attribute of a btf.zarr of scales."""
    return {"joint": joint, "units": units, "settings": [float(v) for v in settings],
            "groups": [scale_group(k) for k in range(len(settings))]}


def write_scales_root(path: Path, scales: dict) -> None:
    """A new, empty btf.zarr of scales at ``path`` (replacing what is there, atomically): the root
    group and its attributes; each scale's store is written into it afterwards."""
    import zarr

    from btfrig.core.io import atomic_dir

    with atomic_dir(Path(path)) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs.update({"format": SCALES_FORMAT, "version": SCALES_VERSION, "frame": FRAME_CONVENTION,
                           "scales": scales})


def scales_of(path: Path) -> dict | None:
    """The ``scales`` attribute of a btf.zarr of scales (checked: a joint, units, as many distinct
    finite settings as groups, the groups named ``s0``, ``s1``, ...), or None for a btf.zarr of one
    scale (or no store). Raises :class:`BTFFormatError` naming the attribute at fault."""
    attrs = _plain_group_attrs(Path(path))       # (None: no group btfrig reads; open_btf says why)
    if attrs is None or attrs.get("format") != SCALES_FORMAT:
        return None
    where = Path(path) / "zarr.json"
    version = attrs.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= SCALES_VERSION:
        raise BTFFormatError(f"{where}: attribute 'version' is {str(version)[:40]!r}; this btfrig reads "
                             f"{SCALES_FORMAT} version {SCALES_VERSION}")
    sc = attrs.get("scales")
    ok = (isinstance(sc, dict) and isinstance(sc.get("joint"), str) and sc.get("units") in ("mm", "deg")
          and isinstance(sc.get("settings"), list) and 0 < len(sc["settings"]) <= 1000
          and all(_number(v) and math.isfinite(v) for v in sc["settings"])
          and len(set(sc["settings"])) == len(sc["settings"])
          and sc.get("groups") == [scale_group(k) for k in range(len(sc["settings"]))])
    if not ok:
        raise BTFFormatError(f"{where}: attribute 'scales' is {str(sc)[:120]}; expected {{'joint': name, 'units': "
                             "'mm' | 'deg', 'settings': [distinct numbers], 'groups': ['s0', 's1', ...]}")
    return sc


def scale_path(path: Path, scale: int) -> Path:
    """The store of scale ``scale`` of the btf.zarr of scales ``path`` (checked: the store has
    scales, and that one)."""
    sc = scales_of(path)
    if sc is None:
        raise BTFFormatError(f"{path}: a btf.zarr of one scale (no scale dimension); scale {scale} asked for")
    n = len(sc["settings"])
    if not (isinstance(scale, int) and 0 <= scale < n):
        raise BTFFormatError(f"{path}: scale {scale} asked for; the store has {n} scales (0..{n - 1}: "
                             f"{sc['joint']} at {', '.join(f'{v:g}' for v in sc['settings'])} {sc['units']})")
    return Path(path) / scale_group(scale)


#: ``units`` of a btf.zarr on the reflectance scale of a radiometric calibration.
REFLECTANCE_UNITS = "reflectance"


@dataclass
class BTFData:
    """A BTF held in memory or lazily (``btf`` may be a zarr array: index it to read)."""

    btf: np.ndarray
    view_dirs: np.ndarray
    light_dirs: np.ndarray
    pixel_pitch_mm: float
    attrs: dict = field(default_factory=dict)
    valid: np.ndarray | None = None
    measured: np.ndarray | None = None
    #: name -> :func:`array_fingerprint` of arrays fingerprinted while they were read
    #: (``open_btf(..., fingerprint=True)``), for :func:`values_digest` without a second read
    fingerprints: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.btf.shape)

    @property
    def reflectance(self) -> bool:
        """Whether the values are on a radiometric calibration's reflectance scale (a texel is the
        radiance relative to a perfect diffuse white under the same light)."""
        return self.attrs.get("units") == REFLECTANCE_UNITS


def create_btf(path: Path, n_views: int, n_lights: int, height: int, width: int,
               view_dirs: np.ndarray, light_dirs: np.ndarray, pixel_pitch_mm: float,
               dtype: str = "float16", attrs: dict | None = None, with_valid: bool = True,
               layout: str = "images", block: int | None = None) -> zarr.Group:
    """Create an empty ``btf.zarr``: to be filled image by image (``layout='images'``, one chunk per
    image) or texel block by texel block (``'pixelwise'``, ``block`` x ``block`` texels with every
    direction per chunk; default :func:`default_block`)."""
    view_dirs = np.asarray(view_dirs, dtype=np.float64)
    light_dirs = np.asarray(light_dirs, dtype=np.float64)
    if view_dirs.shape != (n_views, 2) or light_dirs.shape != (n_lights, 2):
        raise BTFFormatError(
            f"{path}: direction tables must be ({n_views}, 2) and ({n_lights}, 2), "
            f"got {view_dirs.shape} and {light_dirs.shape}")
    if dtype not in ("float16", "float32"):
        raise BTFFormatError(f"{path}: dtype must be float16 or float32, got {dtype!r}")
    import zarr

    chunks = layout_chunks(layout, (n_views, n_lights, height, width, 3), np.dtype(dtype).itemsize, block)
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    # a 'lights' store is written in whole chunks: skip zarr's test of every chunk against the NaN
    # fill value (np.array_equal with equal_nan: a sixth of a streamed import's time)
    config = {"write_empty_chunks": True} if layout == "lights" else None
    root.create_array("btf", shape=(n_views, n_lights, height, width, 3), dtype=dtype,
                      chunks=chunks, fill_value=np.nan, config=config)
    root.create_array("view_dirs", data=view_dirs)
    root.create_array("light_dirs", data=light_dirs)
    if with_valid:
        root.create_array("valid", shape=(n_views, n_lights, height, width), dtype="bool",
                          chunks=chunks[:4], fill_value=False, config=config)
    root.attrs.update({
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "frame": FRAME_CONVENTION,
        "pixel_pitch_mm": float(pixel_pitch_mm),
        "units": "scene-linear radiance, relative",
        **(attrs or {}),
        "chunking": chunking_attr(layout, chunks, with_valid),
    })
    return root


def content_digest(path: Path, known: dict | None = None) -> str:
    """SHA-256 over a ``btf.zarr``'s content: every file of the store (array metadata and chunks,
    by relative path) except the root ``zarr.json``, which holds the attributes and so the digest
    itself (the attributes have their own, :func:`attrs_digest`). Symbolic links and special files
    in the store are refused, never followed.

    The store is listed with ``os.scandir`` (one call per directory, the entry types without a
    stat each) and each small file read whole with plain ``os`` calls (a store of one chunk per
    image has thousands of files of a few KB: the per-file cost is what counts). ``known``
    (relative path -> hex SHA-256, the ``file_digests`` of
    :func:`btfrig.formats.zarrchunks.write_region` or of a read, :func:`values_digest`): files
    just written or read and hashed, taken as they were then (the listing still refuses links
    and special files)."""
    import os

    from btfrig.core.io import FileFormatError, read_regular_bytes, sha256_file

    root = str(Path(path))
    entries: list[tuple[str, str, bool]] = []       # (relative path, absolute path, small)
    known = known or {}
    stack = [("", root)]
    while stack:
        rel_dir, abs_dir = stack.pop()
        try:
            it = os.scandir(abs_dir)
        except OSError as exc:
            raise BTFFormatError(f"{abs_dir}: cannot list ({exc.strerror or exc})") from None
        with it:
            for e in it:
                rel = rel_dir + e.name
                if e.is_symlink():
                    raise BTFFormatError(f"{e.path}: a symbolic link in the store (refused)")
                if e.is_dir(follow_symlinks=False):
                    stack.append((rel + os.sep, e.path))
                elif rel != "zarr.json":
                    # (a file just hashed needs no stat: its digest is known)
                    small = rel not in known and e.is_file(follow_symlinks=False) \
                        and e.stat(follow_symlinks=False).st_size <= (1 << 20)
                    entries.append((rel, e.path, small))
    entries.sort()
    h = hashlib.sha256()
    try:
        for rel, abs_path, small in entries:
            if rel in known:
                digest = known[rel]
            elif small:
                try:
                    digest = hashlib.sha256(read_regular_bytes(abs_path, 1 << 20)).hexdigest()
                except FileFormatError:
                    digest = sha256_file(Path(abs_path))   # it grew since the listing: read it in blocks
            else:
                digest = sha256_file(Path(abs_path))       # (a FIFO or a device is refused, not read)
            h.update(f"{rel}\0{digest}\n".encode())
    except FileFormatError as exc:
        raise BTFFormatError(str(exc)) from None
    return h.hexdigest()


#: side of the canonical texel tile of the value digest
VALUE_TILE = 16
#: arrays up to this many elements are digested whole (direction tables, poses, flags)
_WHOLE_ELEMENTS = 1 << 22
VALUES_DIGEST_SCHEME = "btfrig-values-v1"


#: bytes the value digest reads at a time (whole chunks along the leading axes up to this)
_DIGEST_READ_BYTES = 64 << 20


def _digest_regions(shape, chunks, tile, itemsize):
    """Read regions of an array for the value digest, each made of whole chunks and whole
    canonical units (a unit never straddles two regions): whole along every axis but the
    leading ones, as many whole chunks of axis 0 (then axis 1) as fit in 64 MiB; when a single
    index of axes 0 and 1 is still larger (a texel-block layout: every direction in a chunk),
    bands of rows of the least common multiple of the chunk and the tile height instead."""
    row = math.prod(shape[1:]) * itemsize
    if chunks[0] * row <= _DIGEST_READ_BYTES or shape[2] <= tile:
        step = chunks[0] * max(1, _DIGEST_READ_BYTES // max(1, chunks[0] * row))
        for v0 in range(0, shape[0], step):
            yield (slice(v0, min(v0 + step, shape[0])),) + tuple(slice(0, n) for n in shape[1:])
        return
    cell = math.prod(shape[2:]) * itemsize            # one index of axes 0 and 1: whole images
    if chunks[0] * chunks[1] * cell <= _DIGEST_READ_BYTES:
        # one chunk of axis 0 is still too large (a full-size view of one image or a block of
        # lights per chunk): whole chunks of axis 1 within it
        step = chunks[1] * max(1, _DIGEST_READ_BYTES // max(1, chunks[0] * chunks[1] * cell))
        for v0 in range(0, shape[0], chunks[0]):
            for l0 in range(0, shape[1], step):
                yield (slice(v0, min(v0 + chunks[0], shape[0])), slice(l0, min(l0 + step, shape[1]))) + \
                    tuple(slice(0, n) for n in shape[2:])
        return
    band = math.lcm(chunks[2], tile)
    per_band = math.prod(shape[:2]) * band * math.prod(shape[3:]) * itemsize
    band *= max(1, _DIGEST_READ_BYTES // max(1, per_band))
    for r0 in range(0, shape[2], band):
        yield (slice(0, shape[0]), slice(0, shape[1]), slice(r0, min(r0 + band, shape[2]))) + \
            tuple(slice(0, n) for n in shape[3:])


def _units_sum(data: np.ndarray, origin: tuple[int, ...], tile: int) -> int:
    """Sum over the canonical units of ``data`` (a region of the array at ``origin``, whole along
    axes 3 on, tile-aligned along axis 2) of int(SHA-256(position, bytes)) (see
    :func:`array_fingerprint`). One contiguous copy per tile position, then one hash per unit."""
    a, b, H, W = data.shape[:4]
    acc = 0
    pos = np.empty((a, b, 4), np.uint64)
    pos[..., 0] = origin[0] + np.arange(a)[:, None]
    pos[..., 1] = origin[1] + np.arange(b)[None, :]
    sha = hashlib.sha256
    for r0 in range(0, H, tile):
        for c0 in range(0, W, tile):
            block = np.ascontiguousarray(data[:, :, r0:r0 + tile, c0:c0 + tile])
            n = block[0, 0].nbytes if a and b else 0
            pos[..., 2] = (origin[2] + r0) // tile
            pos[..., 3] = (origin[3] + c0) // tile
            pm = memoryview(pos.tobytes())
            dm = memoryview(block.reshape(-1).view(np.uint8))
            for k in range(a * b):
                u = sha(pm[32 * k:32 * k + 32])
                u.update(dm[n * k:n * k + n])
                acc += int.from_bytes(u.digest(), "little")
    return acc


def units_sum(data: np.ndarray, origin: tuple[int, ...], tile: int = VALUE_TILE) -> int:
    """The sum of the canonical units (:func:`array_fingerprint`) of ``data``, a block of an
    array at ``origin`` (whole along axes 3 on, tile-aligned along axis 2): the fingerprints of
    blocks written by separate processes add up (:func:`fingerprint_of_sums`), so a writer can
    seal a store from what it wrote, without reading it back."""
    return _units_sum(np.asarray(data), tuple(int(o) for o in origin), tile)


def fingerprint_of_sums(dtype, shape, total: int, tile: int = VALUE_TILE) -> str | None:
    """:func:`array_fingerprint` of an array of ``dtype`` and ``shape`` whose units sum to
    ``total`` (:func:`units_sum` over blocks covering it once); None for an array small enough to
    be hashed whole (its fingerprint is not a sum of units)."""
    shape = tuple(int(n) for n in shape)
    if math.prod(shape) <= _WHOLE_ELEMENTS or len(shape) < 4:
        return None
    h = hashlib.sha256(f"{np.dtype(dtype).str}|{list(shape)}|{tile}\n".encode())
    h.update((total % (1 << 256)).to_bytes(32, "little"))
    return h.hexdigest()


def array_fingerprint(arr, tile: int = VALUE_TILE, file_digests: dict | None = None) -> str:
    """A SHA-256 of one array's values that does not depend on how it is chunked or compressed.

    An array of up to 2^22 elements is hashed whole (C order). A larger one (n_0, n_1, H, W, ...)
    is cut into canonical units (one index of each leading axis, a ``tile`` x ``tile`` texel tile,
    everything after): each unit's SHA-256 covers its position (four uint64: the two leading
    indices and the tile's row and column) and its bytes in C order, and the units are combined
    by their sum modulo 2^256 (order-free, so any chunk order and layout give the same
    fingerprint). ``arr`` is a zarr array (read in large regions of whole chunks,
    :func:`btfrig.formats.zarrchunks.read_region`) or a numpy array already in memory (the same
    fingerprint without a second read). ``file_digests``: filled with the SHA-256 of the chunk
    files read (:func:`btfrig.formats.zarrchunks.read_region`)."""
    h = hashlib.sha256(f"{arr.dtype.str}|{list(arr.shape)}|{tile}\n".encode())
    where = getattr(arr, "_where", "array")
    shape = tuple(int(n) for n in arr.shape)
    in_memory = isinstance(arr, np.ndarray)
    if math.prod(shape) <= _WHOLE_ELEMENTS or len(shape) < 4:
        h.update(np.ascontiguousarray(arr if in_memory else _fast_read(arr, where, file_digests=file_digests)).tobytes())
        return h.hexdigest()
    if in_memory:
        acc = _units_sum(arr, (0,) * len(shape), tile)
    else:
        acc = 0
        for region in _digest_regions(shape, tuple(int(c) for c in arr.chunks), tile, arr.dtype.itemsize):
            acc += _units_sum(_fast_read(arr, where, region, file_digests), tuple(s.start for s in region), tile)
    h.update((acc % (1 << 256)).to_bytes(32, "little"))
    return h.hexdigest()


def values_digest(path: Path, fingerprints: dict | None = None, file_digests: dict | None = None) -> str:
    """SHA-256 over the values of every array of a ``btf.zarr`` (by name, dtype, shape and
    :func:`array_fingerprint`), independent of chunking and compression: a rechunked store has
    the same one. ``fingerprints`` (name -> fingerprint) supplies arrays already digested. A
    store of the plain layout (:func:`_plain_arrays`) is read without zarr. ``file_digests``:
    filled with the SHA-256 of every chunk file read directly, for :func:`content_digest`'s
    ``known`` (``btfrig verify`` needs both digests: each chunk file is read once)."""
    path = Path(path)
    fps = dict(fingerprints or {})
    arrays = _plain_arrays(path)
    if arrays is None:
        root = open_store(path)
        arrays = [(name, CheckedArray(arr, f"{path}/{name}")) for name, arr in sorted(root.arrays())]
    h = hashlib.sha256(f"{VALUES_DIGEST_SCHEME}\n".encode())
    for name, arr in arrays:
        fp = fps.get(name) or array_fingerprint(arr, file_digests=file_digests)
        h.update(f"{name}\0{fp}\n".encode())
    return h.hexdigest()


def _plain_arrays(path: Path) -> list | None:
    """The arrays at the top of a store (zarr's ``group.arrays()``: every entry holding a
    ``zarr.json`` of an array), sorted by name, as :class:`PlainArray`; None when the group or
    one of them is not of the plain layout, or the listing finds a link or a special file (zarr
    opens the store and reports it)."""
    import stat

    from btfrig.core.io import FileFormatError, parse_json, read_inside, recover_swap
    from btfrig.formats.zarrchunks import plain_from_doc

    recover_swap(path)
    if os.path.islink(path) or _plain_group_attrs(path) is None:
        return None
    out = []
    try:
        with os.scandir(path) as it:
            entries = sorted(it, key=lambda e: e.name)
    except OSError:
        return None
    for e in entries:
        if e.is_symlink():
            return None
        if not e.is_dir(follow_symlinks=False):
            if not stat.S_ISREG(e.stat(follow_symlinks=False).st_mode):
                return None
            continue
        try:
            doc = parse_json(read_inside(path, f"{e.name}/zarr.json", MAX_METADATA_BYTES), f"{e.path}/zarr.json")
        except (FileNotFoundError, NotADirectoryError):
            continue                         # not a node (zarr lists only what has a zarr.json)
        except (FileFormatError, OSError):
            return None
        if isinstance(doc, dict) and doc.get("node_type") == "group":
            continue
        try:
            arr = plain_from_doc(path, e.name, doc)
        except (KeyError, TypeError, ValueError, AttributeError):
            arr = None
        if arr is None:
            return None
        out.append((e.name, arr))
    return out


ATTRS_DIGEST_SCHEME = "btfrig-attrs-v1"


def attrs_digest(attrs: dict) -> str:
    """SHA-256 over a store's root attributes (all of them but the seal's own, SEAL_ATTRS:
    ``units``, ``pixel_pitch_mm``, ``camera_model``, ``sample_size_mm``, ``chunking``,
    ``registration``, the sources, ...), as canonical JSON (sorted keys, no spaces)."""
    doc = {k: v for k, v in attrs.items() if k not in SEAL_ATTRS}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(f"{ATTRS_DIGEST_SCHEME}\n{text}".encode()).hexdigest()


def seal_btf(path: Path, fingerprints: dict | None = None, file_digests: dict | None = None) -> str:
    """Record the store's :func:`content_digest` in its ``content_sha256`` attribute, its
    :func:`values_digest` in ``values_sha256`` and its :func:`attrs_digest` in ``attrs_sha256``
    (after the last write), so ``btfrig verify`` and the models fitted from it can tell it was
    not changed: the files, the values whatever the chunking, and the attributes. Returns the
    content digest. (A store sealed before ``attrs_sha256`` existed still verifies by the other
    two.) ``fingerprints`` and ``file_digests``: what the writer computed from the bytes it wrote
    (:func:`values_digest`, :func:`content_digest`), so sealing does not read them again."""
    import zarr

    vdig = values_digest(path, fingerprints)
    root = zarr.open_group(str(path), mode="r+")
    digest = content_digest(path, file_digests)
    adig = attrs_digest(dict(root.attrs))
    root.attrs.update({"values_sha256": vdig, "content_sha256": digest, "attrs_sha256": adig})
    return digest


def chunking_attr(layout: str, chunks, with_valid: bool = True) -> dict:
    """The ``chunking`` attribute for a layout (``images`` or ``pixelwise``) and its btf chunks."""
    if layout not in LAYOUTS:
        raise BTFFormatError(f"chunk layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    chunks = [int(c) for c in chunks]
    out = {"layout": layout, "btf": chunks}
    if with_valid:
        out["valid"] = chunks[:4]
    return out


#: uncompressed bytes a pixelwise chunk aims at (a texel block with every direction)
PIXELWISE_CHUNK_BYTES = 32 * 2 ** 20
#: uncompressed bytes a ``lights`` chunk (a block of lights of one view) aims at
LIGHTS_CHUNK_BYTES = 16 * 2 ** 20


def default_light_block(n_lights: int, itemsize: int, height: int, width: int) -> int:
    """Lights per chunk of the ``lights`` layout: as many whole images of one view as fit in
    LIGHTS_CHUNK_BYTES (400 x 400 float16: 17; 48 x 48: every light of a 151-light dome), at least
    1 and at most ``n_lights``. An importer writes whole chunks, a block of lights at a time: one
    chunk file per image is what made a streamed import of small images slow (22801 files)."""
    per_image = max(1, height * width * 3 * itemsize)
    return int(max(1, min(n_lights, LIGHTS_CHUNK_BYTES // per_image)))


def default_block(n_views: int, n_lights: int, itemsize: int, height: int, width: int) -> int:
    """Side b of the square texel block of a pixelwise chunk: the largest power of two with
    n_views n_lights b^2 3 itemsize <= 32 MiB (81 x 81 directions: 16 in float32 and float16),
    at least 1 and at most the image's larger side."""
    per_texel = n_views * n_lights * 3 * itemsize
    b = 1
    while 4 * b * b * per_texel <= PIXELWISE_CHUNK_BYTES and b < max(height, width):
        b *= 2
    return b


def layout_chunks(layout: str, shape, itemsize: int, block: int | None = None) -> tuple[int, ...]:
    """Chunk shape of the btf array (n_v, n_i, H, W, 3) in a layout."""
    nv, nl, h, w, _ = shape
    if layout == "images":
        return (1, 1, h, w, 3)
    if layout == "lights":
        b = int(block) if block else default_light_block(nl, itemsize, h, w)
        if b < 1:
            raise BTFFormatError(f"lights per chunk must be >= 1, got {block}")
        return (1, min(b, nl), h, w, 3)
    if layout == "pixelwise":
        b = int(block) if block else default_block(nv, nl, itemsize, h, w)
        if b < 1:
            raise BTFFormatError(f"texel block must be >= 1, got {block}")
        return (nv, nl, min(b, h), min(b, w), 3)
    raise BTFFormatError(f"chunk layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")


def chunk_layout(attrs: dict) -> str:
    """The layout a store's attributes record (``images`` when it predates the attribute)."""
    layout = (attrs.get("chunking") or {}).get("layout", "images")
    if layout not in LAYOUTS:
        raise BTFFormatError(f"attribute chunking.layout is {layout!r}, expected one of {', '.join(LAYOUTS)}")
    return layout


def write_btf(path: Path, btf: np.ndarray, view_dirs: np.ndarray, light_dirs: np.ndarray,
              pixel_pitch_mm: float, dtype: str = "float32", attrs: dict | None = None,
              valid: np.ndarray | None = None, layout: str = "images", block: int | None = None) -> None:
    """Write a whole in-memory BTF (n_views, n_lights, H, W, 3) to ``path``, chunked in ``layout``
    (:func:`layout_chunks`: ``images``, one chunk per image; ``lights``, a block of lights of one
    view per chunk, far fewer files for small images; ``pixelwise``, texel blocks)."""
    btf = np.asarray(btf)
    if btf.ndim != 5 or btf.shape[-1] != 3:
        raise BTFFormatError(f"{path}: btf must be (n_views, n_lights, H, W, 3), got {btf.shape}")
    nv, nl, h, w, _ = btf.shape
    root = create_btf(path, nv, nl, h, w, view_dirs, light_dirs, pixel_pitch_mm, dtype, attrs,
                      with_valid=valid is not None, layout=layout, block=block)
    from btfrig.formats.zarrchunks import write_region

    data = btf.astype(dtype, copy=False)
    write_region(root["btf"], data)
    fps = {"btf": array_fingerprint(data)}
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        write_region(root["valid"], v)
        fps["valid"] = array_fingerprint(v)
    seal_btf(path, fps)


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_attrs(attrs: dict, where) -> None:
    """The root attributes btfrig reads, typed: a :class:`BTFFormatError` naming the attribute
    for one of the wrong type or value (an edited store), before anything uses it."""
    if attrs.get("format") != FORMAT_NAME:
        raise BTFFormatError(f"{where}: attribute 'format' is {str(attrs.get('format'))[:60]!r}, "
                             f"expected {FORMAT_NAME!r}")
    version = attrs.get("version", 1)
    if not isinstance(version, int) or isinstance(version, bool):
        raise BTFFormatError(f"{where}: attribute 'version' is {str(version)[:40]!r}, not an integer")
    if version > FORMAT_VERSION:
        raise BTFFormatError(f"{where}: format version {version} is newer than this btfrig reads ({FORMAT_VERSION})")
    pitch = attrs.get("pixel_pitch_mm", float("nan"))
    if not _number(pitch) or (math.isfinite(pitch) and pitch <= 0) or math.isinf(pitch):
        raise BTFFormatError(f"{where}: attribute 'pixel_pitch_mm' is {str(pitch)[:40]!r}; a positive number "
                             "(or NaN: unknown) is expected")
    for key, kind in (("units", str), ("frame", str), ("directions", str), ("camera_model", dict),
                      ("registration", list), ("sources", list), ("rectified", dict),
                      ("content_sha256", str), ("values_sha256", str), ("attrs_sha256", str)):
        if key in attrs and not isinstance(attrs[key], kind):
            raise BTFFormatError(f"{where}: attribute {key!r} is a {type(attrs[key]).__name__}, "
                                 f"expected a {kind.__name__}")
    if "sample_size_mm" in attrs:
        size = attrs["sample_size_mm"]
        if not (isinstance(size, list) and len(size) == 2 and all(_number(x) and math.isfinite(x) and x > 0
                                                                   for x in size)):
            raise BTFFormatError(f"{where}: attribute 'sample_size_mm' is {str(size)[:60]}; two positive "
                                 "millimetres are expected")
    if "chunking" in attrs:
        ch = attrs["chunking"]
        if not (isinstance(ch, dict) and ch.get("layout") in LAYOUTS
                and all(isinstance(ch.get(k, []), list) and all(isinstance(c, int) and not isinstance(c, bool)
                                                               for c in ch.get(k, [])) for k in ("btf", "valid"))):
            raise BTFFormatError(f"{where}: attribute 'chunking' is {str(ch)[:80]}; expected "
                                 "{'layout': 'images' | 'pixelwise', 'btf': [chunk shape], 'valid': [...]}")
    for name in ("registration", "sources"):
        if any(not isinstance(r, dict) for r in attrs.get(name) or []):
            raise BTFFormatError(f"{where}: attribute {name!r} holds an entry that is not an object")


def _checked_table(root, name: str, where, expect: tuple, dtype=np.float64) -> np.ndarray:
    """A small array of the store (a direction table, ``measured``), of the ``expect``ed shape
    (checked before it is read), numeric (or bool) and finite."""
    arr = root[name]
    if not _is_array(arr) or tuple(arr.shape) != expect:
        got = tuple(arr.shape) if _is_array(arr) else "a group"
        raise BTFFormatError(f"{where}: array {name!r} has shape {got}, expected {expect}")
    if arr.dtype.kind not in ("b" if dtype is bool else "fiu"):
        raise BTFFormatError(f"{where}: array {name!r} has dtype {arr.dtype}, expected "
                             f"{'bool' if dtype is bool else 'numbers'}")
    out = np.asarray(_fast_read(arr, f"{where}/{name}") if isinstance(arr, PlainArray)
                     else read_region(arr, ..., f"{where}/{name}"), dtype=dtype)
    if dtype is not bool and not np.all(np.isfinite(out)):
        raise BTFFormatError(f"{where}: array {name!r} holds non-finite values")
    return out


def _is_array(node) -> bool:
    """Whether a node of a store is an array (zarr's, or a :class:`PlainArray` read without zarr)."""
    if isinstance(node, PlainArray):
        return True
    import zarr

    return isinstance(node, zarr.Array)


def _plain_group_attrs(path: Path) -> dict | None:
    """The root attributes of a Zarr v3 group from its ``zarr.json`` (checked open, strict
    JSON), or None for anything else (zarr reads it and says what is wrong)."""
    from btfrig.core.io import FileFormatError, parse_json, read_inside

    try:
        doc = parse_json(read_inside(path, "zarr.json", MAX_METADATA_BYTES), path / "zarr.json", allow_constants=True)
    except (FileFormatError, OSError):
        return None
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or doc.get("node_type") != "group" \
            or doc.get("consolidated_metadata") is not None or not isinstance(doc.get("attributes", {}), dict):
        return None
    return dict(doc.get("attributes", {}))


def _plain_nodes(path: Path) -> tuple[dict, dict] | None:
    """(root attributes, name -> :class:`PlainArray` of the arrays open_btf reads) of a store
    of the plain layout, read without zarr; None when the group or one of those arrays is not
    (then zarr opens the store)."""
    from btfrig.formats.zarrchunks import plain_array

    attrs = _plain_group_attrs(path)
    if attrs is None:
        return None
    nodes = {}
    for name in ("btf", "view_dirs", "light_dirs", "valid", "measured"):
        try:
            node = plain_array(path, name)
        except FileNotFoundError:
            continue
        if node is None:
            return None
        nodes[name] = node
    return attrs, nodes


def open_btf(path: Path, load: bool = True, allow_sparse: bool = False, fingerprint: bool = False,
             scale: int | None = None) -> BTFData:
    """Open a ``btf.zarr``; with ``load`` the cube is read into memory as float32 (chunk files
    read directly, :func:`btfrig.formats.zarrchunks.read_region`).

    Everything is read through the checked open (:func:`open_store`: no link or special file in
    the store, bounded sizes) and checked before use: the root attributes (:func:`check_attrs`),
    the arrays' dtypes and shapes (float16/32 cube of at most MAX_DIRECTIONS views and lights and
    MAX_IMAGE_SIDE_PX texels a side, chunks of at most MAX_CHUNK_BYTES, finite direction
    tables); an undecodable chunk is a :class:`BTFFormatError` naming it. Lazily (``load``
    False) ``btf`` and ``valid`` are :class:`CheckedArray` views of the arrays.

    A sparse BTF (not every (view, light) image measured) is refused unless ``allow_sparse``:
    the methods that take a full cube must not receive its NaN placeholders. ``fingerprint``
    (with ``load``, for a store not sealed with a value digest): the :func:`array_fingerprint`
    of ``btf`` and ``valid`` computed from the values read (``BTFData.fingerprints``), so the
    store's :func:`values_digest` needs no second read of the cube.

    With ``load``, a store whose metadata and arrays are all of the plain layout
    (:func:`btfrig.formats.zarrchunks.plain_array`: what btfrig and zarr write by default) is
    read without zarr, from its ``zarr.json`` documents; any other goes through zarr (the same
    values and checks either way).

    A btf.zarr of scales (a scan with a scale dimension, :data:`SCALES_FORMAT`) holds one such
    store per scale: ``scale`` opens that one (``path/s<scale>`` is the same store); without
    ``scale`` it is refused with the scales it has."""
    from btfrig.core.io import recover_swap

    path = Path(path)
    recover_swap(path)
    if not path.exists():
        raise BTFFormatError(f"{path}: no such btf.zarr")
    if scale is not None:
        path = scale_path(path, scale)
        if not path.exists():
            raise BTFFormatError(f"{path}: scale {scale} is not rectified yet (no such store)")
    else:
        sc = scales_of(path)
        if sc is not None:
            n = len(sc["settings"])
            raise BTFFormatError(f"{path}: a btf.zarr of {n} scales ({sc['joint']} at "
                                 f"{', '.join(f'{v:g}' for v in sc['settings'])} {sc['units']}); open one of them: "
                                 f"{path}/{scale_group(0)} .. {path}/{scale_group(n - 1)} (a command takes one "
                                 "scale's store by its path, e.g. `btfrig fit`; in Python open_btf(path, scale=k))")
    plain = _plain_nodes(path) if load else None
    if plain is not None:
        attrs, nodes = plain
        check_attrs(attrs, path)
    else:
        root = open_store(path)
        attrs = dict(root.attrs)
        check_attrs(attrs, path)
        nodes = {}
        for name in ("btf", "view_dirs", "light_dirs", "valid", "measured"):
            try:
                nodes[name] = root[name]
            except KeyError:
                pass
            except BTFFormatError:
                raise
            except Exception as exc:  # noqa: BLE001 - zarr raises several types for metadata it cannot parse
                raise BTFFormatError(f"{path}/{name}/zarr.json: not array metadata btfrig reads "
                                     f"({type(exc).__name__}: {str(exc)[:200]})") from None
    for name in ("btf", "view_dirs", "light_dirs"):
        if name not in nodes:
            raise BTFFormatError(f"{path}: array {name!r} is missing")
    root = nodes
    arr = root["btf"]
    if not _is_array(arr):
        raise BTFFormatError(f"{path}: 'btf' is not an array")
    if arr.dtype not in (np.dtype("float16"), np.dtype("float32")):
        raise BTFFormatError(f"{path}: array 'btf' has dtype {arr.dtype}, expected float16 or float32")
    shape, chunks = tuple(arr.shape), tuple(arr.chunks)
    if len(shape) != 5 or shape[-1] != 3 or not (1 <= shape[0] <= MAX_DIRECTIONS and 1 <= shape[1] <= MAX_DIRECTIONS
                                                 and 1 <= shape[2] <= MAX_IMAGE_SIDE_PX
                                                 and 1 <= shape[3] <= MAX_IMAGE_SIDE_PX):
        raise BTFFormatError(f"{path}: array 'btf' has shape {shape}; expected (views, lights, H, W, 3) of at most "
                             f"{MAX_DIRECTIONS} directions and {MAX_IMAGE_SIDE_PX} texels a side")
    if math.prod(chunks) * arr.dtype.itemsize > MAX_CHUNK_BYTES:
        raise BTFFormatError(f"{path}: array 'btf' has chunks {chunks} of more than {MAX_CHUNK_BYTES} bytes")
    vd = _checked_table(root, "view_dirs", path, (shape[0], 2))
    ld = _checked_table(root, "light_dirs", path, (shape[1], 2))
    valid = None
    if "valid" in root:
        v = root["valid"]
        if not _is_array(v) or v.dtype != np.dtype(bool) or tuple(v.shape) != shape[:4] \
                or math.prod(v.chunks) > MAX_CHUNK_BYTES:
            raise BTFFormatError(f"{path}: array 'valid' is not a bool array of shape {shape[:4]}")
        valid = CheckedArray(v, f"{path}/valid")
    measured = None
    if "measured" in root:
        measured = _checked_table(root, "measured", path, shape[:2], dtype=bool)
    if measured is not None and not measured.all() and not allow_sparse:
        raise BTFFormatError(f"{path}: sparse BTF ({int(measured.sum())} of {measured.size} images measured); "
                             "this needs a full view x light cube")
    btf = CheckedArray(arr, f"{path}/btf")
    fps: dict = {}
    if load:
        raw = _fast_read(arr, f"{path}/btf")   # (a damaged chunk: a BTFFormatError naming it)
        want_fp = fingerprint and not isinstance(attrs.get("values_sha256"), str)
        if want_fp:
            fps["btf"] = array_fingerprint(raw)
        btf = raw.astype(np.float32, copy=False)
        del raw
        if valid is not None:
            raw_valid = _fast_read(root["valid"], f"{path}/valid")
            if want_fp:
                fps["valid"] = array_fingerprint(raw_valid)
            valid = raw_valid.astype(bool, copy=False)
        check = btf if measured is None else btf[measured]
        if not np.all(np.isfinite(check)):
            bad = int(np.count_nonzero(~np.isfinite(check)))
            raise BTFFormatError(f"{path}: {bad} non-finite values in 'btf' (unwritten images?)")
    return BTFData(btf=btf, view_dirs=vd, light_dirs=ld,
                   pixel_pitch_mm=float(attrs.get("pixel_pitch_mm", float("nan"))), attrs=attrs, valid=valid,
                   measured=measured, fingerprints=fps)


def texel_grid(sample_size_mm: tuple[float, float], n_x: int, oversample: int) -> tuple[np.ndarray, float]:
    """Board coordinates (n_y*s, n_x*s, 2) of the sub-texel sample points, and the pitch in mm.

    Texel (row i, column j) of the n_y x n_x grid covers the square
    x in [-w/2 + j p, -w/2 + (j+1) p], y in [h/2 - (i+1) p, h/2 - i p] of the sample plane (row 0
    at +y, seen from above; pitch p = w / n_x, n_y = round(h / p)); each is sampled at
    ``oversample`` x ``oversample`` points at the centres of equal sub-squares."""
    w, h = sample_size_mm
    pitch = w / n_x
    n_y = int(round(h / pitch))
    s = oversample
    xs = -w / 2 + (np.arange(n_x * s) + 0.5) * pitch / s
    ys = h / 2 - (np.arange(n_y * s) + 0.5) * pitch / s
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X, Y], axis=-1), pitch


def texel_directions(path_or_group, view_index: int, light_index: int, *, angles: bool = True,
                     stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The directions texel by texel of image (view, light) of a rectified ``btf.zarr``.

    The view direction of a texel is the calibrated camera centre seen from the texel's centre
    (x, y, 0); its light direction is the LED seen from it (a point LED at ``light_position``,
    or, for a distant light, that direction everywhere). Both come from what ``btf.zarr`` stores
    compactly: the image's ``camera_pose_rt`` (x_cam = R(r) x + t), its ``light_position``
    (homogeneous, sample frame, mm) and the texel grid (``sample_size_mm``, the cube's width).

    Returns ``(view, light)``: (H, W, 2) (theta, phi) in degrees with ``angles`` (default), else
    (H, W, 3) unit vectors; ``stride`` > 1 takes every stride-th texel. Raises
    :class:`BTFFormatError` for an image that was not registered or a cube without poses."""
    import zarr

    root = path_or_group
    if not isinstance(root, zarr.Group):
        root = zarr.open_group(str(path_or_group), mode="r")
    for name in ("camera_pose_rt", "light_position"):
        if name not in root:
            raise BTFFormatError(f"{root.store}: no {name!r} array (rectified by an older btfrig): "
                                 "rectify the scan again for per-texel directions")
    attrs = dict(root.attrs)
    if "sample_size_mm" not in attrs:
        raise BTFFormatError(f"{root.store}: attribute 'sample_size_mm' is missing")
    rt = np.asarray(root["camera_pose_rt"][view_index, light_index], float)
    lp = np.asarray(root["light_position"][view_index, light_index], float)
    if not np.all(np.isfinite(rt)) or not np.all(np.isfinite(lp)):
        raise BTFFormatError(f"{root.store}: image (view {view_index}, light {light_index}) was not registered")
    return directions_at_texels(rt, lp, tuple(attrs["sample_size_mm"]), int(root["btf"].shape[3]),
                                angles=angles, stride=stride)


def directions_at_texels(rt: np.ndarray, light_position: np.ndarray, sample_size_mm: tuple[float, float],
                         n_x: int, *, angles: bool = True, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """:func:`texel_directions` from a pose ``rt`` (Rodrigues r, t: x_cam = R x + t) and a
    homogeneous LED position (sample frame, mm; w = 0 a distant light) for an ``n_x``-wide grid."""
    import cv2

    rt = np.asarray(rt, float)
    lp = np.asarray(light_position, float)
    grid, _ = texel_grid(tuple(sample_size_mm), n_x, 1)
    grid = grid[::stride, ::stride]
    X = np.concatenate([grid, np.zeros(grid.shape[:-1] + (1,))], axis=-1)
    R = cv2.Rodrigues(rt[:3])[0]
    C = -R.T @ rt[3:]                               # camera centre in the sample frame
    v = C - X
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    if lp[3] == 0:
        light = np.broadcast_to(lp[:3] / np.linalg.norm(lp[:3]), v.shape).copy()
    else:
        light = lp[:3] / lp[3] - X
        light /= np.linalg.norm(light, axis=-1, keepdims=True)
    if not angles:
        return v, light
    from btfrig.core.directions import vectors_to_dirs

    return vectors_to_dirs(v), vectors_to_dirs(light)


def add_table(root: zarr.Group, name: str, data: np.ndarray) -> None:
    """Store a small whole array beside the cube (``measured``, a source's height map, ...)."""
    root.create_array(name, data=np.asarray(data), overwrite=True)
