"""Fiducials: AprilTag detection on HDR images, sub-pixel edge refinement, per-tag quality.

Detection runs on an 8-bit tone-mapped copy of the HDR image, with one of two detectors:
``"apriltag"`` (pupil-apriltags, the AprilTag 3 reference implementation) or ``"aruco"`` (OpenCV's
``cv2.aruco`` with its AprilTag 36h11 dictionary and AprilTag corner refinement). Corners are moved
to OpenCV's pixel convention (pixel centres at integers: pupil-apriltags reports them +0.5 px off)
and matched to the board's known tag corners by tag id; corner order is not trusted blindly: with
four or more tags each detected quad is matched to the board corners through a first homography
fitted on the tag centres.

Edge refinement (:func:`refine_tag`) then re-measures each tag's four outer edges on the *HDR*
image itself, not on the 8-bit copy the detector saw. The black square's edges are straight lines
in the ideal (undistorted) image, so the work is done there: at points along each edge the image
is sampled on the edge normal (through the lens model, bilinearly), the edge position on each
profile is the centroid of the profile's positive (dark-to-bright, outwards) derivative in a
window that excludes the tag's inner cells, a line is fitted to the edge points (total least
squares, outliers beyond 3 robust sigmas dropped) and adjacent lines are intersected into the
corners. A symmetric blur (optics, pixel area, demosaicing) moves neither the centroid nor the
line, so the corner is unbiased to first order.

Per-tag quality, from the fit itself: the RMS distance of the edge points from their lines
(``edge_rms_px``, the worst of its four edges), the bright/dark level ratio across the edges (``contrast``) and the HDR
validity of the samples. A tag is rejected when an edge runs through saturated (invalid) pixels,
when its contrast is low (a tag in shadow), when an edge's profiles leave the image (a tag cut
by the image's edge), or when its edge residual is large (a shadow boundary
or a highlight across it, blur, a tag too small to resolve); rejected tags are kept in the
detection with their reason and are not used for the pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from btfrig.calibration.camera import CameraModel

from btfrig.core.board import FiducialBoard, tag_bits, tag_layout

DETECTORS = ("apriltag", "aruco")

#: Rejection thresholds of a refined tag (see the module docstring).
MAX_EDGE_RMS_PX = 0.2
MIN_CONTRAST = 3.0

_DETECTORS: dict[str, object] = {}


def _release_detectors() -> None:
    # pupil-apriltags' Detector.__del__ frees the tag family before the detector, whose destroy
    # then writes into the freed family (a use-after-free seen with valgrind; glibc aborts the
    # process at exit with code 134). At exit the process is ending anyway: leave the C objects to
    # the OS by clearing the pointer __del__ checks.
    for det in _DETECTORS.values():
        if hasattr(det, "tag_detector_ptr"):
            det.tag_detector_ptr = None
    _DETECTORS.clear()


def detector(family: str = "tag36h11"):
    """One long-lived pupil-apriltags Detector per family (never destroyed: see _release_detectors)."""
    if family not in _DETECTORS:
        import atexit

        import pupil_apriltags

        if not _DETECTORS:
            atexit.register(_release_detectors)

        _DETECTORS[family] = pupil_apriltags.Detector(families=family, nthreads=1, quad_decimate=1.0,
                                                      refine_edges=True)
    return _DETECTORS[family]


def aruco_detector(family: str = "tag36h11"):
    """OpenCV's ArUco detector with the AprilTag 36h11 dictionary and AprilTag corner refinement."""
    key = "aruco:" + family
    if key not in _DETECTORS:
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        _DETECTORS[key] = cv2.aruco.ArucoDetector(dictionary, params)
    return _DETECTORS[key]


def hdr_grey(rgb: np.ndarray) -> np.ndarray:
    """Linear luminance (Rec. 709 weights) of an HDR RGB image, float32."""
    return rgb.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def tonemap_for_detection(rgb: np.ndarray) -> np.ndarray:
    """HDR RGB -> 8-bit grey, scaled so the bright board (90th percentile) sits near 200."""
    grey = hdr_grey(rgb)
    ref = float(np.percentile(grey, 90))
    if not np.isfinite(ref) or ref <= 0:
        return np.zeros(grey.shape, np.uint8)
    g = np.clip(grey / ref * 0.78, 0, 1)
    return (g * 255 + 0.5).astype(np.uint8)


