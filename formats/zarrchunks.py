"""Whole regions of a Zarr v3 array read and written chunk file by chunk file, without zarr's
per-chunk overhead.

Zarr 3 spends about a millisecond of Python and asyncio per chunk on every read and write (its
codec pipeline runs each chunk through the event loop and a thread hand-off): a btf.zarr with one
chunk per image of 81 x 81 x 25 x 25 texels (6 561 chunks of 7.5 KB) takes seconds to read and
tens of seconds to write, where the bytes alone are a fraction of a second. For the layout btfrig
and zarr itself write by default -- a regular chunk grid, the default chunk key encoding, the
``bytes`` codec (little endian) followed by nothing or ``zstd``, no storage transformer, a local
store -- :func:`read_region` and :func:`write_region` do what zarr does (read or write each
chunk's file, zstd-(de)compress it, a missing chunk is the fill value, a chunk that is all fill
value is not stored) directly, with a few threads (zstd and file I/O release the GIL). Any other
array (sharded, other codecs, a remote store, zarr v2) goes through zarr unchanged: the result is
the same either way, only the time differs.

Chunk files are read through the checked open (:func:`btfrig.core.io.open_inside`: no symbolic
link anywhere inside the store is followed, a special file is refused without blocking, a file
larger than its chunk can be compressed to is refused), and a Zstandard chunk must declare the
decoded size of its chunk before it is decoded (the decoder allocates what the frame declares);
a chunk that is not what the metadata says is a :class:`ChunkFileError` naming it (an
:class:`~btfrig.core.errors.InputError`: exit 2, not a traceback), a link or a special file a
:class:`~btfrig.core.io.FileFormatError`. Chunks are written
plainly, as zarr writes them: a store is built under a temporary name and renamed into place
when complete (:func:`btfrig.core.io.atomic_dir`).
"""

from __future__ import annotations

import errno
import hashlib
import math
import os
from concurrent.futures import ThreadPoolExecutor
from itertools import product
from pathlib import Path

import numpy as np

from btfrig.core.errors import InputError

#: threads that read/decompress or compress/write chunks
THREADS = 4
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


class ChunkFileError(InputError):
    """A chunk file that cannot be what the array's metadata says (wrong size, not zstd,
    undecodable)."""


def zstd_content_size(data: bytes) -> int | None:
    """The decoded size a Zstandard frame's header declares (RFC 8878 sec. 3.1.1.1), or None
    when the frame does not record it (or ``data`` is not a Zstandard frame)."""
    if len(data) < 6 or not data.startswith(_ZSTD_MAGIC):
        return None
    fhd = data[4]
    single = (fhd >> 5) & 1
    size = (0 if not single else 1, 2, 4, 8)[fhd >> 6]
    at = 5 + (0 if single else 1) + (0, 1, 2, 4)[fhd & 3]
    if size == 0 or len(data) < at + size:
        return None
    value = int.from_bytes(data[at:at + size], "little")
    return value + 256 if size == 2 else value


def _decoder(nbytes: int):
    """A function decoding one Zstandard frame of ``nbytes`` decoded bytes, with one decoding
    context per thread kept for every chunk (numcodecs' ``Zstd.decode`` makes a context a call:
    more than the decoding itself for a chunk of a few KB)."""
    import threading

    import zstandard

    local = threading.local()

    def decode(raw: bytes) -> bytes:
        d = getattr(local, "d", None)
        if d is None:
            d = local.d = zstandard.ZstdDecompressor()
        return d.decompress(raw, max_output_size=nbytes)

    return decode


