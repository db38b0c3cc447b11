"""Rectifying while the scan is still capturing: what is complete is rectified, the rest is picked
up on the next call, and a joint state is redone only when its images changed."""

import json

import numpy as np
import pytest
import zarr
from btfrig.acquisition.executor import run_steps

from btfrig import processing
from btfrig import scanning
from btfrig.cli import main
from btfrig.formats.btfzarr import open_btf
from conftest import oracle_scan


@pytest.mark.slow
def test_rectify_during_the_scan_then_after_it(tmp_path, small_scene, small_schedule, capsys, monkeypatch):
    from btfrig.formats import btfzarr

    # the per-image arrays digested by units, as a full-size cube's are (this one is small): the
    # seal from the units sums of what was written and copied, checked against the store as read
    monkeypatch.setattr(btfzarr, "_WHOLE_ELEMENTS", 64)
    folder = oracle_scan(tmp_path / "s", small_schedule, small_scene)
    steps, sch = scanning.steps_of(folder)
    with scanning.open_rig(folder) as rig:           # the first four steps, then "the night goes on"
        rig.connect()
        rig.home()
        run_steps(rig, folder, steps[:4], list(sch.exposure.bracket_s))
    first = processing.rectify(folder, progress=False)
    assert first.images_pending == 5 and not first.complete and not first.failed
    done = {(s.view_index, s.light_index) for s in steps[:4]}
    data = open_btf(folder.btf_path, allow_sparse=True)
    assert {tuple(p) for p in np.argwhere(data.measured)} == done
    assert np.all(np.isnan(data.btf[~data.measured]))
    assert main(["rectify", str(folder.root), "--quiet"]) == 3        # incomplete: exit 3
    assert "not captured yet" in capsys.readouterr().err
    before = {p: np.asarray(data.btf[p]) for p in done}
    sds = ("view_dir_sd_deg", "light_dir_sd_deg")
    z = zarr.open_group(str(folder.btf_path), mode="r")
    sd_before = {(name, p): np.asarray(z[name][p]) for name in sds for p in done}
    assert all(np.all(np.isfinite(a)) and np.all(a >= 0) for a in sd_before.values())
    assert all(np.all(a > 0) for (name, _), a in sd_before.items() if name == "view_dir_sd_deg")
    scanning.scan(folder, progress=False)
    second = processing.rectify(folder, progress=False)
    assert second.complete and second.images_pending == 0
    # the states all of whose images were already done are kept, the others redone
    full = {s.state: set(s.images) for s in second.states}
    unchanged = [k for k, imgs in full.items() if imgs <= done and any(
        set(s.images) == imgs for s in first.states)]
    assert second.states_reused == len(unchanged) and second.states_processed == len(full) - len(unchanged)
    after = open_btf(folder.btf_path)
    assert after.measured.all()
    assert after.attrs["values_sha256"] == btfzarr.values_digest(folder.btf_path)
    kept = {p for k in unchanged for p in full[k]}
    for p in done:
        if p in kept:                       # not touched
            assert np.array_equal(after.btf[p], before[p])
        else:                               # redone with the pose from more images: about the same
            assert np.allclose(after.btf[p], before[p], rtol=2e-3), p
    assert kept and kept != done
    # the direction sds: of the states redone written by their process, of those kept by this one
    # from the poses it copied, the same as before
    z = zarr.open_group(str(folder.btf_path), mode="r")
    for name in sds:
        a = np.asarray(z[name][...])
        assert np.all(np.isfinite(a)) and np.all(a >= 0) and (name != "view_dir_sd_deg" or np.all(a > 0)), name
        for p in kept:
            assert np.array_equal(a[p], sd_before[name, p]), (name, p)
    # a third call has nothing to do
    third = processing.rectify(folder, progress=False)
    assert third.states_processed == 0 and third.states_reused == len(full)


@pytest.mark.slow
def test_an_image_that_moved_is_flagged_by_rectify_and_status(tmp_path, small_scene, small_schedule, capsys):
    import cv2
    from btfrig.core.io import read_exr, write_exr_atomic

    folder = oracle_scan(tmp_path / "m", small_schedule, small_scene)
    scanning.scan(folder, progress=False)
    rgb, valid = read_exr(folder.hdr_path(1, 2))
    M = np.float32([[1, 0, 1.5], [0, 1, -1.0]])               # the sample slid by 1.8 px for this image
    moved = cv2.warpAffine(rgb, M, rgb.shape[1::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    from btfrig.core.io import sha256_file

    old = sha256_file(folder.hdr_path(1, 2))
    write_exr_atomic(folder.hdr_path(1, 2), moved, valid)
    # as captured so: the journal holds the moved image's checksum
    folder.journal_path.write_text(folder.journal_path.read_text().replace(old, sha256_file(folder.hdr_path(1, 2))))
    rect = processing.rectify(folder, progress=False)
    assert [(v, l) for v, l, _ in rect.flagged] == [(1, 2)] and "moved" in rect.flagged[0][2]
    (st,) = [s for s in rect.states if (1, 2) in s.images]
    assert next(r for r in st.per_image if r.image == (1, 2)).pose == "own (moved)"
    assert main(["status", str(folder.root), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["registration"]["flagged_images"][0][:2] == [1, 2]
    assert any("view 1 light 2" in p for p in doc["problems"])
