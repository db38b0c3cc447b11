"""PCA RF: reflectance field factorisation, one PCA per view (Sattler et al.; [FH09] sec. 4.2.1).

For every view v the n_i images of the reflectance field R_v are the rows of a matrix A_v
(n_i x 3 n_r n_c, RGB stacked per texel); after removing the mean image mu_v the k leading right
singular vectors are the eigenimages E_{v,k} and the projections the weights alpha_{v,k}(i):

    R_v(r, i) ~ sum_{k=1}^{n_c} alpha_{v,k}(i) E_{v,k}(r) + mu_v(r)          ([FH09] eq. 5)

Stored per view: k eigenimages and the mean (s n_r n_c (k + 1) values) and the n_i x k weights,
i.e. exactly (s n_r n_c (k+1) + k n_i) n_v float32 values (Table 6). The thin SVD of the
centred n_i x 3 n_r n_c matrix is computed from its n_i x n_i Gram matrix (syrk in the data's
precision, then the k leading eigenpairs by LAPACK syevr in the same precision; the A A^T route
of [FH09] sec. 4.2.1 for the short side), and the eigenimages as U^T X / s. The
Gram matrix is a sum over texels, so the same three steps run per texel block out of core
(:func:`reflectance_grams`, :func:`reflectance_basis`, :func:`reflectance_eigenimages`).

``k`` larger than n_i is reduced to n_i (a reflectance field has at most n_i - 1 non-trivial
components; components beyond the rank have zero weight and reconstruct exactly); the requested
and effective values are both recorded.
"""

from __future__ import annotations

import numpy as np
from btfrig.models.base import (BTFModel, ModelError, check_btf, check_dirs, check_finite,
                                  make_aux, read_model_folder, scale_aware)


def _fortran_routines(module: str, names: tuple[str, ...]) -> tuple:
    """The f2py routines ``names`` of SciPy's extension ``scipy.linalg.<module>`` (``_fblas``,
    ``_flapack``): the very objects ``scipy.linalg.blas`` and ``scipy.linalg.lapack`` export
    (``from scipy.linalg._fblas import *``), loaded from the extension's file without running
    ``scipy.linalg``'s ``__init__``, which imports the whole of scipy.linalg and, through SciPy's
    array-API layer (``array_api_compat.numpy`` clones numpy's namespace), numpy.f2py,
    numpy.testing, numpy.ma, ...: about 0.25 s of CPU a command, more than a PCA RF fit of an
    81 x 81 x 25 x 25 cube. The module is registered under its own name, so a later import of
    scipy.linalg uses it. Anything unexpected (the extension elsewhere, a routine missing): the
    public import."""
    import sys

    full = f"scipy.linalg.{module}"
    mod = sys.modules.get(full)
    if mod is None:
        try:
            import importlib.machinery
            import importlib.util
            import os

            import scipy  # noqa: F401 - the package's own start-up (its bundled libraries' paths)

            folder = os.path.join(os.path.dirname(scipy.__file__), "linalg")
            for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                path = os.path.join(folder, module + suffix)
                if os.path.isfile(path):
                    loader = importlib.machinery.ExtensionFileLoader(full, path)
                    spec = importlib.util.spec_from_file_location(full, path, loader=loader)
                    mod = importlib.util.module_from_spec(spec)
                    loader.exec_module(mod)
                    sys.modules[full] = mod
                    break
        except (ImportError, OSError, AttributeError, TypeError, ValueError):
            mod = None
    if mod is None or not all(hasattr(mod, n) for n in names):
        import importlib

        mod = importlib.import_module("scipy.linalg.blas" if module == "_fblas" else "scipy.linalg.lapack")
    return tuple(getattr(mod, n) for n in names)


dsyrk, ssyrk = _fortran_routines("_fblas", ("dsyrk", "ssyrk"))
dsyevr, ssyevr = _fortran_routines("_flapack", ("dsyevr", "ssyevr"))

METHOD = "pca-rf"


