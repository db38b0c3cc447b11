"""Chunk files read and written directly (btfrig.formats.zarrchunks) give zarr's values, and the
digests computed from them are the ones their definitions give (the values written into folders
already sealed stay valid)."""

from __future__ import annotations

import hashlib
import math
import os
from itertools import product

import numpy as np
import pytest
import zarr

from btfrig.formats.btfzarr import (VALUE_TILE, array_fingerprint, content_digest, create_btf, open_btf,
                                    values_digest, write_btf)
from btfrig.formats.zarrchunks import ChunkFileError, _plan, read_region, write_region


def _array(tmp_path, shape, chunks, dtype="float32", fill=np.nan, name="a", **kw):
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="a", zarr_format=3)
    return root.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill, **kw)


@pytest.mark.parametrize("shape,chunks", [((3, 4, 10, 7, 3), (1, 1, 10, 7, 3)), ((3, 4, 10, 7, 3), (3, 4, 4, 4, 3)),
                                          ((5, 9), (2, 4))])
def test_reads_and_writes_give_zarrs_values(tmp_path, shape, chunks):
    rng = np.random.default_rng(1)
    a = _array(tmp_path, shape, chunks)
    assert _plan(a) is not None
    x = rng.random(shape, np.float32)
    a[...] = x
    a[(0,) * len(shape)] = np.nan
    want = a[...]
    assert np.array_equal(read_region(a), want, equal_nan=True)
    sub = tuple(slice(1, n - 1) for n in shape)              # not aligned to the chunks
    assert np.array_equal(read_region(a, sub), want[sub], equal_nan=True)
    b = _array(tmp_path, shape, chunks, name="b")
    write_region(b, want)
    assert np.array_equal(b[...], want, equal_nan=True)
    assert np.array_equal(read_region(b), want, equal_nan=True)


def test_missing_and_fill_chunks(tmp_path):
    a = _array(tmp_path, (4, 2, 3, 3), (1, 1, 3, 3))
    x = np.full((4, 2, 3, 3), np.nan, np.float32)
    x[2, 1] = 5.0
    write_region(a, x)
    files = [f for _, _, fs in os.walk(tmp_path / "s.zarr" / "a" / "c") for f in fs]
    assert len(files) == 1                                   # chunks of fill value are not stored
    assert np.array_equal(read_region(a), x, equal_nan=True) and np.array_equal(a[...], x, equal_nan=True)
    v = _array(tmp_path, (4, 2, 3, 3), (1, 1, 3, 3), dtype="bool", fill=False, name="v")
    write_region(v, x > 1)
    assert np.array_equal(v[...], x > 1) and np.array_equal(read_region(v), x > 1)
    with pytest.raises(ValueError, match="not aligned"):
        write_region(a, x[:, :, 1:], (slice(None), slice(None), slice(1, 3)))


def test_a_linked_or_corrupt_chunk_file_is_refused(tmp_path):
    a = _array(tmp_path, (2, 1, 4, 4), (1, 1, 4, 4))
    write_region(a, np.ones((2, 1, 4, 4), np.float32))
    chunk = tmp_path / "s.zarr" / "a" / "c" / "1" / "0" / "0" / "0"
    other = tmp_path / "elsewhere"
    other.write_bytes(chunk.read_bytes())
    chunk.unlink()
    chunk.symlink_to(other)
    from btfrig.core.io import FileFormatError

    with pytest.raises(FileFormatError, match="symbolic link"):
        read_region(a)
    chunk.unlink()
    import numcodecs

    chunk.write_bytes(numcodecs.Zstd().encode(b"\0" * 12))   # a valid frame of the wrong size
    with pytest.raises(ChunkFileError, match="bytes decoded"):
        read_region(a)


