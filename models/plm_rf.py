"""PLM RF: one-lobe Lafortune model per view with a polynomial histogram-matching correction
(Filip & Haindl [23], [24]; [FH09] sec. 4.1.2).

Per view v, texel r and colour channel the one-lobe Lafortune model

    Y_v(r, i) ~ rho_v(r) [a_{v,1}(r) u_1 + a_{v,2}(r) u_2 + a_{v,3}(r) u_3]^{n_v(r)}     ([FH09] eq. 3)

(u the unit light vector) is fitted by Levenberg-Marquardt, all texels of a view at once
(batched 5 x 5 normal equations, per-texel damping). Robust initial values: the lobe direction
is the intensity-weighted mean light direction, and (rho, n) come from a linear fit of
log Y = log rho + n log(a . u) over the lit samples; black texels start (and stay) at rho = 0.
To keep the model finite the lobe base a . u is clamped to >= 1e-6, the exponent n to
[0, ``n_max``] and n log(a . u) to <= 60 before exponentiation (no overflow, no NaN); an LM step
that does not lower a texel's error, or is not finite, is rejected for that texel.

The per-image correction (eq. 4) maps the Lafortune image to the measured one through a
polynomial fitted between their cumulative histograms (sorted values):

    R_v(r, i) ~ sum_j a_{v,i,j} Y_v(r, i)^j                                        ([FH09] eq. 4)

with n_p = 5 coefficients per image and channel (here j = 0..4, i.e. a rank-4 polynomial with
an offset, as the text's "(n_p - 1) is a rank of this polynomial" and Table 6's 5 values per
image and channel state; eq. 4's printed sum over j = 1..n_p would have no offset). A correction
that would increase the image's pixelwise squared error is replaced by the identity.

Stored: s (5 n_r n_c + 5 n_i) n_v float32 values (Table 6). The light direction is an argument
of eq. 3; for an unmeasured light the eq. 4 corrections of the three barycentric-nearest
measured lights are blended.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from btfrig.models.base import BTFModel, ModelError, check_btf, check_dirs, make_aux, read_model_folder
from btfrig.models.interp import barycentric_weights

from btfrig.core.directions import dirs_to_vectors, vectors_to_dirs

METHOD = "plm-rf"
_EPS = 1e-6
#: LM stops for a series once an accepted step lowers its squared error by less than this fraction
FTOL = 1e-6
_MAXLOG = 60.0


def lafortune(params: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Eq. 3. ``params`` (5, ...) = (rho, a1, a2, a3, n); ``u`` (n_i, 3) -> (n_i, ...)."""
    rho, a1, a2, a3, n = params
    base = np.maximum(u[:, 0, None] * a1.ravel() + u[:, 1, None] * a2.ravel() + u[:, 2, None] * a3.ravel(), _EPS)
    y = rho.ravel() * np.exp(np.minimum(n.ravel() * np.log(base), _MAXLOG))
    return y.reshape((u.shape[0],) + rho.shape)


def _poly(coef: np.ndarray, y: np.ndarray) -> np.ndarray:
    # coef (..., 5) for powers 0..4, evaluated in float64 (Horner)
    out = np.zeros_like(y, dtype=np.float64)
    for j in range(coef.shape[-1] - 1, -1, -1):
        out = out * y + coef[..., j]
    return out


class PLMRFModel(BTFModel):
    method = METHOD
    direct_light = True
    equation = "[FH09] eqs. 3-4"

    def _lafortune(self, v: int, u: np.ndarray) -> np.ndarray:
        p = self.arrays["lafortune"][v].astype(np.float64)     # (5, H, W, 3)
        return lafortune(p, np.atleast_2d(u))                    # (n, H, W, 3)

    def evaluate(self, view_index: int, light_index: int) -> np.ndarray:
        v, i = self._check_index(view_index, light_index)
        y = self._lafortune(v, dirs_to_vectors(self.light_dirs[i]))[0]
        return _poly(self.arrays["correction"][v, i][None, None], y).astype(np.float32)

    def reconstruct_view(self, view_index: int) -> np.ndarray:
        v = int(view_index)
        y = self._lafortune(v, dirs_to_vectors(self.light_dirs))          # (n_i, H, W, 3)
        c = self.arrays["correction"][v][:, None, None, :, :]             # (n_i, 1, 1, 3, 5)
        return _poly(c, y).astype(np.float32)

    def evaluate_light_vector(self, view_index: int, light_vec) -> np.ndarray:
        lv = np.asarray(light_vec, dtype=np.float64)
        th, ph = vectors_to_dirs(lv)
        idx, wts = barycentric_weights(self.light_dirs, (min(th, 90.0), ph))
        y = self._lafortune(int(view_index), lv)[0]
        out = np.zeros_like(y)
        for i, wt in zip(idx, wts):
            if wt > 0:
                out += wt * _poly(self.arrays["correction"][int(view_index), i][None, None], y)
        return out.astype(np.float32)


