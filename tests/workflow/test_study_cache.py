"""The trade-off study's cache is read with the checked open: a batch index that is a link (to
anything outside the cache) or a FIFO is treated as missing (that batch is measured again), never
followed or waited on; strict JSON (a NaN there is not a number the study uses)."""

import json
import os

from btfrig.study.measure import ImageCache


def test_a_cache_index_that_is_a_link_a_fifo_or_not_strict_json_is_not_used(tmp_path):
    cache = ImageCache(tmp_path)
    batch = tmp_path / "b.npz"
    (tmp_path / "b.json").write_text(json.dumps({"keys": [["l0", "s0"], ["l1", "s0"]]}))
    assert cache._index(batch) == [("l0", "s0"), ("l1", "s0")]
    outside = tmp_path.parent / f"{tmp_path.name}-outside.json"
    (tmp_path / "b.json").rename(outside)
    (tmp_path / "b.json").symlink_to(outside)
    assert cache._index(batch) is None
    (tmp_path / "b.json").unlink()
    os.mkfifo(tmp_path / "b.json")
    assert cache._index(batch) is None                      # (reading it would block)
    (tmp_path / "b.json").unlink()
    (tmp_path / "b.json").write_text('{"keys": [[NaN, "s0"]]}')
    assert cache._index(batch) is None


def test_a_cache_batch_is_read_as_an_outside_npz_a_link_or_pickle_refused(tmp_path):
    import numpy as np
    import pytest

    from btfrig.core.io import FileFormatError

    cache = ImageCache(tmp_path)
    images = np.arange(2 * 3 * 4 * 3, dtype=np.float32).reshape(2, 3, 4, 3)
    np.savez(tmp_path / "a.npz", images=images, blurred=np.array([0.0, 1.0]))
    got = cache.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(got["images"], images)
    assert got["blurred"].tolist() == [0.0, 1.0]

    outside = tmp_path.parent / f"{tmp_path.name}-outside.npz"
    np.savez(outside, images=images)
    (tmp_path / "b.npz").symlink_to(outside)
    with pytest.raises(FileFormatError, match="b.npz"):
        cache.load(tmp_path / "b.npz")

    np.savez(tmp_path / "c.npz", images=np.array([object()], dtype=object))
    with pytest.raises(FileFormatError, match="Python objects"):
        cache.load(tmp_path / "c.npz")


def test_a_truth_image_declaring_more_than_it_holds_is_refused_before_allocation(tmp_path):
    import io

    import numpy as np
    import pytest

    from btfrig.core.checked import read_npy
    from btfrig.core.io import FileFormatError

    buf = io.BytesIO()
    np.save(buf, np.ones((4, 5, 3), np.float32))
    data = buf.getvalue()
    np.testing.assert_array_equal(read_npy(data, "t.npy"), np.ones((4, 5, 3), np.float32))
    # the same header claiming 40 000 x 40 000 x 3 float32 (19 GB) over the 240 bytes it holds
    forged = data.replace(b"(4, 5, 3)", b"(40000, 40000, 3)")
    with pytest.raises(FileFormatError, match="declares"):
        read_npy(forged[:len(data)], "t.npy")


_KILLED_STORE = r"""
import os, signal, sys
from pathlib import Path
import numpy as np
import btfrig.core.io as io
from btfrig.study.measure import ImageCache
nth, calls = int(sys.argv[2]), {"n": 0}
real = io._fsync_file
def fsync(path):
    calls["n"] += 1
    if calls["n"] == nth:
        os.kill(os.getpid(), signal.SIGKILL)     # the power cut: at the n-th file made durable
    return real(path)
io._fsync_file = fsync
ImageCache.store(Path(sys.argv[1]), [("l0", "settled"), ("l1", "settled")],
                 {"images": np.ones((2, 4, 4, 3), np.float32), "valid": np.ones((2, 4, 4), bool)})
"""


def test_a_batch_killed_at_any_step_is_whole_or_absent_and_its_leftovers_are_swept(tmp_path):
    """SIGKILL at each file a batch writes (its npz, then its index): the cache lists the batch
    whole or not at all, never a half-written npz; the temporary file left behind is removed by
    the next study's sweep once it is stale, and a fresh one (a live writer's) is kept."""
    import signal
    import subprocess
    import sys

    import numpy as np

    from btfrig.study.measure import STALE_TMP_S, sweep_cache

    for nth, listed in ((1, False), (2, False), (3, True)):       # 3: not reached, the batch is whole
        folder = tmp_path / f"k{nth}"
        r = subprocess.run([sys.executable, "-c", _KILLED_STORE, str(folder), str(nth)], capture_output=True)
        assert r.returncode == (-signal.SIGKILL if nth < 3 else 0), r.stderr.decode()[-2000:]
        cache = ImageCache(tmp_path)
        entries = {}
        for f in sorted(folder.glob("*.npz")):
            meta = cache._index(f)
            if meta is not None:
                entries.update({k: (f, i) for i, k in enumerate(meta)})
        assert bool(entries) == listed, (nth, sorted(p.name for p in folder.iterdir()))
        if listed:
            f, row = entries[("l1", "settled")]
            np.testing.assert_array_equal(cache.load(f)["images"][row], np.ones((4, 4, 3), np.float32))
        left = [p for p in folder.iterdir() if ".tmp-" in p.name]
        assert len(left) == (1 if nth < 3 else 0), sorted(p.name for p in folder.iterdir())
        assert sweep_cache(folder) == []                          # fresh: perhaps a live writer's
        assert sorted(sweep_cache(folder, now=max(p.lstat().st_mtime for p in folder.iterdir()) + STALE_TMP_S + 1)) == left
        assert not [p for p in folder.iterdir() if ".tmp-" in p.name]


def test_the_sweep_removes_dead_processes_scratch_only_and_follows_no_link(tmp_path):
    import subprocess
    import sys

    from btfrig.study.measure import SCRATCH_PREFIX, STALE_TMP_S, sweep_cache, sweep_scratch

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    mine = tmp_path / f"{SCRATCH_PREFIX}{os.getpid()}-abc"
    gone = tmp_path / f"{SCRATCH_PREFIX}{dead_pid}-xyz"
    other = tmp_path / "btfrig-tradeoff-notapid"
    outside = tmp_path.parent / f"{tmp_path.name}-outside"
    for d in (mine, gone / "f0" / "raw", other, outside):
        d.mkdir(parents=True)
    (gone / "f0" / "raw" / "frame.dng").write_bytes(b"x" * 100)
    (outside / "keep").write_text("kept")
    link = tmp_path / f"{SCRATCH_PREFIX}{dead_pid}-link"
    link.symlink_to(outside, target_is_directory=True)
    assert sweep_scratch(tmp_path) == [gone]
    assert mine.is_dir() and other.is_dir() and link.is_symlink() and (outside / "keep").read_text() == "kept"

    cache = tmp_path / "cache" / "images"
    cache.mkdir(parents=True)
    (cache / ".b.npz.tmp-1").symlink_to(outside / "keep")        # a planted link: removed, not followed
    (cache / "b.npz").write_bytes(b"a batch")
    now = (cache / "b.npz").lstat().st_mtime + STALE_TMP_S + 1
    os.utime(cache / ".b.npz.tmp-1", (now - 2 * STALE_TMP_S,) * 2, follow_symlinks=False)
    assert sweep_cache(tmp_path / "cache", now=now) == [cache / ".b.npz.tmp-1"]
    assert (cache / "b.npz").read_bytes() == b"a batch" and (outside / "keep").read_text() == "kept"