def one_blas_thread():
    """A context in which BLAS and LAPACK run on one thread: the per-view fit's products are
    small (an n_i x n_i Gram matrix, n_i x 3 n_r n_c projections: 12 MFlop a view on an
    81 x 81 x 25 x 25 cube) and alternate between SciPy's OpenBLAS (syrk, syevr) and numpy's (the
    projections), two libraries with their own thread pools, whose idle threads spin while the other
    works. Measured on that cube (load 33, 2 cores): 12.0-19.6 s of wall and 3.0-4.5 s of CPU with
    each library's default two threads against 0.50 s and 0.09-0.11 s with one; on 9 x 81 x 128 x
    128 (320 MFlop a view) 8-24 s against 0.72-1.13 s. The eigenpairs agree to the last bits only
    (another summation order in the blocked products)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(1)


class PCARFModel(BTFModel):
    method = METHOD
    equation = "[FH09] eq. 5"

    def _evaluate(self, view_index: int, light_index: int) -> np.ndarray:
        v, i = self._check_index(view_index, light_index)
        _, _, h, w = self.shape
        e = self.arrays["eigenimages"][v]          # (k, P)
        img = self.arrays["weights"][v, i] @ e + self.arrays["mean"][v]
        return img.reshape(h, w, 3).astype(np.float32, copy=False)

    def _reconstruct_view(self, view_index: int) -> np.ndarray:
        nv, nl, h, w = self.shape
        v = int(view_index)
        out = self.arrays["weights"][v] @ self.arrays["eigenimages"][v] + self.arrays["mean"][v]
        return out.reshape(nl, h, w, 3).astype(np.float32, copy=False)


def _centre_view(xv: np.ndarray, buf: np.ndarray, ones: np.ndarray) -> np.ndarray:
    """The mean image (P,) float64 of one view's field ``xv`` (n_i, P), and ``buf`` = xv - mean in
    the data's precision. The mean by a matrix-vector product in the data's precision (a float32
    sum of n_i values: ~sqrt(n_i) epsilons, below the float32 it is stored and subtracted in)
    while the view is in cache for the centring; in float64 if that overflowed."""
    with np.errstate(over="ignore", invalid="ignore"):
        mean = (ones @ xv).astype(np.float64)
    if not np.all(np.isfinite(mean)):
        mean = xv.sum(axis=0, dtype=np.float64)
    mean /= xv.shape[0]
    with np.errstate(invalid="ignore"):                   # non-finite values: the caller reports them
        np.subtract(xv, mean.astype(xv.dtype), out=buf)
    return mean


def _gram_upper(buf: np.ndarray) -> np.ndarray:
    """buf buf^T (n_i, n_i) by BLAS syrk in buf's precision, the upper triangle (zeros below):
    buf^T seen as a Fortran (P, n_i) matrix, read in place (no copy)."""
    syrk = ssyrk if buf.dtype == np.float32 else dsyrk
    return syrk(1.0, buf.T, trans=1, lower=0)


def reflectance_grams(block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-view Gram matrices of the centred reflectance fields of ``block`` (n_v, n_i, ...).

    Returns ``gram`` (n_v, n_i, n_i) float64 and ``mean`` (n_v, P) float64, P the product of the
    remaining axes. The mean over the lights is per texel, so a texel block's Gram matrices are
    exact partial sums: the Gram of the whole field is the sum over any partition of the texels
    (how the out-of-core fit streams it). Formed by a rank-k update (BLAS syrk) in the data's
    precision: for float32 data each entry is a float32 sum of P products of the centred values,
    accurate to about sqrt(P) float32 epsilons of the largest entry (3e-7 measured for P = 1875),
    below the float32 resolution the eigenimages are stored at; the rank-k reconstruction error
    is the float64 Gram's to 1e-7 relative on the Table 8 tile (benchmarks/bench_models.py)."""
    nv, nl = block.shape[:2]
    x = block.reshape(nv, nl, -1)
    mean = np.empty((nv, x.shape[2]))
    gram = np.empty((nv, nl, nl))
    buf = np.empty(x.shape[1:], x.dtype)                  # one buffer: no allocation per view
    ones = np.ones(nl, x.dtype)
    for v in range(nv):
        mean[v] = _centre_view(x[v], buf, ones)
        gram[v] = _gram_upper(buf)
    low = np.tril_indices(nl, -1)
    gram[:, low[0], low[1]] = gram[:, low[1], low[0]]
    return gram, mean


