"""models/ imports numpy, scipy, the standard library and itself only (ARCHITECTURE.md), and
never pickles."""

import ast
import sys
from pathlib import Path

MODELS = Path(__file__).resolve().parents[1] / "models"
ALLOWED = {"numpy", "scipy", "models", "__future__"}


def test_models_imports_only_numpy_scipy_stdlib():
    bad = []
    for path in sorted(MODELS.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            for n in names:
                top = n.split(".")[0]
                if top not in ALLOWED and top not in sys.stdlib_module_names:
                    bad.append(f"{path.name}: {n}")
                if top in ("pickle", "zarr", "rig", "acquisition", "sim", "btfrig", "sklearn"):
                    bad.append(f"{path.name}: {n}")
    assert not bad, bad
    assert len(list(MODELS.glob("*.py"))) >= 12


def test_model_files_never_allow_pickle():
    src = (MODELS / "base.py").read_text()
    assert "allow_pickle=False" in src and "allow_pickle=True" not in src


def test_model_folder_with_object_array_or_wrong_format_is_rejected(tmp_path):
    import json

    import numpy as np
    import pytest

    from models import pca_rf, registry
    from models.base import ModelError
    from models.synthetic import make_btf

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
