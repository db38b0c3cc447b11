"""Method registry: name -> module. Every module exposes ``METHOD``, ``fit(btf, ...)``,
``load(dir)`` and a model class derived from :class:`models.base.BTFModel` (``evaluate``,
``reconstruct``, ``evaluate_dir``, ``save``, ``stored_bytes``, ``params``).

:func:`fit_method` maps the common options (``k``, ``clusters``, ``seed``, ...) onto each
method's own keyword arguments so the CLI and the comparison treat all methods alike.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from btfrig.models.base import ModelError

METHODS = {
    "ptm-rf": "btfrig.models.ptm_rf",
    "plm-rf": "btfrig.models.plm_rf",
    "pca-rf": "btfrig.models.pca_rf",
    "pca-btf": "btfrig.models.pca_btf",
    "lpca-btf": "btfrig.models.lpca_btf",
    "gmrf": "btfrig.models.mrf",
    "car2d": "btfrig.models.mrf",
    "car3d": "btfrig.models.mrf",
    "tiling": "btfrig.models.tiling",
}

# Defaults: the survey's averages over samples (Table 3) where it gives one, clipped by the data.
DEFAULTS = {"pca-rf": {"k": 8}, "pca-btf": {"k": 41}, "lpca-btf": {"k": 19}}
PIXELWISE = ("ptm-rf", "plm-rf", "pca-rf", "pca-btf", "lpca-btf")
PROBABILISTIC = ("gmrf", "car2d", "car3d")


def module(name: str):
    if name not in METHODS:
        raise ModelError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    return importlib.import_module(METHODS[name])


def fit_method(name: str, btf, view_dirs=None, light_dirs=None, *, k: int | None = None,
               clusters: int | None = None, seed: int = 0, **extra):
    """Fit method ``name`` with the common options; unspecified ones take :data:`DEFAULTS`.
    ``extra`` goes to the method's ``fit``: an option the method does not take is a TypeError."""
    mod = module(name)
    d = DEFAULTS.get(name, {})
    k = k if k is not None else d.get("k")
    clusters = clusters if clusters is not None else d.get("clusters")
    if name == "pca-rf":
        return mod.fit(btf, k, view_dirs=view_dirs, light_dirs=light_dirs, **extra)
    if name == "pca-btf":
        return mod.fit(btf, k, view_dirs=view_dirs, light_dirs=light_dirs, seed=seed, **extra)
    if name == "lpca-btf":
        return mod.fit(btf, k, clusters, view_dirs=view_dirs, light_dirs=light_dirs, seed=seed, **extra)
    if name == "tiling":
        return mod.fit(btf, extra.pop("tile", None), view_dirs=view_dirs, light_dirs=light_dirs)
    if name in ("ptm-rf", "plm-rf"):
        return mod.fit(btf, light_dirs=light_dirs, view_dirs=view_dirs, **extra)
    # probabilistic models: --clusters is the number c of subspace images
    return mod.fit(btf, view_dirs=view_dirs, light_dirs=light_dirs, kind=name,
                   n_subspace=clusters, seed=seed, **extra)


def load(directory):
    """Load any saved model folder by its ``model.json`` method."""
    path = Path(directory) / "model.json"
    if not path.is_file():
        raise ModelError(f"{directory}: not a model folder (no model.json)")
    try:
        method = json.loads(path.read_text()).get("method")
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: cannot read model description ({exc})") from None
    return module(method).load(directory)