def _initial(y: np.ndarray, u: np.ndarray, n_max: float) -> np.ndarray:
    """Robust start for every series: y (n_i, P), u (n_i, 3) -> params (5, P)."""
    yp = np.clip(y, 0.0, None)
    wsum = yp.sum(axis=0)
    a = (u.T @ yp) / np.maximum(wsum, 1e-30)                      # weighted mean light direction
    a[2] = np.maximum(a[2], 0.05)
    a /= np.linalg.norm(a, axis=0, keepdims=True)
    base = u @ a                                                   # (n_i, P)
    lit = (base > 0.05) & (yp > 1e-4 * np.maximum(yp.max(axis=0), 1e-30))
    lb = np.where(lit, np.log(np.maximum(base, 1e-6)), 0.0)
    ly = np.where(lit, np.log(np.maximum(yp, 1e-30)), 0.0)
    cnt = lit.sum(axis=0)
    mb = lb.sum(0) / np.maximum(cnt, 1)
    my = ly.sum(0) / np.maximum(cnt, 1)
    sbb = np.where(lit, (lb - mb) ** 2, 0).sum(0)
    sby = np.where(lit, (lb - mb) * (ly - my), 0).sum(0)
    n = np.where((cnt >= 2) & (sbb > 1e-12), sby / np.maximum(sbb, 1e-12), 1.0)
    n = np.clip(n, 0.5, n_max)
    rho = np.where(cnt >= 1, np.exp(np.clip(my - n * mb, -60, 60)), 0.0)
    rho = np.where(wsum > 0, rho, 0.0)
    return np.stack([rho, a[0], a[1], a[2], n])