def _plan(arr):
    """(chunk directory, key encoder, chunk shape, zstd codec or None, fill value) of an array
    the fast path handles, else None."""
    try:
        from zarr.storage import LocalStore

        meta = arr.metadata
        if getattr(meta, "zarr_format", None) != 3 or not isinstance(arr.store, LocalStore):
            return None
        if getattr(meta, "storage_transformers", ()) or type(meta.chunk_key_encoding).__name__ not in (
                "DefaultChunkKeyEncoding", "V2ChunkKeyEncoding"):
            return None
        if type(meta.chunk_grid).__name__ not in ("RegularChunkGrid", "RegularChunkGridMetadata"):
            return None
        codecs = list(meta.codecs)
        if not codecs or type(codecs[0]).__name__ != "BytesCodec":
            return None
        endian = getattr(codecs[0].endian, "value", codecs[0].endian)
        if arr.dtype.itemsize > 1 and endian != "little":
            return None
        zstd = None
        if len(codecs) == 2 and type(codecs[1]).__name__ == "ZstdCodec":
            from numcodecs import Zstd

            zstd = Zstd(level=int(codecs[1].level), checksum=bool(codecs[1].checksum))
        elif len(codecs) != 1:
            return None
        if arr.dtype.byteorder not in ("=", "|", "<") or arr.dtype.hasobject:
            return None
        base = Path(arr.store.root) / arr.path if arr.path else Path(arr.store.root)
        return base, meta.chunk_key_encoding.encode_chunk_key, tuple(int(c) for c in arr.chunks), zstd, arr.fill_value
    except (AttributeError, ImportError, TypeError):
        return None


def _normalise(region, shape):
    if region is None:
        region = ()
    if not isinstance(region, tuple):
        region = (region,)
    region = tuple(region) + (slice(None),) * (len(shape) - len(region))
    out = []
    for s, n in zip(region, shape):
        if not isinstance(s, slice) or s.step not in (None, 1):
            raise ValueError(f"a region is a tuple of contiguous slices, got {region!r}")
        a, b, _ = s.indices(n)
        out.append((a, max(a, b)))
    return out


