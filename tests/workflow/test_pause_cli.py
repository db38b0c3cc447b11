"""Pause in place end to end: `btfrig scan` runs in its own process on the emulated rig while
another process runs `btfrig pause DIR` / `btfrig continue DIR` and sends SIGUSR1 / SIGUSR2; the
scan stops taking steps while paused (status says so), goes on without homing again, and ends
complete. A pause longer than the job's pause limit ends the scan with exit 6, and the same
folder resumes to the end.

The scans run at time scale 20: each request is made once the scan has reached a state the test
reads from the folder (a step journaled, a pause or a continue logged), with most of the scan's
steps still to come, and what happened while paused is read from the scan's log (no step between
a pause and its continue), not from a wall-time wait."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, sim_job

from btfrig.cli import main


STEP_EVENT = "step"          # scan.log's event for a step journaled


def _events(d: Path) -> list[dict]:
    p = d / "scan.log"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def _records(d: Path) -> int:
    p = d / "journal.jsonl"
    return len(p.read_bytes().splitlines()) if p.exists() else 0


def _wait(cond, timeout=120.0, what=""):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _start(job: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "btfrig.cli", "scan", str(job), "--out", str(out), "--quiet",
                             "--oracle-calibration"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _status(out: Path, capsys) -> dict:
    capsys.readouterr()
    main(["status", str(out), "--json"])
    return json.loads(capsys.readouterr().out)


@pytest.mark.slow
def test_pause_and_continue_from_another_process_and_by_signal(tmp_path, capsys):
    job = sim_job(tmp_path, views=4, lights=3, executor={"retries": 0, "min_free_mb": 1, "time_scale": 20.0})
    out = tmp_path / "scan"
    proc = _start(job, out)
    try:
        _wait(lambda: _records(out) >= 1, what="the first step")
        capsys.readouterr()
        assert main(["pause", str(out), "--json"]) == 0
        req = json.loads(capsys.readouterr().out)
        assert req["pause"] is True and req["capture_pid"] == proc.pid
        _wait(lambda: any(e["event"] == "paused" for e in _events(out)), what="the pause")
        n = _records(out)
        st = _status(out, capsys)
        assert st["state"] == "running" and st["activity"] == "paused" and st["paused_since_iso"]
        assert _records(out) == n                        # no step while paused (the log says so below)
        assert main(["continue", str(out)]) == 0
        _wait(lambda: any(e["event"] == "continued" for e in _events(out)), what="the request to continue")
        proc.send_signal(signal.SIGUSR1)
        _wait(lambda: [e.get("by") for e in _events(out) if e["event"] == "paused"][-1:] == ["SIGUSR1"],
              what="the pause by SIGUSR1")
        proc.send_signal(signal.SIGUSR2)
        rc = proc.wait(timeout=300)
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0, stderr
    ev = _events(out)
    paused = [e for e in ev if e["event"] == "paused"]
    cont = [e for e in ev if e["event"] == "continued"]
    assert [e["by"].split(" (")[0] for e in paused] == ["btfrig pause", "SIGUSR1"]
    assert [e["by"].split(" (")[0] for e in cont] == ["btfrig continue", "SIGUSR2"]
    names = [e["event"] for e in ev]
    for p_at, c_at in zip([i for i, e in enumerate(names) if e == "paused"], [i for i, e in enumerate(names) if e == "continued"]):
        assert p_at < c_at and STEP_EVENT not in names[p_at:c_at], names[p_at:c_at]     # no step while paused
    assert names.count(STEP_EVENT) == 12
    assert all(e["rehomed"] is False for e in cont) and not [e for e in ev if e["event"] == "rehome"]
    assert [e["event"] for e in ev].count("homing") == 1
    st = _status(out, capsys)
    assert st["complete"] and st["pauses"] == 2
    # nothing runs now: a pause has nothing to pause
    assert main(["pause", str(out)]) == 2
    assert "no capture is running" in capsys.readouterr().err


@pytest.mark.slow
def test_a_pause_past_the_limit_ends_the_scan_resumably(tmp_path, capsys):
    job = sim_job(tmp_path, views=3, lights=3, executor={"retries": 0, "min_free_mb": 1, "time_scale": 20.0,
                                                          "pause_limit_s": 1.0})
    out = tmp_path / "scan"
    proc = _start(job, out)
    try:
        _wait(lambda: _records(out) >= 1, what="the first step")
        assert main(["pause", str(out)]) == 0
        rc = proc.wait(timeout=300)
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 6, stderr
    assert "longer than the pause limit" in stderr and f"btfrig scan --resume {out}" in stderr
    st = _status(out, capsys)
    assert st["stopped"]["exit_code"] == 6 and "pause limit" in st["stopped"]["meaning"]
    done = _records(out)
    assert 0 < done < 9
    assert main(["scan", "--resume", str(out), "--quiet"]) == 0
    assert _records(out) == 9