def test_a_linked_chunk_folder_or_a_fifo_chunk_is_refused_without_following_or_blocking(tmp_path):
    import shutil
    import threading

    from btfrig.core.io import FileFormatError

    a = _array(tmp_path, (2, 1, 4, 4), (1, 1, 4, 4))
    write_region(a, np.ones((2, 1, 4, 4), np.float32))
    row = tmp_path / "s.zarr" / "a" / "c" / "1"
    shutil.move(row, tmp_path / "elsewhere")
    row.symlink_to(tmp_path / "elsewhere")                          # a folder of chunks linked outside
    with pytest.raises(FileFormatError, match=r"c/1: is a symbolic link"):
        read_region(a)
    row.unlink()
    shutil.move(tmp_path / "elsewhere", row)
    chunk = row / "0" / "0" / "0"
    chunk.unlink()
    os.mkfifo(chunk)
    result = []
    t = threading.Thread(target=lambda: result.append(pytest.raises(FileFormatError, read_region, a)), daemon=True)
    t.start()
    t.join(20)
    assert not t.is_alive(), "reading the array blocked on a FIFO"
    assert "a FIFO, not a regular file" in str(result[0].value)


def _fingerprint_by_definition(x: np.ndarray, tile: int = VALUE_TILE, whole: int = 1 << 22) -> str:
    """array_fingerprint as its docstring defines it, one canonical unit at a time."""
    h = hashlib.sha256(f"{x.dtype.str}|{list(x.shape)}|{tile}\n".encode())
    if x.size <= whole or x.ndim < 4:
        h.update(np.ascontiguousarray(x).tobytes())
        return h.hexdigest()
    acc = 0
    for v, lt in product(range(x.shape[0]), range(x.shape[1])):
        for r0 in range(0, x.shape[2], tile):
            for c0 in range(0, x.shape[3], tile):
                u = hashlib.sha256(np.array([v, lt, r0 // tile, c0 // tile], np.uint64).tobytes())
                u.update(np.ascontiguousarray(x[v, lt, r0:r0 + tile, c0:c0 + tile]).tobytes())
                acc += int.from_bytes(u.digest(), "little")
    h.update((acc % (1 << 256)).to_bytes(32, "little"))
    return h.hexdigest()


@pytest.mark.parametrize("chunks", [(1, 1, 37, 41, 3), (6, 5, 16, 16, 3), (6, 5, 5, 7, 3)])
def test_fingerprint_is_its_definition_whatever_the_chunking(tmp_path, chunks):
    # units are used above 2^22 elements: lower that threshold for a small array
    import btfrig.formats.btfzarr as bz

    rng = np.random.default_rng(2)
    x = rng.random((6, 5, 37, 41, 3)).astype(np.float16)
    a = _array(tmp_path, x.shape, chunks, dtype="float16")
    a[...] = x
    old = bz._WHOLE_ELEMENTS
    bz._WHOLE_ELEMENTS = 1000
    try:
        want = _fingerprint_by_definition(x, whole=1000)
        assert array_fingerprint(a) == want == array_fingerprint(x)
        # regions of several reads (a small read budget): the same
        budget = bz._DIGEST_READ_BYTES
        bz._DIGEST_READ_BYTES = 20_000
        try:
            assert array_fingerprint(a) == want
        finally:
            bz._DIGEST_READ_BYTES = budget
    finally:
        bz._WHOLE_ELEMENTS = old


def _content_by_definition(path):
    h = hashlib.sha256()
    rels = sorted(os.path.relpath(os.path.join(d, f), path) for d, _, fs in os.walk(path) for f in fs)
    for rel in rels:
        if rel != "zarr.json":
            h.update(f"{rel}\0{hashlib.sha256((path / rel).read_bytes()).hexdigest()}\n".encode())
    return h.hexdigest()


def test_written_store_digests_and_one_read_fingerprints(tmp_path):
    rng = np.random.default_rng(3)
    btf = rng.random((3, 4, 9, 9, 3)).astype(np.float32)
    valid = rng.random((3, 4, 9, 9)) > 0.1
    dirs = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 90.0], [60.0, 180.0]])
    p = tmp_path / "btf.zarr"
    write_btf(p, btf, dirs[:3], dirs, 0.1, valid=valid)
    root = zarr.open_group(str(p), mode="r")
    assert root.attrs["content_sha256"] == content_digest(p) == _content_by_definition(p)
    assert root.attrs["values_sha256"] == values_digest(p)
    d = open_btf(p)
    assert np.array_equal(d.btf, btf) and np.array_equal(d.valid, valid)
    # an unsealed store: the fit's one read fingerprints the cube; the digest from it is the digest
    q = tmp_path / "foreign.zarr"
    r = create_btf(q, 3, 4, 9, 9, dirs[:3], dirs, 0.1, dtype="float16")
    r["btf"][...] = btf.astype(np.float16)
    r["valid"][...] = valid
    d = open_btf(q, fingerprint=True)
    assert set(d.fingerprints) == {"btf", "valid"} and d.btf.dtype == np.float32
    assert values_digest(q, d.fingerprints) == values_digest(q)
    assert content_digest(q) == _content_by_definition(q)
    assert d.fingerprints["btf"] == _fingerprint_by_definition(btf.astype(np.float16))
    assert open_btf(p, fingerprint=True).fingerprints == {}     # sealed: its digest is recorded
    assert math.isclose(d.pixel_pitch_mm, 0.1)