def _chunk_ranges(bounds, chunks):
    return [range(a // c, (b + c - 1) // c) if b > a else range(0) for (a, b), c in zip(bounds, chunks)]


def read_region(arr, region=None, threads: int = THREADS) -> np.ndarray:
    """``arr[region]`` (a tuple of contiguous slices; None: the whole array) as a numpy array in
    the array's dtype (module docstring: the same values as zarr's read, chunk files read
    directly when the layout allows).

    Each chunk file costs one checked open relative to the store's held root
    (:class:`btfrig.core.io.FolderReader`: ``openat2`` refusing a link at any component, or a
    walk with a bounded cache of directory fds), one fstat, one read and one close."""
    from btfrig.core.io import FolderReader

    plan = _plan(arr)
    shape = tuple(int(n) for n in arr.shape)
    bounds = _normalise(region, shape)
    if plan is None:
        return np.asarray(arr[tuple(slice(a, b) for a, b in bounds)])
    base, encode, chunks, zstd, fill = plan
    store_root = Path(arr.store.root)
    prefix = f"{arr.path}/" if arr.path else ""

    out = np.empty(tuple(b - a for a, b in bounds), arr.dtype)
    nbytes = math.prod(chunks) * arr.dtype.itemsize
    limit = nbytes + nbytes // 64 + 4096                    # zstd's worst case is below this
    ranges = _chunk_ranges(bounds, chunks)
    # per axis, per chunk index: (slice in the chunk, slice in ``out``)
    cuts = [{i: (slice(max(a, i * c) - i * c, min(b, (i + 1) * c) - i * c), slice(max(a, i * c) - a, min(b, (i + 1) * c) - a))
             for i in r} for r, c, (a, b) in zip(ranges, chunks, bounds)]
    whole = all(cut[i][0] == slice(0, c) for cut, c in zip(cuts, chunks) for i in cut)
    dtype = arr.dtype
    decode = _decoder(nbytes) if zstd is not None else None
    reader = FolderReader(store_root, f"the store {store_root}")
    read = reader.read

    def too_large(msg):
        return ChunkFileError(msg.replace("larger than", "more than its chunk can be compressed to:"))

    def bad(rel, why):
        return ChunkFileError(f"{store_root / rel}: a chunk cannot be decoded ({why}); the store is damaged "
                              "(write it again: rectify, import or rechunk from a good copy)")

    def one(idx):
        rel = prefix + encode(idx)
        dst = tuple(cut[i][1] for cut, i in zip(cuts, idx))
        raw = read(rel, limit, too_large)
        if raw is None:
            out[dst] = fill
            return
        if decode is not None:
            if raw[:4] != _ZSTD_MAGIC or zstd_content_size(raw) != nbytes:
                declared = zstd_content_size(raw)
                raise bad(rel, f"its Zstandard frame declares "
                               f"{'no size' if declared is None else f'{declared} bytes decoded'}, a chunk of "
                               f"{chunks} {dtype} is {nbytes}; refused before decoding")
            try:
                data = decode(raw)
            except Exception as exc:  # noqa: BLE001 - the decoder's error, for a damaged chunk
                raise bad(rel, f"{type(exc).__name__}: {str(exc)[:200]}") from None
        else:
            data = raw
        if len(data) != nbytes:
            raise ChunkFileError(f"{store_root / rel}: {len(data)} bytes decoded, a chunk of {chunks} "
                                 f"{dtype} is {nbytes}")
        block = np.frombuffer(data, dtype).reshape(chunks)
        out[dst] = block if whole else block[tuple(cut[i][0] for cut, i in zip(cuts, idx))]

    idxs = list(product(*ranges))
    try:
        _run(one, idxs, threads)
    finally:
        reader.close()
    return out


def write_region(arr, data, region=None, threads: int = THREADS, file_digests: dict | None = None) -> None:
    """``arr[region] = data`` for a ``region`` aligned to the chunk grid (every chunk it touches is
    written whole; the array's edge chunks may be partial), chunk files written directly when
    the layout allows (module docstring), else through zarr. A chunk that is all fill value is not
    stored (its file removed), as zarr does. ``file_digests``: filled with the hex SHA-256 of
    every chunk file written, by its path relative to the store's root (what
    :func:`btfrig.formats.btfzarr.content_digest` takes as known); left empty when zarr writes."""
    plan = _plan(arr)
    shape = tuple(int(n) for n in arr.shape)
    bounds = _normalise(region, shape)
    data = np.asarray(data)
    want = tuple(b - a for a, b in bounds)
    if data.shape != want:
        data = np.broadcast_to(data, want)
    if plan is None:
        arr[tuple(slice(a, b) for a, b in bounds)] = data
        return
    base, encode, chunks, zstd, fill = plan
    for (a, b), c, n in zip(bounds, chunks, shape):
        if a % c or (b % c and b != n):
            raise ValueError(f"region {bounds} is not aligned to the chunks {chunks} of an array of shape {shape}")
    data = data.astype(arr.dtype, copy=False)
    fill_v = np.asarray(fill, arr.dtype)
    base_s = str(base) + os.sep
    prefix = f"{arr.path}/" if arr.path else ""
    made: set[str] = set()

    def one(idx):
        src, full = [], []
        for i, c, (a, _b), n in zip(idx, chunks, bounds, shape):
            lo, hi = i * c, min((i + 1) * c, n)
            src.append(slice(lo - a, hi - a))
            full.append(hi - lo == c)
        part = data[tuple(src)]
        path = base_s + encode(idx)
        is_fill = (np.all(np.isnan(part)) if np.isnan(fill_v) else np.all(part == fill_v)) \
            if np.issubdtype(arr.dtype, np.floating) else np.all(part == fill_v)
        if is_fill:
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
            return
        if all(full):
            chunk = np.ascontiguousarray(part)
        else:
            chunk = np.full(chunks, fill_v, arr.dtype)
            chunk[tuple(slice(0, s) for s in part.shape)] = part
        buf = chunk.tobytes()
        if zstd is not None:
            buf = zstd.encode(buf)
        if file_digests is not None:
            file_digests[prefix + encode(idx)] = hashlib.sha256(buf).hexdigest()
        parent = os.path.dirname(path)
        if parent not in made:
            os.makedirs(parent, exist_ok=True)
            made.add(parent)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise ChunkFileError(f"{path}: a symbolic link in the store (refused)") from None
            raise
        try:
            view = memoryview(buf)
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)

    idxs = list(product(*_chunk_ranges(bounds, chunks)))
    _run(one, idxs, threads)


def _run(fn, items, threads):
    if threads <= 1 or len(items) < 8:
        for it in items:
            fn(it)
        return
    def batch(part):
        for it in part:
            fn(it)

    n = min(threads, len(items))
    with ThreadPoolExecutor(max_workers=n) as pool:
        for _ in pool.map(batch, [items[k::n] for k in range(n)]):
            pass


__all__ = ["read_region", "write_region", "ChunkFileError", "THREADS"]
