"""Where a sparsely sampled BTF is least certain, and which (view, light) pairs to measure next.

An adaptive scan ([FH09] section 2: non-uniform sampling, so that a narrow specular peak or a
sharp shadow boundary is not missed; adaptive BRDF sampling reaches a regular grid's error with
2-5x fewer samples, Vavra & Filip) measures a sparse first pass, estimates the error of the BTF
reconstructed from it at every candidate (view, light) pair of the domain, and spends the next
pass where measuring takes over the most of that estimate (:func:`choose_pairs`).

Reconstruction between measured directions is the survey's direction interpolation
([FH09] sec. 7.4): barycentric weights over the three nearest measured views and, at each, the
three nearest lights measured at that view (:func:`btfrig.models.interp.sparse_weights`).

Per view v with measured lights M_v, a per-texel model of the reflectance field is fitted:

``pca-rf``  ([FH09] eq. 5) the images of M_v as mean + k eigenimages; between lights the k
            weights are interpolated.
``ptm-rf``  ([FH09] eq. 2) the biquadratic polynomial in the light vector per texel, fitted by
            least squares to M_v.
``basis-interp``  the angular basis with its interpolated residual
            (:mod:`btfrig.models.basis_interp`, eqs. 1-2) fitted to every measured image, its lobes
            chosen afresh from the images measured so far (:func:`choose_sparse_lobes`): the
            held-out residuals are that model's own (:func:`basis_held_out`), and a candidate's
            neighbours disagree in their residuals from the basis. Where no lobe set beats the
            nine-weight interpolation by more than a standard error of the paired held-out
            differences, the ``pca-rf`` estimate.

Error estimates (mean Delta E*_ab per candidate, in CIE Lab relative to ``white``,
:mod:`btfrig.models.metrics`):

``held-out``   the residual at each measured light when it is left out: for PCA RF (of the
               reflectance, image / cos theta_i, as the reconstruction interpolates it) its weights
               interpolated from the other lights of the view; for PTM RF the closed-form
               leave-one-out residual of least squares, e_j / (1 - h_jj) (h the hat matrix). A
               candidate's estimate is its interpolation neighbours' residuals, weighted by its
               barycentric weights and scaled by its distance to the nearest measured light
               relative to the held-out light's own spacing (min 1): an interpolated value is no
               worse than a held-out one at twice the spacing, and exact where it was measured;
               plus how much those neighbours disagree (the largest Delta E between one of them
               and the interpolated image), scaled by the distance relative to the view's median
               spacing: a highlight or a shadow edge between two measured lights makes them
               disagree even where no held-out residual has seen it yet.
``bootstrap``  the spread of reconstructions from ``n_boot`` random subsets (80 %) of each
               view's measured lights: mean Delta E of each subset's reconstruction from their
               mean.

The estimates are computed on a texel grid reduced to at most ``max_side`` x ``max_side`` block
means (the direction structure matters here, not fine texture). Views with fewer than four
measured lights get no model and a uniform estimate (their error is unknown, so they come first).
"""

from __future__ import annotations

import numpy as np
from btfrig.models.errors import ModelError
from btfrig.models.interp import barycentric_table
from btfrig.models.metrics import default_white, linear_rgb_to_lab
from btfrig.models.ptm_rf import design

from btfrig.core.directions import dirs_to_vectors

MODELS = ("pca-rf", "ptm-rf", "basis-interp")
ESTIMATES = ("held-out", "bootstrap")