def test_a_model_of_an_unsealed_store_is_matched_by_value_without_its_content_digest(tmp_path, monkeypatch):
    """The fit's record of an unsealed store: the value digest from its one read, no listing of
    the store for a content digest; verify matches the model by that value digest (computed for
    the unsealed store), and a changed value is caught."""
    from types import SimpleNamespace

    from btfrig.formats import btfzarr
    from btfrig.processing import verify

    rng = np.random.default_rng(4)
    btf = rng.random((2, 3, 5, 5, 3)).astype(np.float32)
    dirs = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 90.0]])
    q = tmp_path / "btf.zarr"
    r = create_btf(q, 2, 3, 5, 5, dirs[:2], dirs, 0.1, dtype="float32")
    r["btf"][...] = btf
    r["valid"][...] = True
    d = open_btf(q, fingerprint=True)
    listed = []
    monkeypatch.setattr(verify, "content_digest", lambda *a, **k: listed.append(a) or "x")
    model = tmp_path / "models" / "m"
    model.mkdir(parents=True)
    (model / "model.json").write_text("{}")
    doc = verify.record_model_source(model, q, d.fingerprints)
    monkeypatch.undo()
    assert listed == [] and doc["content_sha256"] is None and doc["values_sha256"] == values_digest(q)
    monkeypatch.setattr("btfrig.models.base.read_model_folder", lambda *a, **k: None)
    store = {"path": str(q), "content_sha256": content_digest(q), "values_sha256": None}
    problems = []
    assert verify._check_models(SimpleNamespace(root=tmp_path), dict(store), problems)[0]["source_matches"]
    assert problems == []
    r["btf"][1, 2, 4, 4, 0] = 0.5 + float(btf[1, 2, 4, 4, 0])
    verify._check_models(SimpleNamespace(root=tmp_path), dict(store), problems)
    assert len(problems) == 1 and "another btf.zarr" in problems[0]
    assert btfzarr.values_digest(q) != doc["values_sha256"]


def _no_zarr_open(monkeypatch):
    """Every way into a zarr store made to fail: what runs after this reads without zarr."""
    def refuse(*a, **k):
        raise AssertionError("zarr opened a store")

    monkeypatch.setattr(zarr, "open_group", refuse)
    monkeypatch.setattr(zarr, "open_array", refuse)


@pytest.mark.parametrize("dtype,compressors,key_encoding", [("float32", "default", None), ("float16", None, None),
                                                             ("float32", "default", {"name": "v2", "separator": "."})])