def _solve_spd5(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve the damped normal equations a x = b for a stack (P, 5, 5) of symmetric positive
    definite matrices, vectorised over P (Cholesky, then two triangular substitutions). A matrix
    that is not positive definite (overflowed sums) gives a non-finite x, which LM rejects."""
    n = a.shape[-1]
    low = np.zeros_like(a)
    with np.errstate(all="ignore"):
        for j in range(n):
            d = a[:, j, j] - np.einsum("pk,pk->p", low[:, j, :j], low[:, j, :j])
            low[:, j, j] = np.sqrt(np.where(d > 0, d, np.nan))
            for i in range(j + 1, n):
                low[:, i, j] = (a[:, i, j] - np.einsum("pk,pk->p", low[:, i, :j], low[:, j, :j])) / low[:, j, j]
        z = np.empty_like(b)
        for i in range(n):
            z[:, i] = (b[:, i] - np.einsum("pk,pk->p", low[:, i, :i], z[:, :i])) / low[:, i, i]
        x = np.empty_like(b)
        for i in range(n - 1, -1, -1):
            x[:, i] = (z[:, i] - np.einsum("pk,pk->p", low[:, i + 1:, i], x[:, i + 1:])) / low[:, i, i]
    return x


def _lm(y: np.ndarray, u: np.ndarray, p: np.ndarray, iters: int, n_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Batched Levenberg-Marquardt for eq. 3: y (n_i, P), p (5, P). Returns (params, rms).

    Every series (texel and channel) is independent: its own damping, its own acceptance test,
    so any partition of the texels (a texel block out of core) gives the same parameters up to
    float rounding. A series stops iterating once an accepted step lowers its squared error by
    less than ``FTOL`` (1e-6) of itself; the converged series are dropped from the arrays.

    The Jacobian columns for the lobe direction are w u_c with w = n f / (a . u), so the 3 x 3
    block of J^T J is (u_c u_d)^T w^2 and its coupling with the other two columns u_c^T (w e),
    u_c^T (w f log(a . u)): small matrix products over the lights instead of per-sample sums."""
    # The per-sample arithmetic and the sums of the normal equations run in float32 (sums of n_i
    # products, relative error ~n_i 6e-8, far below the damping), redone in float64 for a series
    # whose float32 sums overflow; the 5 x 5 solves and the acceptance test in float64.
    y = np.ascontiguousarray(y, dtype=np.float32)
    p = p.astype(np.float32)
    u = np.ascontiguousarray(u, dtype=np.float32)
    lam = np.full(p.shape[1], 1e-2)
    uu = np.stack([u[:, c] * u[:, d] for c in range(3) for d in range(c, 3)])     # (6, n_i)
    pairs = [(c, d) for c in range(3) for d in range(c, 3)]
    fmax = np.float32(np.exp(80.0))

    def model(p):
        raw = u @ p[1:4]                                      # a . u, (n_i, P)
        lg = np.log(np.maximum(raw, _EPS))
        e = np.exp(np.minimum(p[4] * lg, _MAXLOG))            # base^n <= e^60, finite in float32
        f = np.minimum(p[0] * e, fmax)                        # rho >= 0: never NaN
        return [f, raw, lg, e]

    def sums(jac_e, jac_l, w, r, dtype):
        jtj = np.empty((r.shape[1], 5, 5), dtype=np.float64)
        jtr = np.empty((r.shape[1], 5), dtype=np.float64)
        d = lambda x, y: np.einsum("ip,ip->p", x, y, dtype=dtype)      # noqa: E731
        jtj[:, 0, 0], jtj[:, 0, 4], jtj[:, 4, 4] = d(jac_e, jac_e), d(jac_e, jac_l), d(jac_l, jac_l)
        jtj[:, 4, 0] = jtj[:, 0, 4]
        ww = (uu.astype(dtype) @ (w * w)).astype(np.float64)
        for q, (c, dd) in enumerate(pairs):
            jtj[:, 1 + c, 1 + dd] = jtj[:, 1 + dd, 1 + c] = ww[q]
        we = (u.T.astype(dtype) @ (w * jac_e)).astype(np.float64)
        wl = (u.T.astype(dtype) @ (w * jac_l)).astype(np.float64)
        jtj[:, 0, 1:4] = jtj[:, 1:4, 0] = we.T
        jtj[:, 4, 1:4] = jtj[:, 1:4, 4] = wl.T
        jtr[:, 0], jtr[:, 4] = d(jac_e, r), d(jac_l, r)
        jtr[:, 1:4] = (u.T.astype(dtype) @ (w * r)).T
        return jtj, jtr

    def normal_eq(p, state, r):
        f, raw, lg, e = state
        with np.errstate(all="ignore"):
            w = np.where(raw > _EPS, p[4] * f / np.maximum(raw, _EPS), np.float32(0.0))
        jac_l = f * lg
        with np.errstate(over="ignore", invalid="ignore"):      # float32 overflow: redone below
            jtj, jtr = sums(e, jac_l, w, r, np.float32)
        bad = ~(np.all(np.isfinite(jtj), axis=(1, 2)) & np.all(np.isfinite(jtr), axis=1))
        if bad.any():                                          # float32 overflow: redo in float64
            jtj[bad], jtr[bad] = sums(e[:, bad], jac_l[:, bad], w[:, bad], r[:, bad], np.float64)
        return jtj, jtr

    state = model(p)
    res = state[0] - y
    cost = np.einsum("ip,ip->p", res, res, dtype=np.float64)
    out_p, out_cost = p.copy(), cost.copy()
    idx = np.arange(p.shape[1])                 # the series still iterating
    done = np.zeros(p.shape[1], bool)
    for _ in range(iters):
        if done.mean() > 0.25:
            # drop the converged series from the arrays (their results are kept)
            out_p[:, idx], out_cost[idx] = p, cost
            keep = ~done
            idx, y, p, res, cost, lam, done = idx[keep], y[:, keep], p[:, keep], res[:, keep], cost[keep], lam[keep], done[keep]
            state = [s_[:, keep] for s_ in state]
            if not idx.size:
                break
        jtj, jtr = normal_eq(p, state, res)
        diag = np.einsum("paa->pa", jtj)
        with np.errstate(all="ignore"):
            a_mat = jtj.copy()
            a_mat[:, np.arange(5), np.arange(5)] += lam[:, None] * diag + 1e-12
            step = _solve_spd5(a_mat, -jtr)
        q = (p + step.T).astype(np.float32)
        q[0] = np.maximum(q[0], 0.0)
        q[4] = np.clip(q[4], 0.0, n_max)
        ok_step = np.all(np.isfinite(q), axis=0)
        q = np.where(ok_step, q, p)
        new = model(q)
        new_res = new[0] - y
        cq = np.einsum("ip,ip->p", new_res, new_res, dtype=np.float64)
        # a converged series takes no further step (so when it leaves the arrays does not matter)
        better = ok_step & np.isfinite(cq) & (cq < cost) & ~done
        # converged: an accepted step that lowered the squared error by less than FTOL of itself
        done |= better & (cost - cq <= FTOL * cost)
        p = np.where(better, q, p)
        for old, nw in zip(state + [res], new + [new_res]):
            np.copyto(old, nw, where=better)
        cost = np.where(better, cq, cost)
        lam = np.where(better, lam / 3.0, np.minimum(lam * 4.0, 1e8))
    out_p[:, idx], out_cost[idx] = p, cost
    return out_p.astype(np.float64), np.sqrt(out_cost / y.shape[0])


def fit_lafortune(y: np.ndarray, u: np.ndarray, iterations: int = 6, n_max: float = 256.0):
    """Eq. 3 for every series: ``y`` (n_i, P) samples under unit light vectors ``u`` (n_i, 3).
    Returns (params (5, P) float32 = rho, a1, a2, a3, n; rms (P,)). Series are independent."""
    p = _initial(np.asarray(y, dtype=np.float64), u, n_max)
    p, rms = _lm(y, u, p, int(iterations), n_max)
    return p.astype(np.float32), rms


DEGREE = 4


def correction_moments(t: np.ndarray, rs: np.ndarray, degree: int = DEGREE) -> tuple[np.ndarray, np.ndarray]:
    """Normal equations of eq. 4 for rows of rank-paired samples: ``t`` (m, P) the model values
    scaled to [0, 1] in ascending order, ``rs`` (m, P) the measured values in ascending order.
    Returns (A^T A (m, d+1, d+1), A^T b (m, d+1)); A^T A needs only the power sums of t (any
    order), A^T b the rank pairing."""
    sums = np.empty((t.shape[0], 2 * degree + 1))
    cross = np.empty((t.shape[0], degree + 1))
    tp = np.ones_like(t)
    for j in range(2 * degree + 1):
        sums[:, j] = tp.sum(axis=1)
        if j <= degree:
            cross[:, j] = np.einsum("mp,mp->m", tp, rs)
        tp *= t
    idx = np.arange(degree + 1)
    return sums[:, idx[:, None] + idx[None, :]], cross


def correction_candidates(ata: np.ndarray, atb: np.ndarray, scale: np.ndarray, ref_mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares eq. 4 coefficients (powers 0..d, of the unscaled model value) from the normal
    equations (SVD-based, minimum norm when an image is constant), and the identity fallback
    (the best constant for a black model image). Returns (candidate, identity), each (m, d+1)."""
    ok = scale > 0
    d1 = ata.shape[-1]
    u, sv, vt = np.linalg.svd(ata)
    keep = sv > 1e-12 * sv[:, :1]
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    coef = np.einsum("mba,mb,mcb,mc->ma", vt, inv, u, atb)
    coef = coef / np.where(ok, scale, 1.0)[:, None] ** np.arange(d1)
    ident = np.zeros_like(coef)
    ident[:, 1] = 1.0
    ident[~ok] = 0.0
    ident[~ok, 0] = ref_mean[~ok]
    coef[~ok] = ident[~ok]
    return coef, ident


def _histogram_polys(yhat: np.ndarray, ref: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """Eq. 4 coefficients (powers 0..degree) mapping sorted yhat to sorted ref, per image/channel.
    yhat, ref: (n_i, P_img, 3). Returns (n_i, 3, degree + 1). The values are scaled by their
    maximum, the (degree+1)^2 normal equations formed from power sums and solved by SVD-based
    least squares per image (minimum norm when an image is constant). A correction that would
    increase the image's pixelwise squared error is replaced by the identity."""
    ni, npx, s = yhat.shape
    y = np.moveaxis(yhat.astype(np.float64), 2, 1).reshape(ni * s, npx)     # (m, P)
    r = np.moveaxis(ref.astype(np.float64), 2, 1).reshape(ni * s, npx)
    scale = np.max(np.abs(y), axis=1)
    t = np.sort(y, axis=1) / np.where(scale > 0, scale, 1.0)[:, None]
    ata, atb = correction_moments(t, np.sort(r, axis=1), degree)
    coef, ident = correction_candidates(ata, atb, scale, r.mean(axis=1))
    pc = _poly(coef[:, None, :], y)
    representable = np.all(np.abs(pc) < np.finfo(np.float32).max, axis=1)
    diff = pc - r
    err_c = np.einsum("mp,mp->m", diff, diff)
    # the identity is y itself, or the best constant for a black model image
    diff = np.where((scale > 0)[:, None], y, ident[:, :1]) - r
    err_i = np.einsum("mp,mp->m", diff, diff)
    use = representable & np.isfinite(err_c) & (err_c < err_i)
    out = np.where(use[:, None], coef, ident)
    return out.reshape(ni, s, degree + 1)


def fit(btf: np.ndarray, light_dirs, view_dirs=None, iterations: int = 6, n_max: float = 256.0) -> PLMRFModel:
    """Fit eqs. 3-4 per view. ``iterations`` of LM (the survey uses t = 2; more are cheap here)."""
    btf = check_btf(btf)
    nv, nl, h, w, _ = btf.shape
    light_dirs = check_dirs(light_dirs, nl, "light", required=True)
    view_dirs = check_dirs(view_dirs, nv, "view")
    u = dirs_to_vectors(light_dirs)
    laf = np.empty((nv, 5, h, w, 3), dtype=np.float32)
    corr = np.empty((nv, nl, 3, 5), dtype=np.float32)
    rms = np.empty(nv)

    def one_view(v):
        p, r = fit_lafortune(btf[v].reshape(nl, -1), u, iterations, n_max)
        laf[v] = p.reshape(5, h, w, 3)
        yhat = lafortune(laf[v], u).reshape(nl, h * w, 3)
        corr[v] = _histogram_polys(yhat, btf[v].reshape(nl, h * w, 3))
        rms[v] = float(np.mean(r))

    # Views are independent and numpy releases the GIL in its array loops: one thread per core.
    with ThreadPoolExecutor(max_workers=max(1, min(nv, os.cpu_count() or 1))) as pool:
        list(pool.map(one_view, range(nv)))
    return assemble(laf, corr, rms, (nv, nl, h, w), int(iterations), n_max, view_dirs, light_dirs)


def assemble(laf, corr, rms, shape, iterations: int, n_max: float, view_dirs=None, light_dirs=None) -> PLMRFModel:
    """The model from its parts, checked finite (shared by the in-memory and out-of-core fits)."""
    if not (np.all(np.isfinite(laf)) and np.all(np.isfinite(corr))):
        raise ModelError("plm-rf: fitted model is not finite (please report: this is a bug)")
    meta = {"shape": [int(x) for x in shape], "iterations": int(iterations), "n_max": n_max,
            "report": {"lafortune_rms_mean": float(np.mean(rms))}}
    return PLMRFModel({"lafortune": laf, "correction": corr}, meta, make_aux(view_dirs, light_dirs))


def load(directory) -> PLMRFModel:
    doc, arrays, aux = read_model_folder(directory)
    if doc["method"] != METHOD:
        raise ModelError(f"{directory}: model method is {doc['method']!r}, not {METHOD!r}")
    return PLMRFModel(arrays, doc["meta"], aux)
