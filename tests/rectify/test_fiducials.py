"""Tag detection and sub-pixel edge refinement against the true corners; rejection of tags in
shadow or saturated; the second detector (cv2.aruco)."""

import numpy as np
import pytest
from btfrig.rectify.fiducials import detect_board

from rectify_helpers import board  # noqa: F401 (the board fixture)


def _rms(det, board, pose, which="corners_px"):
    used = det.used
    px = np.concatenate([getattr(t, which) for t in used])
    return float(np.sqrt(np.mean(np.sum((px - board.true_px(pose, det.board_mm)) ** 2, axis=1))))


@pytest.mark.parametrize("theta,phi,limit", [(0, 0, 0.01), (30, 20, 0.015), (60, 0, 0.04)])
def test_edge_refinement_is_far_better_than_the_detector(board, theta, phi, limit):
    img, pose = board.render(theta, phi)
    det = detect_board(img, board.scene.board, board.camera)
    assert det.n_tags == 8 and all(t.refined for t in det.used)
    refined, raw = _rms(det, board, pose), _rms(det, board, pose, "detector_px")
    assert refined < limit and refined < raw / 3, (refined, raw)
    assert all(t.edge_rms_px < 0.2 and t.contrast > 5 for t in det.used), [(t.edge_rms_px, t.contrast) for t in det.used]


def test_aruco_detector_finds_and_refines_the_same_tags(board):
    img, pose = board.render(30, 20)
    a = detect_board(img, board.scene.board, board.camera, method="aruco")
    p = detect_board(img, board.scene.board, board.camera, method="apriltag")
    assert a.detector == "aruco" and {t.tag_id for t in a.used} == {t.tag_id for t in p.used}
    assert _rms(a, board, pose) < 0.02
    with pytest.raises(ValueError, match="unknown fiducial detector"):
        detect_board(img, board.scene.board, board.camera, method="nope")


def test_saturated_and_shadowed_tags_are_rejected_by_their_fit(board):
    img, pose = board.render(0, 0)
    det = detect_board(img, board.scene.board, board.camera)
    tags = {t.tag_id: t for t in det.used}
    valid = np.ones(img.shape[:2], bool)
    hurt = img.copy()
    # tag 0 saturated: its pixels clipped and invalid (every exposure of the bracket clipped)
    x0, y0 = np.floor(tags[0].detector_px.min(axis=0)).astype(int) - 15
    x1, y1 = np.ceil(tags[0].detector_px.max(axis=0)).astype(int) + 15
    region = hurt[y0:y1, x0:x1]
    cap = 0.5 * float(region.max())
    clipped = region.max(axis=2) > cap                 # the white board around it clips, the tag does not
    valid[y0:y1, x0:x1] &= ~clipped
    hurt[y0:y1, x0:x1] = np.minimum(region, cap)
    # tag 2: a cast shadow on the board just beside one of its edges (its outer side dark)
    c = tags[2].detector_px
    right = int(np.ceil(c[:, 0].max())) + 2
    lo_y, hi_y = int(c[:, 1].min()) - 4, int(c[:, 1].max()) + 4
    hurt[lo_y:hi_y, right:right + 30] *= 0.05
    # tag 4 wholly in a shadow: dimmer but as sharp, it is kept
    c4 = tags[4].detector_px
    hurt[int(c4[:, 1].min()) - 15:int(c4[:, 1].max()) + 15, int(c4[:, 0].min()) - 15:int(c4[:, 0].max()) + 15] *= 0.1
    d2 = detect_board(hurt, board.scene.board, board.camera, valid)
    why = {t.tag_id: t.reason for t in d2.rejected}
    assert "saturated" in why.get(0, ""), why
    assert "low contrast" in why.get(2, ""), why
    assert {t.tag_id for t in d2.used} == set(tags) - {0, 2}
    assert _rms(d2, board, pose) < 0.03
