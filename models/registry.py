"""Method registry, as data: name -> :class:`Method` (module, kind, how the common options map
onto its ``fit``, which extra options it takes, its defaults and its Table 8 complexity).

Every module exposes ``METHOD``, ``fit(btf, ...)``, ``load(dir)`` and a model class derived from
:class:`btfrig.models.base.BTFModel` (``evaluate``, ``reconstruct``, ``evaluate_dir``, ``save``,
``stored_bytes``, ``params``). Adding a method touches its module and one entry of
:data:`METHODS`.

The common options ``k`` (components), ``clusters`` and ``seed`` apply where a method has them and
are ignored where it has none (a deterministic method has no seed); any other option is checked
against the method's ``extra`` list before the fit and refused with a :class:`ModelError` naming
what the method does take.

Reference: [FH09] J. Filip, M. Haindl, "Bidirectional Texture Function Modeling: A State of the
Art Survey", IEEE TPAMI 31(11), 2009: sections 4-5 (methods), Table 3 (average components), Table 8.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from btfrig.models.errors import ModelError


@dataclass(frozen=True)
class Method:
    """One entry of the registry."""

    module: str
    kind: str                                   # "pixelwise", "probabilistic" or "tiling"
    common: dict[str, str] = field(default_factory=dict)   # common option -> fit keyword
    extra: tuple[str, ...] = ()                 # further options passed through by name
    defaults: dict = field(default_factory=dict)  # common option -> default ([FH09] Table 3 averages)
    fixed: dict = field(default_factory=dict)   # keywords always passed (the variant of a module)
    complexity: str = "-"                       # [FH09] Table 8, analysis complexity
    #: the largest ``k`` a cube of (n_views, n_lights, H, W) allows (None: ``k`` is not bounded by it)
    k_max: Callable[[int, int, int, int], int] | None = None
    #: further options sized to the cube, ``(module, n_views, n_lights, H, W) -> dict`` (a comparison's)
    sized: Callable[..., dict] | None = None

    @property
    def pixelwise(self) -> bool:
        return self.kind == "pixelwise"


METHODS: dict[str, Method] = {
    "ptm-rf": Method("btfrig.models.ptm_rf", "pixelwise", complexity="O(nv ni (np^3 + np^2) n)"),
    "plm-rf": Method("btfrig.models.plm_rf", "pixelwise", extra=("iterations",),
                     complexity="O(nv ni np^2 t n)"),
    # k: at most a view's lights (PCA RF), all the images (PCA BTF), a cluster's rows (LPCA BTF)
    "pca-rf": Method("btfrig.models.pca_rf", "pixelwise", {"k": "n_components"}, defaults={"k": 8},
                     complexity="O(nv ni^2 n)", k_max=lambda nv, nl, h, w: nl),
    "pca-btf": Method("btfrig.models.pca_btf", "pixelwise", {"k": "n_components", "seed": "seed"},
                      extra=("solver",), defaults={"k": 41}, complexity="O((ni nv)^2 n)",
                      k_max=lambda nv, nl, h, w: nv * nl),
    "lpca-btf": Method("btfrig.models.lpca_btf", "pixelwise",
                       {"k": "n_components", "clusters": "n_clusters", "seed": "seed"},
                       extra=("iterations",), defaults={"k": 19}, complexity="O(1/c ni nv n^2)",
                       k_max=lambda nv, nl, h, w: min(nv * nl * 3, h * w),
                       sized=lambda mod, nv, nl, h, w: {"clusters": mod.default_clusters(h, w)}),
    # probabilistic models: `clusters` is the number c of subspace images
    "gmrf": Method("btfrig.models.mrf", "probabilistic", {"clusters": "n_subspace", "seed": "seed"},
                   extra=("levels", "mapping"), fixed={"kind": "gmrf"}),
    "car2d": Method("btfrig.models.mrf", "probabilistic", {"clusters": "n_subspace", "seed": "seed"},
                    extra=("levels", "mapping"), fixed={"kind": "car2d"}),
    "car3d": Method("btfrig.models.mrf", "probabilistic", {"clusters": "n_subspace", "seed": "seed"},
                    extra=("levels", "mapping"), fixed={"kind": "car3d"}),
    # a comparison cuts half the sample (a whole-sample tile, the fit's default, repeats nothing)
    "tiling": Method("btfrig.models.tiling", "tiling", extra=("tile", "overlap"),
                     sized=lambda mod, nv, nl, h, w: {"tile": (max(1, h // 2), max(1, w // 2))}),
    # the survey's further families ([FH09] sec. 4): k is the PCA BTF size the ranks are chosen
    # within (equal storage), unless `ranks` gives them
    "nmode-svd": Method("btfrig.models.nmode_svd", "pixelwise", {"k": "n_components", "seed": "seed"},
                        extra=("ranks", "iterations", "solver"), defaults={"k": 41},
                        complexity="O(ni nv n (kt + kl) t)", k_max=lambda nv, nl, h, w: nv * nl),
    # k is the number of Lafortune lobes per view, texel and channel (1 to 3)
    "lafortune-rf": Method("btfrig.models.lafortune_rf", "pixelwise", {"k": "n_lobes"}, extra=("iterations",),
                           defaults={"k": 2}, complexity="O(nv ni (4L)^2 t n)", k_max=lambda nv, nl, h, w: 3),
    # a reconstruction between the measured directions: an angular basis over the 4D domain (its
    # lobes chosen by leave-one-view-out cross-validation) and the nine-weight interpolated residual
    "basis-interp": Method("btfrig.models.basis_interp", "pixelwise", extra=("exponents", "cosine", "ridge", "parallax", "height"),
                           complexity="O(nv ni 2^p p n + folds |candidates| nv ni p^2)"),
}


def method(name: str) -> Method:
    """The registry entry of ``name`` (a :class:`ModelError` listing the known ones otherwise)."""
    if not isinstance(name, str) or name not in METHODS:
        raise ModelError(f"unknown method {str(name)[:60]!r}; known: {', '.join(METHODS)}")
    return METHODS[name]


def default_options(name: str, shape) -> dict:
    """The options method ``name`` is compared with on a cube of ``shape``.

    Parameters
    ----------
    name : str
        A key of :data:`METHODS`.
    shape : tuple of int
        The cube's shape, ``(n_views, n_lights, H, W, ...)``.

    Returns
    -------
    dict
        ``k``: the entry's default ([FH09] Table 3 average) no larger than the cube allows
        (:attr:`Method.k_max`); the options sized to the cube (:attr:`Method.sized`: LPCA BTF's
        clusters, the tile of tiling). Empty for a method without either.
    """
    m = method(name)
    nv, nl, h, w = (int(v) for v in shape[:4])
    out = {}
    if "k" in m.defaults:
        out["k"] = m.defaults["k"] if m.k_max is None else min(m.defaults["k"], m.k_max(nv, nl, h, w))
    if m.sized is not None:
        out.update(m.sized(module(name), nv, nl, h, w))
    return out


def module(name: str):
    """The module implementing method ``name``."""
    return importlib.import_module(method(name).module)


def fit_method(name: str, btf, view_dirs=None, light_dirs=None, *, k: int | None = None,
               clusters: int | None = None, seed: int = 0, valid=None, invalid: str = "omit", **extra):
    """Fit method ``name`` with the common options (unspecified ones take the entry's defaults).

    Parameters
    ----------
    name : str
        A key of :data:`METHODS`.
    btf : (n_views, n_lights, H, W, 3) ndarray
    view_dirs, light_dirs : (n, 2) array_like, optional
        The (theta, phi) degree tables (stored with the model; required where the method says).
    k, clusters, seed
        The common options, where the method has them (:attr:`Method.common`); ``None``: the
        entry's default ([FH09] Table 3).
    valid : (n_views, n_lights, H, W) bool ndarray, optional
        Texels marked false (clipped, unmeasured) are left out of the fit (``invalid="omit"``) or
        taken as lower bounds (``"lower-bound"``); see :mod:`btfrig.models.missing`.
    invalid : str
        ``"omit"`` or ``"lower-bound"``.
    **extra
        Further options; they must be among those the method takes (:attr:`Method.extra`).

    Returns
    -------
    BTFModel
        The fitted model (``reconstruct``, ``evaluate_dir``, ``save``, ``stored_bytes``).

    Raises
    ------
    ModelError
        An unknown method, an option it does not take, an input it cannot fit.
    """
    m = method(name)
    bad = sorted(set(extra) - set(m.extra))
    if bad:
        takes = ", ".join(sorted(set(m.common) | set(m.extra))) or "no options"
        raise ModelError(f"{name}: option(s) {', '.join(bad)} not applicable to this method (it takes {takes})")
    given = {"k": k, "clusters": clusters, "seed": seed}
    kwargs = dict(m.fixed)
    for opt, keyword in m.common.items():
        value = given[opt] if given[opt] is not None else m.defaults.get(opt)
        if value is not None:
            kwargs[keyword] = value
    kwargs.update(extra)
    mod = importlib.import_module(m.module)
    if valid is None:
        return mod.fit(btf, view_dirs=view_dirs, light_dirs=light_dirs, **kwargs)
    from btfrig.models.missing import fit_with_missing

    return fit_with_missing(lambda cube: mod.fit(cube, view_dirs=view_dirs, light_dirs=light_dirs, **kwargs),
                            btf, valid, mode=invalid)


def load(directory):
    """Load any saved model folder by its ``model.json`` method.

    ``model.json`` is read with the checked open (not through a link, a FIFO refused without
    blocking, bounded) as strict JSON; its ``meta`` must be an object."""
    from btfrig.core.io import FileFormatError, parse_json, read_inside
    from btfrig.models.base import MAX_MODEL_JSON_BYTES

    directory = Path(directory)
    path = directory / "model.json"
    if os.path.islink(directory):
        raise ModelError(f"{directory}: a symbolic link, not a model folder of its own (refused)")
    try:
        doc = parse_json(read_inside(directory, "model.json", MAX_MODEL_JSON_BYTES, f"the model folder {directory}"),
                         path)
    except (FileNotFoundError, NotADirectoryError):
        raise ModelError(f"{directory}: not a model folder (no model.json)") from None
    except FileFormatError as exc:
        raise ModelError(str(exc)) from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot read model description ({exc.strerror or exc})") from None
    if not isinstance(doc, dict):
        raise ModelError(f"{path}: not a model description (a JSON object)")
    meta = doc.get("meta")
    if meta is not None and not isinstance(meta, dict):
        raise ModelError(f"{path}: field 'meta' is a {type(meta).__name__}, expected an object")
    q = (meta or {}).get("quantisation")
    if q is not None:
        from btfrig.models import quantise
        from btfrig.models.base import BTFModel

        if not isinstance(q, dict) or q.get("method") != doc.get("method"):
            raise ModelError(f"{path}: field 'meta.quantisation' does not describe this model's method")
        cls = getattr(module(doc.get("method")), str(q.get("class")), None)
        if not (isinstance(cls, type) and issubclass(cls, BTFModel)):
            raise ModelError(f"{path}: field 'meta.quantisation.class' {q.get('class')!r} is not a model class of "
                             f"method {doc.get('method')!r}")
        return quantise.load(directory, cls)
    return module(doc.get("method")).load(directory)
