"""core.io.FolderReader: the checked open of many files of one folder (a store's chunks), in both
of its ways (openat2 where the kernel has it, else the walk with a bounded cache of directory
fds): links refused at any component, nothing outside the folder, special files refused without
blocking, sizes bounded, file descriptors bounded, and a link swapped in for a directory after
it was looked up never followed."""

from __future__ import annotations

import os
import resource
import threading

import numpy as np
import pytest

from btfrig.core.io import FileFormatError, FolderReader

MODES = ["kernel", "walk"]


def _reader(root, mode, **kw):
    return FolderReader(root, use_openat2=(mode == "kernel"), **kw)


def _folder(tmp_path):
    root = tmp_path / "store"
    (root / "a" / "b").mkdir(parents=True)
    (root / "a" / "b" / "f").write_bytes(b"inside")
    out = tmp_path / "outside"
    (out / "b").mkdir(parents=True)
    (out / "b" / "f").write_bytes(b"SECRET")
    return root, out


@pytest.mark.parametrize("mode", MODES)
def test_files_are_read_and_links_specials_and_escapes_are_refused(tmp_path, mode):
    root, out = _folder(tmp_path)
    with _reader(root, mode) as r:
        assert r.read("a/b/f", 100) == b"inside"
        assert r.read("a/b/missing", 100) is None
        assert r.read("a/nothing/f", 100) is None
        assert r.read("a/b", 100) is None                     # a directory: not a file
        with pytest.raises(FileFormatError, match="larger than 3"):
            r.read("a/b/f", 3)
        for bad in ("../outside/b/f", "a/../../outside/b/f", "/etc/passwd", "a//b/f", "a/./b/f"):
            with pytest.raises(FileFormatError, match="not a plain relative path"):
                r.read(bad, 100)
    (root / "l").symlink_to(out / "b" / "f")                  # a linked file
    (root / "d").symlink_to(out)                              # a linked directory
    (root / "a" / "up").symlink_to("..")
    os.mkfifo(root / "a" / "fifo")
    with _reader(root, mode) as r:
        with pytest.raises(FileFormatError, match=r"store/l: is a symbolic link"):
            r.read("l", 100)
        with pytest.raises(FileFormatError, match=r"store/d: is a symbolic link"):
            r.read("d/b/f", 100)
        with pytest.raises(FileFormatError, match=r"store/a/up: is a symbolic link"):
            r.read("a/up/a/b/f", 100)
        result = []
        t = threading.Thread(target=lambda: result.append(pytest.raises(FileFormatError, r.read, "a/fifo", 100)),
                             daemon=True)
        t.start()
        t.join(10)
        assert not t.is_alive(), "reading a FIFO blocked"
        assert "a FIFO, not a regular file" in str(result[0].value)


def test_the_kernel_way_is_used_where_the_kernel_has_openat2(tmp_path):
    root, _ = _folder(tmp_path)
    release = tuple(int(x) for x in os.uname().release.split(".")[:2] if x.isdigit())
    with FolderReader(root) as r:
        assert r.read("a/b/f", 100) == b"inside"
        if os.uname().sysname == "Linux" and release >= (5, 6) and os.uname().machine in ("x86_64", "aarch64"):
            assert r.kernel_checked        # (a sandbox refusing the call falls back: then this fails, visibly)
    with FolderReader(root, use_openat2=False) as r:
        assert not r.kernel_checked


def test_the_walk_keeps_at_most_max_dirs_directory_fds(tmp_path):
    root = tmp_path / "store"
    for i in range(40):
        (root / str(i) / "0").mkdir(parents=True)
        (root / str(i) / "0" / "x").write_bytes(bytes([i]))
    before = len(os.listdir("/proc/self/fd"))
    with FolderReader(root, use_openat2=False, max_dirs=5) as r:
        for i in range(40):
            assert r.read(f"{i}/0/x", 10) == bytes([i])
            assert len(r._dirs) <= 5
        assert len(os.listdir("/proc/self/fd")) <= before + 6
    assert len(os.listdir("/proc/self/fd")) <= before