def test_a_plain_store_is_opened_and_digested_without_zarr_with_zarrs_values(tmp_path, monkeypatch, dtype,
                                                                             compressors, key_encoding):
    from btfrig.formats.btfzarr import _plain_arrays

    rng = np.random.default_rng(7)
    btf = rng.random((3, 4, 6, 5, 3)).astype(dtype)
    valid = rng.random(btf.shape[:4]) > 0.3
    measured = np.ones((3, 4), bool)
    measured[2, 3] = False
    btf[2, 3] = np.nan
    dirs = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 90.0], [60.0, 180.0]])
    p = tmp_path / "a.zarr"
    root = zarr.open_group(str(p), mode="w", zarr_format=3)
    kw = {} if compressors == "default" else {"compressors": compressors}
    if key_encoding:
        kw["chunk_key_encoding"] = key_encoding
    root.create_array("btf", shape=btf.shape, dtype=dtype, chunks=(1, 1, 6, 5, 3), fill_value=np.nan, **kw)
    root["btf"][:2] = btf[:2]
    root["btf"][2, :3] = btf[2, :3]                   # image (2, 3) never written: the fill value
    root.create_array("valid", shape=valid.shape, dtype=bool, chunks=(1, 2, 6, 5), fill_value=False, **kw)
    root["valid"][...] = valid
    root.create_array("view_dirs", data=dirs[:3])
    root.create_array("light_dirs", data=dirs)
    root.create_array("measured", data=measured)
    root.create_group("extra").create_array("t", data=np.arange(4))     # a group: not one of the arrays
    root.attrs.update({"format": "btfrig-btf", "version": 1, "pixel_pitch_mm": float("nan")})
    by_zarr = open_btf(p, allow_sparse=True)
    digest = values_digest(p)
    assert [n for n, _ in _plain_arrays(p)] == ["btf", "light_dirs", "measured", "valid", "view_dirs"]
    _no_zarr_open(monkeypatch)
    d = open_btf(p, allow_sparse=True, fingerprint=True)
    assert np.array_equal(d.btf, by_zarr.btf, equal_nan=True) and np.isnan(d.btf[2, 3]).all()
    assert np.array_equal(d.btf[:2], btf[:2].astype(np.float32)) and np.array_equal(d.valid, valid)
    assert np.array_equal(d.measured, measured) and np.array_equal(d.light_dirs, dirs)
    assert math.isnan(d.pixel_pitch_mm) and repr(d.attrs) == repr(by_zarr.attrs)
    assert values_digest(p) == digest == values_digest(p, d.fingerprints)


def test_a_store_of_another_codec_is_read_through_zarr_with_the_same_values(tmp_path):
    from zarr.codecs import GzipCodec

    from btfrig.formats.btfzarr import _plain_arrays, _plain_nodes
    from btfrig.formats.zarrchunks import plain_array

    rng = np.random.default_rng(8)
    btf = rng.random((2, 3, 4, 4, 3)).astype(np.float32)
    dirs = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 90.0]])
    p = tmp_path / "g.zarr"
    root = zarr.open_group(str(p), mode="w", zarr_format=3)
    root.create_array("btf", data=btf, chunks=(1, 1, 4, 4, 3), compressors=GzipCodec())
    root.create_array("view_dirs", data=dirs[:2])
    root.create_array("light_dirs", data=dirs)
    root.attrs.update({"format": "btfrig-btf", "version": 1, "pixel_pitch_mm": 0.1})
    assert plain_array(p, "btf") is None and plain_array(p, "view_dirs") is not None
    assert _plain_nodes(p) is None and _plain_arrays(p) is None
    assert np.array_equal(open_btf(p).btf, btf)
    with pytest.raises(FileNotFoundError):
        plain_array(p, "valid")


def test_btfrig_fit_of_a_foreign_store_reads_it_without_zarr(tmp_path, monkeypatch, capsys):
    import json

    from btfrig.cli import main

    rng = np.random.default_rng(9)
    btf = (0.1 + 0.05 * rng.random((3, 4, 6, 6, 3))).astype(np.float32)
    dirs = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 90.0], [60.0, 180.0]])
    p = tmp_path / "A.zarr"
    r = create_btf(p, 3, 4, 6, 6, dirs[:3], dirs, 0.1, dtype="float32")
    r["btf"][...] = btf
    r["valid"][...] = True
    digest = values_digest(p)
    _no_zarr_open(monkeypatch)
    assert main(["fit", str(p), "--method", "pca-rf", "--k", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    src = json.loads((tmp_path / "models" / "pca-rf" / "source.json").read_text())
    assert src["values_sha256"] == digest and src["content_sha256"] is None and res["mae_lab"] > 0


def test_the_value_digest_read_gives_the_content_digest_its_chunk_file_hashes(tmp_path, monkeypatch):
    """btfrig verify needs both digests of a sealed store: each chunk file is read once."""
    import btfrig.core.io as cio

    rng = np.random.default_rng(10)
    btf = rng.random((3, 4, 9, 9, 3)).astype(np.float32)
    dirs = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 90.0], [60.0, 180.0]])
    p = tmp_path / "btf.zarr"
    write_btf(p, btf, dirs[:3], dirs, 0.1, valid=rng.random((3, 4, 9, 9)) > 0.5)
    attrs = zarr.open_group(str(p), mode="r").attrs
    files: dict = {}
    assert values_digest(p, file_digests=files) == attrs["values_sha256"]
    chunks = {os.path.relpath(os.path.join(d, f), p) for d, _, fs in os.walk(p) for f in fs
              if f != "zarr.json"}
    assert set(files) == chunks and len(chunks) == 2 * 3 * 4 + 2       # btf, valid, the two tables
    read = []
    real = cio.read_regular_bytes
    monkeypatch.setattr(cio, "read_regular_bytes", lambda path, *a: read.append(path) or real(path, *a))
    assert content_digest(p, files) == attrs["content_sha256"] == _content_by_definition(p)
    assert read and all(str(r).endswith("zarr.json") for r in read)    # the metadata only


