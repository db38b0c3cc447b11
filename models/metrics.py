"""Quality criteria of the survey's section 7.2: mean average error in CIE Lab (Table 5) over the
whole BTF and per view direction (Fig. 10).

Colour assumptions (stated, since a BTF is scene-linear and has no absolute white):

* the RGB values are **scene-linear with sRGB / Rec. 709 primaries and a D65 white point**
  (the convention of ``btf.zarr``); no transfer curve is applied or removed;
* values are **normalised by a white** ``white`` before conversion: RGB = (w, w, w) maps to
  XYZ = D65 with Y = 1, i.e. L* = 100. ``white`` may be a scalar or an RGB triple. A BTF on the
  reflectance scale of a radiometric calibration (``btf.zarr`` attribute ``units =
  "reflectance"``: a texel is the radiance relative to a perfect diffuse white under the same
  light) takes ``white = 1``, the perfect diffuse white (:data:`REFLECTANCE_WHITE`). With
  ``white=None`` (a BTF without that scale) the white is the **maximum luminance Y of the
  reference's valid texels**, so the brightest reference texel has L* = 100; pass an explicit
  white to compare numbers across BTFs;
* texels whose ``valid`` flag is false (clipped in every exposure, unmeasured) are **left out**
  of every mean, and of the default white;
* the error per texel is the CIE 1976 colour difference Delta E*_ab (Euclidean distance in Lab);
  MAE is its mean over texels, lights (and views).

Values above the white and negative values are converted with the CIE formula's linear segment
extended (finite for every finite input), never producing NaN.
"""

from __future__ import annotations

import numpy as np

from btfrig.core.color import RGB_TO_XYZ

D65_XYZ = np.array([0.95047, 1.00000, 1.08883])
_DELTA = 6.0 / 29.0
#: The white of a BTF on the reflectance scale: the perfect diffuse white reads 1 in every channel.
REFLECTANCE_WHITE = 1.0


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Relative luminance Y of linear sRGB (..., 3)."""
    return np.asarray(rgb, dtype=np.float64) @ RGB_TO_XYZ[1]


def default_white(reference: np.ndarray, valid: np.ndarray | None = None) -> float:
    """The white used when none is given: the maximum luminance of ``reference`` over its valid
    texels (``valid``: the leading-axes mask; all when None); 1 if that is black."""
    y = max_luminance(reference, valid)
    return y if y > 1e-12 else 1.0


def max_luminance(reference: np.ndarray, valid: np.ndarray | None = None) -> float:
    """The largest luminance Y of ``reference``'s valid texels (-inf when there are none): the
    white of :func:`default_white` is the maximum of this over any partition of the texels."""
    reference = np.asarray(reference)
    mask = None if valid is None else _mask(valid, reference.shape).reshape(-1)
    if not reference.size or (mask is not None and not mask.any()):
        return float("-inf")
    rows = reference.reshape(-1, 3)
    coef = RGB_TO_XYZ[1].astype(rows.dtype)
    # every row's Y, then the valid ones' maximum: the same per-row products as Y of the valid
    # rows gathered first, without the gathered copy of the cube (most of this function's time)
    best = float("-inf")
    for j in range(0, len(rows), 1 << 20):
        y = rows[j:j + (1 << 20)] @ coef
        if mask is not None:
            y = y[mask[j:j + (1 << 20)]]
        if y.size:
            best = max(best, float(np.max(y)))
    return best


def _f(t: np.ndarray) -> np.ndarray:
    """CIE f(t): cube root above delta^3, linear below (also for negative t; keeps values finite).
    The linear segment is evaluated only where it applies (a cube's texels are mostly above it)."""
    big = t > _DELTA ** 3
    if big.all():
        return np.cbrt(t)
    if np.ndim(t) == 0:
        return np.where(big, np.cbrt(np.maximum(t, _DELTA ** 3)), t / (3 * _DELTA ** 2) + 4.0 / 29.0)
    out = np.cbrt(np.maximum(t, _DELTA ** 3))
    small = ~big
    out[small] = t[small] / (3 * _DELTA ** 2) + 4.0 / 29.0
    return out


def linear_rgb_to_lab(rgb: np.ndarray, white) -> np.ndarray:
    """Scene-linear sRGB (..., 3) -> CIE L*a*b* (..., 3) float64, relative to ``white``.

    ``white`` (scalar or RGB triple) is the linear RGB value taken as the reference white
    (L* = 100, a* = b* = 0). See the module docstring for the assumptions.
    """
    return np.stack(_lab_planes(rgb, white), axis=-1)


def _lab_planes(rgb: np.ndarray, white) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`linear_rgb_to_lab` as its three planes L*, a*, b* (..., ) float64 (not stacked)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.shape[-1] != 3:
        raise ValueError(f"rgb must end in 3 channels, got {rgb.shape}")
    white = np.broadcast_to(np.asarray(white, dtype=np.float64), (3,))
    if not np.all(np.isfinite(white)) or np.any(white <= 0):
        raise ValueError(f"white must be finite and positive, got {white}")
    xyz = (rgb / white) @ RGB_TO_XYZ.T
    # A white triple that is not grey still maps to D65: divide per channel before the matrix.
    fx, fy, fz = (_f(xyz[..., c] / D65_XYZ[c]) for c in range(3))
    return 116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)


