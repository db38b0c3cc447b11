"""AprilTag detection on HDR images and the board-to-image homography.

Detection runs on an 8-bit tone-mapped copy of the HDR image; corners are moved to OpenCV's pixel
convention (pixel centres at integers: pupil-apriltags reports them +0.5 px off) and matched to
the board's known tag corners by tag id. Corner order is not trusted blindly: each detected quad is
matched to the board corners through a first homography fitted on tag centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from btfrig.calibration.camera import CameraModel

from btfrig.core.board import FiducialBoard, tag_layout

_DETECTORS: dict[str, object] = {}


def _release_detectors() -> None:
    # pupil-apriltags' Detector.__del__ frees the tag family before the detector, whose destroy
    # then writes into the freed family (a use-after-free seen with valgrind; glibc aborts the
    # process at exit with code 134). At exit the process is ending anyway: leave the C objects to
    # the OS by clearing the pointer __del__ checks.
    for det in _DETECTORS.values():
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


def tonemap_for_detection(rgb: np.ndarray) -> np.ndarray:
    """HDR RGB -> 8-bit grey, scaled so the bright board (90th percentile) sits near 200."""
    grey = rgb.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    ref = float(np.percentile(grey, 90))
    if not np.isfinite(ref) or ref <= 0:
        return np.zeros(grey.shape, np.uint8)
    g = np.clip(grey / ref * 0.78, 0, 1)
    return (g * 255 + 0.5).astype(np.uint8)


@dataclass
class BoardDetection:
    tag_ids: list[int]
    image_px: np.ndarray      # (N, 2) undistorted pixel coordinates of matched corners
    board_mm: np.ndarray      # (N, 2) matching board coordinates
    H: np.ndarray | None      # board mm -> undistorted pixel homography
    rms_px: float             # corner reprojection RMS (per point) under H

    @property
    def n_tags(self) -> int:
        return len(self.tag_ids)


def detect_board(rgb: np.ndarray, board: FiducialBoard, camera: CameraModel) -> BoardDetection:
    """Find the board's tags in an HDR image; fit the board-to-image homography (>= 2 tags)."""
    img = tonemap_for_detection(rgb)
    layout = {t.tag_id: t for t in tag_layout(board)}
    dets = [d for d in detector(board.family).detect(img) if d.tag_id in layout and d.hamming == 0]
    if len(dets) < 2:
        return BoardDetection([d.tag_id for d in dets], np.zeros((0, 2)), np.zeros((0, 2)), None, float("nan"))
    centres_img = camera.undistort_pixels(np.array([d.center for d in dets]) - 0.5)
    centres_mm = np.array([layout[d.tag_id].center_mm for d in dets])
    img_pts, brd_pts, ids = [], [], []
    if len(dets) >= 4:
        H0, _ = cv2.findHomography(centres_mm, centres_img, 0)
    else:
        H0 = None
    for d in dets:
        corners = camera.undistort_pixels(np.asarray(d.corners, float) - 0.5)
        truth = layout[d.tag_id].corners_mm
        if H0 is not None:
            # match each board corner to the nearest detected one under the centres' homography
            pred = cv2.perspectiveTransform(truth.reshape(-1, 1, 2), H0).reshape(-1, 2)
            order = np.argmin(np.linalg.norm(corners[:, None, :] - pred[None, :, :], axis=2), axis=0)
            if len(set(order.tolist())) != 4:
                continue
            corners = corners[order]
        # with fewer than 4 tags there is no first homography: the detector's order is taken as is
        img_pts.append(corners)
        brd_pts.append(truth)
        ids.append(d.tag_id)
    if len(ids) < 2:
        return BoardDetection(ids, np.zeros((0, 2)), np.zeros((0, 2)), None, float("nan"))
    img_pts = np.concatenate(img_pts)
    brd_pts = np.concatenate(brd_pts)
    H, _ = cv2.findHomography(brd_pts, img_pts, 0)
    if H is None:
        return BoardDetection(ids, img_pts, brd_pts, None, float("nan"))
    proj = cv2.perspectiveTransform(brd_pts.reshape(-1, 1, 2), H).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((proj - img_pts) ** 2, axis=1))))
    return BoardDetection(ids, img_pts, brd_pts, H, rms)


def view_direction_from_detection(det: BoardDetection, camera: CameraModel) -> tuple[float, float] | None:
    """The camera centre's direction in the board (sample) frame, from a PnP pose: (theta, phi)."""
    if det.H is None or len(det.board_mm) < 8:
        return None
    obj = np.concatenate([det.board_mm, np.zeros((len(det.board_mm), 1))], axis=1)
    ok, rvec, tvec = cv2.solvePnP(obj, det.image_px.reshape(-1, 1, 2), camera.K, None,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    C = -R.T @ tvec.ravel()
    from btfrig.core.directions import Direction

    d = Direction.from_unit(C)
    return d.theta_deg, d.phi_deg
