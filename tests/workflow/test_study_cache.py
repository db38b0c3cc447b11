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
