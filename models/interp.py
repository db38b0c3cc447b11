"""Direction interpolation for arbitrary (light, view) pairs ([FH09] sec. 7.4).

"Such an interpolation ... was performed by means of the three closest barycentric weights [7],
computed separately for the three closest i and v directions resulting in nine interpolation
weights." Here the measured directions are projected onto the unit disk
(x, y) = (sin theta cos phi, sin theta sin phi) and Delaunay-triangulated; a query inside the
triangulation gets the barycentric weights of its enclosing triangle (the three nearest directions
that enclose it). Outside the measured hull (e.g. a grazing query beyond the last ring) or for
degenerate tables (one or two directions, all on a line) it falls back to the nearest directions
with non-negative weights. Weights are non-negative and sum to 1.
"""

from __future__ import annotations

import numpy as np
from btfrig.models.errors import ModelError
from scipy.spatial import Delaunay, QhullError

from btfrig.core.directions import dirs_to_vectors


def _disk(dirs_deg: np.ndarray) -> np.ndarray:
    v = dirs_to_vectors(dirs_deg)
    return v[..., :2]


def barycentric_weights(dirs_deg, query_deg) -> tuple[np.ndarray, np.ndarray]:
    """Indices (3,) into ``dirs_deg`` and their weights (3,) for the query direction.

    Parameters
    ----------
    dirs_deg : (n, 2) measured (theta, phi) in degrees.
    query_deg : (2,) query (theta, phi) in degrees, theta in [0, 90].
    """
    dirs_deg = np.asarray(dirs_deg, dtype=np.float64)
    q = np.asarray(query_deg, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(q)) or not (0.0 <= q[0] <= 90.0):
        raise ModelError(f"query direction must be finite with theta in [0, 90] degrees, got {q.tolist()}")
    n = len(dirs_deg)
    if n == 0:
        raise ModelError("empty direction table")
    qv = dirs_to_vectors(q)
    dv = dirs_to_vectors(dirs_deg)
    ang = np.arccos(np.clip(dv @ qv, -1.0, 1.0))
    order = np.argsort(ang, kind="stable")
    if n == 1 or ang[order[0]] < 1e-9:
        return _pad([order[0]], [1.0])
    pts = _disk(dirs_deg)
    # De-duplicate (all theta = 0 entries project to the same point).
    _, first = np.unique(np.round(pts, 9), axis=0, return_index=True)
    first = np.sort(first)
    if len(first) >= 3:
        try:
            tri = Delaunay(pts[first])
            s = int(tri.find_simplex(qv[:2][None, :], tol=1e-12)[0])
        except QhullError:
            s = -1
        if s >= 0:
            t = tri.transform[s]
            b = t[:2] @ (qv[:2] - t[2])
            w = np.array([b[0], b[1], 1.0 - b.sum()])
            w = np.clip(w, 0.0, None)
            w /= w.sum()
            return _pad(first[tri.simplices[s]], w)
    # Fallback: nearest (up to) three, weights by least squares in 3D, clipped and normalised;
    # inverse-angle weights if that degenerates.
    near = order[: min(3, n)]
    a = dv[near].T
    w, *_ = np.linalg.lstsq(a, qv, rcond=None)
    w = np.clip(w, 0.0, None)
    if not np.isfinite(w).all() or w.sum() <= 1e-12:
        w = 1.0 / np.maximum(ang[near], 1e-9)
    w = w / w.sum()
    return _pad(near, w)


def _pad(idx, w) -> tuple[np.ndarray, np.ndarray]:
    idx = list(int(i) for i in idx)
    w = list(float(x) for x in w)
    while len(idx) < 3:
        idx.append(idx[0])
        w.append(0.0)
    return np.array(idx, dtype=np.int64), np.array(w, dtype=np.float64)


def nine_weights(view_dirs, light_dirs, view_q, light_q) -> list[tuple[int, int, float]]:
    """The nine (view index, light index, weight) triples of [FH09] sec. 7.4 (zero weights dropped)."""
    vi, vw = barycentric_weights(view_dirs, view_q)
    li, lw = barycentric_weights(light_dirs, light_q)
    return [(int(a), int(b), float(x * y)) for a, x in zip(vi, vw) for b, y in zip(li, lw) if x * y > 0]