@dataclass
class TagObservation:
    """One board tag seen in one image."""

    tag_id: int
    corners_px: np.ndarray            # (4, 2) distorted pixels (OpenCV convention), board corner order
    detector_px: np.ndarray           # (4, 2) the detector's corners, same order
    board_mm: np.ndarray              # (4, 2) the corners on the board
    refined: bool = False
    edge_rms_px: float = float("nan")
    contrast: float = float("nan")
    ok: bool = True
    reason: str = ""

    def as_dict(self) -> dict:
        f = (lambda x: None if not np.isfinite(x) else round(float(x), 4))
        return {"tag": self.tag_id, "refined": self.refined, "edge_rms_px": f(self.edge_rms_px),
                "contrast": f(self.contrast), "ok": self.ok, "reason": self.reason}


@dataclass
class BoardDetection:
    """The board's tags found in one image (rejected ones kept, with their reason)."""

    tags: list[TagObservation] = field(default_factory=list)
    detector: str = "apriltag"

    @property
    def used(self) -> list[TagObservation]:
        return [t for t in self.tags if t.ok]

    @property
    def n_tags(self) -> int:
        return len(self.used)

    @property
    def corners_px(self) -> np.ndarray:
        u = self.used
        return np.concatenate([t.corners_px for t in u]) if u else np.zeros((0, 2))

    @property
    def board_mm(self) -> np.ndarray:
        u = self.used
        return np.concatenate([t.board_mm for t in u]) if u else np.zeros((0, 2))

    @property
    def rejected(self) -> list[TagObservation]:
        return [t for t in self.tags if not t.ok]


def _raw_detections(img8: np.ndarray, family: str, method: str) -> list[tuple[int, np.ndarray]]:
    """(tag id, corners (4, 2) in OpenCV's pixel convention) as the detector orders them."""
    if method == "apriltag":
        return [(int(d.tag_id), np.asarray(d.corners, float) - 0.5)
                for d in detector(family).detect(img8) if d.hamming == 0]
    if method == "aruco":
        corners, ids, _ = aruco_detector(family).detectMarkers(img8)
        if ids is None:
            return []
        return [(int(i), np.asarray(c, float).reshape(4, 2)) for c, i in zip(corners, ids.ravel())]
    raise ValueError(f"unknown fiducial detector {method!r} (expected one of {DETECTORS})")


def detect_board(rgb: np.ndarray, board: FiducialBoard, camera: CameraModel, valid: np.ndarray | None = None,
                 method: str = "apriltag", refine: bool = True) -> BoardDetection:
    """Find the board's tags in an HDR image, their corners in board order, refined on the HDR
    image unless ``refine`` is false (then ``corners_px`` are the detector's)."""
    layout = {t.tag_id: t for t in tag_layout(board)}
    raw = [(i, c) for i, c in _raw_detections(tonemap_for_detection(rgb), board.family, method) if i in layout]
    out = BoardDetection(detector=method)
    if not raw:
        return out
    H0 = None
    if len(raw) >= 4:
        centres_img = camera.undistort_pixels(np.array([c.mean(axis=0) for _, c in raw]))
        centres_mm = np.array([layout[i].center_mm for i, _ in raw])
        H0, _ = cv2.findHomography(centres_mm, centres_img, 0)
    grey = hdr_grey(rgb) if refine else None
    for tag_id, corners in raw:
        truth = layout[tag_id].corners_mm
        if H0 is not None:
            # match each board corner to the nearest detected one under the centres' homography
            ideal = camera.undistort_pixels(corners)
            pred = cv2.perspectiveTransform(truth.reshape(-1, 1, 2), H0).reshape(-1, 2)
            order = np.argmin(np.linalg.norm(ideal[:, None, :] - pred[None, :, :], axis=2), axis=0)
            if len(set(order.tolist())) != 4:
                continue
            corners = corners[order]
        # with fewer than 4 tags there is no first homography: the detector's order is taken as is
        obs = TagObservation(tag_id, corners.copy(), corners.copy(), truth)
        if refine:
            refine_tag(grey, valid, obs, camera, board)
        out.tags.append(obs)
    return out


def _dark_runs(tag_id: int) -> list[np.ndarray]:
    """Per outer edge k of the tag (board corner order: bottom, right, top, left), for each of the
    8 cells along it (in the edge's direction), how many cells inward from the edge are black
    (the border cell, then the data cells that continue it)."""
    bits = tag_bits(tag_id)                     # row 0 at the tag's top (+y), column 0 at -x
    def run(cells):
        n = 0
        for c in cells:
            if not c:
                break
            n += 1
        return n
    bottom = [run(bits[::-1, c]) for c in range(8)]            # edge 0: -x -> +x along y = -h
    right = [run(bits[7 - r, ::-1]) for r in range(8)]         # edge 1: -y -> +y along x = +h
    top = [run(bits[:, 7 - c]) for c in range(8)]              # edge 2: +x -> -x along y = +h
    left = [run(bits[r, :]) for r in range(8)]                 # edge 3: +y -> -y along x = -h
    return [np.array(e, float) for e in (bottom, right, top, left)]