def _fixed_cube():
    """A cube of 17 x 17 x 64 x 96 x 3 float16 values (5.3 M: above the 2^22 elements digested
    whole, so the value digest sums canonical units) and its validity, made by arithmetic alone."""
    n = 17 * 17 * 64 * 96 * 3
    x = ((np.arange(n, dtype=np.int64) % 1009) / 1009.0).astype(np.float16).reshape(17, 17, 64, 96, 3)
    valid = (np.arange(n // 3).reshape(17, 17, 64, 96) % 7) != 3
    return x, valid


#: the value digest of :func:`_fixed_cube`'s store, as the reader of one chunk file at a time
#: computed it (recorded in the models fitted from it and sealed stores: it must not change)
FIXED_VALUES_SHA256 = "f7e1f9d3318d44a0a708d210401e10352240516f9cb525e65f0f83b6e3fd70a2"


@pytest.mark.parametrize("layout", ["images", "lights"])
def test_the_value_digest_of_a_fixed_store_is_the_recorded_one_in_any_layout(tmp_path, layout):
    x, valid = _fixed_cube()
    d = np.stack([np.linspace(0, 70, 17), np.linspace(0, 300, 17)], axis=1)
    p = tmp_path / "f.zarr"
    write_btf(p, x, d, d, 0.1, dtype="float16", valid=valid, layout=layout)
    assert zarr.open_group(str(p), mode="r")["btf"].chunks == ((1, 1, 64, 96, 3) if layout == "images"
                                                                else (1, 17, 64, 96, 3))
    assert values_digest(p) == FIXED_VALUES_SHA256               # from disk, chunk files read in batches
    root = zarr.open_group(str(p), mode="r")
    assert root.attrs["values_sha256"] == FIXED_VALUES_SHA256    # sealed from the values in memory
    data = open_btf(p)
    assert np.array_equal(data.btf, x) and np.array_equal(data.valid, valid)


def test_a_batch_of_chunk_files_reads_other_frames_fills_missing_ones_and_names_a_damaged_one(tmp_path):
    import zstandard

    shape = (3, 100, 4, 5, 3)                                    # 300 chunk files: three batches
    a = _array(tmp_path, shape, (1, 1, 4, 5, 3))
    x = np.random.default_rng(3).random(shape, np.float32)
    write_region(a, x)
    base = tmp_path / "s.zarr" / "a" / "c"
    # a frame with another header (a checksum, no recorded size would be refused), a missing chunk
    (base / "1" / "7" / "0" / "0" / "0").write_bytes(
        zstandard.ZstdCompressor(level=9, write_checksum=True).compress(x[1, 7].tobytes()))
    (base / "2" / "99" / "0" / "0" / "0").unlink()
    want = x.copy()
    want[2, 99] = np.nan
    assert np.array_equal(read_region(a), want, equal_nan=True)
    assert np.array_equal(read_region(a, threads=1), want, equal_nan=True)
    assert np.array_equal(read_region(a, (slice(1, 3), slice(5, 60))), want[1:3, 5:60], equal_nan=True)
    bad = base / "1" / "50" / "0" / "0" / "0"
    bad.write_bytes(bad.read_bytes()[:-9])                       # truncated: its header still says 240 bytes
    with pytest.raises(ChunkFileError, match=r"a/c/1/50/0/0/0: a chunk cannot be decoded"):
        read_region(a)