def test_a_store_of_many_chunk_folders_reads_under_a_low_file_descriptor_limit(tmp_path):
    """A store of one chunk per image has a directory chain per image: a cache of every
    directory's fd (one per chunk and level) ran out of file descriptors at the usual limit."""
    import zarr

    from btfrig.formats.zarrchunks import read_region, write_region

    g = zarr.open_group(str(tmp_path / "s.zarr"), mode="w", zarr_format=3)
    a = g.create_array("a", shape=(20, 20, 2, 2), chunks=(1, 1, 2, 2), dtype="float32", fill_value=0.0)
    x = np.random.default_rng(0).random((20, 20, 2, 2)).astype(np.float32)
    write_region(a, x)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    in_use = len(os.listdir("/proc/self/fd"))
    resource.setrlimit(resource.RLIMIT_NOFILE, (in_use + 120, hard))     # 400 chunk folders, 20 row folders
    try:
        got = read_region(a, threads=1)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    np.testing.assert_array_equal(got, x)


@pytest.mark.parametrize("mode", MODES)
def test_a_link_swapped_in_for_a_directory_after_it_was_opened_is_never_followed(tmp_path, mode):
    """The directory ``a/b`` is looked up (the walk caches its fd), then renamed away and a link
    to a folder outside put in its place: a later read of ``a/b/f`` is refused (openat2 sees the
    link) or reads the real directory through the held fd (the walk never resolves the name
    again); it never reads the file outside."""
    root, out = _folder(tmp_path)
    with _reader(root, mode) as r:
        assert r.read("a/b/f", 100) == b"inside"
        os.rename(root / "a" / "b", root / "a" / "b-moved")
        (root / "a" / "b").symlink_to(out / "b")
        try:
            got = r.read("a/b/f", 100)
        except FileFormatError as exc:
            assert "symbolic link" in str(exc)
            assert mode == "kernel" or not r.kernel_checked
        else:
            assert got == b"inside"                            # the held fd: the verified directory
            assert mode == "walk"
    with _reader(root, mode) as r:                             # a new reader refuses the link
        with pytest.raises(FileFormatError, match="a/b: is a symbolic link"):
            r.read("a/b/f", 100)


@pytest.mark.parametrize("mode", MODES)
def test_a_directory_flipping_to_a_link_while_files_are_read_never_leaks_the_outside(tmp_path, mode):
    """A race, not a staged swap: one thread keeps replacing ``a/b`` by a link to a folder
    outside and back while reads go on (both ways, fresh readers and a held one)."""
    root, out = _folder(tmp_path)
    stop = threading.Event()
    link = root / "a" / "b-link"
    real = root / "a" / "b-real"

    def flip():
        while not stop.is_set():
            link.symlink_to(out / "b")
            os.rename(root / "a" / "b", real)
            os.rename(link, root / "a" / "b")                # the link in place
            os.rename(root / "a" / "b", link)
            os.rename(real, root / "a" / "b")                # the directory back
            link.unlink()

    t = threading.Thread(target=flip, daemon=True)
    t.start()
    seen = {"inside": 0, "refused": 0, "missing": 0}
    try:
        held = _reader(root, mode)
        for i in range(600):
            r = held if i % 2 else _reader(root, mode)
            try:
                got = r.read("a/b/f", 100)
            except FileFormatError:
                seen["refused"] += 1
            else:
                assert got != b"SECRET", "a file outside the folder was read through a link"
                seen["inside" if got == b"inside" else "missing"] += 1
            if r is not held:
                r.close()
        held.close()
    finally:
        stop.set()
        t.join(10)
    assert seen["inside"] > 0


@pytest.mark.parametrize("mode", MODES)
def test_read_many_returns_and_refuses_what_read_does_file_by_file(tmp_path, mode):
    root, out = _folder(tmp_path)
    (root / "a" / "g").write_bytes(b"second")
    (root / "l").symlink_to(out / "b" / "f")
    (root / "d").symlink_to(out)
    (root / "a" / "up").symlink_to("..")
    os.mkfifo(root / "a" / "fifo")
    with _reader(root, mode) as r:
        names = ["a/b/f", "a/b/missing", "a/b", "a/g", "a/nothing/f", ".hidden", "a/g"]
        assert r.read_many(names, 100) == [r.read(n, 100) for n in names] == \
            [b"inside", None, None, b"second", None, None, b"second"]
        for bad, limit, msg in [("a/g", 5, "larger than 5"), ("l", 100, r"store/l: is a symbolic link"),
                                ("d/b/f", 100, r"store/d: is a symbolic link"),
                                ("a/up/a/b/f", 100, r"store/a/up: is a symbolic link"),
                                ("../outside/b/f", 100, "not a plain relative path"),
                                ("a/./b/f", 100, "not a plain relative path"),
                                ("a/fifo", 100, "a FIFO, not a regular file")]:
            with pytest.raises(FileFormatError, match=msg):
                r.read_many(["a/b/f", bad, "a/g"], limit)
