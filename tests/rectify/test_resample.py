"""Resampling to the nominal directions: texel by texel nine-weight interpolation from the
directions each texel was measured at; exact for a BTF linear in the (disk) directions."""

import cv2
import numpy as np
import pytest
import zarr
from btfrig.rectify.directions import ResampleError, resample_to_nominal
from btfrig.rectify.scan import _create
from btfrig.sim.render import camera_pose

from btfrig.core.directions import Direction, dirs_to_vectors
from btfrig.formats.btfzarr import directions_at_texels, open_btf, seal_btf, texel_directions

VIEWS = np.array([[0.0, 0.0], [30, 0], [30, 90], [30, 180], [30, 270], [60, 45], [60, 135], [60, 225], [60, 315]])
LIGHTS = np.array([[10.0, 45], [40, 0], [40, 120], [40, 240], [70, 60], [70, 180], [70, 300]])


def _cube(path, n=12):
    nv, nl = len(VIEWS), len(LIGHTS)
    root = _create(path, nv, nl, n, n, VIEWS, LIGHTS, 40.0 / n, "float32",
                   {"sample_size_mm": [40.0, 40.0], "camera_model": {}, "source_scan": "test"})
    rt = np.full((nv, nl, 6), np.nan)
    lp = np.full((nv, nl, 4), np.nan)
    for v, d in enumerate(VIEWS):
        pose = camera_pose(Direction(*d), 300.0)
        rt[v, :] = np.r_[cv2.Rodrigues(pose.R)[0].ravel(), pose.t]
    off = np.array([1.5, -1.0])                       # the LEDs the rig lit: 1-2 degrees off nominal
    for l, d in enumerate(LIGHTS):
        lp[:, l] = np.r_[dirs_to_vectors(np.asarray(d) + off), 0.0]
    root["camera_pose_rt"][...] = rt
    root["light_position"][...] = lp
    root["measured"][...] = True
    root["valid"][...] = True

    def f(view_vec, light_vec):                       # linear in the disk coordinates of both
        return (2.0 + 0.8 * view_vec[..., 0] - 0.5 * view_vec[..., 1] + 0.3 * light_vec[..., 0]
                + 0.6 * light_vec[..., 1])[..., None] * np.array([1.0, 0.9, 0.8])

    cube = np.empty((nv, nl, n, n, 3), np.float32)
    for v in range(nv):
        for l in range(nl):
            vv, ll = directions_at_texels(rt[v, l], lp[v, l], (40.0, 40.0), n, angles=False)
            cube[v, l] = f(vv, ll)
    root["btf"][...] = cube
    # the reader gives the same directions from the store
    vv, ll = texel_directions(root, 5, 3, angles=False)
    assert np.allclose(vv, directions_at_texels(rt[5, 3], lp[5, 3], (40.0, 40.0), n, angles=False)[0])
    seal_btf(path)
    return f


@pytest.mark.slow
def test_linear_btf_is_resampled_exactly_to_the_nominal_table(tmp_path):
    f = _cube(tmp_path / "btf.zarr")
    rep = resample_to_nominal(tmp_path / "btf.zarr", tmp_path / "nominal.zarr")
    out = open_btf(tmp_path / "nominal.zarr")
    want = f(dirs_to_vectors(VIEWS)[:, None, None, None, :], dirs_to_vectors(LIGHTS)[None, :, None, None, :])
    assert np.abs(out.btf - np.broadcast_to(want, out.btf.shape)).max() < 2e-4
    # it moved every texel by the perspective (up to ~5.3 degrees) and by the LED offset
    assert 1.0 < rep.view_correction_deg[0] < rep.view_correction_deg[1] < 6.0
    assert 1.0 < rep.light_correction_deg[0] < 2.5 and rep.relative_change_rms > 0.005
    assert "nominal" in out.attrs["directions"] and out.valid.all()


def test_sparse_cube_is_refused(tmp_path):
    _cube(tmp_path / "btf.zarr", n=4)
    zarr.open_group(str(tmp_path / "btf.zarr"), mode="r+")["measured"][0, 0] = False
    with pytest.raises(ResampleError, match="not measured"):
        resample_to_nominal(tmp_path / "btf.zarr", tmp_path / "nominal.zarr")
