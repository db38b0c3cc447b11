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

import numpy as np
from btfrig.models.base import BTFModel, ModelError, check_btf, check_dirs, make_aux, read_model_folder
from btfrig.models.interp import barycentric_weights

from btfrig.core.directions import dirs_to_vectors, vectors_to_dirs

METHOD = "plm-rf"
_EPS = 1e-6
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


def _lm(y: np.ndarray, u: np.ndarray, p: np.ndarray, iters: int, n_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Batched Levenberg-Marquardt for eq. 3: y (n_i, P), p (5, P). Returns (params, rms)."""
    # The per-sample arithmetic runs in float32 (half the memory traffic); the 5 x 5 solves and
    # the acceptance test in float64.
    y = y.astype(np.float32)
    p = p.astype(np.float32)
    u = u.astype(np.float32)
    lam = np.full(p.shape[1], 1e-2)
    ux, uy, uz = u[:, 0, None], u[:, 1, None], u[:, 2, None]

    def model(p):
        rho, a1, a2, a3, n = p
        raw = ux * a1 + uy * a2 + uz * a3
        base = np.maximum(raw, _EPS)
        lg = np.log(base)
        e = np.exp(np.minimum(n * lg, _MAXLOG))               # base^n <= e^60, finite in float32
        with np.errstate(divide="ignore"):
            f = np.where(rho > 0, np.exp(np.minimum(n * lg + np.log(rho), 80.0)), 0.0).astype(np.float32)
        return f, (raw > _EPS), base, lg, e

    def normal_eq(p, f, active, base, lg, e, r):
        n = p[4]
        dnb = np.where(active, n * f / base, 0.0)
        jac = (e, dnb * ux, dnb * uy, dnb * uz, f * lg)       # each (n_i, P)
        jtj = np.empty((p.shape[1], 5, 5), dtype=np.float64)
        for a in range(5):
            for b in range(a, 5):
                jtj[:, a, b] = jtj[:, b, a] = np.einsum("ip,ip->p", jac[a], jac[b], dtype=np.float64)
        jtr = np.stack([np.einsum("ip,ip->p", j, r, dtype=np.float64) for j in jac], axis=-1)
        return jtj, jtr

    f, active, base, lg, e = model(p)
    cost = np.sum((f - y).astype(np.float64) ** 2, axis=0)
    for _ in range(iters):
        jtj, jtr = normal_eq(p, f, active, base, lg, e, f - y)
        diag = np.einsum("paa->pa", jtj)
        a_mat = jtj + (lam[:, None] * diag + 1e-12)[:, :, None] * np.eye(5)
        with np.errstate(all="ignore"):
            try:
                step = np.linalg.solve(a_mat, -jtr[..., None])[..., 0]
            except np.linalg.LinAlgError:
                step = np.stack([np.linalg.lstsq(m, -b, rcond=None)[0] for m, b in zip(a_mat, jtr)])
        q = (p + step.T).astype(np.float32)
        q[0] = np.maximum(q[0], 0.0)
        q[4] = np.clip(q[4], 0.0, n_max)
        ok_step = np.all(np.isfinite(q), axis=0)
        q = np.where(ok_step, q, p)
        fq, aq, bq, lq, eq = model(q)
        cq = np.sum((fq - y).astype(np.float64) ** 2, axis=0)
        better = ok_step & np.isfinite(cq) & (cq < cost)
        p = np.where(better, q, p)
        f, active, base, lg, e = (np.where(better, new, old) for new, old in
                                  ((fq, f), (aq, active), (bq, base), (lq, lg), (eq, e)))
        cost = np.where(better, cq, cost)
        lam = np.where(better, lam / 3.0, np.minimum(lam * 4.0, 1e8))
    return p.astype(np.float64), np.sqrt(cost / y.shape[0])


def _histogram_polys(yhat: np.ndarray, ref: np.ndarray, degree: int = 4) -> np.ndarray:
    """Eq. 4 coefficients (powers 0..degree) mapping sorted yhat to sorted ref, per image/channel.
    yhat, ref: (n_i, P_img, 3). Returns (n_i, 3, degree + 1). All images at once: the values are
    scaled by their maximum, the (degree+1)^2 normal equations solved by SVD-based least squares
    per image (minimum norm when an image is constant)."""
    ni, npx, s = yhat.shape
    y = np.moveaxis(yhat.astype(np.float64), 2, 1).reshape(ni * s, npx)     # (m, P)
    r = np.moveaxis(ref.astype(np.float64), 2, 1).reshape(ni * s, npx)
    scale = np.max(np.abs(y), axis=1)
    ok = scale > 0
    t = np.sort(y, axis=1) / np.where(ok, scale, 1.0)[:, None]
    rs = np.sort(r, axis=1)
    powers = np.arange(degree + 1)
    vand = t[:, :, None] ** powers                                             # (m, P, d+1)
    ata = np.einsum("mpa,mpb->mab", vand, vand)
    atb = np.einsum("mpa,mp->ma", vand, rs)
    u, sv, vt = np.linalg.svd(ata)
    keep = sv > 1e-12 * sv[:, :1]
    inv = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    coef = np.einsum("mba,mb,mcb,mc->ma", vt, inv, u, atb)
    coef = coef / np.where(ok, scale, 1.0)[:, None] ** powers
    ident = np.zeros_like(coef)
    ident[:, 1] = 1.0
    # a black model image: the best constant
    ident[~ok] = 0.0
    ident[~ok, 0] = r[~ok].mean(axis=1)
    coef[~ok] = ident[~ok]
    err_c = np.sum((_poly(coef[:, None, :], y) - r) ** 2, axis=1)
    err_i = np.sum((_poly(ident[:, None, :], y) - r) ** 2, axis=1)
    use = np.isfinite(err_c) & (err_c < err_i)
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
    for v in range(nv):
        y = btf[v].reshape(nl, -1).astype(np.float64)
        p = _initial(y, u, n_max)
        p, r = _lm(y, u, p, int(iterations), n_max)
        laf[v] = p.reshape(5, h, w, 3)
        yhat = lafortune(laf[v].astype(np.float64), u).reshape(nl, h * w, 3)
        corr[v] = _histogram_polys(yhat, btf[v].reshape(nl, h * w, 3))
        rms[v] = float(np.mean(r))
    meta = {"shape": [nv, nl, h, w], "iterations": int(iterations), "n_max": n_max,
            "report": {"lafortune_rms_mean": float(rms.mean())}}
    model = PLMRFModel({"lafortune": laf, "correction": corr}, meta, make_aux(view_dirs, light_dirs))
    rec = model.reconstruct()
    if not np.all(np.isfinite(rec)):
        raise ModelError("plm-rf: fitted model is not finite (please report: this is a bug)")
    return model


def load(directory) -> PLMRFModel:
    doc, arrays, aux = read_model_folder(directory)
    if doc["method"] != METHOD:
        raise ModelError(f"{directory}: model method is {doc['method']!r}, not {METHOD!r}")
    return PLMRFModel(arrays, doc["meta"], aux)
