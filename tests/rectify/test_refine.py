"""Image-based refinement: a sub-pixel shift between differently lit images of one pose is found;
a featureless sample falls back to the fiducials, and says so."""

import cv2
import numpy as np
from btfrig.rectify.refine import crop_window, make_reference, measure_shift
from btfrig.rectify.warp import texel_map

from rectify_helpers import Board, board, rt_of  # noqa: F401 (the board fixture)


def _grey(img):
    return img @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def _shifted(img, dx, dy):
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, img.shape[1::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_a_sub_pixel_shift_under_another_light_is_measured(board):
    ref_img, pose = board.render(30, 0, (30, 200))
    other, _ = board.render(30, 0, (60, 45))          # another light: other shading, same texture
    tm = texel_map(board.camera, rt_of(pose), (40.0, 40.0), 16)
    crop = crop_window(tm.mx, tm.my, ref_img.shape[:2])
    ref = make_reference((0, 0), _grey(ref_img), crop)
    assert ref.snr > 5
    still = measure_shift(ref, _grey(other))
    assert np.hypot(still.dx, still.dy) < 0.05 and not still.used        # nothing moved: not applied
    for dx, dy in [(0.3, -0.2), (-0.6, 0.45)]:
        s = measure_shift(ref, _grey(_shifted(other, dx, dy)))
        assert s.used and abs(s.dx - dx) < 0.05 and abs(s.dy - dy) < 0.05, (dx, dy, s)


def test_featureless_sample_keeps_the_fiducials_and_says_so():
    plain = Board({"sample": {"size_mm": [40.0, 40.0], "material": {
        "specular": 0.0, "diffuse": {"kind": "constant", "base": [0.5, 0.5, 0.5]}}},
        "effects": ["specular", "sensor_noise"]})
    img, pose = plain.render(30, 0)
    rng = np.random.default_rng(3)
    noisy = img * (1 + 0.01 * rng.standard_normal(img.shape)).astype(np.float32)
    tm = texel_map(plain.camera, rt_of(pose), (40.0, 40.0), 16)
    ref = make_reference((0, 0), _grey(noisy), crop_window(tm.mx, tm.my, img.shape[:2]))
    s = measure_shift(ref, _grey(_shifted(noisy, 0.4, 0.0)))
    assert not s.used and "featureless sample" in s.note
