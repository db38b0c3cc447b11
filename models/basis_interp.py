"""Angular basis with interpolated residual: a reconstruction between the measured directions.

The survey's direction interpolation ([FH09] sec. 7.4: barycentric weights over the three nearest
views and the three nearest lights, nine weights; :mod:`btfrig.models.interp`) blends measured
images. Between sparse directions it cannot place a highlight where no image saw it: halfway
between two views the blend shows two faint highlights where the surface shows one. This method
models the reflectance of every texel over the whole 4D (view, light) domain with an angular
basis, a constant (diffuse) and normalised Blinn-Phong lobes about the sample normal in the
halfway vector h = (l + v) / |l + v|,

    rho(v, l) ~ c_0 + sum_j c_j (n_j + 2) / 2 cos(theta_h)^n_j                 (1)

(the per-texel BRDF models of [FH09] sec. 4.1.2, here linear in their coefficients: the exponents
n_j are shared), fitted jointly across every view and light, and interpolates only what the basis
leaves, the residual at the measured images, by the nine weights:

    rho(q) = basis(q) c + sum_k w_k(q) (rho_k - basis(k) c)                    (2)

(both terms moved to the query's view when the sample lies above the registration plane: see
Parallax below)

so a measured image is reproduced exactly (the weights of a measured pair are that pair alone),
and where the basis explains nothing (a relief's shadows, an unsampled peak) the result is the
nine-weight interpolation. ``rho`` is the radiance over the light's cosine (clamped at
:data:`~btfrig.models.interp.MIN_COSINE`), as the study's interpolation takes it (``cosine``;
off for a btf.zarr already on the reflectance scale).

Fit. The coefficients of (1) are non-negative (a diffuse term and lobes add light) and found per
texel and channel by exact NNLS: for at most :data:`MAX_TERMS` terms every support set is solved by
least squares from the Gram matrix X^T X (summed over the images, one image at a time: no matrix
of images x texels) with a ridge of ``ridge`` times its mean diagonal, and the feasible solution of
least residual kept (the NNLS optimum is the least-squares solution on its support). Conditioning:
the design's columns are scaled to unit norm; its condition number is reported
(``report.design_condition``); two lobes of close exponents with no image near either peak are
nearly collinear, which the ridge and the non-negativity bound.

Which lobes: chosen from :data:`CANDIDATES` (the empty basis, which is the nine-weight
interpolation itself, included) by leave-one-view-out cross-validation of (2) on the measured
images reduced to at most 16 x 16 block means: every view (at most :data:`MAX_FOLDS`, spread over
the table) is left out in turn, the basis fitted to the other views, the left-out view's images
predicted by (2) from them, and the mean Delta E*_ab ([FH09] Table 5) against them scored. The
choice with the lowest score wins (ties: the fewer terms). So the method never does worse than the
nine-weight interpolation *on its own held-out views*; the report keeps every candidate's score.
With fewer than three views the folds are the images.

Parallax. Rectification registers every view to a reference plane (the fiducial board's); a
sample whose surface lies h above it is seen from view v at the plane point x where the ground
point x + h t_v is, t_v = tan(theta_v) (cos phi_v, sin phi_v): the views' images of one texel are
shifted against each other, and the nine weights blend shifted textures. With a parallax of s = h /
pitch texel pitches, every image is moved to the view it is blended into, out(x) = img(x + s (t_q -
t_v)) (a translation by Lanczos-4 interpolation; theta clamped at 80 degrees), and the basis is
fitted on the images moved to the ground (t = 0). s is found from the images: the candidate of
:data:`PARALLAX` that makes the views' log luminance (each image less its mean) agree best on the
ground (:func:`parallax_sweep`, refined by a parabola), taken only if the leave-one-view-out error
with it beats the error without by more than one standard error of the paired differences. One
height for the whole sample: on the simulator's fabric (a weave 0 to 0.57 mm above the plane) the
sample's true height field undoes hardly more than its mean (benchmarks/bench_recon.py).

Stored: the coefficients (p, H, W, 3) and the residual at every measured image
(n_v, n_i, H, W, 3), float32: more than the measured BTF (a reconstruction, not a compression).
"""

from __future__ import annotations

import itertools

import numpy as np
from btfrig.models.base import (BTFModel, ModelError, check_btf, check_dirs, make_aux, read_model_folder,
                                scale_aware)
from btfrig.models.interp import MIN_COSINE, sparse_weights

from btfrig.core.directions import dirs_to_vectors

METHOD = "basis-interp"
#: lobe exponent sets tried by the cross-validation (the empty set is the nine-weight interpolation)
CANDIDATES: tuple[tuple[float, ...], ...] = ((), (8.0,), (32.0,), (128.0,), (512.0,), (8.0, 32.0),
                                             (32.0, 128.0), (128.0, 512.0), (8.0, 32.0, 128.0),
                                             (32.0, 128.0, 512.0))
#: at most this many terms (constant + lobes): the NNLS enumerates their 2^p - 1 supports
MAX_TERMS = 4
#: the cross-validation leaves out at most this many views (spread over the table)
MAX_FOLDS = 16
#: block-mean side of the images the cross-validation scores
CV_SIDE = 16


def lobe_design(view_dirs, light_dirs, exponents) -> np.ndarray:
    """The basis (1) at (view, light) pairs: (m, 1 + len(exponents)) float64, columns
    [1, (n_j + 2) / 2 cos(theta_h)^n_j] (a lobe is 0 for a view at or below the horizon)."""
    v = dirs_to_vectors(np.asarray(view_dirs, np.float64).reshape(-1, 2))
    l = dirs_to_vectors(np.asarray(light_dirs, np.float64).reshape(-1, 2))
    h = v + l
    norm = np.sqrt(np.einsum("mk,mk->m", h, h))
    cos_h = np.where(norm > 1e-12, h[:, 2] / np.maximum(norm, 1e-12), 0.0)
    cos_h = np.clip(cos_h, 0.0, 1.0) * (v[:, 2] > 0)
    cols = [np.ones(len(v))] + [(n + 2.0) / 2.0 * cos_h ** n for n in exponents]
    return np.stack(cols, axis=1)


