"""A full disk at any write ends the scan with exit 4, the rig safe, the folder consistent and
resumable: EFBIG for real (a file size limit, RLIMIT_FSIZE, on the scan process: the raw frame
written by Python and the EXR written by OpenEXR's C++ both fail), ENOSPC at the journal append,
an fsync and the log line (injected at the system-call wrappers); rectify on a full disk keeps
the old btf.zarr."""

import errno
import os
import resource
import signal
import subprocess
import sys

import pytest
from conftest import ROOT, sim_job, oracle_scan

from btfrig import processing
from btfrig import scanning
from btfrig.cli import main
from btfrig.formats.scan import ScanFolder

@pytest.fixture
def job(tmp_path):
    return sim_job(tmp_path, executor={"retries": 2, "backoff_s": 0.01, "min_free_mb": 1, "time_scale": 200.0},
                   views=2, lights=2, texture="blobs")


def checksums(folder) -> dict:
    return {i: [f.sha256 for f in r.files] for i, r in ScanFolder(folder).read_journal().records.items()}


def consistent(out) -> None:
    folder = ScanFolder(out)
    st = folder.read_journal()
    assert not st.problems and not st.torn_tail
    assert all(not folder.verify_record(r) for r in st.records.values())
    assert not list(out.rglob(".*.tmp-*")) and not (out / ".lock").exists()


def limited(max_bytes: int):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)         # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))
    return pre


@pytest.mark.slow
def test_a_file_size_limit_is_exit_4_and_the_scan_resumes_identically(tmp_path, job, capsys):
    """The limited scans in their own process (the limit is the process's); the reference scan
    and the resumes in this one (the same command line, the same bits)."""
    ref = tmp_path / "ref"
    cmd = [sys.executable, "-m", "btfrig.cli", "scan"]
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    assert main(["scan", str(job), "--out", str(ref), "--quiet", "--oracle-calibration"]) == 0
    want = checksums(ref)
    dng = max(p.stat().st_size for p in (ref / "raw").iterdir())
    exr = max(p.stat().st_size for p in (ref / "hdr").iterdir())
    assert exr > dng, (dng, exr)          # the limit below can stop the EXR (C++) after the DNGs (Python)
    for limit, what in ((dng - 1, "raw"), (exr - 1, "hdr")):
        out = tmp_path / f"limited-{what}"
        p = subprocess.run(cmd + [str(job), "--out", str(out), "--quiet", "--oracle-calibration"], cwd=ROOT, env=env, timeout=300,
                           preexec_fn=limited(limit), capture_output=True, text=True)
        assert p.returncode == 4, p.stderr
        assert "File too large (EFBIG)" in p.stderr and "resume" in p.stderr and "Traceback" not in p.stderr
        assert f"{what}/" in p.stderr                     # the message names the file
        consistent(out)
        assert len(ScanFolder(out).read_journal().records) < 4         # it stopped at the write
        assert '"event":"step_failed"' not in (out / "scan.log").read_text()      # not retried: resumable
        capsys.readouterr()
        assert main(["scan", "--resume", str(out), "--quiet"]) == 0, capsys.readouterr().err
        assert checksums(out) == want


def enospc(*_a, **_k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.slow
@pytest.mark.parametrize("target, nth", [("journal.jsonl", 2),     # the journal append
                                         (".exr", 3),              # an EXR's fsync
                                         ("scan.log", 4)])         # a log line: not fatal
def test_no_space_at_a_write_is_exit_4_and_resumable(tmp_path, job, monkeypatch, capsys, target, nth):
    """ENOSPC injected into the system calls on one file of the folder (os.write / fsync on a
    file descriptor whose path names ``target``), the ``nth`` time."""
    import btfrig.core.io as io

    calls = {"n": 0}

    def hits(fd_or_path) -> bool:
        path = os.readlink(f"/proc/self/fd/{fd_or_path}") if isinstance(fd_or_path, int) else str(fd_or_path)
        if target in path:
            calls["n"] += 1
            return calls["n"] == nth
        return False

    real_write, real_fsync = os.write, io._fsync_file
    monkeypatch.setattr(os, "write", lambda fd, data: enospc() if hits(fd) else real_write(fd, data))
    monkeypatch.setattr(io, "_fsync_file", lambda p: enospc() if hits(p) else real_fsync(p))
    out = tmp_path / "s"
    code = main(["scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration"])
    monkeypatch.setattr(os, "write", real_write)
    monkeypatch.setattr(io, "_fsync_file", real_fsync)
    err = capsys.readouterr().err
    assert calls["n"] >= nth, f"{target} was written fewer than {nth} times"
    consistent(out)
    if target == "scan.log":                        # the log is informative: the scan goes on
        assert code == 0, err
        return
    assert code == 4, err
    assert "No space left on device (ENOSPC)" in err and "Traceback" not in err
    assert main(["scan", "--resume", str(out), "--quiet"]) == 0
    assert len(ScanFolder(out).read_journal().records) == 4


@pytest.mark.slow
def test_rectify_on_a_full_disk_is_exit_4_and_keeps_the_old_cube(tmp_path, small_scene, small_schedule, monkeypatch,
                                                                   capsys):
    folder = oracle_scan(tmp_path / "scan", small_schedule, small_scene)
    scanning.scan(folder, progress=False)
    processing.rectify(folder, progress=False)
    before = {p: p.read_bytes() for p in folder.btf_path.rglob("*") if p.is_file()}
    import btfrig.core.io as io

    real = io._fsync_file
    calls = {"n": 0}

    def failing(path):
        calls["n"] += 1
        return enospc() if calls["n"] == 3 else real(path)

    monkeypatch.setattr(io, "_fsync_file", failing)
    assert main(["rectify", str(folder.root), "--quiet"]) == 4
    assert "ENOSPC" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in folder.btf_path.rglob("*") if p.is_file()} == before
    assert not [p for p in folder.root.iterdir() if p.name.startswith(".btf.zarr")]