def _mask(valid, shape) -> np.ndarray:
    valid = np.asarray(valid)
    if valid.shape != tuple(shape[:-1]) or valid.dtype != bool:
        raise ValueError(f"valid must be a boolean mask of shape {tuple(shape[:-1])}, got {valid.dtype} {valid.shape}")
    return valid


def _delta_e(reference, estimate, white):
    reference = np.asarray(reference)
    estimate = np.asarray(estimate)
    if reference.shape != estimate.shape:
        raise ValueError(f"reference {reference.shape} and estimate {estimate.shape} differ in shape")
    if not np.all(np.isfinite(estimate)):
        raise ValueError(f"estimate has {int(np.count_nonzero(~np.isfinite(estimate)))} non-finite values")
    if white is None:
        white = default_white(reference)
    # per plane (no stacked (..., 3) copies): the same sums as np.sum(d * d, axis=-1), in order
    (l1, a1, b1), (l2, a2, b2) = _lab_planes(reference, white), _lab_planes(estimate, white)
    dl, da, db = l1 - l2, a1 - a2, b1 - b2
    return np.sqrt(dl * dl + da * da + db * db)


#: values of one leading index above which :func:`mae_lab` spreads the indices over threads
_THREADED_VALUES = 1 << 16


def _map_leading(fn, n: int, values_each: int) -> list:
    """``[fn(j) for j in range(n)]``, on up to 4 threads (at most the cores) when each index holds
    enough values (numpy's element-wise loops and BLAS release the GIL: the cube roots of a Lab
    conversion are most of an MAE's time)."""
    import os

    workers = min(4, os.cpu_count() or 1, n)
    if workers < 2 or values_each < _THREADED_VALUES:
        return [fn(j) for j in range(n)]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fn, range(n)))


def mae_lab(reference: np.ndarray, estimate: np.ndarray, white=None, valid: np.ndarray | None = None) -> float:
    """Mean Delta E*_ab between two images or BTFs of equal shape ([FH09] Table 5).

    Arrays of more than three axes are processed one leading index at a time (bounded memory).

    Parameters
    ----------
    reference, estimate : (..., 3) ndarray
        Linear RGB of equal shape.
    white : float or array_like, optional
        The Lab white (default: :func:`default_white` of ``reference``).
    valid : bool ndarray, optional
        The texels compared (a mask of the leading axes; all when None).

    Returns
    -------
    float
        The mean CIE 1976 colour difference.
    """
    reference = np.asarray(reference)
    if np.shape(estimate) != reference.shape:
        raise ValueError(f"reference {reference.shape} and estimate {np.shape(estimate)} differ in shape")
    if valid is not None:
        valid = _mask(valid, reference.shape)
        if not valid.any():
            raise ValueError("mae_lab: no valid texel to compare")
    if white is None:
        white = default_white(reference, valid)
    if reference.ndim > 3 and reference.shape[0] > 1:
        estimate = np.asarray(estimate)

        def part(j):
            de = _delta_e(reference[j], estimate[j], white)
            if valid is not None:
                de = de[valid[j]]
            return float(np.sum(de)), de.size

        total, count = 0.0, 0
        for s, n in _map_leading(part, reference.shape[0], reference[0].size):
            total += s                      # (in index order, whatever thread computed each part)
            count += n
        return total / count
    de = _delta_e(reference, estimate, white)
    return float(np.mean(de if valid is None else de[valid]))


def mae_lab_per_view(reference: np.ndarray, estimate: np.ndarray, white=None,
                     valid: np.ndarray | None = None) -> np.ndarray:
    """Mean Delta E*_ab per view of two BTFs (n_views, n_lights, H, W, 3) -> (n_views,) ([FH09] Fig. 10),
    over the texels ``valid`` (n_views, n_lights, H, W) marks (all when None); NaN for a view
    without a valid texel.

    The white (if not given) is computed once from the whole reference, so per-view values average
    to :func:`mae_lab` (when every view has the same number of valid texels).
    """
    reference = np.asarray(reference)
    if reference.ndim != 5:
        raise ValueError(f"expected (n_views, n_lights, H, W, 3), got {reference.shape}")
    if np.shape(estimate) != reference.shape:
        raise ValueError(f"reference {reference.shape} and estimate {np.shape(estimate)} differ in shape")
    if valid is not None:
        valid = _mask(valid, reference.shape)
    if white is None:
        white = default_white(reference, valid)
    nv = reference.shape[0]
    out = np.empty(nv)
    for v in range(nv):
        de = _delta_e(reference[v], np.asarray(estimate)[v], white)
        if valid is not None:
            de = de[valid[v]]
        out[v] = float(np.mean(de)) if de.size else float("nan")
    return out