def _edge_points(grey: np.ndarray, valid: np.ndarray | None, camera: CameraModel, edges: list[tuple],
                 step: float = 0.2) -> list[tuple[np.ndarray, np.ndarray, float, float, bool, bool]]:
    """For each edge ``(a, b, normal, cell_px, runs)`` of a tag (ideal pixels, outward normal):
    its edge points (M, 2) in ideal pixels, their weights, the dark and bright levels, whether
    a sample was invalid (saturated) and whether the profiles leave the image (a tag cut by the
    image's edge). All edges of a tag are sampled in one pass.

    On each profile the window reaches inwards over 0.7 of the dark run behind the edge there
    (``runs``: black cells per cell along the edge, from the tag's bit pattern), so the next,
    bright-to-dark, edge inside the tag stays out of it; outwards the board is white."""
    bases, normals, w_ins, which = [], [], [], []
    for k, (a, b, normal, cell_px, runs) in enumerate(edges):
        length = float(np.linalg.norm(b - a))
        n_pts = int(np.clip(round(length * 0.8), 4, 400))
        ts = np.linspace(0.15, 0.85, n_pts)                   # keep away from the corners
        # the dark run behind each point, the shorter one within 1 px of a cell boundary
        dt = 1.0 / max(length, 1e-9)
        cells = lambda t, runs=runs: runs[np.clip((t * 8).astype(int), 0, 7)]
        run = np.minimum(cells(ts), np.minimum(cells(ts - dt), cells(ts + dt)))
        w_ins.append(np.clip(0.7 * run * cell_px, 0.6, 4.0))
        bases.append(a[None, :] + ts[:, None] * (b - a)[None, :])
        normals.append(np.broadcast_to(normal, (n_pts, 2)))
        which.append(np.full(n_pts, k))
    base, nrm, w_in, which = (np.concatenate(x) for x in (bases, normals, w_ins, which))
    w_out = 4.0
    offs = np.arange(-float(w_in.max()) - 2 * step, w_out + 1e-9, step)
    pts = base[:, None, :] + offs[None, :, None] * nrm[:, None, :]
    px = camera.distort_pixels(pts).astype(np.float32)
    prof = cv2.remap(grey, px[..., 0], px[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=np.nan)
    inside = offs[None, :] >= -w_in[:, None] - 2 * step
    h, w = grey.shape[:2]
    off_row = np.any((px[..., 0] < 0) | (px[..., 0] > w - 1) | (px[..., 1] < 0) | (px[..., 1] > h - 1), axis=1)
    prof = np.where(off_row[:, None], 0.0, prof)              # such a profile is not used (the tag is rejected)
    bad_row = ~np.all(np.isfinite(np.where(inside, prof, 0.0)), axis=1)
    if valid is not None:
        vm = cv2.remap(valid.astype(np.float32), px[..., 0], px[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        bad_row |= np.any((vm < 0.999) & inside, axis=1)
    lo_row = np.nanmin(np.where(inside, prof, np.inf), axis=1)      # the darkest sample behind the edge
    hi_row = np.nanmean(prof[:, -3:], axis=1)
    d = np.nan_to_num(np.diff(prof, axis=1))                   # derivative at the half steps
    mid = 0.5 * (offs[1:] + offs[:-1])
    allowed = (mid[None, :] >= -w_in[:, None]) & (mid[None, :] <= w_out - step)
    dpos = np.clip(d, 0, None)
    # first pass: centroid over the whole window; second: a symmetric window around it
    s0 = np.zeros(len(base))
    for second in (False, True):
        sel = allowed
        if second:
            hw = np.clip(np.nan_to_num(s0) + w_in, 0.6, 2.5)     # reach back to the inner limit
            sel = allowed & (np.abs(mid[None, :] - s0[:, None]) <= hw[:, None])
        dp = np.where(sel, dpos, 0.0)
        tot = dp.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            s0 = np.where(tot > 0, (dp * mid[None, :]).sum(axis=1) / tot, np.nan)
    ok = np.isfinite(s0)
    # where the dark band behind the edge is narrower than the blur, the inner edge can pull the
    # centroid: such points count less in the line fit
    weight = tot * np.clip(w_in / 1.5, 0.2, 1.0) ** 2
    edge_pts = base + np.nan_to_num(s0)[:, None] * nrm
    out = []
    for k in range(len(edges)):
        m = which == k
        mk = m & ok
        out.append((edge_pts[mk], weight[mk], float(np.median(lo_row[m])), float(np.median(hi_row[m])),
                    bool(bad_row[m].any()), bool(off_row[m].any())))
    return out


def _fit_line(pts: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Weighted total-least-squares line through ``pts`` (point, unit direction, RMS distance),
    dropping points beyond 3 robust sigmas once."""
    keep = np.ones(len(pts), bool)
    for _ in range(2):
        if keep.sum() < 3:
            return None
        ww = w[keep] / w[keep].sum()
        c = (ww[:, None] * pts[keep]).sum(axis=0)
        X = pts[keep] - c
        cov = (ww[:, None, None] * X[:, :, None] * X[:, None, :]).sum(axis=0)
        evals, evecs = np.linalg.eigh(cov)
        direction = evecs[:, 1]
        nrm = np.array([-direction[1], direction[0]])
        dist = (pts - c) @ nrm
        sig = 1.4826 * np.median(np.abs(dist[keep])) + 1e-3
        keep = np.abs(dist) <= 3 * sig
    rms = float(np.sqrt(np.mean(dist[keep] ** 2)))
    return c, direction, rms


def _intersect(p1, d1, p2, d2) -> np.ndarray | None:
    A = np.column_stack([d1, -d2])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    s = np.linalg.solve(A, p2 - p1)
    return p1 + s[0] * d1


def refine_tag(grey: np.ndarray, valid: np.ndarray | None, obs: TagObservation, camera: CameraModel,
               board: FiducialBoard) -> TagObservation:
    """Refine a tag's corners by fitting its four outer edges on the HDR luminance ``grey``
    (module docstring); sets ``corners_px``, ``refined``, ``edge_rms_px``, ``contrast`` and, for a
    rejected tag, ``ok = False`` and ``reason``."""
    ideal = camera.undistort_pixels(obs.detector_px)
    centre = ideal.mean(axis=0)
    runs = _dark_runs(obs.tag_id)
    edges = []
    for k in range(4):
        a, b = ideal[k], ideal[(k + 1) % 4]
        t = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        n = np.array([-t[1], t[0]])
        if np.dot(n, 0.5 * (a + b) - centre) < 0:
            n = -n
        # the tag's width across this edge, in ideal px: its black border cell is 1/8 of it
        opp = 0.5 * (ideal[(k + 2) % 4] + ideal[(k + 3) % 4])
        edges.append((a, b, n, abs(np.dot(0.5 * (a + b) - opp, n)) / 8.0, runs[k]))
    lines, rms, levels, saturated = [], [], [], False
    for k, (pts, w, lo, hi, bad, off) in enumerate(_edge_points(grey, valid, camera, edges)):
        if off:
            obs.ok, obs.reason = False, f"edge {k}: runs off the image"
            return obs
        saturated |= bad
        fit = _fit_line(pts, w) if len(pts) >= 3 else None
        if fit is None:
            obs.ok, obs.reason = False, f"edge {k}: no edge found (tag too small or blurred)"
            return obs
        lines.append(fit[:2])
        rms.append(fit[2])
        levels.append((lo, hi))
    corners = []
    for k in range(4):
        p = _intersect(*lines[(k - 1) % 4], *lines[k])
        if p is None:
            obs.ok, obs.reason = False, "edges do not intersect"
            return obs
        corners.append(p)
    refined = camera.distort_pixels(np.array(corners))
    obs.edge_rms_px = float(max(rms))
    # the worst edge's bright/dark ratio: a shadow on the board beside one edge shows there
    obs.contrast = float(min(h / max(l, 1e-12) for l, h in levels))
    if float(np.max(np.linalg.norm(refined - obs.detector_px, axis=1))) > 2.0:
        obs.ok, obs.reason = False, "refined corners more than 2 px from the detector's (a wrong edge)"
    elif saturated:
        obs.ok, obs.reason = False, "saturated pixels on its edges"
    elif obs.contrast < MIN_CONTRAST:
        obs.ok, obs.reason = False, f"low contrast {obs.contrast:.1f} (shadow)"
    elif obs.edge_rms_px > MAX_EDGE_RMS_PX:
        obs.ok, obs.reason = False, f"edge residual {obs.edge_rms_px:.2f} px (shadow, highlight or blur across it)"
    obs.corners_px = refined
    obs.refined = True
    return obs