def light_cosine(light_dirs, cosine: bool) -> np.ndarray:
    """The divisor of the reflectance: cos(theta_i) clamped at MIN_COSINE (ones without ``cosine``)."""
    ld = np.asarray(light_dirs, np.float64).reshape(-1, 2)
    return np.maximum(np.cos(np.radians(ld[:, 0])), MIN_COSINE) if cosine else np.ones(len(ld))


#: parallax candidates: the sample's surface height above the registration plane, in texel pitches
PARALLAX = (-2.0, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
#: view elevations beyond this count as at it for the parallax (tan theta grows without bound)
PARALLAX_MAX_THETA = 80.0
#: the sweep scores at most this many lights (spread; measured at every view)
PARALLAX_LIGHTS = 9
#: Lanczos taps per side of the translation
LANCZOS_A = 4


def view_shift(dirs) -> np.ndarray:
    """t = tan(theta) (cos phi, sin phi) of view directions (n, 2) -> (n, 2), theta clamped at
    :data:`PARALLAX_MAX_THETA`: a surface point of height h above the registration plane is seen
    from view v at the plane point x with x + h t_v its place on the ground."""
    d = np.asarray(dirs, np.float64).reshape(-1, 2)
    th = np.radians(np.minimum(d[:, 0], PARALLAX_MAX_THETA))
    ph = np.radians(d[:, 1])
    return np.tan(th)[:, None] * np.column_stack([np.cos(ph), np.sin(ph)])


def shift_taps(n: int, delta: float, a: int = LANCZOS_A) -> tuple[np.ndarray, np.ndarray]:
    """The translation x(i + delta) of n samples by the Lanczos-a kernel: source indices and
    weights (n, 2a) (weights normalised; samples beyond the ends mirrored, the edge repeated)."""
    pos = np.arange(n, dtype=np.float64) + float(delta)
    j = np.floor(pos).astype(np.int64)[:, None] + np.arange(-a + 1, a + 1)[None, :]
    x = pos[:, None] - j
    w = np.sinc(x) * np.sinc(x / a)
    w /= w.sum(axis=1, keepdims=True)
    period = 2 * n
    jm = np.mod(j, period)
    return np.where(jm >= n, period - 1 - jm, jm), w


def shift_matrix(n: int, delta: float, a: int = LANCZOS_A) -> np.ndarray:
    """(n, n) matrix M with (M x)[i] = x(i + delta) (:func:`shift_taps` as a matrix)."""
    j, w = shift_taps(n, delta, a)
    m = np.zeros((n, n))
    np.add.at(m, (np.repeat(np.arange(n), 2 * a), j.ravel()), w.ravel())
    return m


def move(img: np.ndarray, s, t_from, t_to) -> np.ndarray:
    """An image (..., H, W, C) of the view with shift vector ``t_from`` as the view ``t_to`` sees it
    for a surface ``s`` texel pitches above the registration plane: out(x) = img(x + s (t_to -
    t_from)) (x along the columns, y against the rows), a translation by Lanczos interpolation;
    the image itself when the shift is below 1e-6 texel. ``s`` an (H, W) height field: the
    displacement of each texel its own (:func:`warp`)."""
    if np.ndim(s):
        return warp(img, s, t_from, t_to)
    d = float(s) * (np.asarray(t_to, np.float64) - np.asarray(t_from, np.float64))
    dc, dr = d[0], -d[1]
    if abs(dc) < 1e-6 and abs(dr) < 1e-6:
        return img
    a = np.asarray(img)
    out = _along(a, -3, *shift_taps(a.shape[-3], dr)) if abs(dr) >= 1e-6 else a
    out = _along(out, -2, *shift_taps(a.shape[-2], dc)) if abs(dc) >= 1e-6 else out
    return out.astype(a.dtype, copy=False)


#: fixed-point iterations of :func:`warp` for the surface point a texel sees
WARP_ITERATIONS = 3


def warp(img: np.ndarray, height: np.ndarray, t_from, t_to) -> np.ndarray:
    """:func:`move` with a height field on the ground: out(y) = img(y + s(X) (t_to - t_from)),
    ``height`` s (H, W) in texel pitches, X the surface point the view ``t_to`` sees at y, X = y +
    s(X) t_to (exact, X = y, when moving to the ground, t_to = 0; else :data:`WARP_ITERATIONS`
    fixed-point steps from X = y, s read bilinearly: they converge where the field's slope times
    |t_to| is below 1, i.e. where the surface does not hide itself from that view; at a steeper
    place, a fold seen at a grazing view, the result is one of the points along the ray). So
    moving an image to the ground and from there to a view is the move to that view. Cubic-spline
    interpolation (:func:`scipy.ndimage.map_coordinates`, mirrored at the border as :func:`move`)."""
    from scipy.ndimage import map_coordinates

    a = np.asarray(img)
    hgt = np.asarray(height, np.float64)
    h, w = a.shape[-3:-1]
    if hgt.shape != (h, w):
        raise ModelError(f"{METHOD}: height field {hgt.shape} does not match the images' {(h, w)}")
    d = np.asarray(t_to, np.float64) - np.asarray(t_from, np.float64)
    if abs(d[0]) < 1e-9 and abs(d[1]) < 1e-9:
        return a
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    to = np.asarray(t_to, np.float64)
    sx = hgt
    if abs(to[0]) > 1e-9 or abs(to[1]) > 1e-9:
        for _ in range(WARP_ITERATIONS):
            sx = map_coordinates(hgt, np.stack([yy - sx * to[1], xx + sx * to[0]]), order=1, mode="nearest")
    out = _cubic_at(a.reshape((-1, h, w, a.shape[-1])), yy - sx * d[1], xx + sx * d[0])
    return out.reshape(a.shape).astype(a.dtype, copy=False)


def _keys(x: np.ndarray) -> np.ndarray:
    """Keys' cubic convolution kernel (a = -1/2: exact for quadratics) at offsets ``x``."""
    x = np.abs(x)
    return np.where(x < 1.0, (1.5 * x - 2.5) * x * x + 1.0,
                    np.where(x < 2.0, ((-0.5 * x + 2.5) * x - 4.0) * x + 2.0, 0.0))


def _cubic_at(a: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Images ``a`` (n, H, W, C) at the points (rows, cols) (H, W) by Keys' cubic convolution, 16
    gathers (samples beyond the ends mirrored with the edge repeated, as :func:`shift_taps`)."""
    h, w = a.shape[1:3]
    r0, c0 = np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)
    fr, fc = rows - r0, cols - c0

    def mirror(j, n):
        j = np.mod(j, 2 * n)
        return np.where(j >= n, 2 * n - 1 - j, j)

    out = np.zeros(a.shape, np.float64)
    for i in range(-1, 3):
        ri, wr = mirror(r0 + i, h), _keys(fr - i)
        for j in range(-1, 3):
            wgt = (wr * _keys(fc - j))[None, :, :, None]
            out += wgt * a[:, ri, mirror(c0 + j, w)]
    return out


def _along(a: np.ndarray, axis: int, j: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The taps (source indices ``j``, weights ``w``, (n, 2a)) applied along ``axis`` of ``a``: a
    sum of 2a gathers (no BLAS call: a small matrix product is slow with the BLAS threads of a
    loaded machine)."""
    x = np.moveaxis(a, axis, 0)
    out = np.zeros(x.shape, np.float64)
    shape = (-1,) + (1,) * (x.ndim - 1)
    for k in range(j.shape[1]):
        out += w[:, k].reshape(shape) * x[j[:, k]]
    return np.moveaxis(out, 0, axis)


def nnls_coefficients(gram: np.ndarray, xty: np.ndarray, yty: np.ndarray, ridge: float) -> np.ndarray:
    """Non-negative least squares for many right-hand sides with one design: (p, T) coefficients.

    ``gram`` (p, p) = X^T X, ``xty`` (p, T) = X^T y, ``yty`` (T,) = y^T y. Every support set is
    solved (with ``ridge`` x the mean diagonal added to its Gram matrix); per column the feasible
    solution (all >= 0) of least residual is kept; the empty support (all zero) is always feasible.
    """
    p, t = xty.shape
    if p > MAX_TERMS:
        raise ModelError(f"{METHOD}: at most {MAX_TERMS} basis terms (got {p})")
    lam = ridge * float(np.mean(np.diag(gram))) if p else 0.0
    best = np.zeros((p, t))
    best_sse = yty.astype(np.float64).copy()
    for size in range(1, p + 1):
        for sup in itertools.combinations(range(p), size):
            s = list(sup)
            g = gram[np.ix_(s, s)] + lam * np.eye(size)
            try:
                c = np.linalg.solve(g, xty[s])
            except np.linalg.LinAlgError:
                continue
            sse = yty - 2.0 * np.einsum("pt,pt->t", c, xty[s]) + np.einsum("pt,pq,qt->t", c, gram[np.ix_(s, s)], c)
            ok = np.all(c >= 0.0, axis=0) & (sse < best_sse) & np.all(np.isfinite(c), axis=0)
            if ok.any():
                best[:, ok] = 0.0
                best[np.ix_(s, np.flatnonzero(ok))] = c[:, ok]
                best_sse = np.where(ok, sse, best_sse)
    return best


def _fit_coefficients(rho, vidx, lidx, vd, ld, exponents, ridge):
    """Coefficients (p, T) of (1) for the images (vidx[m], lidx[m]) of ``rho`` (nv, nl, T)."""
    x = lobe_design(vd[vidx], ld[lidx], exponents)
    gram = x.T @ x
    xty = np.zeros((x.shape[1], rho.shape[-1]))
    yty = np.zeros(rho.shape[-1])
    for a in range(0, len(x), 64):             # 64 images at a time: no matrix of images x texels
        y = rho[vidx[a:a + 64], lidx[a:a + 64]].astype(np.float64)
        xty += x[a:a + 64].T @ y
        yty += np.einsum("mt,mt->t", y, y)
    return nnls_coefficients(gram, xty, yty, ridge)


def _reduce(img: np.ndarray, side: int) -> np.ndarray:
    h, w = img.shape[-3:-1]
    fy, fx = max(1, -(-h // side)), max(1, -(-w // side))
    hh, ww = h // fy * fy, w // fx * fx
    x = img[..., :hh, :ww, :]
    x = x.reshape(x.shape[:-3] + (hh // fy, fy, ww // fx, fx, 3))
    return x.mean(axis=(-4, -2), dtype=np.float64)


def _folds(vd: np.ndarray, nl: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(held-out views, held-out lights) index pairs per fold: whole views (spread over the table,
    at most MAX_FOLDS), or single images with fewer than three views."""
    nv = len(vd)
    if nv >= 3:
        from btfrig.core.directions import spread_subset

        pick = range(nv) if nv <= MAX_FOLDS else spread_subset(vd, MAX_FOLDS)
        return [(np.full(nl, v), np.arange(nl)) for v in sorted(int(i) for i in pick)]
    if nv * nl >= 3:
        return [(np.array([v]), np.array([l])) for v in range(nv) for l in range(nl)]
    return []


def cross_validate(rho_small, vd, ld, cos_l, white, candidates=CANDIDATES, ridge: float = 1e-6,
                   shift: float = 0.0) -> list[dict]:
    """The held-out score of every candidate lobe set (see the module docstring): a list of
    {"exponents", "mae_lab", "per_image"} (mae_lab None when there are no folds); ``shift``: the
    parallax in texel pitches of ``rho_small``."""
    if np.ndim(shift) or shift:
        return _cross_validate_parallax(rho_small, vd, ld, cos_l, white, candidates, ridge, shift)
    from btfrig.models.metrics import linear_rgb_to_lab

    nv, nl = rho_small.shape[:2]
    shape = rho_small.shape[2:]
    flat = rho_small.reshape(nv, nl, -1)
    folds = _folds(vd, nl)
    vi_all, li_all = np.repeat(np.arange(nv), nl), np.tile(np.arange(nl), nv)
    designs = {exps: lobe_design(vd[vi_all], ld[li_all], exps) for exps in candidates}
    errs: dict = {exps: [] for exps in candidates}
    for hv, hl in folds:
        train = np.ones((nv, nl), bool)
        train[hv, hl] = False
        try:         # the weights depend on the fold, not on the candidate: once per fold
            wv, wl, w = sparse_weights(train, vd, ld, vd[hv], ld[hl], views_present=train.any(axis=1))
        except ModelError:
            continue
        vi, li = np.nonzero(train)
        true = flat[hv, hl] * cos_l[hl, None]
        lab_true = linear_rgb_to_lab(true.reshape((-1,) + shape), white)
        for exps in candidates:
            coef = _fit_coefficients(flat, vi, li, vd, ld, exps, ridge)
            resid = flat - (designs[exps] @ coef).reshape(nv, nl, -1)
            pred = lobe_design(vd[hv], ld[hl], exps) @ coef
            for s in range(w.shape[1]):
                pred += w[:, s, None] * resid[wv[:, s], wl[:, s]]
            pred = np.maximum(pred, 0.0) * cos_l[hl, None]
            d = lab_true - linear_rgb_to_lab(pred.reshape((-1,) + shape), white)
            errs[exps].append(np.sqrt(np.sum(d * d, axis=-1)).mean(axis=(-2, -1)))
    out = []
    for exps in candidates:
        per = np.concatenate(errs[exps]) if errs[exps] else np.zeros(0)
        out.append({"exponents": list(exps), "mae_lab": float(per.mean()) if len(per) else None, "per_image": per})
    return out


def _cross_validate_parallax(rho, vd, ld, cos_l, white, candidates, ridge, shift):
    """:func:`cross_validate` with the parallax undone: the basis fitted to the images moved to
    the ground, the left-out images predicted by (2) with every image moved to their view."""
    from btfrig.models.metrics import linear_rgb_to_lab

    nv, nl = rho.shape[:2]
    shape = rho.shape[2:]
    t = view_shift(vd)
    ground = np.stack([move(rho[v], shift, t[v], (0.0, 0.0)) for v in range(nv)])
    gflat = ground.reshape(nv, nl, -1)
    errs: dict = {exps: [] for exps in candidates}
    for hv, hl in _folds(vd, nl):
        train = np.ones((nv, nl), bool)
        train[hv, hl] = False
        try:
            wv, wl, w = sparse_weights(train, vd, ld, vd[hv], ld[hl], views_present=train.any(axis=1))
        except ModelError:
            continue
        vi, li = np.nonzero(train)
        lab_true = linear_rgb_to_lab(rho[hv, hl] * cos_l[hl, None, None, None], white)
        for exps in candidates:
            coef = _fit_coefficients(gflat, vi, li, vd, ld, exps, ridge).reshape((-1,) + shape)
            pred = np.empty((len(hv),) + shape)
            for r in range(len(hv)):
                q = t[hv[r]]
                acc = move(np.tensordot(lobe_design(vd[hv[r]], ld[hl[r]], exps)[0], coef, axes=(0, 0)), shift,
                           (0.0, 0.0), q)
                for k in range(w.shape[1]):
                    if w[r, k] <= 0:
                        continue
                    v, l = wv[r, k], wl[r, k]
                    basis_k = move(np.tensordot(lobe_design(vd[v], ld[l], exps)[0], coef, axes=(0, 0)), shift,
                                   (0.0, 0.0), t[v])
                    acc = acc + w[r, k] * move(rho[v, l] - basis_k, shift, t[v], q)
                pred[r] = acc
            pred = np.maximum(pred, 0.0) * cos_l[hl, None, None, None]
            d = lab_true - linear_rgb_to_lab(pred, white)
            errs[exps].append(np.sqrt(np.sum(d * d, axis=-1)).mean(axis=(-2, -1)))
    out = []
    for exps in candidates:
        per = np.concatenate(errs[exps]) if errs[exps] else np.zeros(0)
        out.append({"exponents": list(exps), "mae_lab": float(per.mean()) if len(per) else None, "per_image": per})
    return out


def parallax_sweep(rho, vd, ld, candidates=PARALLAX) -> tuple[float | None, list[dict]]:
    """The parallax (texel pitches) that makes the views agree best: every view's log luminance
    under up to :data:`PARALLAX_LIGHTS` lights measured at every view (spread) moved to the ground
    for each candidate, each image less its mean (the views' shading differs in level), the
    variance across the views summed over the texels away from the border; the best candidate,
    refined by a parabola through it and its neighbours. None when it cannot be scored (one
    view, fewer than 8 x 8 texels)."""
    from btfrig.core.directions import spread_subset

    nv, nl, h, w = rho.shape[:4]
    if nv < 2 or h < 8 or w < 8:
        return None, []
    lights = spread_subset(ld, min(PARALLAX_LIGHTS, nl))
    lum = np.log(np.maximum(rho[:, lights].astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722]), 1e-6))
    lum = lum[..., None]                                          # (nv, nl', H, W, 1)
    t = view_shift(vd)
    reach = max(abs(c) for c in candidates) * float(np.abs(t).max())
    m = int(min(np.ceil(reach) + LANCZOS_A, (min(h, w) - 2) // 2))
    costs = []
    for c in candidates:
        g = np.stack([move(lum[v], c, t[v], (0.0, 0.0)) for v in range(nv)])[..., m:h - m, m:w - m, 0]
        g = g - g.mean(axis=(-2, -1), keepdims=True)
        costs.append(float(np.mean((g - g.mean(axis=0, keepdims=True)) ** 2)))
    k = int(np.argmin(costs))
    best = float(candidates[k])
    if 0 < k < len(candidates) - 1:
        x0, x1, x2 = candidates[k - 1], candidates[k], candidates[k + 1]
        y0, y1, y2 = costs[k - 1], costs[k], costs[k + 1]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
        if a > 0:
            best = float(np.clip(-b / (2 * a), x0, x2))
    return best, [{"texels": float(c), "cost": v} for c, v in zip(candidates, costs)]


#: the height field's sweep: offsets (texel pitches) about the sample's one height
HEIGHT_STEPS = tuple(float(x) for x in np.arange(-3.0, 3.001, 0.25))
#: side (texels) of the window the height field's matching cost is summed over
HEIGHT_WINDOW = 5


def height_field(rho, vd, ld, base: float, steps=HEIGHT_STEPS, window: int = HEIGHT_WINDOW) -> tuple[np.ndarray, dict]:
    """A height field (H, W) in texel pitches: a plane sweep of :func:`parallax_sweep`'s cost per
    texel. For every height ``base + step`` every view's log luminance (the lights of the sweep,
    each image less its mean) is moved to the ground as one translation, its variance across the
    views taken at each texel, averaged over the lights and over a ``window`` x ``window`` box;
    each texel takes the height of least cost, refined by a parabola through its neighbours (a
    step at either end of the sweep is kept unrefined and counted: ``at_bound``). Conditioning: a
    texel whose views agree at every height (a uniform patch, a black one: the log is clamped at
    1e-6) has a flat cost and an arbitrary height; the window shares its neighbours' texture, and
    a wrong height there costs little (the views agree anyway); where the cost does not change with
    the height at all (no texture within the window: uniform, black or saturated in every view)
    the texel keeps ``base`` (counted: ``flat``)."""
    from scipy.ndimage import uniform_filter

    from btfrig.core.directions import spread_subset

    nv, nl, h, w = rho.shape[:4]
    if nv < 2 or h < 8 or w < 8:
        raise ModelError(f"{METHOD}: a height field needs two views and 8 x 8 texels (got {nv}, {h} x {w})")
    lights = spread_subset(ld, min(PARALLAX_LIGHTS, nl))
    lum = np.log(np.maximum(rho[:, lights].astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722]), 1e-6))
    lum = (lum - lum.mean(axis=(-2, -1), keepdims=True))[..., None]
    t = view_shift(vd)
    steps = np.asarray(steps, np.float64)
    costs = np.empty((len(steps), h, w))
    for k, st in enumerate(steps):
        g = np.stack([move(lum[v], base + st, t[v], (0.0, 0.0)) for v in range(nv)])[..., 0]
        c = np.mean((g - g.mean(axis=0, keepdims=True)) ** 2, axis=(0, 1))
        costs[k] = uniform_filter(c, size=int(window), mode="reflect")
    k = np.argmin(costs, axis=0)
    inner = (k > 0) & (k < len(steps) - 1)
    kc = np.clip(k, 1, len(steps) - 2)
    yy, xx = np.mgrid[0:h, 0:w]
    y0, y1, y2 = costs[kc - 1, yy, xx], costs[kc, yy, xx], costs[kc + 1, yy, xx]
    den = y0 - 2.0 * y1 + y2
    off = np.where(inner & (den > 0), 0.5 * (y0 - y2) / np.where(den > 0, den, 1.0), 0.0)
    step = float(np.median(np.diff(steps))) if len(steps) > 1 else 0.0
    field = base + steps[k] + np.clip(off, -0.5, 0.5) * step
    flat = np.ptp(costs, axis=0) <= 1e-12 * (1.0 + costs.max(axis=0))
    field[flat] = base                   # no texture to match (uniform, black, saturated): the one height
    info = {"base": float(base), "steps": [float(steps[0]), float(steps[-1]), step], "window": int(window),
            "at_bound": int((~inner & ~flat).sum()), "flat": int(flat.sum()), "mean": float(field.mean()),
            "sd": float(field.std())}
    return field, info


def choose(scores: list[dict], margin: float = 1.0) -> tuple[tuple[float, ...], dict]:
    """The lobe set of least held-out error, taken if it beats the empty basis (the nine-weight
    interpolation) by more than ``margin`` standard errors of the paired per-image differences;
    else the empty basis. Returns the exponents and the decision (paired difference, its SE, the
    images)."""
    scored = [s for s in scores if s["mae_lab"] is not None and len(s["per_image"])]
    base = next((s for s in scored if not s["exponents"]), None)
    if not scored or base is None:
        return (), {"decision": "no held-out images: the nine-weight interpolation"}
    best = min(scored, key=lambda s: (s["mae_lab"], len(s["exponents"])))
    if not best["exponents"] or len(best["per_image"]) != len(base["per_image"]):
        return (), {"decision": "the nine-weight interpolation scores best"}
    d = best["per_image"] - base["per_image"]
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("inf")
    info = {"best": best["exponents"], "paired_diff": float(d.mean()), "paired_se": se, "images": int(len(d))}
    if -float(d.mean()) > margin * se:
        return tuple(best["exponents"]), {**info, "decision": f"lobes {best['exponents']}"}
    return (), {**info, "decision": f"lobes {best['exponents']} within {margin:g} SE of the nine-weight "
                                    "interpolation: not taken"}


class BasisInterpModel(BTFModel):
    method = METHOD
    equation = "angular basis (eq. 1 of btfrig.models.basis_interp) + [FH09] sec. 7.4 on the residual"
    evaluates_pairs = True      # evaluates any (view, light) pair itself: the basis at the pair

    @property
    def exponents(self) -> tuple[float, ...]:
        return tuple(float(x) for x in self.meta["exponents"])

    @property
    def cosine(self) -> bool:
        return bool(self.meta.get("cosine", True))

    @property
    def parallax(self) -> float:
        """The surface's height above the registration plane undone between views (texel pitches)."""
        return float(self.meta.get("parallax_texels", 0.0))

    @property
    def shift(self):
        """What moves the images between the views: the height field (H, W) in texel pitches when
        one was fitted (``arrays["height"]``), else :attr:`parallax`."""
        if "height" in self.arrays:
            return self.arrays["height"].astype(np.float64)
        return self.parallax

    def _model(self, view_dirs, light_dirs) -> np.ndarray:
        """The basis part (m, H, W, 3) float64 at (view, light) pairs, in reflectance, on the
        ground (as the nadir view sees it)."""
        x = lobe_design(view_dirs, light_dirs, self.exponents)
        c = self.arrays["coefficients"].astype(np.float64)
        return np.tensordot(x, c, axes=(1, 0))

    def _t(self, view_dirs) -> np.ndarray:
        return view_shift(view_dirs)

    def _evaluate(self, view_index: int, light_index: int) -> np.ndarray:
        v, i = self._check_index(view_index, light_index)
        if self.sparse:
            return self._pairs(self.view_dirs[v:v + 1], self.light_dirs[i:i + 1])[0].astype(np.float32)
        basis = move(self._model(self.view_dirs[v], self.light_dirs[i])[0], self.shift, (0.0, 0.0),
                     self._t(self.view_dirs[v])[0])
        rho = basis + self.arrays["residual"][v, i]
        return (rho * light_cosine(self.light_dirs[i], self.cosine)[0]).astype(np.float32)

    def _reconstruct_view(self, view_index: int) -> np.ndarray:
        v = int(view_index)
        nl = self.shape[1]
        if self.sparse:
            return self._pairs(np.repeat(self.view_dirs[v:v + 1], nl, 0), self.light_dirs).astype(np.float32)
        basis = move(self._model(np.repeat(self.view_dirs[v:v + 1], nl, 0), self.light_dirs), self.shift,
                     (0.0, 0.0), self._t(self.view_dirs[v])[0])
        rho = basis + self.arrays["residual"][v]
        return (rho * light_cosine(self.light_dirs, self.cosine)[:, None, None, None]).astype(np.float32)

    def evaluate_pairs(self, view_q, light_q, weights=None) -> np.ndarray:
        """Images (q, H, W, 3) float32 at (view, light) queries by (2).

        Parameters
        ----------
        view_q, light_q : (q, 2) array_like
            (theta, phi) degrees.
        weights : (view index, light index, weight) of shape (q, 9) each, optional
            The residual's interpolation weights into this model's tables (default:
            :func:`~btfrig.models.interp.sparse_weights` over them; a caller whose view table is
            larger than the model's passes those of its own table, mapped to the model's views).
        """
        view_q = np.asarray(view_q, np.float64).reshape(-1, 2)
        light_q = np.asarray(light_q, np.float64).reshape(-1, 2)
        if self.view_dirs is None or self.light_dirs is None:
            raise ModelError(f"{METHOD}: model has no direction tables")
        for name, q in (("view", view_q), ("light", light_q)):
            bad = ~(np.isfinite(q).all(axis=1) & (q[:, 0] >= 0.0) & (q[:, 0] <= 90.0))
            if bad.any():
                raise ModelError(f"{METHOD}: {name} query {q[bad][0].tolist()} is not a direction (finite, theta in "
                                 "[0, 90] degrees)")
        if len(view_q) != len(light_q):
            raise ModelError(f"{METHOD}: {len(view_q)} view queries for {len(light_q)} light queries")
        return self._out(self._pairs(view_q, light_q, weights))

    @property
    def sparse(self) -> bool:
        """Fitted to a sparse cube (:func:`fit_sparse`): the residual is held at the measured images alone."""
        return "measured" in self.arrays

    def _pairs(self, view_q, light_q, weights=None) -> np.ndarray:
        nv, nl = self.shape[:2]
        if weights is None:            # a sparse fit's residual is held at its measured images alone
            mask = self.arrays["measured"] if "measured" in self.arrays else np.ones((nv, nl), bool)
            weights = sparse_weights(np.asarray(mask, bool), self.view_dirs, self.light_dirs, view_q, light_q)
        vi, li, w = (np.asarray(a) for a in weights)
        out = self._model(view_q, light_q)
        res = self.arrays["residual"]
        s = self.shift
        if np.ndim(s) == 0 and s == 0.0:
            for k in range(w.shape[1]):
                out += w[:, k, None, None, None] * res[vi[:, k], li[:, k]]
        else:           # every image moved to the query view: the parallax undone (one interpolation each)
            tq, tv = self._t(view_q), self._t(self.view_dirs)
            for r in range(len(view_q)):
                acc = move(out[r], s, (0.0, 0.0), tq[r])
                for k in range(w.shape[1]):
                    if w[r, k] > 0:
                        acc = acc + w[r, k] * move(res[vi[r, k], li[r, k]].astype(np.float64), s, tv[vi[r, k]], tq[r])
                out[r] = acc
        out *= light_cosine(light_q, self.cosine)[:, None, None, None]
        return out

    def evaluate_dir(self, light_dir, view_dir) -> np.ndarray:
        """Image for an arbitrary (light, view) pair of (theta, phi) degrees by (2)."""
        return self.evaluate_pairs(np.reshape(view_dir, (1, 2)), np.reshape(light_dir, (1, 2)))[0]


@scale_aware
def fit(btf: np.ndarray, view_dirs=None, light_dirs=None, exponents=None, cosine: bool = True,
        ridge: float = 1e-6, parallax=None, height=None) -> BasisInterpModel:
    """Fit the angular basis (1) with its residual (2) (see the module docstring).

    Parameters
    ----------
    btf : (n_views, n_lights, H, W, 3) ndarray
    view_dirs, light_dirs : (n, 2) array_like
        The (theta, phi) degree tables (required: the basis is a function of the directions).
    exponents : sequence of float, optional
        The lobe exponents (at most ``MAX_TERMS - 1``; ``()`` is the nine-weight interpolation);
        default: chosen by leave-one-view-out cross-validation among :data:`CANDIDATES`.
    cosine : bool
        Model the radiance over the light's cosine (off for a cube on the reflectance scale).
    ridge : float
        Added to the Gram matrix, times its mean diagonal (conditioning; >= 0).
    parallax : float, optional
        The sample surface's height above the registration plane in texel pitches, undone between
        the views (0: none); default: found by :func:`parallax_sweep` and taken only if the
        held-out views confirm it.
    height : (H, W) array_like or False, optional
        A height field in texel pitches undone between the views instead of the one ``parallax``
        (False: none); default: :func:`height_field` about the parallax, tried where a parallax
        was taken and kept only if the held-out views confirm it against the one height
        (:func:`_choose_height`).

    Returns
    -------
    BasisInterpModel
    """
    btf = check_btf(btf)
    nv, nl, h, w, _ = btf.shape
    view_dirs = check_dirs(view_dirs, nv, "view", required=True)
    light_dirs = check_dirs(light_dirs, nl, "light", required=True)
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ModelError(f"{METHOD}: ridge must be a finite number >= 0, got {ridge}")
    if parallax is not None and not (np.isfinite(parallax) and abs(parallax) <= 64):
        raise ModelError(f"{METHOD}: parallax must be a finite number of texel pitches within +-64, got {parallax}")
    cos_l = light_cosine(light_dirs, cosine)
    rho = btf / cos_l[None, :, None, None, None].astype(np.float32)
    report: dict = {}
    from btfrig.models.metrics import default_white

    white = default_white(btf)
    if exponents is None:
        small = _reduce(rho, CV_SIDE)
        scores = cross_validate(small, view_dirs, light_dirs, cos_l, white, CANDIDATES, ridge)
        exponents, decision = choose(scores)
        report["cross_validation"] = {"folds": "views" if nv >= 3 else "images", "block_side": CV_SIDE,
                                      "scores": [{"exponents": s["exponents"], "mae_lab": s["mae_lab"]}
                                                 for s in scores], **decision}
    exponents = tuple(float(x) for x in exponents)
    if len(exponents) + 1 > MAX_TERMS or any(not (np.isfinite(n) and n >= 0) for n in exponents):
        raise ModelError(f"{METHOD}: exponents must be at most {MAX_TERMS - 1} finite numbers >= 0, got "
                         f"{list(exponents)}")
    if parallax is None:
        parallax, report["parallax"] = _choose_parallax(rho, view_dirs, light_dirs, cos_l, white, exponents, ridge)
    parallax = float(parallax)
    if height is None:
        height, report["height"] = _choose_height(rho, view_dirs, light_dirs, cos_l, white, exponents, ridge,
                                                  parallax)
    elif height is not False:
        height = np.asarray(height, np.float64)
        if height.shape != (h, w) or not (np.all(np.isfinite(height)) and np.abs(height).max() <= 64):
            raise ModelError(f"{METHOD}: height must be finite texel pitches within +-64 of shape {(h, w)}, got "
                             f"shape {height.shape}")
    if height is False or height is None:
        height = None
    else:
        parallax = float(np.mean(height))
    shift = parallax if height is None else height
    t = view_shift(view_dirs)
    ground = rho if (height is None and parallax == 0.0) else np.stack([move(rho[v], shift, t[v], (0.0, 0.0))
                                                                          for v in range(nv)])
    flat = ground.reshape(nv, nl, -1)
    vi, li = np.repeat(np.arange(nv), nl), np.tile(np.arange(nl), nv)
    coef = _fit_coefficients(flat, vi, li, view_dirs, light_dirs, exponents, ridge)
    x = lobe_design(view_dirs[vi], light_dirs[li], exponents)
    xs = x / np.maximum(np.linalg.norm(x, axis=0), 1e-300)
    report["design_condition"] = float(np.linalg.cond(xs)) if len(x) >= x.shape[1] else float("inf")
    coef32 = coef.reshape((len(exponents) + 1, h, w, 3)).astype(np.float32)
    resid = np.empty_like(rho)
    for v in range(nv):
        basis = np.tensordot(x[v * nl:(v + 1) * nl], coef32.astype(np.float64), axes=(1, 0))
        resid[v] = rho[v] - move(basis, shift, (0.0, 0.0), t[v])
    report["residual_share"] = float(np.abs(resid).sum() / max(float(np.abs(rho).sum(dtype=np.float64)), 1e-300))
    meta = {"shape": [nv, nl, h, w], "exponents": list(exponents), "cosine": bool(cosine), "ridge": float(ridge),
            "parallax_texels": parallax, "report": report}
    arrays = {"coefficients": coef32, "residual": resid.astype(np.float32)}
    if height is not None:
        arrays["height"] = height.astype(np.float32)
    return BasisInterpModel(arrays, meta, make_aux(view_dirs, light_dirs))


def fit_sparse(btf: np.ndarray, measured, view_dirs, light_dirs, exponents, cosine: bool = True,
               ridge: float = 1e-6, parallax: float = 0.0) -> BasisInterpModel:
    """Fit (1) and (2) to a sparse cube: the images ``measured`` marks, a different set of lights
    at each view (an adaptive scan's domain). The lobes and the parallax are given (a sparse
    domain has no leave-one-view-out of equal folds: choose them with :func:`fit` on a regular
    part of the scan, e.g. its first pass); the coefficients are fitted to every measured image,
    the residual is kept at those alone and interpolated by :func:`~btfrig.models.interp.sparse_weights`
    over them (``arrays["measured"]``), so a measured image is reproduced exactly and an
    unmeasured one is never read.

    Parameters
    ----------
    btf : (n_views, n_lights, H, W, 3) ndarray
        Any value (NaN too) where not measured.
    measured : (n_views, n_lights) bool array_like
    view_dirs, light_dirs : (n, 2) array_like
    exponents : sequence of float
        The lobe exponents (``()``: the nine-weight interpolation of the sparse images).
    cosine, ridge, parallax
        As :func:`fit` (``parallax`` in texel pitches, given).

    Returns
    -------
    BasisInterpModel
    """
    btf = np.asarray(btf)
    mask = np.asarray(measured, bool)
    if btf.ndim != 5 or mask.shape != btf.shape[:2]:
        raise ModelError(f"{METHOD}: measured mask {mask.shape} does not match the cube {btf.shape}")
    if not mask.any():
        raise ModelError(f"{METHOD}: no measured image to fit")
    cube = np.where(mask[:, :, None, None, None], btf, np.float32(0.0)).astype(np.float32)
    return _fit_sparse(cube, mask, view_dirs, light_dirs, exponents, cosine, ridge, parallax)


@scale_aware
def _fit_sparse(btf, mask, view_dirs, light_dirs, exponents, cosine, ridge, parallax) -> BasisInterpModel:
    btf = check_btf(btf)
    nv, nl, h, w, _ = btf.shape
    view_dirs = check_dirs(view_dirs, nv, "view", required=True)
    light_dirs = check_dirs(light_dirs, nl, "light", required=True)
    exponents = tuple(float(x) for x in exponents)
    if len(exponents) + 1 > MAX_TERMS or any(not (np.isfinite(n) and n >= 0) for n in exponents):
        raise ModelError(f"{METHOD}: exponents must be at most {MAX_TERMS - 1} finite numbers >= 0, got "
                         f"{list(exponents)}")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ModelError(f"{METHOD}: ridge must be a finite number >= 0, got {ridge}")
    if np.ndim(parallax) and np.shape(parallax) != (h, w):
        raise ModelError(f"{METHOD}: height field {np.shape(parallax)} does not match the images' {(h, w)}")
    if not (np.all(np.isfinite(parallax)) and np.max(np.abs(parallax)) <= 64):
        raise ModelError(f"{METHOD}: parallax must be finite texel pitches within +-64, got {parallax}")
    height = np.asarray(parallax, np.float64) if np.ndim(parallax) else None
    parallax = float(np.mean(parallax))
    shift = parallax if height is None else height
    cos_l = light_cosine(light_dirs, cosine)
    vi, li = np.nonzero(mask)
    t = view_shift(view_dirs)
    rho = np.zeros(btf.shape, np.float32)
    for v, i in zip(vi, li):
        r = btf[v, i] / np.float32(cos_l[i])
        rho[v, i] = r if (height is None and parallax == 0.0) else move(r, shift, t[v], (0.0, 0.0))
    coef = _fit_coefficients(rho.reshape(nv, nl, -1), vi, li, view_dirs, light_dirs, exponents, ridge)
    coef32 = coef.reshape((len(exponents) + 1, h, w, 3)).astype(np.float32)
    x = lobe_design(view_dirs[vi], light_dirs[li], exponents)
    resid = np.zeros(btf.shape, np.float32)
    for m, (v, i) in enumerate(zip(vi, li)):
        basis = np.tensordot(x[m:m + 1], coef32.astype(np.float64), axes=(1, 0))[0]
        resid[v, i] = btf[v, i] / cos_l[i] - move(basis, shift, (0.0, 0.0), t[v])
    xs = x / np.maximum(np.linalg.norm(x, axis=0), 1e-300)
    meta = {"shape": [nv, nl, h, w], "exponents": list(exponents), "cosine": bool(cosine), "ridge": float(ridge),
            "parallax_texels": parallax, "report": {
                "design_condition": float(np.linalg.cond(xs)) if len(x) >= x.shape[1] else float("inf"),
                "sparse": {"measured": int(mask.sum()), "of": int(mask.size)}}}
    arrays = {"coefficients": coef32, "residual": resid, "measured": mask}
    if height is not None:
        arrays["height"] = height.astype(np.float32)
    return BasisInterpModel(arrays, meta, make_aux(view_dirs, light_dirs))


#: the parallax is validated on images of at most this side (block means)
PARALLAX_CV_SIDE = 64


def _choose_parallax(rho, vd, ld, cos_l, white, exponents, ridge) -> tuple[float, dict]:
    """The parallax of :func:`parallax_sweep`, taken if the leave-one-view-out error with it
    (on block means of at most :data:`PARALLAX_CV_SIDE` per side, the parallax scaled to them)
    beats the error without by more than one standard error of the paired differences."""
    best, sweep = parallax_sweep(rho, vd, ld)
    info: dict = {"sweep": sweep, "swept": best}
    if best is None or abs(best) < 0.05 or len(vd) < 3:
        return 0.0, {**info, "decision": "no parallax (none found or fewer than three views)"}
    h, w = rho.shape[2:4]
    f = max(1, -(-max(h, w) // PARALLAX_CV_SIDE))
    small = _reduce(rho, PARALLAX_CV_SIDE) if f > 1 else rho.astype(np.float64)
    a = cross_validate(small, vd, ld, cos_l, white, (exponents,), ridge)[0]["per_image"]
    b = cross_validate(small, vd, ld, cos_l, white, (exponents,), ridge, shift=best / f)[0]["per_image"]
    if not len(a) or len(a) != len(b):
        return 0.0, {**info, "decision": "no held-out views: no parallax"}
    d = b - a
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("inf")
    info.update({"paired_diff": float(d.mean()), "paired_se": se, "images": int(len(d)), "block_factor": f})
    if -float(d.mean()) > se:
        return best, {**info, "decision": f"parallax {best:.3f} texel pitches"}
    return 0.0, {**info, "decision": f"parallax {best:.3f} within 1 SE of none: not taken"}


def _choose_height(rho, vd, ld, cos_l, white, exponents, ridge, parallax) -> tuple[np.ndarray | None, dict]:
    """The :func:`height_field` about ``parallax``, taken if the leave-one-view-out error with it
    (block means as :func:`_choose_parallax`'s, the field's block means scaled to them) beats the
    error with the one height by more than one standard error of the paired differences."""
    nv, _, h, w = rho.shape[:4]
    if nv < 3 or h < 8 or w < 8:
        return None, {"decision": "no height field (fewer than three views or 8 x 8 texels)"}
    if parallax == 0.0:
        return None, {"decision": "no height field (no parallax taken: a sample on the registration plane)"}
    field, info = height_field(rho, vd, ld, parallax)
    f = max(1, -(-max(h, w) // PARALLAX_CV_SIDE))
    if f > 1:
        small = _reduce(rho, PARALLAX_CV_SIDE)
        hh, ww = small.shape[2:4]
        fs = field[:hh * f, :ww * f].reshape(hh, f, ww, f).mean(axis=(1, 3)) / f
    else:
        small, fs = rho.astype(np.float64), field
    a = cross_validate(small, vd, ld, cos_l, white, (exponents,), ridge, shift=parallax / f)[0]["per_image"]
    b = cross_validate(small, vd, ld, cos_l, white, (exponents,), ridge, shift=fs)[0]["per_image"]
    if not len(a) or len(a) != len(b):
        return None, {**info, "decision": "no held-out views: no height field"}
    d = b - a
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("inf")
    info.update({"paired_diff": float(d.mean()), "paired_se": se, "images": int(len(d)), "block_factor": f})
    if -float(d.mean()) > se:
        return field, {**info, "decision": f"height field (mean {info['mean']:.3f}, sd {info['sd']:.3f} texel pitches)"}
    return None, {**info, "decision": "height field within 1 SE of the one height: not taken"}


def load(directory) -> BasisInterpModel:
    doc, arrays, aux = read_model_folder(directory)
    if doc["method"] != METHOD:
        raise ModelError(f"{directory}: model method is {doc['method']!r}, not {METHOD!r}")
    return BasisInterpModel(arrays, doc["meta"], aux)
