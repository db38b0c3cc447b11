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


def _zstd_header(data: bytes) -> tuple[int | None, int]:
    """(the decoded size a Zstandard frame's header declares or None, the header's length in
    bytes: magic, descriptor, window, dictionary id and size fields)."""
    if len(data) < 6 or not data.startswith(_ZSTD_MAGIC):
        return None, 0
    fhd = data[4]
    single = (fhd >> 5) & 1
    size = (0 if not single else 1, 2, 4, 8)[fhd >> 6]
    at = 5 + (0 if single else 1) + (0, 1, 2, 4)[fhd & 3]
    return zstd_content_size(data), at + size


_LOCAL: list = []


def _local_decoder():
    """This thread's Zstandard decoding function ``(frame, size) -> bytes``: one context per
    thread, kept for every chunk it decodes (the decode releases the GIL)."""
    if not _LOCAL:
        import threading

        _LOCAL.append(threading.local())
    local = _LOCAL[0]
    d = getattr(local, "decompress", None)
    if d is None:
        import zstandard

        d = local.decompress = zstandard.ZstdDecompressor().decompress
    return d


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


#: data types of the arrays :class:`PlainArray` describes (Zarr v3 ``data_type`` names)
_PLAIN_DTYPES = {"bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                 "float16", "float32", "float64"}
#: the fields of an array's zarr.json (any other, an extension, is left to zarr)
_PLAIN_FIELDS = {"zarr_format", "node_type", "shape", "data_type", "chunk_grid", "chunk_key_encoding", "fill_value",
                 "codecs", "attributes", "dimension_names", "storage_transformers"}
_FLOAT_FILLS = {"NaN": float("nan"), "Infinity": float("inf"), "-Infinity": float("-inf")}


class _Root:
    __slots__ = ("root",)

    def __init__(self, root: Path):
        self.root = root


class PlainArray:
    """A Zarr v3 array of the layout :func:`read_region` reads directly (module docstring),
    described by its ``zarr.json`` alone: what reading it needs without importing zarr (half a
    second of CPU, a large part of a command that reads one store). Read-only; made by
    :func:`plain_array`."""

    def __init__(self, root: Path, path: str, shape, dtype, chunks, fill_value, zstd: bool, separator: str,
                 v2_keys: bool):
        self.store = _Root(Path(root))
        self.path = path
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.chunks = tuple(chunks)
        self.fill_value = fill_value
        self.zstd = zstd
        self._sep = separator
        self._v2 = v2_keys
        self._where = f"{Path(root) / path}"

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def encode(self, idx) -> str:
        """The chunk key of chunk ``idx`` (zarr's ``default`` or ``v2`` chunk key encoding)."""
        if self._v2:
            return self._sep.join(map(str, idx)) if idx else "0"
        return "c" + self._sep + self._sep.join(map(str, idx)) if idx else "c"

    def __repr__(self):
        return f"PlainArray({self._where!r}, shape={self.shape}, dtype={self.dtype}, chunks={self.chunks})"


def plain_array(root: Path, name: str) -> PlainArray | None:
    """The array ``name`` of the Zarr v3 store at ``root`` as a :class:`PlainArray`, from its
    ``zarr.json`` read through the checked open (at most a metadata document's bytes, strict
    JSON); None when its metadata is anything else (another codec, a sharded or irregular grid,
    a group, an unknown field value, a link, unreadable JSON: zarr reads it, and reports what is
    wrong); ``FileNotFoundError`` when the store has no such node."""
    from btfrig.core.io import FileFormatError, parse_json, read_inside
    from btfrig.core.limits import MAX_DOCUMENT_BYTES

    try:
        doc = parse_json(read_inside(root, f"{name}/zarr.json", MAX_DOCUMENT_BYTES), f"{root}/{name}/zarr.json")
    except (FileNotFoundError, NotADirectoryError):
        raise FileNotFoundError(f"{root}/{name}") from None
    except (FileFormatError, OSError):
        return None
    try:
        return plain_from_doc(root, name, doc)
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


def _ints(x, positive: bool) -> tuple[int, ...]:
    if not isinstance(x, list) or not all(isinstance(n, int) and not isinstance(n, bool) and (n > 0 or
                                                                                              (not positive and n == 0))
                                          for n in x):
        raise ValueError(x)
    return tuple(x)


def plain_from_doc(root, name, doc) -> PlainArray | None:
    """:func:`plain_array` from the parsed ``zarr.json`` of the array (may raise KeyError,
    TypeError, ValueError, AttributeError for a document of another shape)."""
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or doc.get("node_type") != "array":
        return None
    if set(doc) - _PLAIN_FIELDS or doc.get("storage_transformers") not in (None, []) \
            or not isinstance(doc.get("data_type"), str):
        return None
    if doc["data_type"] not in _PLAIN_DTYPES:
        return None
    dtype = np.dtype(doc["data_type"])
    shape = _ints(doc["shape"], positive=False)
    grid = doc["chunk_grid"]
    if grid.get("name") != "regular" or set(grid) - {"name", "configuration"}:
        return None
    chunks = _ints(grid["configuration"]["chunk_shape"], positive=True)
    if len(chunks) != len(shape):
        return None
    enc = doc.get("chunk_key_encoding", {"name": "default"})
    conf = enc.get("configuration") or {}
    if enc.get("name") not in ("default", "v2") or set(conf) - {"separator"}:
        return None
    sep = conf.get("separator", "/" if enc["name"] == "default" else ".")
    if sep not in ("/", "."):
        return None
    codecs = doc["codecs"]
    if not isinstance(codecs, list) or not 1 <= len(codecs) <= 2 or codecs[0].get("name") != "bytes":
        return None
    endian = (codecs[0].get("configuration") or {}).get("endian", "little")
    if dtype.itemsize > 1 and endian != "little":
        return None
    zstd = len(codecs) == 2
    if zstd:
        c = codecs[1]
        zc = c.get("configuration") or {}
        if c.get("name") != "zstd" or set(zc) - {"level", "checksum"} or zc.get("checksum", False) is not False:
            return None                  # (a frame with a checksum: zarr verifies it)
    fill = doc["fill_value"]
    if dtype.kind == "b":
        if not isinstance(fill, bool):
            return None
    elif dtype.kind == "f":
        if isinstance(fill, str):
            if fill not in _FLOAT_FILLS:
                return None              # (a hexadecimal bit pattern: zarr decodes it)
            fill = _FLOAT_FILLS[fill]
        elif not isinstance(fill, (int, float)) or isinstance(fill, bool):
            return None
    elif not isinstance(fill, int) or isinstance(fill, bool):
        return None
    return PlainArray(root, name, shape, dtype, chunks, fill, zstd, sep, enc["name"] == "v2")


def _plan(arr):
    """(chunk directory, key encoder, chunk shape, zstd codec or None, fill value) of an array
    the fast path handles, else None (a :class:`PlainArray`: True for its zstd codec)."""
    if isinstance(arr, PlainArray):
        return (Path(arr.store.root) / arr.path, arr.encode, arr.chunks, True if arr.zstd else None,
                arr.fill_value)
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


def read_region(arr, region=None, threads: int = THREADS, file_digests: dict | None = None) -> np.ndarray:
    """``arr[region]`` (a tuple of contiguous slices; None: the whole array) as a numpy array in
    the array's dtype (module docstring: the same values as zarr's read, chunk files read
    directly when the layout allows). ``file_digests``: filled with the hex SHA-256 of every
    chunk file read, by its path relative to the store's root (what
    :func:`btfrig.formats.btfzarr.content_digest` hashes), so a command that needs both the
    values and the content digest reads each chunk file once.

    Each chunk file costs one checked open relative to the store's held root
    (:class:`btfrig.core.io.FolderReader`: ``openat2`` refusing a link at any component, or a
    walk with a bounded cache of directory fds), one fstat, one read and one close. Chunks are
    read in batches of :data:`BATCH` consecutive chunk files, a batch a thread (at most one
    thread a core): the files of a batch opened and read in one loop
    (:meth:`~btfrig.core.io.FolderReader.read_many`) and, when each chunk is one index of the
    leading axes and whole along the others (one chunk per image, a store's validity), each
    Zstandard frame checked by its header (the first frame's header parsed, the same bytes
    compared in the others: the same declared size) and decoded straight into its row of the
    result; any other chunk (missing, partial, of another header, damaged) goes the way of one
    chunk, which fills, refuses or names it."""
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
    sha = hashlib.sha256

    def too_large(msg):
        return ChunkFileError(msg.replace("larger than", "more than its chunk can be compressed to:"))

    def bad(rel, why):
        return ChunkFileError(f"{store_root / rel}: a chunk cannot be decoded ({why}); the store is damaged "
                              "(write it again: rectify, import or rechunk from a good copy)")

    def one(idx, raw):
        rel = prefix + encode(idx)
        dst = tuple(cut[i][1] for cut, i in zip(cuts, idx))
        if raw is None:
            out[dst] = fill
            return
        if file_digests is not None:
            file_digests[rel] = sha(raw).hexdigest()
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

    # whole chunks of one index along every axis but the last ones, which they cover whole
    # (one chunk per image, a store's valid flags): chunk k of the region is row k of ``out``
    # seen as (chunks in the region, values per chunk), so a batch is read, checked and decoded
    # in one loop with no per-chunk indexing
    lead = 0
    while lead < len(chunks) and chunks[lead] == 1:
        lead += 1
    rows = out.reshape(-1, math.prod(chunks)) if (
        whole and all(c == n == b - a for c, n, (a, b) in zip(chunks[lead:], shape[lead:], bounds[lead:]))) else None
    header = []                                  # a frame header checked once (the writer's)

    def batch(part):
        rels = [prefix + encode(idx) for idx in part]
        raws = reader.read_many(rels, limit, too_large)
        if rows is None or any(r is None for r in raws):
            for idx, raw in zip(part, raws):
                one(idx, raw)
            return
        if file_digests is not None:
            for rel, raw in zip(rels, raws):
                file_digests[rel] = sha(raw).hexdigest()
        base_row = _row(part[0])
        if decode is None:
            for k, raw in enumerate(raws):
                if len(raw) != nbytes:
                    raise ChunkFileError(f"{store_root / rels[k]}: {len(raw)} bytes decoded, a chunk of {chunks} "
                                         f"{dtype} is {nbytes}")
            rows[base_row:base_row + len(raws)] = np.frombuffer(b"".join(raws), dtype).reshape(len(raws), -1)
            return
        dec = _local_decoder()
        good = header[0] if header else None
        for k, raw in enumerate(raws):
            if good is None or not raw.startswith(good):
                size, hlen = _zstd_header(raw)
                if size != nbytes:
                    one(part[k], raw)            # (refused there, naming the chunk and its declared size)
                    continue
                good = raw[:hlen]
                if not header:
                    header.append(good)
            try:
                data = dec(raw, nbytes)
            except Exception:  # noqa: BLE001 - reported with the chunk's name by one()
                one(part[k], raw)
                continue
            if len(data) != nbytes:
                one(part[k], raw)
                continue
            rows[base_row + k] = np.frombuffer(data, dtype)

    grid = [len(r) for r in ranges]
    starts = [r.start for r in ranges]

    def _row(idx):
        k = 0
        for i, s0, g in zip(idx, starts, grid):
            k = k * g + (i - s0)
        return k

    idxs = list(product(*ranges))
    try:
        _run_batches(batch, idxs, threads)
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
    if isinstance(arr, PlainArray):
        raise TypeError(f"{arr!r} is read-only: write through zarr")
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


#: chunks a thread reads and decodes at a time (:func:`read_region`)
BATCH = 128


def _run_batches(fn, items, threads, batch: int = BATCH):
    """``fn(part)`` for consecutive parts of ``items`` of ``batch`` items, on up to ``threads``
    threads (at most the machine's cores: each part holds the GIL for its Python and releases it
    for its system calls and decoding; more threads than cores only trade the GIL)."""
    parts = [items[k:k + batch] for k in range(0, len(items), batch)]
    n = min(threads, len(parts), os.cpu_count() or 1)
    if n <= 1:
        for part in parts:
            fn(part)
        return
    with ThreadPoolExecutor(max_workers=n) as pool:
        for _ in pool.map(fn, parts):
            pass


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


__all__ = ["read_region", "write_region", "plain_array", "PlainArray", "ChunkFileError", "THREADS"]
