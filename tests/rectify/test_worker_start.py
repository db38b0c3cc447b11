"""How rectification's worker processes start: forked where nothing that does not survive a fork
is live in this process (no GL context, no thread but zarr's and a progress bar's), else
spawned; a forked pool gives the cube one process gives."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import oracle_scan

_PROBE = r"""
import sys, threading, time
from btfrig.rectify import scan
import zarr
zarr.open_group(sys.argv[1], mode="w")           # zarr's I/O thread and loop now run
print(scan._fork_safe(), scan._pool_context().get_start_method())
stop = threading.Event()
t = threading.Thread(target=stop.wait, name="a user's thread")
t.start()
print(scan._fork_safe())
stop.set(); t.join()
print(scan._fork_safe())
sys.modules["pyrender"] = object()              # as if a GL renderer had been loaded
print(scan._fork_safe(), scan._pool_context().get_start_method())
"""


def test_workers_are_forked_only_without_other_threads_or_a_gl_context(tmp_path):
    out = subprocess.run([sys.executable, "-c", _PROBE, str(tmp_path / "z.zarr")], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "fork", "False", "True", "False", "spawn"]


@pytest.mark.slow
def test_a_forked_pool_gives_the_cube_of_one_process(tmp_path, small_scene, small_schedule, monkeypatch):
    from btfrig import processing, scanning
    from btfrig.formats import btfzarr
    from btfrig.formats.btfzarr import content_digest, open_btf, values_digest
    from btfrig.rectify import scan

    folder = oracle_scan(tmp_path / "s", small_schedule, small_scene)
    scanning.scan(folder, progress=False)
    one = processing.rectify(folder, progress=False, workers=1)
    a = open_btf(folder.btf_path).btf
    import zarr

    z1 = zarr.open_group(str(folder.btf_path), mode="r")
    sd_one = {name: np.asarray(z1[name][...]) for name in ("btf_sd", "view_dir_sd_deg", "light_dir_sd_deg")}
    assert math.prod(a.shape) > 64
    marks = tmp_path / "pids"
    marks.mkdir()
    real = scan.process_state

    def recorded(task):                      # (inherited by a forked worker, not by a spawned one)
        (marks / f"{os.getpid()}-{task.state.index}").touch()
        return real(task)

    monkeypatch.setattr(scan, "process_state", recorded)
    monkeypatch.setattr(scan, "_fork_safe", lambda: True)
    # the cube and its validity digested by units, as a full-size cube is (this one is small)
    monkeypatch.setattr(btfzarr, "_WHOLE_ELEMENTS", 64)
    read_back = []
    real_fp = btfzarr.array_fingerprint

    def fingerprint(arr, *a, **kw):
        read_back.append(str(getattr(arr, "_where", "")).rsplit("/", 1)[-1])
        return real_fp(arr, *a, **kw)

    monkeypatch.setattr(btfzarr, "array_fingerprint", fingerprint)
    shutil.rmtree(folder.btf_path)                 # (else every state is reused)
    two = processing.rectify(folder, progress=False, workers=2)
    # sealed from what was written, the direction sds too (they were read back: 330 MB at 800 px)
    assert not {"btf", "valid", "btf_sd", "view_dir_sd_deg", "light_dir_sd_deg"} & set(read_back), read_back
    assert two.workers == 2
    pids = {p.name.split("-")[0] for p in marks.iterdir()}
    assert len(pids) == 2, "the forked worker rectified no state"
    b = open_btf(folder.btf_path)
    assert np.array_equal(a, b.btf)
    # the per-texel sds too, the direction sds written by each state's process
    import zarr

    z = zarr.open_group(str(folder.btf_path), mode="r")
    for name in ("btf_sd", "view_dir_sd_deg", "light_dir_sd_deg"):
        assert np.all(np.isfinite(sd_one[name])) and np.all(sd_one[name] >= 0), name
        assert name == "light_dir_sd_deg" or np.all(sd_one[name] > 0), name      # (the LEDs here: exact)
        assert np.array_equal(np.asarray(z[name][...]), sd_one[name]), name
    assert [s.rt for s in one.states] == [s.rt for s in two.states]
    # sealed from what the processes wrote (not read back): the digests of the store as it is
    assert b.attrs["values_sha256"] == values_digest(folder.btf_path)
    assert b.attrs["content_sha256"] == content_digest(folder.btf_path)


@pytest.mark.slow
def test_a_partial_rectification_is_sealed_with_its_unwritten_images_as_read(tmp_path, small_scene, small_schedule,
                                                                             monkeypatch):
    """Images not captured yet are never written: the seal counts them at the fill value, as a
    read of the store gives them (by units, as a full-size cube is digested)."""
    from btfrig.acquisition.executor import run_steps

    from btfrig import processing, scanning
    from btfrig.formats import btfzarr
    from btfrig.formats.btfzarr import content_digest, open_btf, values_digest

    folder = oracle_scan(tmp_path / "s", small_schedule, small_scene)
    steps, sch = scanning.steps_of(folder)
    with scanning.open_rig(folder) as rig:
        rig.connect()
        rig.home()
        run_steps(rig, folder, steps[:4], list(sch.exposure.bracket_s))
    monkeypatch.setattr(btfzarr, "_WHOLE_ELEMENTS", 64)
    first = processing.rectify(folder, progress=False, workers=1)
    assert first.images_pending == 5
    data = open_btf(folder.btf_path, allow_sparse=True)
    assert not data.measured.all()
    assert data.attrs["values_sha256"] == values_digest(folder.btf_path)
    assert data.attrs["content_sha256"] == content_digest(folder.btf_path)


def test_the_states_are_claimed_largest_first_in_capture_order_among_equals():
    """The processes go through the states in one order, the largest (most images) first, so the
    last to be claimed are the smallest: on the flat scan of 8 one-image states (the view at the
    pole, the turntable turned between lights) and 3 of eight images, the two processes end
    within about one small state of each other, where the old order (this process from the front,
    the worker from the back) left the worker with the three large ones (18 s of CPU against 15)."""
    from types import SimpleNamespace

    from btfrig.rectify.scan import _largest_first

    sizes = [1, 1, 1, 1, 1, 1, 1, 1, 8, 8, 8]
    tasks = [SimpleNamespace(state=SimpleNamespace(images=[(0, k)] * n)) for k, n in enumerate(sizes)]
    order = _largest_first(tasks)
    assert order == [8, 9, 10, 0, 1, 2, 3, 4, 5, 6, 7]
    assert _largest_first([SimpleNamespace(state=SimpleNamespace(images=[(0, 0)] * n)) for n in (2, 5, 3, 5)]) \
        == [1, 3, 2, 0]
