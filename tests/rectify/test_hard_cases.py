"""Hard cases of registration: a grazing view, a motion-blurred image, a sample that fills almost
the whole image (tags at the image's edge)."""

import numpy as np
import pytest
from btfrig.rectify.fiducials import detect_board
from btfrig.rectify.pose import fit_state, project_board
from btfrig.rectify.warp import apply_map, texel_map
from btfrig.sim.effects import apply_kernel, vibration_kernel
from btfrig.sim.scene import VibrationSpec

from rectify_helpers import Board, board, rt_of  # noqa: F401 (the board fixture)

GRID = np.stack(np.meshgrid(np.linspace(-20, 20, 5), np.linspace(-20, 20, 5)), -1).reshape(-1, 2)


def _err(b, rt, pose, shift=(0.0, 0.0)):
    d = project_board(b.camera, rt, GRID) - (project_board(b.camera, rt_of(pose), GRID) + np.asarray(shift))
    return float(np.abs(d).max())


@pytest.mark.slow
@pytest.mark.parametrize("theta,phi,limit", [(75, 30, 0.01), (80, 0, 0.02)])
def test_grazing_views_at_2_mp(theta, phi, limit):
    b = Board({"camera": {"resolution": [1600, 1200], "focal_px": 4667.0, "distance_mm": 300.0}})
    img, pose = b.render(theta, phi, (45, 180 + phi))
    det = detect_board(img, b.scene.board, b.camera)
    sf = fit_state(b.camera, {(0, 0): det}, GRID)
    assert det.n_tags >= 6 and _err(b, sf.pose.rt, pose) < limit
    assert sf.pose.mapping_sigma_px < 0.1                     # not flagged


def test_grazing_view_with_small_tags_is_registered_or_refused_never_wrong(board):
    # 75 degrees at 3.9 px/mm: tags 10 px high, some found, the pose within the 0.1 px
    img, pose = board.render(75, 30, (45, 210))
    sf = fit_state(board.camera, {(0, 0): detect_board(img, board.scene.board, board.camera)}, GRID)
    assert _err(board, sf.pose.rt, pose) < 0.1
    # 80 degrees: no tag decodes at this resolution: no pose, and the reason
    img80, _ = board.render(80, 0, (45, 180))
    sf80 = fit_state(board.camera, {(0, 0): detect_board(img80, board.scene.board, board.camera)}, GRID)
    assert sf80.pose is None and "no usable fiducial tags" in sf80.reason


def test_motion_blur_displaces_the_image_and_it_gets_its_own_pose(board):
    img, pose = board.render(30, 0)
    # the camera still ringing 50 ms after the move, a 40 ms exposure: blurred and displaced by
    # the kernel's centroid (cv2.filter2D correlates: the content moves by minus the centroid)
    k = vibration_kernel(VibrationSpec(amplitude_px=2.0, settle_s=0.3), 0.05, 0.04)
    r = k.shape[0] // 2
    ys, xs = np.mgrid[-r:r + 1, -r:r + 1]
    centroid = np.array([(k * xs).sum(), (k * ys).sum()]) / k.sum()
    assert np.hypot(*centroid) > 0.3
    blurred = apply_kernel(img, k)
    dets = {(0, l): detect_board(img, board.scene.board, board.camera) for l in range(2)}
    dets[(0, 2)] = detect_board(blurred, board.scene.board, board.camera)
    sf = fit_state(board.camera, dets, GRID)
    assert set(sf.own) == {(0, 2)}
    # the two in place were checked by their own tags, to 0.1 px (the state's image shift is not
    # applied beyond that)
    assert set(sf.checked) == {(0, 0), (0, 1)} and all(0.1 <= t < 0.25 for t in sf.checked.values())
    assert _err(board, sf.pose.rt, pose) < 0.01
    assert _err(board, sf.own[(0, 2)].rt, pose, -centroid) < 0.02


def test_sample_filling_almost_the_whole_image():
    # 150 mm away, a board with 4 mm tags just around the sample: the sample spans 0.78 of the
    # image and the tags' outer edges are 6 px from the image's edge; tilted by 10 degrees, the
    # far side's tags run off the image: those are not used, the rest give the pose
    b = Board({"camera": {"resolution": [400, 400], "focal_px": 1167.0, "distance_mm": 150.0},
               "board": {"tag_size_mm": 4.0, "ring_mm": 46.0, "size_mm": 54.0}})
    img, pose = b.render(0, 0)
    corners = b.true_px(pose, np.array([[-20.0, -20.0], [20.0, 20.0]]))
    assert np.ptp(corners[:, 0]) > 0.75 * 400
    det = detect_board(img, b.scene.board, b.camera)
    assert det.n_tags == 8
    sf = fit_state(b.camera, {(0, 0): det}, GRID)
    assert _err(b, sf.pose.rt, pose) < 0.02
    rect, ok = apply_map(texel_map(b.camera, sf.pose.rt, (40.0, 40.0), 32), img)
    assert ok[1:-1, 1:-1].all() and np.isfinite(rect).all()
    img, pose = b.render(10, 0)
    det = detect_board(img, b.scene.board, b.camera)
    cut = [t for t in det.rejected if "off the image" in t.reason]
    assert cut and 2 <= det.n_tags < 8
    sf = fit_state(b.camera, {(0, 0): det}, GRID)
    assert _err(b, sf.pose.rt, pose) < 0.02
