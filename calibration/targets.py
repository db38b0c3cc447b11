"""Finding a ChArUco calibration board's corners in an image.

The image (scene-linear, any exposure) is tone-mapped to 8 bits for OpenCV's ArUco detector
(``cv2.aruco.CharucoDetector``): markers are found and identified, the chessboard corners between
them interpolated and refined on the 8-bit image (``cv2.cornerSubPix``), then refined again on the
linear image as the crossing of the corner's two edges (:func:`refine_edges`). Corners are reported
in the OpenCV / mrcal pixel convention (centre of the top-left pixel at (0, 0), the pixel covering
[-0.5, 0.5]; mrcal uses OpenCV's, https://mrcal.secretsauce.net/conventions.html) with their ids;
a corner is only kept when the markers on both sides of it were found, so a board that is partly
out of the frame, occluded or in shadow gives fewer corners, never wrong ones.

Why the second refinement. ``cv2.cornerSubPix`` (the gradient-orthogonality saddle point) is
biased by where the corner falls inside its pixel ("pixel locking"): on a sharp, area-sampled
image its error is about 0.035 sin(2 pi f) px for a corner at fractional position f from a pixel
centre (measured on the simulator's renders of the demo camera: rms 0.023 / 0.032 px in x / y with
no noise at all). A refinement on a blurred image does not help (the error is aliasing, already in
the samples). Because the rig photographs the board at the same poses each time, that error is the
same in every calibration, and through the principal point's weak determination (its shift is
almost a turn of the camera plus tangential distortion) it put the principal point 1-3 px off,
2-5 of mrcal's standard deviations, in every calibration of the simulated demo rig. A pixel's value
is the integral of the image over its area (what a sensor measures, and a symmetric lens blur
keeps), so the sum of a row of pixels across a straight edge gives the edge's crossing of that
row's centre line exactly, whatever its sub-pixel phase: :func:`refine_edges` fits each edge's line
through such crossings on both sides of the corner and intersects the two (corner error on the same
renders: rms 0.004 px, no phase dependence).

A raw frame is best read through :func:`board_image`: its colour sites scaled to one another on the
neutral board, every pixel a sample of the board at the sensor's full resolution. The bilinear
demosaic interpolates the red and blue sites from a 2-pixel lattice, which aliases an edge again
(corner rms 0.015-0.020 px with the refinement, the principal point 1.3 px off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from btfrig.core.targets import CharucoTarget

_DETECTORS: dict = {}


@dataclass
class CornerDetection:
    """The identified inner corners of one image of a ChArUco board."""

    ids: np.ndarray        # (N,) corner ids (row * columns + column of the inner-corner grid)
    px: np.ndarray         # (N, 2) pixel coordinates
    n_markers: int

    def __len__(self) -> int:
        return len(self.ids)

    def grid(self, target: CharucoTarget) -> np.ndarray:
        """mrcal's observation layout: (rows, columns, 3) of (x, y, weight), weight -1 where the
        corner was not seen."""
        rows, cols = target.corners_shape
        out = np.zeros((rows * cols, 3))
        out[:, 2] = -1.0
        out[self.ids, :2] = self.px
        out[self.ids, 2] = 1.0
        return out.reshape(rows, cols, 3)


def to_8bit(img: np.ndarray, percentile: float = 99.0) -> np.ndarray:
    """Scene-linear grey or RGB -> 8-bit grey with the ``percentile`` level at 230 (gamma 1/2.2,
    so a dimly lit part of the board keeps its contrast)."""
    g = np.asarray(img, dtype=np.float32)
    if g.ndim == 3:
        g = g @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    ref = float(np.percentile(g, percentile))
    if not np.isfinite(ref) or ref <= 0:
        return np.zeros(g.shape, np.uint8)
    v = np.clip(g / ref, 0.0, 1.0) ** (1 / 2.2) * 230.0
    return (v + 0.5).astype(np.uint8)


def _detector(target: CharucoTarget):
    key = target.model_dump_json()
    det = _DETECTORS.get(key)
    if det is None:
        import cv2

        cp = cv2.aruco.CharucoParameters()
        cp.minMarkers = 2              # a corner needs both of its neighbouring markers
        dp = cv2.aruco.DetectorParameters()
        dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        det = _DETECTORS[key] = cv2.aruco.CharucoDetector(target.cv_board(), cp, dp)
    return det


def board_image(frame) -> np.ndarray:
    """A raw frame of the (neutral grey) board as one grey image at the sensor's resolution: the
    normalised mosaic (:func:`btfrig.rig.camera.normalized_mosaic`) with each colour's sites
    scaled to the green sites' level on the board's white (the ratio of their 95th percentiles:
    the colour of the light and of the filters, the same for the board's black and white). (H, W)
    float32, linear."""
    from btfrig.rig.camera import normalized_mosaic

    m = normalized_mosaic(frame)
    colors = np.asarray(frame.colors)
    levels = {int(c): float(np.percentile(m[colors == c], 95)) for c in np.unique(colors)}
    ref = levels.get(1, max(levels.values()))
    if not (np.isfinite(ref) and ref > 0):
        return m
    out = m.copy()
    for c, lv in levels.items():
        if c != 1 and np.isfinite(lv) and lv > 0:
            out[colors == c] *= np.float32(ref / lv)
    return out


def _linear_grey(img: np.ndarray) -> np.ndarray:
    g = np.asarray(img, dtype=np.float64)
    if g.ndim == 3:
        g = g @ np.array([0.2126, 0.7152, 0.0722])
    return g


def _edge_line(g: np.ndarray, p: np.ndarray, e: np.ndarray, o: np.ndarray, half_width: int, reach: int, gap: int):
    """The edge through corner ``p`` along unit ``e`` (the other edge along ``o``) as the line
    through its crossings of pixel rows (an edge steeper than 45 degrees) or columns: (axis stepped
    along, the edge's other coordinate at ``p[axis]``, its slope), or None."""
    ax = 1 if abs(e[1]) >= abs(e[0]) else 0          # step along rows (y) for a steep edge
    n_along, n_across = g.shape[1 - ax], g.shape[ax]   # lines along ax, length across
    k = np.r_[np.arange(-reach, -gap + 1), np.arange(gap, reach + 1)]
    j = np.round(p[ax]).astype(int) + k
    cross = p[1 - ax] + (j - p[ax]) / e[ax] * e[1 - ax]
    keep = (j >= 0) & (j < n_along)
    if abs(o[ax]) > 1e-9:           # the other edge's crossing of the same row is off the segment
        other = p[1 - ax] + (j - p[ax]) / o[ax] * o[1 - ax]
        keep &= np.abs(other - cross) > half_width + 2
    a0 = np.round(cross).astype(int) - half_width
    keep &= (a0 >= 0) & (a0 + 2 * half_width < n_across)
    if keep.sum() < 4:
        return None
    j, a0 = j[keep], a0[keep]
    idx = a0[:, None] + np.arange(2 * half_width + 1)[None, :]
    seg = g[j[:, None], idx] if ax == 1 else g[idx, j[:, None]]
    vl, vr = seg[:, 0], seg[:, -1]
    contrast = np.abs(vl - vr)
    good = contrast > 0.2 * np.maximum(np.maximum(np.abs(vl), np.abs(vr)), 1e-12)
    if good.sum() < 4:
        return None
    j, a0, seg, vl, vr = j[good], a0[good], seg[good], vl[good], vr[good]
    # the share of each pixel on the first side, summed: the crossing's distance from the segment's start
    x = (a0 - 0.5) + np.sum((seg - vr[:, None]) / (vl - vr)[:, None], axis=1)
    A = np.c_[np.ones(len(j)), j - p[ax]]
    (c, m), *_ = np.linalg.lstsq(A, x, rcond=None)
    return ax, float(c), float(m)


def refine_edges(img: np.ndarray, target: CharucoTarget, ids: np.ndarray, px: np.ndarray, half_width: int = 3,
                 reach: int = 8, gap: int = 2, max_move_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Corners refined as the crossing of their two edges on the linear image (see the module
    docstring): each edge's crossings of the pixel rows (or columns) ``gap`` to ``reach`` px from the
    corner on both sides, each from the sum of ``2 half_width + 1`` pixels across it, a line fitted
    through them. The edges' directions at each corner come from the board-to-image homography of
    the corners found. Returns (refined pixels, kept): a corner whose edges cannot be measured (at
    the image's border, too little contrast) or that moves more than ``max_move_px`` is not kept."""
    import cv2

    ids = np.asarray(ids, int)
    px = np.asarray(px, np.float64)
    kept = np.zeros(len(ids), bool)
    out = px.copy()
    if len(ids) < 4:
        return out, kept
    g = _linear_grey(img)
    rows, cols = target.corners_shape
    bc = np.stack([ids % cols, ids // cols], axis=1).astype(np.float64)
    H, _ = cv2.findHomography(bc, px)
    if H is None or not np.all(np.isfinite(H)):
        return out, kept

    def direction(step):
        a = cv2.perspectiveTransform((bc - step / 2)[None], H)[0]
        b = cv2.perspectiveTransform((bc + step / 2)[None], H)[0]
        d = b - a
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    e1, e2 = direction(np.array([1.0, 0.0])), direction(np.array([0.0, 1.0]))
    for i, p in enumerate(px):
        lines = [_edge_line(g, p, e1[i], e2[i], half_width, reach, gap),
                 _edge_line(g, p, e2[i], e1[i], half_width, reach, gap)]
        if any(ln is None for ln in lines):
            continue
        # each line: coordinate (1 - ax) = c + m (coordinate ax - p[ax])
        M, rhs = np.zeros((2, 2)), np.zeros(2)
        for r, (ax, c, m) in enumerate(lines):
            M[r, 1 - ax], M[r, ax] = 1.0, -m
            rhs[r] = c - m * p[ax]
        if abs(np.linalg.det(M)) < 1e-6:
            continue
        q = np.linalg.solve(M, rhs)
        if np.all(np.isfinite(q)) and np.linalg.norm(q - p) <= max_move_px:
            out[i], kept[i] = q, True
    return out, kept


def detect_corners(img: np.ndarray, target: CharucoTarget, refine_window: int = 4,
                   edges: bool = True) -> CornerDetection:
    """The board's identified inner corners in an image.

    Parameters
    ----------
    img : ndarray
        Scene-linear grey or RGB (a raw frame: :func:`board_image`), or 8-bit grey.
    target : CharucoTarget
        The board.
    refine_window : int
        Half-size (px) of the ``cv2.cornerSubPix`` window on the 8-bit image (the chessboard
        saddle point; keep it below a third of a square's size in pixels).
    edges : bool
        Refine a linear image's corners as the crossing of their edges (:func:`refine_edges`; the
        corners it cannot measure are left out). An 8-bit image is not linear: there the
        saddle point is the result.

    Returns
    -------
    CornerDetection
        The corners' ids and pixels, and the markers found.
    """
    import cv2

    linear = not (img.dtype == np.uint8 and img.ndim == 2)
    g8 = to_8bit(img) if linear else img
    cc, ci, mc, mi = _detector(target).detectBoard(g8)
    n_markers = 0 if mi is None else len(mi)
    if cc is None or ci is None or len(ci) == 0:
        return CornerDetection(np.zeros(0, int), np.zeros((0, 2)), n_markers)
    px = np.ascontiguousarray(cc.reshape(-1, 2), dtype=np.float32)
    if refine_window > 0:
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        px = cv2.cornerSubPix(g8, px.reshape(-1, 1, 2), (refine_window, refine_window), (-1, -1), crit).reshape(-1, 2)
    ids = ci.ravel().astype(int)
    order = np.argsort(ids)
    ids, px = ids[order], px[order].astype(np.float64)
    if edges and linear:
        px, kept = refine_edges(img, target, ids, px)
        ids, px = ids[kept], px[kept]
    return CornerDetection(ids, px, n_markers)