def _reduce(images: np.ndarray, max_side: int) -> np.ndarray:
    """(..., H, W, 3) -> block means on a grid of at most max_side per side."""
    h, w = images.shape[-3:-1]
    fy, fx = max(1, -(-h // max_side)), max(1, -(-w // max_side))
    hh, ww = h // fy * fy, w // fx * fx
    x = images[..., :hh, :ww, :]
    x = x.reshape(x.shape[:-3] + (hh // fy, fy, ww // fx, fx, 3))
    return x.mean(axis=(-4, -2), dtype=np.float64)


def _delta_e(a: np.ndarray, b: np.ndarray, white) -> np.ndarray:
    """Mean Delta E*_ab over texels: (..., h, w, 3) x2 -> (...)."""
    d = linear_rgb_to_lab(a, white) - linear_rgb_to_lab(b, white)
    return np.sqrt(np.sum(d * d, axis=-1)).mean(axis=(-2, -1))


def _angles(light_dirs: np.ndarray) -> np.ndarray:
    v = dirs_to_vectors(light_dirs)
    return np.degrees(np.arccos(np.clip(v @ v.T, -1.0, 1.0)))


def _pca(a: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean (P,), weights (m, k), eigenimages (k, P)) of the rows of ``a``."""
    mu = a.mean(axis=0)
    u, s, vt = np.linalg.svd(a - mu, full_matrices=False)
    k = min(k, len(s))
    return mu, u[:, :k] * s[:k], vt[:k]


def _cos(dirs: np.ndarray, cosine: bool = True) -> np.ndarray:
    """Each light's cosine factor (1 for every light without ``cosine``: the images are on the
    reflectance scale already)."""
    from btfrig.models.interp import MIN_COSINE

    if not cosine:
        return np.ones(len(dirs))
    return np.maximum(np.cos(np.radians(dirs[:, 0])), MIN_COSINE)


def _held_out_view(imgs: np.ndarray, dirs: np.ndarray, model: str, k: int, white, cosine: bool = True
                   ) -> np.ndarray:
    """Held-out residual (m,) at each measured light of one view (PCA RF on the reflectance,
    image / cos theta_i, as the reconstruction interpolates it)."""
    m = len(dirs)
    shape = imgs.shape[1:]
    a = imgs.reshape(m, -1)
    if model == "ptm-rf":
        b = design(dirs_to_vectors(dirs))                       # (m, 6)
        pinv = np.linalg.pinv(b, rcond=1e-6)
        hat = np.clip(np.einsum("ij,ji->i", b, pinv), 0.0, 1.0 - 1e-6)
        resid = a - b @ (pinv @ a)
        pred = a - resid / (1.0 - hat)[:, None]
    else:
        c = _cos(dirs, cosine)
        mu, wts, eig = _pca(a / c[:, None], k)
        pred = np.empty_like(a)
        for j in range(m):
            others = np.delete(np.arange(m), j)
            idx, w = barycentric_table(dirs[others], dirs[j:j + 1])
            pred[j] = (mu + (w[0] @ wts[others[idx[0]]]) @ eig) * c[j]
    return _delta_e(a.reshape((m,) + shape), pred.reshape((m,) + shape), white)


def _spread(imgs: np.ndarray, dirs: np.ndarray, query: np.ndarray, li: np.ndarray, w: np.ndarray, white,
            cosine: bool = True, base_m=None, base_q=None) -> np.ndarray:
    """How much the interpolation neighbours of each query disagree: the largest Delta E between
    a neighbour's image (brought to the query's light cosine) and the interpolated image. With a
    basis (``base_m`` at the measured lights, ``base_q`` at the queries, reflectance) the
    neighbours' residuals from it are interpolated and each brought to the query by adding the
    query's basis (eq. 2 of :mod:`btfrig.models.basis_interp` with one neighbour)."""
    refl = imgs / _cos(dirs, cosine)[:, None, None, None]
    if base_m is not None:
        refl = refl - base_m
    bq = 0.0 if base_q is None else base_q
    cq = _cos(query, cosine)[:, None, None, None]
    pred = (np.einsum("qj,qj...->q...", w, refl[li]) + bq) * cq
    return np.max([_delta_e((refl[li[:, j]] + bq) * cq, pred, white) * (w[:, j] > 0) for j in range(li.shape[1])],
                  axis=0)


def _spacing(dirs: np.ndarray) -> np.ndarray:
    """Angle (deg) from each direction to its nearest other one."""
    ang = _angles(dirs)
    np.fill_diagonal(ang, np.inf)
    return ang.min(axis=1)


def basis_held_out(btf, measured, view_dirs, light_dirs, candidates=None, *, white=None, max_side: int = 16,
                   cosine: bool = True, ridge: float = 1e-6, min_lights: int = 4) -> tuple[np.ndarray, dict]:
    """Leave-one-out error of the angular basis with its interpolated residual
    (:mod:`btfrig.models.basis_interp`, eq. 2) over the measured lights of each view, for every
    candidate lobe set.

    Image j = (v, l) is left out, the basis's coefficients refitted to every other measured image
    (a rank-one downdate of the Gram matrix X^T X and of X^T y, then the exact NNLS of
    :func:`~btfrig.models.basis_interp.nnls_coefficients`), and the image predicted at the domain's
    own view v, as the reconstruction does there: the basis at (v, l) plus the residuals of the
    lights measured at v, barycentric weights over the three nearest. The score is the Delta E*_ab
    (mean over texels, CIE Lab relative to ``white``) against the left-out image. The empty lobe
    set is the nine-weight interpolation (its constant term cancels: the weights sum to 1). Views
    with fewer than ``min_lights`` measured lights hold out nothing (three neighbours must remain).

    Cost: one NNLS per candidate and measured image on at most ``max_side`` x ``max_side`` block
    means, every image's at once (:func:`_nnls_batch`; no images x texels matrix beyond the measured
    images' and one per candidate).

    Returns
    -------
    (pairs (m, 2) int, {exponents tuple: per-image errors (m,) float64})
    """
    from btfrig.models.basis_interp import CANDIDATES, lobe_design

    candidates = CANDIDATES if candidates is None else tuple(tuple(float(x) for x in c) for c in candidates)
    measured = np.asarray(measured, bool)
    view_dirs = np.asarray(view_dirs, np.float64)
    light_dirs = np.asarray(light_dirs, np.float64)
    vi, li = np.nonzero(measured)
    if not len(vi):
        raise ModelError("no measured image: nothing to hold out")
    imgs = _reduce(np.stack([np.asarray(btf[v, l], np.float64) for v, l in zip(vi, li)]), max_side)
    if not np.all(np.isfinite(imgs)):
        raise ModelError("measured images hold non-finite values")
    if white is None:
        white = default_white(imgs.reshape(-1, 3))
    shape = imgs.shape[1:]
    cos_l = _cos(light_dirs, cosine)
    y = (imgs / cos_l[li][:, None, None, None]).reshape(len(vi), -1)         # reflectance (m, T)
    lab_true = linear_rgb_to_lab(imgs, white)
    held, neigh = [], []              # held-out rows and, for each, (rows of its neighbours, weights)
    for v in range(len(view_dirs)):
        rows = np.flatnonzero(vi == v)
        if len(rows) < min_lights:
            continue
        for j in rows:
            others = rows[rows != j]
            idx, w = barycentric_table(light_dirs[li[others]], light_dirs[li[j]:li[j] + 1])
            held.append(j)
            neigh.append((others[idx[0]], w[0]))
    held = np.asarray(held, np.int64)
    nb = np.stack([n for n, _ in neigh]) if len(held) else np.zeros((0, 3), np.int64)
    wts = np.stack([w for _, w in neigh]) if len(held) else np.zeros((0, 3))
    lab_true = lab_true[held]
    yty = np.einsum("mt,mt->t", y, y)
    out: dict = {}
    for exps in candidates:
        if exps:
            x = lobe_design(view_dirs[vi], light_dirs[li], exps)
            xh = x[held]
            coef = _nnls_batch(x.T @ x - np.einsum("mp,mq->mpq", xh, xh),
                               (x.T @ y)[None] - np.einsum("mp,mt->mpt", xh, y[held]),
                               yty[None] - y[held] * y[held], ridge)                 # (m, p, T)
            fit = np.einsum("mp,mpt->mt", xh, coef)
            nres = y[nb] - np.einsum("mkp,mpt->mkt", x[nb], coef)                    # neighbours' residuals
            pred = fit + np.einsum("mk,mkt->mt", wts, nres)
        else:
            pred = np.einsum("mk,mkt->mt", wts, y[nb])
        pred = np.maximum(pred, 0.0) * cos_l[li[held]][:, None]
        d = lab_true - linear_rgb_to_lab(pred.reshape((len(held),) + shape), white)
        per = np.sqrt(np.sum(d * d, axis=-1)).mean(axis=(-2, -1))
        if not np.all(np.isfinite(per)):
            raise FloatingPointError(f"basis held-out error of lobes {list(exps)} is not finite")
        out[exps] = per
    return np.column_stack([vi[held], li[held]]), out


#: a sparse scan's lobes must lower the mean held-out log(1 + Delta E) by more than this (about 1 %
#: of the error) as well as by more than a standard error: on the simulator's fabric lobes that
#: took 0.1 % off the held-out images (1.2 SE) added 1.5 % over the domain
MIN_LOG_GAIN = 0.01


def _nnls_batch(gram: np.ndarray, xty: np.ndarray, yty: np.ndarray, ridge: float) -> np.ndarray:
    """:func:`btfrig.models.basis_interp.nnls_coefficients` for m systems at once: ``gram`` (m, p, p),
    ``xty`` (m, p, T), ``yty`` (m, T) -> (m, p, T); the same enumeration of supports (every support
    solved with ``ridge`` x its system's mean diagonal added, per column the feasible solution of
    least residual kept, the empty support always feasible)."""
    import itertools

    from btfrig.models.basis_interp import MAX_TERMS, METHOD

    m, p, t = xty.shape
    if p > MAX_TERMS:
        raise ModelError(f"{METHOD}: at most {MAX_TERMS} basis terms (got {p})")
    lam = ridge * np.einsum("mpp->m", gram) / p
    best = np.zeros((m, p, t))
    best_sse = yty.astype(np.float64).copy()
    for size in range(1, p + 1):
        for sup in itertools.combinations(range(p), size):
            sl = list(sup)
            g = gram[:, sl][:, :, sl]
            try:
                c = np.linalg.solve(g + lam[:, None, None] * np.eye(size), xty[:, sl])
            except np.linalg.LinAlgError:
                continue
            sse = (yty - 2.0 * np.einsum("mpt,mpt->mt", c, xty[:, sl])
                   + np.einsum("mpt,mpq,mqt->mt", c, g, c))
            ok = np.all(c >= 0.0, axis=1) & (sse < best_sse) & np.all(np.isfinite(c), axis=1)     # (m, T)
            if ok.any():
                new = np.zeros((m, p, t))
                new[:, sl] = c
                best = np.where(ok[:, None, :], new, best)
                best_sse = np.where(ok, sse, best_sse)
    return best


def choose_sparse_lobes(btf, measured, view_dirs, light_dirs, candidates=None, *, margin: float = 1.0,
                        white=None, max_side: int = 16, cosine: bool = True, ridge: float = 1e-6
                        ) -> tuple[tuple[float, ...], dict]:
    """The lobes of :mod:`btfrig.models.basis_interp` for a sparse scan (a different set of lights
    at each view: no leave-one-view-out of equal folds), from its own images by their
    :func:`basis_held_out` errors e: the candidate of least mean log(1 + e), taken only if it beats
    the nine-weight interpolation (the empty set) by more than ``margin`` standard errors of the
    paired per-image differences of log(1 + e) (:func:`~btfrig.models.basis_interp.choose`) and by
    more than :data:`MIN_LOG_GAIN`; else ``()``.

    On the log scale each held-out image counts for its relative gain or loss: in Delta E a few
    images at a highlight the nine weights miss by 100 or more decide the mean, and a broad lobe
    that reproduces those while adding a false highlight to most other images won on them (on
    the simulator's lacquered wood a lobe of n = 128 took 8 of a regular scan's 17 Delta E off its
    held-out images and doubled the error over the domain; n = 512, which the log scale takes,
    lowers both).

    Returns the exponents and the decision, with every candidate's mean held-out Delta E and
    mean log(1 + Delta E) (``scores``) and the held-out pairs and per-image Delta E of the lobes
    taken (``pairs``, ``per_image``: arrays)."""
    pairs, per = basis_held_out(btf, measured, view_dirs, light_dirs, candidates, white=white,
                                max_side=max_side, cosine=cosine, ridge=ridge)
    return _choose_lobes(pairs, per, margin)


def _choose_lobes(pairs, per: dict, margin: float = 1.0, min_gain: float = MIN_LOG_GAIN
                  ) -> tuple[tuple[float, ...], dict]:
    from btfrig.models.basis_interp import choose

    if () not in per:
        raise ModelError("the candidates must include the empty lobe set (the nine-weight interpolation)")
    scores = [{"exponents": list(e), "mae_lab": float(np.log1p(p).mean()) if len(p) else None,
               "per_image": np.log1p(p)} for e, p in per.items()]
    exps, decision = choose(scores, margin)
    decision = {("log_" + k if k in ("paired_diff", "paired_se") else k): x for k, x in decision.items()}
    if exps and -decision["log_paired_diff"] <= min_gain:
        exps = ()
        decision["decision"] = (f"lobes {decision['best']} gain {-decision['log_paired_diff']:.4f} in log(1 + "
                                f"Delta E), not above {min_gain:g}: not taken")
    return exps, {**decision, "held_out_images": int(len(pairs)),
                  "scores": [{"exponents": list(e), "mae_lab": float(p.mean()) if len(p) else None,
                              "mean_log1p": float(np.log1p(p).mean()) if len(p) else None} for e, p in per.items()],
                  "pairs": pairs, "per_image": per[exps]}


def estimate_errors(btf, measured, view_dirs, light_dirs, *, model: str = "pca-rf", k: int = 8,
                    estimate: str = "held-out", white=None, n_boot: int = 8, seed: int = 0,
                    max_side: int = 16, cosine: bool = True, report: dict | None = None) -> np.ndarray:
    """Estimated reconstruction error (mean Delta E*_ab) at every (view, light) pair, (n_views, n_lights).

    Parameters
    ----------
    btf : (n_views, n_lights, H, W, 3) array; only the ``measured`` images are read.
    measured : (n_views, n_lights) bool.
    view_dirs, light_dirs : (theta, phi) degree tables of the domain.
    model, k, estimate : see the module docstring.
    white : the Lab white (default: the maximum luminance of the measured images).
    n_boot, seed : the bootstrap's resamples and its seed (``estimate="bootstrap"``).
    max_side : the images are subsampled to at most this many texels a side.
    cosine : the images are radiance-like (an HDR scan without radiometric calibration): the
        models interpolate image / cos theta_i, as :func:`reconstruct_domain` does; False for
        images on the reflectance scale (divided by the incidence cosine already).
    report : dict, optional
        Filled with ``model`` (the model whose residuals were estimated: ``basis-interp`` falls
        back to ``pca-rf`` where no lobe set passes) and, for ``basis-interp``, ``lobes`` and the
        lobe choice (``lobe_choice``: :func:`choose_sparse_lobes`'s decision).

    Returns
    -------
    (n_views, n_lights) float64, 0 at measured pairs, finite everywhere.
    """
    if model not in MODELS:
        raise ModelError(f"unknown model {model!r} for the error estimate; known: {', '.join(MODELS)}")
    if estimate not in ESTIMATES:
        raise ModelError(f"unknown error estimate {estimate!r}; known: {', '.join(ESTIMATES)}")
    measured = np.asarray(measured, bool)
    light_dirs = np.asarray(light_dirs, np.float64)
    nv, nl = measured.shape
    if not measured.any():
        raise ModelError("no measured image: nothing to estimate the error from")
    red = {}
    for v in range(nv):
        idx = np.flatnonzero(measured[v])
        if len(idx):
            red[v] = _reduce(np.stack([np.asarray(btf[v, i], np.float64) for i in idx]), max_side)
            if not np.all(np.isfinite(red[v])):
                raise ModelError(f"view {v}: measured images hold non-finite values")
    if white is None:
        white = default_white(np.concatenate([r.reshape(-1, 3) for r in red.values()]))
    basis = None
    if model == "basis-interp":
        if estimate != "held-out":
            raise ModelError("the basis-interp error estimate is held-out only")
        pairs, per = basis_held_out(_Blocks(red, measured), measured, view_dirs, light_dirs, white=white,
                                    max_side=max_side, cosine=cosine)
        exps, decision = _choose_lobes(pairs, per)
        if report is not None:
            report.update({"lobes": list(exps), "lobe_choice": {k: x for k, x in decision.items()
                                                                 if k not in ("pairs", "per_image")}})
        if exps:
            basis = _basis_parts(red, measured, view_dirs, light_dirs, exps, pairs, per[exps], cosine)
        else:
            model = "pca-rf"
    if report is not None:
        report["model"] = "basis-interp" if basis is not None else model
    ang = _angles(light_dirs)
    est = np.zeros((nv, nl))
    known = []
    rng = np.random.default_rng(seed)
    for v in range(nv):
        idx = np.flatnonzero(measured[v])
        todo = np.flatnonzero(~measured[v])
        if not len(todo):
            continue
        if len(idx) < 4:
            est[v, todo] = np.nan            # filled below: unknown, so first in line
            continue
        known.append(v)
        dirs = light_dirs[idx]
        imgs = red[v]
        if estimate == "held-out":
            spacing = _spacing(dirs)
            li, w = barycentric_table(dirs, light_dirs[todo])
            dnear = ang[np.ix_(todo, idx)].min(axis=1)
            scale = np.minimum(1.0, dnear[:, None] / np.maximum(spacing[li], 1e-6))
            if basis is None:
                r = _held_out_view(imgs, dirs, model, k, white, cosine)
                spread = _spread(imgs, dirs, light_dirs[todo], li, w, white, cosine)
            else:
                r = basis["held_out"][v]
                spread = _spread(imgs, dirs, light_dirs[todo], li, w, white, cosine, basis["at"](v, idx),
                                 basis["at"](v, todo))
            est[v, todo] = (np.sum(w * r[li] * scale, axis=1)
                            + spread * np.minimum(1.0, dnear / max(float(np.median(spacing)), 1e-6)))
        else:
            recon = []
            for _ in range(n_boot):
                sub = np.sort(rng.choice(len(idx), size=max(3, int(round(0.8 * len(idx)))), replace=False))
                li, w = barycentric_table(dirs[sub], light_dirs[todo])
                recon.append(np.einsum("qj,qj...->q...", w, imgs[sub][li]))
            recon = np.stack(recon)
            mean = recon.mean(axis=0)
            est[v, todo] = np.mean([_delta_e(r_, mean, white) for r_ in recon], axis=0)
    if np.isnan(est).any():
        top = float(np.max(est[known])) if known else 1.0
        est[np.isnan(est)] = 2.0 * max(top, 1.0)
    if not np.all(np.isfinite(est)):
        raise FloatingPointError("error estimate produced non-finite values")
    est[measured] = 0.0
    return est


def _basis_parts(red: dict, measured, view_dirs, light_dirs, exps, pairs, per, cosine: bool) -> dict:
    """What the basis-interp estimate needs of the lobes ``exps``: each view's held-out errors in
    the order of its measured lights (``pairs``, ``per``: :func:`basis_held_out`'s), and
    ``at(v, lights)``, the basis fitted to every measured image (reflectance, from the block means
    ``red`` of each view) at view v."""
    from btfrig.models.basis_interp import lobe_design, nnls_coefficients

    view_dirs = np.asarray(view_dirs, np.float64)
    held = {}
    for v in red:
        sel = np.flatnonzero(pairs[:, 0] == v)
        if len(sel):
            order = {int(pairs[n, 1]): n for n in sel}
            held[v] = per[[order[int(l)] for l in np.flatnonzero(measured[v])]]
    vi, li = np.nonzero(measured)                                   # view-major, as y below
    cos_l = _cos(light_dirs, cosine)
    shape = next(iter(red.values())).shape[1:]
    y = np.concatenate([red[v].reshape(len(red[v]), -1) / cos_l[np.flatnonzero(measured[v])][:, None]
                        for v in sorted(red)])
    x = lobe_design(view_dirs[vi], light_dirs[li], exps)
    coef = nnls_coefficients(x.T @ x, x.T @ y, np.einsum("mt,mt->t", y, y), 1e-6)

    def at(v, lights):
        xs = lobe_design(np.repeat(view_dirs[v:v + 1], len(lights), 0), light_dirs[lights], exps)
        return (xs @ coef).reshape((len(lights),) + shape)

    return {"held_out": held, "at": at}


class _Blocks:
    """The block means of each view's measured images (``{view: (m, h, w, 3)}``) read as a cube
    ``[v, l]`` at the measured pairs (what :func:`basis_held_out` reads)."""

    def __init__(self, red: dict, measured):
        self._pos = {(v, int(l)): imgs[n] for v, imgs in red.items()
                     for n, l in enumerate(np.flatnonzero(np.asarray(measured)[v]))}

    def __getitem__(self, key):
        return self._pos[(int(key[0]), int(key[1]))]


def choose_pairs(est: np.ndarray, measured, light_dirs, n: int, allowed=None) -> list[tuple[int, int]]:
    """The next ``n`` (view, light) pairs, greedily by the estimated error a new measurement takes
    over, not by its own estimate alone.

    At a view with measured lights M, a new light l becomes the nearest measured one of every light
    l' closer to it than d(l') = min angle(l', M); its benefit is the estimate it takes over,

        b(l) = sum over l' of est(l') * max(0, 1 - angle(l, l') / d(l'))^2

    (its own estimate in full, its neighbours' less the farther they are; the square, as the
    damping below, because a new light mostly fixes what is near it). The pair with the
    largest benefit is taken, then the estimates it took over are damped by (angle / d)^2 and
    d updated, so one pass covers a region of large error instead of piling onto its peak, and a
    broad region (a shadowed band of grazing lights) counts for its extent, not only its peak.

    ``allowed`` (n_views, n_lights) bool restricts the candidates (e.g. to the pairs the rig can
    reach); the estimates of the others still count towards their neighbours' benefit (they are
    interpolated too). Measured pairs are never chosen; fewer than ``n`` come back when the domain
    runs out.
    """
    est = np.maximum(np.nan_to_num(np.array(est, dtype=np.float64)), 0.0)
    measured = np.asarray(measured, bool)
    free = ~measured
    if allowed is not None:
        free &= np.asarray(allowed, bool)
    est[measured] = 0.0
    nv, nl = est.shape
    ang = _angles(np.asarray(light_dirs, np.float64))

    def nearest(v):
        m = measured[v]
        return ang[:, m].min(axis=1) if m.any() else np.full(nl, 180.0)

    def benefit(v, d):
        k = np.clip(1.0 - ang / np.maximum(d, 1e-9)[None, :], 0.0, None) ** 2   # k[l, l']
        b = k @ est[v]
        b[~free[v]] = -np.inf
        return b

    dist = [nearest(v) for v in range(nv)]
    ben = np.stack([benefit(v, dist[v]) for v in range(nv)])
    out: list[tuple[int, int]] = []
    for _ in range(int(n)):
        flat = int(np.argmax(ben))
        v, l = divmod(flat, nl)
        if not np.isfinite(ben[v, l]):
            break
        out.append((v, l))
        free[v, l] = False
        take = ang[l] < dist[v]
        est[v, take] *= (ang[l, take] / np.maximum(dist[v][take], 1e-9)) ** 2
        dist[v] = np.minimum(dist[v], ang[l])
        ben[v] = benefit(v, dist[v])
    return out


def light_spacing_deg(light_dirs) -> float:
    """Median angle (deg) from each direction of a table to its nearest other one (0 for fewer
    than two)."""
    light_dirs = np.asarray(light_dirs, np.float64).reshape(-1, 2)
    return float(np.median(_spacing(light_dirs))) if len(light_dirs) > 1 else 0.0


def reconstruct_domain(btf, measured, view_dirs, light_dirs, cosine: bool = True) -> np.ndarray:
    """Every (view, light) image of the domain, (n_views, n_lights, H, W, 3) float32: measured ones
    interpolated from themselves (i.e. kept), the others by the sparse direction interpolation of
    :func:`btfrig.models.interp.interpolate_sparse`."""
    from btfrig.models.interp import interpolate_sparse

    measured = np.asarray(measured, bool)
    view_dirs = np.asarray(view_dirs, np.float64)
    light_dirs = np.asarray(light_dirs, np.float64)
    nv, nl = measured.shape
    out = None
    for v in range(nv):
        imgs = interpolate_sparse(btf, measured, view_dirs, light_dirs, np.repeat(view_dirs[v:v + 1], nl, 0),
                                  light_dirs, cosine=cosine)
        if out is None:
            out = np.empty((nv, nl) + imgs.shape[1:], np.float32)
        out[v] = imgs
    return out
