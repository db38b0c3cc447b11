"""Truncated SVD used by the PCA methods: exact for small matrices, randomized (Halko, Martinsson
& Tropp 2011, Alg. 4.4 with power iterations) for large ones, without forming the covariance.
"""

from __future__ import annotations

import numpy as np


def exact_svd(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top-k SVD by LAPACK gesdd on the thin matrix: U (m, k), s (k,), Vt (k, n)."""
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    return u[:, :k], s[:k], vt[:k]


def randomized_svd(x: np.ndarray, k: int, oversample: int = 10, n_iter: int = 4,
                   seed: int | np.random.Generator = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top-k SVD of ``x`` (m, n) by a randomized range finder with ``n_iter`` power iterations,
    re-orthonormalised by QR at each step (stable in float32)."""
    rng = np.random.default_rng(seed)
    m, n = x.shape
    ell = min(k + oversample, m, n)
    omega = rng.standard_normal((n, ell)).astype(x.dtype, copy=False)
    q, _ = np.linalg.qr(x @ omega)
    for _ in range(n_iter):
        z, _ = np.linalg.qr(x.T @ q)
        q, _ = np.linalg.qr(x @ z)
    b = q.T @ x
    ub, s, vt = np.linalg.svd(b, full_matrices=False)
    u = q @ ub
    return u[:, :k], s[:k], vt[:k]


def truncated_svd(x: np.ndarray, k: int, solver: str = "auto", seed=0):
    """Top-k SVD. ``solver``: 'exact', 'randomized' or 'auto' (exact when the smaller side is at
    most 4 k + 64 or 600, where gesdd is as fast; randomized otherwise)."""
    small = min(x.shape)
    if k > small:
        raise ValueError(f"k = {k} exceeds min(matrix shape) = {small}")
    if solver == "auto":
        solver = "exact" if small <= max(600, 4 * k + 64) else "randomized"
    if solver == "exact":
        return exact_svd(x, k)
    if solver == "randomized":
        return randomized_svd(x, k, seed=seed)
    raise ValueError(f"unknown solver {solver!r} (exact, randomized, auto)")