def _leading(gram_v: np.ndarray, k: int, v: int, single: bool) -> tuple[np.ndarray, np.ndarray]:
    """The k largest eigenvalues (descending) and their eigenvectors (n_i, k) of one symmetric
    matrix, of which LAPACK syevr reads the upper triangle. MRRR: no back-transformation of the
    other n_i - k. In float32 when the Gram matrix was summed in float32: its entries carry
    ~sqrt(P) float32 epsilons of error already, more than the float32 solver's backward error (one
    epsilon of the norm), so float64 would buy nothing but time (1.5x)."""
    nl = gram_v.shape[0]
    syevr = ssyevr if single else dsyevr
    a = gram_v.astype(np.float32 if single else np.float64, copy=False)
    if not np.all(np.isfinite(a)):
        raise ModelError(f"pca-rf: view {v}'s Gram matrix is not finite (sums of squared values overflowed "
                         f"float{'32' if single else '64'}: the cube's magnitude is outside what this fit handles)")
    w, z, m, _, info = syevr(a, compute_v=1, range="I", il=nl - k + 1, iu=nl, overwrite_a=0)
    if info != 0:
        raise ModelError(f"pca-rf: LAPACK syevr failed on view {v}'s Gram matrix (info {info}: "
                         f"{'an illegal argument' if info < 0 else 'an internal error'})")
    if m != k:
        raise ModelError(f"pca-rf: LAPACK syevr found {m} of the {k} leading eigenpairs of view {v}'s Gram matrix")
    return w[k - 1::-1], z[:, ::-1]


def _basis_from_pairs(vals: np.ndarray, vecs: np.ndarray, tot: np.ndarray):
    """``u``, ``s``, energy (see :func:`reflectance_basis`) from the leading eigenpairs, and the
    factor (n_v, k) that turns the projections vecs^T (X - mu) into eigenimages (sign / s, zero for a
    dropped component)."""
    s = np.sqrt(np.clip(vals, 0.0, None))
    good = s > s[:, :1] * 1e-7
    s = np.where(good, s, 0.0)
    u = np.where(good[:, None, :], vecs, 0.0)
    # sign convention: each eigenvector's largest entry is positive (reproducible across solvers)
    big = np.take_along_axis(u, np.argmax(np.abs(u), axis=1)[:, None, :], axis=1)[:, 0, :]
    sign = np.where(big < 0, -1.0, 1.0)
    u = u * sign[:, None, :]
    energy = np.where(tot > 0, np.sum(s ** 2, axis=1) / np.where(tot > 0, tot, 1.0), 1.0)
    factor = np.where(good, sign / np.where(good, s, 1.0), 0.0)
    return u, s, energy, factor


