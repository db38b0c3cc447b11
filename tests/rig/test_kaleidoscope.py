"""A kaleidoscope's one image divided among its virtual views (rig/kaleidoscope.py): NewYork03's
tube of three bounded facets ([FH09] ref. [39])."""

from pathlib import Path

import numpy as np
import pytest

from btfrig.rig.chain import Mirror, mirror_viewpoints
from btfrig.rig.config import load_rig_config
from btfrig.rig.kaleidoscope import NO_VIEW, Facet, kaleidoscope_regions, trace, tube_outlines

ROOT = Path(__file__).resolve().parents[2]
W = H = 200
K = np.array([[500.0, 0.0, (W - 1) / 2], [0.0, 500.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _newyork03():
    d = load_rig_config(ROOT / "configs" / "seed" / "newyork03-rig.toml").chain.camera_arrays[0].directions
    seqs = [s for _, s in mirror_viewpoints(d.camera_mm, d.mirrors, d.max_bounces, d.max_theta_deg)]
    return d, seqs


@pytest.fixture(scope="module")
def kaleido():
    d, seqs = _newyork03()
    return d, seqs, kaleidoscope_regions(d.camera_mm, d.mirrors, d.max_bounces, seqs, K, (W, H))


def test_every_virtual_view_has_its_own_region_of_the_one_image(kaleido):
    d, seqs, img = kaleido
    assert len(seqs) == 22
    px = img.pixels()
    assert (px > 0).all(), dict(zip(seqs, px))          # the 100 mm tube shows all 22 sequences
    assert px[0] == px.max()                              # the direct view: the floor triangle itself
    # the tube is symmetric about the camera's image x axis (the rig's y axis): mirrors 1 and 2 swap
    by = dict(zip(seqs, px))
    assert by[(1,)] == by[(2,)] and by[(0, 1)] == by[(0, 2)] and by[(1, 2, 1)] == by[(2, 1, 2)]
    # disjoint, and together every pixel that shows the sample
    masks = np.stack([img.mask(k) for k in range(len(seqs))])
    assert masks.sum(axis=0).max() == 1 and masks.sum() == int((img.labels != NO_VIEW).sum())
    # each inside the image, off its border (the tube's opening is in the frame, no view cut off)
    for k in range(len(seqs)):
        x0, y0, x1, y1 = img.bounding_box(k)
        assert 0 < x0 <= x1 < W - 1 and 0 < y0 <= y1 < H - 1


def test_each_region_is_its_virtual_cameras_image_of_the_sample_plane(kaleido):
    """Every labelled pixel's traced ray lands where that view's virtual camera (the real camera
    reflected in the facets in order, the real intrinsics) projects back onto the same pixel; the
    virtual cameras are the chain's viewpoints."""
    d, seqs, img = kaleido
    vps = mirror_viewpoints(d.camera_mm, d.mirrors, d.max_bounces, d.max_theta_deg)
    for k, (vc, (x, s)) in enumerate(zip(img.views, vps)):
        assert vc.sequence == s and np.allclose(vc.C, x, atol=1e-9)
        assert vc.flipped == (len(s) % 2 == 1)
        ys, xs = np.nonzero(img.mask(k))
        P = img.landing[ys, xs]
        assert np.isfinite(P).all() and np.allclose(P[:, 2], 0.0, atol=1e-9)
        uv = vc.project(K, P)
        assert np.abs(uv - np.stack([xs, ys], axis=1)).max() < 1e-6, s
    assert np.isnan(img.landing[img.labels == NO_VIEW]).all()
    # a view cut out: its region's pixels, nothing else
    frame = np.random.default_rng(0).random((H, W, 3)).astype(np.float32)
    v = img.extract(frame, 1)
    assert np.array_equal(v[img.mask(1)], frame[img.mask(1)]) and np.isnan(v[~img.mask(1)]).all()


def test_a_ray_is_reflected_by_a_facets_front_and_stopped_by_its_back():
    # a vertical mirror at x = 10 facing -x, 40 mm square: from (0, 0, 100) towards (20, 0, 0) the
    # ray meets it at z = 50 and comes down at the origin; from behind it is stopped
    m = Mirror(point_mm=(10.0, 0.0, 0.0), normal=(-1.0, 0.0, 0.0),
               outline_mm=[(10.0, -20.0, 0.0), (10.0, 20.0, 0.0), (10.0, 20.0, 100.0), (10.0, -20.0, 100.0)])
    f = [Facet.from_mirror(m)]
    seqs, land = trace((0.0, 0.0, 100.0), np.array([[0.2, 0.0, -1.0], [0.05, 0.0, -1.0], [0.2, 0.0, 1.0]]), f, 3)
    assert seqs == [(0,), (), None]
    assert np.allclose(land[0], (0.0, 0.0, 0.0), atol=1e-12) and np.allclose(land[1], (5.0, 0.0, 0.0))
    seqs, _ = trace((20.0, 0.0, 100.0), np.array([[-0.2, 0.0, -1.0]]), f, 3)
    assert seqs == [None]
    # past the facet's outline (above 100 mm) the ray goes on: it lands outside the tube, no view
    seqs, _ = trace((0.0, 0.0, 300.0), np.array([[0.2, 0.0, -1.0]]), f, 3)
    assert seqs == [None]
    # no more reflections than the views have
    assert trace((0.0, 0.0, 100.0), np.array([[0.2, 0.0, -1.0]]), f, 0)[0] == [None]


def test_a_facet_is_a_convex_polygon_on_its_mirrors_plane():
    d, _ = _newyork03()
    outlines = tube_outlines(d.mirrors, 100.0)
    assert [list(map(list, o)) for o in outlines] == [[list(v) for v in m.outline_mm] for m in d.mirrors]
    good = dict(point_mm=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match=r"outline_mm\[2\] .* off the mirror's plane"):
        Mirror(**good, outline_mm=[(0, 0, 0), (1, 0, 0), (1, 1, 0.5)])
    with pytest.raises(ValueError, match="not a convex polygon"):
        Mirror(**good, outline_mm=[(0, 0, 0), (1, 1, 0), (1, 0, 0), (0, 1, 0)])      # a bow tie
    with pytest.raises(ValueError, match="needs its facet's outline"):
        Facet.from_mirror(Mirror(**good))
