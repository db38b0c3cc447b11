"""The truth at each texel's true directions is on the reflectance scale of its own light: a
Lambertian sample reads its albedo whatever direction the LED really lit it from (an LED mounted
off its nominal place included), as a calibrated measurement does."""

import json

import numpy as np
import pytest
from btfrig.formats.btfzarr import open_btf
from btfrig.sim.scene import Scene
from btfrig.sim.truth import write_truth

from btfrig.core.directions import Direction

ALBEDO = [0.5, 0.4, 0.3]


def _scene(effects=()):
    return Scene.model_validate({
        "name": "lambert", "seed": 1, "effects": list(effects),
        "sample": {"size_mm": [40.0, 40.0], "material": {"specular": 0.0,
                                                          "diffuse": {"kind": "constant", "base": ALBEDO}}},
        "camera": {"resolution": [320, 320], "focal_px": 933.0, "distance_mm": 300.0}})


@pytest.mark.parametrize("effects", [(), ("light_falloff",)])
def test_texel_truth_of_a_lambertian_sample_is_its_albedo_under_an_led_off_its_nominal_place(tmp_path, effects):
    scene = _scene(effects)
    tdir = tmp_path / "truth"
    tdir.mkdir()
    # the LED lit the sample from 61.0 deg, the schedule says 60 (a lamp mounted a degree off)
    rec = {"file": "raw/v000_l000_e0.dng", "pose": {"center_mm": [0.0, 0.0, 300.0]},
           "true_lights": [[61.0, 10.0, 1.0]]}
    (tdir / "captures.jsonl").write_text(json.dumps(rec) + "\n")
    write_truth(tmp_path, scene, [Direction(0.0, 0.0)], [Direction(60.0, 10.0)], 8, dtype="float32")
    got = open_btf(tdir / "btf_texel_dirs.zarr", allow_sparse=True).btf[0, 0]
    assert np.allclose(got, np.asarray(ALBEDO), rtol=1e-4)          # the old scale: cos 61 / cos 60, 3 % low
