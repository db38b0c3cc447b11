"""The live view (`btfrig watch`, another process, reading only) of a scan running on the device
rig, and the morning report (`btfrig report DIR --night`, written after every scan) of a night with
a fault survived, a run that failed, and a resume."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, sim_job

from btfrig.cli import main
from btfrig.formats.scan import ScanFolder


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_watch_follows_a_running_scan_from_another_process(tmp_path, capsys):
    """The scan (time scale 20) is paused once it has journaled a step (``btfrig pause``: the
    scan holds, whatever the machine's load), so the first look sees it running; the loop then
    follows it from the request to continue to its end."""
    import threading

    import cv2

    from btfrig.acquisition.control import write_request

    job = sim_job(tmp_path, executor="retries = 0\nmin_free_mb = 1\ntime_scale = 20.0\n", views=3, lights=2)
    out = tmp_path / "scan"
    proc = subprocess.Popen([sys.executable, "-m", "btfrig.cli", "scan", str(job), "--out", str(out), "--quiet",
                             "--oracle-calibration"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if (out / "journal.jsonl").exists() and (out / "journal.jsonl").read_bytes().count(b"\n") >= 1:
                break
            time.sleep(0.01)
        assert main(["pause", str(out)]) == 0
        while b'"event":"paused"' not in (out / "scan.log").read_bytes().replace(b" ", b""):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.01)
        capsys.readouterr()
        assert main(["watch", str(out), "--json"]) == 3        # incomplete: still running
        doc = json.loads(capsys.readouterr().out)
        assert doc["state"] == "running" and 1 <= doc["steps_done"] < 6 and doc["steps_total"] == 6
        last = doc["last"]
        assert 0.0 <= last["saturated_fraction"] <= 1.0 and 0.0 <= last["black_fraction"] <= 1.0
        assert sum(last["histogram"]["counts"]) == 96 * 96            # every pixel of the last image
        preview = Path(doc["preview"])
        assert preview == tmp_path / "scan.watch.png" and preview.parent == out.parent   # beside, not inside
        img = cv2.imread(str(preview))
        assert img is not None and img.shape == (96, 96, 3)
        assert not any(f.endswith(".png") for f in _files(out))
        # the loop refreshes until the scan ends, then exits 0 (complete)
        threading.Timer(0.3, write_request, args=(out, False, "the test (btfrig continue)")).start()
        assert main(["watch", str(out), "--interval", "0.2", "--image", "none", "--no-preview"]) == 0
        text = capsys.readouterr().out
        assert "[complete]" in text and "6 / 6" in text
    finally:
        if proc.poll() is None and (out / "manifest.json").exists():
            write_request(out, False, "the test's clean-up")     # a scan a failed check left paused
        proc.wait(timeout=120)
    assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]


def test_watch_of_a_stopped_scan_exits_3_and_writes_nothing_inside(tmp_path, capsys):
    job = sim_job(tmp_path, views=2, lights=2)
    out = tmp_path / "s"
    assert main(["scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration"]) == 0
    j = out / "journal.jsonl"
    j.write_bytes(b"".join(j.read_bytes().splitlines(keepends=True)[:-1]))
    before = {f: (out / f).read_bytes() for f in _files(out)}
    capsys.readouterr()
    assert main(["watch", str(out), "--image", "blocks"]) == 3
    text = capsys.readouterr().out
    assert "[stopped]" in text and "3 / 4" in text and "\x1b[38;2;" in text      # the image as colour blocks
    assert {f: (out / f).read_bytes() for f in _files(out)} == before


def test_terminal_image_protocols():
    from btfrig.scanning.preview import terminal_image, terminal_protocol

    img = np.zeros((8, 12, 3), np.uint8)
    img[..., 0] = 200
    assert terminal_protocol({"KITTY_WINDOW_ID": "1"}) == "kitty"
    assert terminal_protocol({"TERM_PROGRAM": "iTerm.app"}) == "iterm2"
    assert terminal_protocol({"COLORTERM": "truecolor", "TERM": "xterm-256color"}) == "blocks"
    assert terminal_protocol({"TERM": "dumb"}) == "none"
    assert terminal_image(img, "kitty").startswith("\x1b_Ga=T,f=100")
    assert terminal_image(img, "iterm2").startswith("\x1b]1337;File=inline=1")
    blocks = terminal_image(img, "blocks", columns=12)
    assert blocks.count("▀") == 12 * 4 and "\x1b[38;2;200;0;0m" in blocks


def test_image_stats_count_saturated_and_black_pixels():
    from btfrig.scanning.preview import image_stats

    rgb = np.ones((10, 10, 3), np.float32)
    rgb[:2] = 0.0                          # 20 black pixels
    valid = np.ones((10, 10), bool)
    valid[-1, :5] = False                  # 5 the merge could not measure
    s = image_stats(rgb, valid)
    assert s["black_fraction"] == pytest.approx(0.20) and s["saturated_fraction"] == pytest.approx(0.05)
    assert sum(s["histogram"]["counts"]) == 100


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs, self.links, self.title = [], [], ""
        self._in_title = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.srcs.append(a.get("src", ""))
        if tag in ("link", "script") or (tag == "a" and a.get("href")):
            self.links.append(tag)
        self._in_title = tag == "title"

    def handle_endtag(self, tag):
        self._in_title = False

    def handle_data(self, data):
        if self._in_title:
            self.title += data


def test_the_morning_report_of_a_night_with_faults_and_a_resume(tmp_path, monkeypatch, capsys):
    from btfrig.rig.errors import DeviceTimeout
    from btfrig.sim.camera import SimCamera

    job = sim_job(tmp_path, executor="retries = 1\nbackoff_s = 0.01\nmin_free_mb = 1\ntime_scale = 200.0\n",
                  views=3, lights=3)
    out = tmp_path / "night"
    real = SimCamera.expose
    calls = {"n": 0}
    fail_at = {3, 9, 10}       # one fault survived by the retry; then two in a row: the run fails

    def expose(self, exposure_s, path):
        calls["n"] += 1
        if calls["n"] in fail_at:
            raise DeviceTimeout("camera (sim)", "sim", f"no frame (injected, exposure {calls['n']})")
        return real(self, exposure_s, path)

    monkeypatch.setattr(SimCamera, "expose", expose)
    assert main(["scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration"]) == 1
    monkeypatch.setattr(SimCamera, "expose", real)
    assert main(["scan", "--resume", str(out), "--quiet"]) == 0
    report = out / "report"
    md, page = (report / "night.md").read_text(), (report / "night.html").read_text()
    capsys.readouterr()
    assert main(["report", str(out), "--night", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["complete"] and doc["steps_done"] == 9 and len(doc["runs"]) == 2
    first, second = doc["runs"]
    assert first["failed_tries"] == 3 and first["ended"].startswith("failed after 3 failed tries")
    assert second["ended"] == "completed its steps" and first["captured"] + second["captured"] == 9
    assert doc["failed_tries"] == 3 and doc["faults_survived"] == 1
    assert doc["errors"][0]["count"] == 1 and "injected" in doc["errors"][0]["error"]
    assert doc["next"] == f"btfrig rectify {out}"
    assert doc["planned_s"] > 0 and doc["taken_s"] > 0
    # markdown: its images are files next to it; html: one file, every image inline
    assert len(doc["thumbnails"]) == 9 and all((report / t).is_file() for t in doc["thumbnails"])
    assert md.count("![step") == 9 and "| faults | 3 failed tries, 1 survived by a retry" in md
    p = _Page()
    p.feed(page)
    assert p.title == "Night report: night" and len(p.srcs) == 9
    assert all(s.startswith("data:image/png;base64,") for s in p.srcs) and p.links == []
    # written after every scan, the failed one included (its report said it was incomplete)
    log = [json.loads(x) for x in (out / "scan.log").read_text().splitlines()]
    assert not any(e["event"] == "night_report_failed" for e in log)


def test_the_morning_report_after_rectify_shows_the_first_rectified_image(tmp_path, capsys):
    job = sim_job(tmp_path, views=2, lights=2)
    scene = tmp_path / "scene.toml"            # a camera that resolves the fiducials
    scene.write_text(scene.read_text().replace("resolution = [96, 96]", "resolution = [200, 200]")
                     .replace("focal_px = 540.0", "focal_px = 1100.0"))
    out = tmp_path / "s"
    assert main(["scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration"]) == 0
    assert main(["rectify", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["report", str(out), "--night", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (out / "report" / "night" / "rectified.png").is_file()
    assert "fit" in doc["next"] and "First rectified image" in (out / "report" / "night.md").read_text()
    assert ScanFolder(out).read_journal().records          # the folder is still a scan folder


def test_the_report_removes_the_temp_files_of_a_killed_writer_only(tmp_path):
    import os

    from btfrig.scanning.morning import remove_dead_temps

    dead = tmp_path / ".step000001.png.tmp-999999999"          # no such process
    live = tmp_path / f".step000002.png.tmp-{os.getpid()}"
    dead.write_bytes(b"x")
    live.write_bytes(b"x")
    assert remove_dead_temps(tmp_path) == [dead]
    assert not dead.exists() and live.exists()
