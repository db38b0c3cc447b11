"""Model folders never unpickle: an object array in params.npz is refused (what models/ may
import is checked by tests/test_architecture.py)."""


def test_model_folder_with_object_array_or_wrong_format_is_rejected(tmp_path):
    import json

    import numpy as np
    import pytest
    from btfrig.models import pca_rf, registry
    from btfrig.models.base import ModelError
    from btfrig.models.synthetic import make_btf

    btf, vd, ld = make_btf(2, 3, 4, 4)
    d = pca_rf.fit(btf, 2, vd, ld).save(tmp_path / "m")
    np.savez(d / "params.npz", **{"p:mean": np.array([{"x": 1}], dtype=object)})
    with pytest.raises(ModelError, match="unreadable"):
        pca_rf.load(d)
    doc = json.loads((d / "model.json").read_text())
    doc["format"] = "something-else"
    (d / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="format"):
        registry.load(d)
    with pytest.raises(ModelError, match="not a model folder"):
        registry.load(tmp_path / "missing")
