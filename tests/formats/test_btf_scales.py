"""A btf.zarr of scales (a scan with a scale dimension): its root names the scales, each scale is a
btf.zarr of its own; a store of one scale reads as before."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfrig.formats.btfzarr import (
    BTFFormatError,
    open_btf,
    scale_group,
    scales_attr,
    scales_of,
    write_btf,
    write_scales_root,
)

VD = np.array([[0.0, 0.0], [30.0, 90.0]])
LD = np.array([[10.0, 0.0]])


def _cube(value: float) -> np.ndarray:
    return np.full((2, 1, 4, 4, 3), value, np.float32)


def test_each_scale_is_a_store_of_its_own_and_the_root_refuses_to_be_one(tmp_path):
    path = tmp_path / "btf.zarr"
    sc = scales_attr("scale", "mm", [300.0, 600.0])
    write_scales_root(path, sc)
    for k, v in enumerate((1.0, 2.0)):
        write_btf(path / scale_group(k), _cube(v), VD, LD, 10.0, dtype="float32")
    assert scales_of(path) == {"joint": "scale", "units": "mm", "settings": [300.0, 600.0], "groups": ["s0", "s1"]}
    assert open_btf(path, scale=1).btf.mean() == 2.0
    assert open_btf(path / "s0").btf.mean() == 1.0              # the same store, by its path
    with pytest.raises(BTFFormatError, match=r"a btf.zarr of 2 scales \(scale at 300, 600 mm\); open one"):
        open_btf(path)
    with pytest.raises(BTFFormatError, match=r"scale 2 asked for; the store has 2 scales \(0..1"):
        open_btf(path, scale=2)
    # a store of one scale: as before, and no scale to ask for
    one = tmp_path / "one.zarr"
    write_btf(one, _cube(3.0), VD, LD, 10.0, dtype="float32")
    assert scales_of(one) is None and open_btf(one).btf.mean() == 3.0
    with pytest.raises(BTFFormatError, match="a btf.zarr of one scale"):
        open_btf(one, scale=0)


@pytest.mark.parametrize("bad,what", [
    ({"joint": "scale", "units": "mm", "settings": [300.0, 300.0], "groups": ["s0", "s1"]}, "settings twice"),
    ({"joint": "scale", "units": "inch", "settings": [300.0], "groups": ["s0"]}, "units"),
    ({"joint": "scale", "units": "mm", "settings": [300.0], "groups": ["../x"]}, "groups"),
    ("300 mm", "not a table"),
])
def test_an_edited_scales_attribute_is_refused_naming_it(tmp_path, bad, what):
    path = tmp_path / "btf.zarr"
    write_scales_root(path, scales_attr("scale", "mm", [300.0]))
    meta = path / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["scales"] = bad
    meta.write_text(json.dumps(doc))
    with pytest.raises(BTFFormatError, match=r"zarr.json: attribute 'scales' is"):
        scales_of(path)
    with pytest.raises(BTFFormatError, match="attribute 'scales'"):
        open_btf(path, scale=0)
