"""The joint state's pose from the tags of all its images: accuracy, residual rejection, images
that moved, and the uncertainty flag of a pose the tags do not pin down."""

import copy

import numpy as np
from btfrig.rectify.fiducials import BoardDetection, detect_board
from btfrig.rectify.pose import fit_state, project_board

from rectify_helpers import board, rt_of  # noqa: F401 (the board fixture)

GRID = np.stack(np.meshgrid(np.linspace(-20, 20, 5), np.linspace(-20, 20, 5)), -1).reshape(-1, 2)


def _mapping_error(board, fit_rt, pose):
    return float(np.abs(project_board(board.camera, fit_rt, GRID) - project_board(board.camera, rt_of(pose), GRID)).max())


def test_pooled_pose_is_accurate_and_a_biased_tag_is_rejected(board):
    dets = {}
    for li, light in enumerate([(30, 200), (60, 20), (45, 110)]):
        img, pose = board.render(45, 30, light)
        dets[(0, li)] = detect_board(img, board.scene.board, board.camera)
    sf = fit_state(board.camera, dets, GRID)
    assert not sf.own and sf.pose.n_tag_ids == 8 and sf.pose.n_tags == 24
    assert _mapping_error(board, sf.pose.rt, pose) < 0.02
    assert sf.pose.mapping_sigma_px < 0.01
    # one observation of tag 5 off by 0.8 px (a penumbra across it): rejected by its residual
    bad = copy.deepcopy(dets)
    t5 = next(t for t in bad[(0, 1)].tags if t.tag_id == 5)
    t5.corners_px = t5.corners_px + [0.8, 0.0]
    sf2 = fit_state(board.camera, bad, GRID)
    assert [(img, tag) for img, tag, _ in sf2.pose.rejected] == [((0, 1), 5)]
    assert _mapping_error(board, sf2.pose.rt, pose) < 0.02


def test_an_image_that_moved_gets_its_own_pose_and_is_split_off(board):
    img, pose = board.render(30, 0)
    moved_img, moved_pose = board.render(30, 2)           # the turntable crept by 2 degrees
    dets = {(0, 0): detect_board(img, board.scene.board, board.camera),
            (0, 1): detect_board(img, board.scene.board, board.camera),
            (0, 2): detect_board(moved_img, board.scene.board, board.camera)}
    sf = fit_state(board.camera, dets, GRID)
    assert set(sf.own) == {(0, 2)} and sf.pose.images == [(0, 0), (0, 1)]
    assert _mapping_error(board, sf.pose.rt, pose) < 0.02
    assert _mapping_error(board, sf.own[(0, 2)].rt, moved_pose) < 0.03


def test_two_neighbouring_tags_at_a_grazing_view_give_an_uncertain_pose(board):
    img, pose = board.render(70, 0)
    det = detect_board(img, board.scene.board, board.camera)
    full = fit_state(board.camera, {(0, 0): det}, GRID).pose
    two = BoardDetection([t for t in det.used if t.tag_id in (0, 1)])
    few = fit_state(board.camera, {(0, 0): two}, GRID).pose
    assert few.n_tag_ids == 2 and few.mapping_sigma_px > 5 * full.mapping_sigma_px
    assert few.mapping_sigma_px > 0.1 > full.mapping_sigma_px        # flagged by the default limit
    none = fit_state(board.camera, {(0, 0): BoardDetection([])}, GRID)
    assert none.pose is None and "no usable fiducial tags" in none.reason