def reflectance_basis(gram: np.ndarray, k: int, single: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leading k eigenvectors of each view's Gram matrix: ``u`` (n_v, n_i, k), the singular values
    ``s`` (n_v, k) and the captured energy (n_v,). Singular values below 1e-7 of the largest (below
    float32 resolution in the reconstruction) are returned as zero with zero vectors (exact).
    ``single``: the Gram matrices were summed from float32 data (solve in float32, :func:`_leading`)."""
    nv, nl = gram.shape[:2]
    vals = np.empty((nv, k))
    vecs = np.empty((nv, nl, k))
    for v in range(nv):
        vals[v], vecs[v] = _leading(gram[v], k, v, single)
    u, s, energy, _ = _basis_from_pairs(vals, vecs, np.trace(gram, axis1=1, axis2=2))
    return u, s, energy


def reflectance_eigenimages(block: np.ndarray, mean: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Eigenimages (n_v, k, P) float32 of ``block`` (n_v, n_i, ...): E_v = U_v^T (X_v - mu_v) / s_v,
    column by column, so a texel block gives its own columns. The eigenvectors with s > 0 are
    orthogonal to the all-ones vector (the field is centred), so U^T mu is subtracted only to
    remove the float32 rounding of U^T X."""
    nv, nl = block.shape[:2]
    x = block.reshape(nv, nl, -1)
    k = u.shape[2]
    out = np.zeros((nv, k, x.shape[2]), dtype=np.float32)
    inv = np.where(s > 0, 1.0 / np.where(s > 0, s, 1.0), 0.0)
    for v in range(nv):
        ut = u[v].T
        proj = ut.astype(np.float32) @ x[v] - (ut.sum(axis=1)[:, None] * mean[v]).astype(np.float32)
        out[v] = proj * inv[v, :, None].astype(np.float32)
    return out


@scale_aware
def fit(btf: np.ndarray, n_components: int, view_dirs=None, light_dirs=None) -> PCARFModel:
    """Fit PCA RF ([FH09] eq. 5) per view.

    One pass over the cube: per view the mean, the centring, the Gram matrix, its k leading
    eigenpairs and the projections U^T (X - mu) follow one another while the view's field is in
    cache (the out-of-core fit runs the same steps as three passes over texel blocks).

    Parameters
    ----------
    btf : (n_views, n_lights, H, W, 3) ndarray
    n_components : int
        k, the components per view (at most n_lights).
    view_dirs, light_dirs : (n, 2) array_like, optional
        The (theta, phi) degree tables (stored with the model; required where the method says).

    Returns
    -------
    PCARFModel
    """
    btf = check_btf(btf, finite=False)
    nv, nl, h, w, _ = btf.shape
    view_dirs = check_dirs(view_dirs, nv, "view")
    light_dirs = check_dirs(light_dirs, nl, "light")
    k = effective_k(n_components, nl, h * w * 3)
    x = btf.reshape(nv, nl, -1)
    single = x.dtype == np.float32
    mean = np.empty((nv, x.shape[2]))
    vals, vecs, tot = np.empty((nv, k)), np.empty((nv, nl, k)), np.empty(nv)
    eig = np.empty((nv, k, x.shape[2]), np.float32)
    buf = np.empty(x.shape[1:], x.dtype)
    ones = np.ones(nl, x.dtype)
    with one_blas_thread():
        for v in range(nv):
            mean[v] = _centre_view(x[v], buf, ones)
            if not np.all(np.isfinite(mean[v])):   # a non-finite value makes its texel's mean so
                check_finite(btf)
            gram = _gram_upper(buf)
            tot[v] = np.trace(gram, dtype=np.float64)
            vals[v], vecs[v] = _leading(gram, k, v, single)
            np.matmul(vecs[v].T.astype(x.dtype), buf, out=eig[v], casting="same_kind")   # the projections
    u, s, energy, factor = _basis_from_pairs(vals, vecs, tot)
    eig *= factor[:, :, None].astype(np.float32)
    return assemble(eig, u, s, mean, energy, int(n_components), (nv, nl, h, w), view_dirs, light_dirs)


def effective_k(n_components, nl: int, p: int) -> int:
    """``k`` reduced to the rank bound min(n_i, P) (a ModelError below 1)."""
    k_req = int(n_components)
    if k_req < 1:
        raise ModelError(f"pca-rf: n_components must be >= 1, got {n_components}")
    return min(k_req, nl, p)


def assemble(eig: np.ndarray, u: np.ndarray, s: np.ndarray, mean: np.ndarray, energy: np.ndarray, k_req: int,
             shape, view_dirs=None, light_dirs=None) -> PCARFModel:
    """The model from its parts (shared by the in-memory and the out-of-core fit)."""
    k = eig.shape[1]
    meta = {"shape": [int(x) for x in shape], "n_components": k, "n_components_requested": k_req,
            "report": {"captured_energy_min": float(energy.min()), "captured_energy_mean": float(energy.mean())}}
    arrays = {"eigenimages": eig, "weights": (u * s[:, None, :]).astype(np.float32),
              "mean": mean.astype(np.float32)}
    return PCARFModel(arrays, meta, make_aux(view_dirs, light_dirs))


def load(directory) -> PCARFModel:
    doc, arrays, aux = read_model_folder(directory)
    if doc["method"] != METHOD:
        raise ModelError(f"{directory}: model method is {doc['method']!r}, not {METHOD!r}")
    return PCARFModel(arrays, doc["meta"], aux)
