"""A manual joint (``driver = "manual"``) on the emulated device rig, set through the capture
engine's operator prompts: the default rig with its light arc turned by hand, in a scene nobody
attends (``attended = false``: the simulated rig sets nothing itself, a person must confirm).

A scan without a terminal stops at the first setting it needs with exit 7, the prompt's message
and a resumable folder; the prompt reached the local SMTP and HTTP servers; ``btfrig confirm DIR``
lets the next run go on past it. A scan killed while it waits resumes to the same prompt, and a
confirmation from another process lets the waiting scan continue; on a terminal, Enter does. A
confirmation that the joint's reading disagrees with is asked again, saying what was read."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import ROOT, SIM_SCENE, merged, schedule_doc, sim_job
from test_night import servers  # noqa: F401 - the local SMTP and HTTP servers

from btfrig.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

ACTION = "turn the light arc to the {value:g} deg mark"


def manual_rig(d: Path) -> Path:
    """configs/sim-rig.toml with its light arc set by hand (no servo)."""
    text = (ROOT / "configs" / "sim-rig.toml").read_text()
    old = 'tolerance = 0.3\ndriver = "servos"\nchannel = 2\n'
    assert text.count(old) == 1
    path = d / "manual-rig.toml"
    path.write_text(text.replace(old, 'tolerance = 0.3\ndriver = "manual"\nmanual_s = 20.0\n'
                                      'prompt = "turn the light arc to the {value:g} {units} mark"\n'))
    return path


#: Two views a quarter turn apart, two lights at one azimuth: the turntable turns the sample for
#: the views, so the arc must follow it: two settings, neither the arc's home.
SCHEDULE = schedule_doc("manual-arc", {"kind": "list", "directions": [[45.0, 0.0], [45.0, 90.0]]},
                        {"kind": "list", "directions": [[30.0, 30.0], [60.0, 30.0]]})
STEPS = 4


def manual_job(d: Path, wait_s: float = 0.0) -> Path:
    return sim_job(d, rig=manual_rig(d), schedule=SCHEDULE, scene=merged(SIM_SCENE, attended=False),
                   executor={"retries": 0, "min_free_mb": 1, "time_scale": 200.0, "prompt_wait_s": wait_s})


def settings(out: Path) -> list[float]:
    """The arc settings a person is asked for, in capture order: every change of the planned arc
    target from where the arc stands at the start (its home, 0; the emulated reading shows it)."""
    man = json.loads((out / "manifest.json").read_text())
    arcs = [man["step_joints"][str(i)]["arc"] for i in man["step_order"]]
    out_, cur = [], 0.0
    for a in arcs:
        if abs(a - cur) > 0.3:
            out_.append(a)
            cur = a
    # the plan groups the steps by the arc: each setting once
    assert len(out_) == len({round(a, 6) for a in arcs} - ({0.0} if abs(arcs[0]) <= 0.3 else set()))
    return out_


def _cli(*args: str, wait: bool = True, **kw):
    cmd = [sys.executable, "-m", "btfrig.cli", *args]
    if wait:
        return subprocess.run(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300, **kw)
    return subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def _events(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "scan.log").read_text().splitlines()]


def _records(out: Path) -> int:
    p = out / "journal.jsonl"
    return len(p.read_bytes().splitlines()) if p.exists() else 0


def _prompt(out: Path) -> dict | None:
    try:
        return json.loads((out / "prompt.json").read_text())
    except (OSError, ValueError):
        return None


def _wait(cond, timeout=180.0, what=""):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _mail_text(raw: str) -> str:
    """The text of a mail as its reader sees it: the MIME parts decoded (quoted-printable breaks
    long lines with a soft ``=`` at a place that depends on the text, here the folder's path),
    white space joined."""
    import email

    msg = email.message_from_string(raw)
    parts = [m for m in msg.walk() if m.get_content_type() == "text/plain"] or \
            [m for m in msg.walk() if not m.is_multipart()]
    return " ".join(" ".join(m.get_payload(decode=True).decode("utf-8", "replace").split()) for m in parts)


def test_a_scan_without_a_terminal_stops_at_a_manual_joint_and_resumes_once_confirmed(tmp_path, servers, capsys):
    job = manual_job(tmp_path)
    out = tmp_path / "scan"
    r = _cli("scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration")
    assert r.returncode == 7, r.stderr
    wanted = settings(out)
    assert len(wanted) == 2, wanted
    for n, value in enumerate(wanted):
        action = ACTION.format(value=value)
        # the documented message: what to do, how to confirm, how to resume; nothing guessed
        assert f"*** a person is needed: {action}" in r.stderr
        assert f"{action}: a person must do this and confirm it, and this run has no terminal" in r.stderr
        assert f"run `btfrig confirm {out}`, then `btfrig scan --resume {out}`" in r.stderr
        assert "Nothing was guessed" in r.stderr
        waiting = _prompt(out)
        assert waiting["prompt"] == {"key": f"joint/arc={value:g}", "action": action, "kind": "manual_joint",
                                     "slot": "joint:arc", "joint": "arc", "value": value,
                                     "detail": waiting["prompt"]["detail"]}
        # no image at the new setting before it is confirmed; what was captured is journaled
        man = json.loads((out / "manifest.json").read_text())
        first = next(k for k, i in enumerate(man["step_order"]) if abs(man["step_joints"][str(i)]["arc"] - value) <= 0.3)
        assert _records(out) == first
        # the prompt went out as a notification, by mail and to the webhook
        # (then the run's end: stopped, exit 7)
        asked, ended = servers.posts[-2:]
        assert asked["title"] == f"btfrig: {out.name} needs a person: {action}"
        assert f"btfrig confirm {out}" in asked["message"] and "stops now (exit 7)" in asked["message"]
        assert ended["title"] == f"btfrig: scan {out.name} stopped (exit 7)"
        mail = next(m for m in reversed(servers.mails) if f"Subject: btfrig: {out.name} needs a person" in m)
        assert f"waits for a person: {action}" in _mail_text(mail)
        # the folder says what it waits for and is resumable
        capsys.readouterr()
        main(["status", str(out), "--json"])
        st = json.loads(capsys.readouterr().out)
        assert st["stopped"]["exit_code"] == 7 and st["prompt"]["key"] == f"joint/arc={value:g}"
        assert not st["complete"]
        # a second run without the confirmation stops at the same prompt again, taking nothing
        if n == 0:
            again = _cli("scan", "--resume", str(out), "--quiet")
            assert again.returncode == 7 and f"*** a person is needed: {action}" in again.stderr
            assert _records(out) == first
        # the person sets the arc and confirms from another shell; the next run goes on past it
        c = _cli("confirm", str(out), "--json")
        assert c.returncode == 0, c.stderr
        assert json.loads(c.stdout)["key"] == f"joint/arc={value:g}"
        r = _cli("scan", "--resume", str(out), "--quiet")
        assert r.returncode == (7 if n + 1 < len(wanted) else 0), r.stderr
    assert _records(out) == STEPS and _prompt(out) is None and not (out / "confirm.json").exists()
    ev = _events(out)
    conf = [(e["key"], e["how"]) for e in ev if e["event"] == "confirmed"]
    assert conf == [(f"joint/arc={v:g}", "btfrig confirm") for v in wanted]
    # every image was taken with the arc where the plan put it (the emulated arc the camera saw)
    recs = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
    for rec in recs:
        assert rec["axes"]["arc"] == pytest.approx(man["step_joints"][str(rec["step"])]["arc"], abs=1e-6)
    assert main(["verify", str(out)]) == 0


def test_a_scan_killed_while_it_waits_resumes_to_the_same_prompt_and_goes_on_when_confirmed(tmp_path):
    job = manual_job(tmp_path, wait_s=300.0)
    out = tmp_path / "scan"
    proc = _cli("scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration", wait=False)
    try:
        _wait(lambda: _prompt(out) is not None, what="the first prompt")
        first = _prompt(out)
        assert first["pid"] == proc.pid
        n = _records(out)
        time.sleep(0.5)
        assert proc.poll() is None and _records(out) == n     # it waits, capturing nothing
        os.kill(proc.pid, signal.SIGKILL)                      # a power cut while it waits
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert _prompt(out)["token"] == first["token"]
    # the resumed scan asks the very same prompt again (a new token: a confirmation of the dead
    # run's prompt would be stale only if given before it died; none was)
    proc = _cli("scan", "--resume", str(out), "--quiet", wait=False)
    try:
        _wait(lambda: (_prompt(out) or {}).get("pid") == proc.pid, what="the prompt of the resumed scan")
        again = _prompt(out)
        assert again["prompt"] == first["prompt"] and again["token"] != first["token"]
        assert _records(out) == n
        wanted = settings(out)
        seen = []
        while proc.poll() is None:
            p = _prompt(out)
            if p is None or p["pid"] != proc.pid or (seen and seen[-1] == p["token"]):
                time.sleep(0.05)
                continue
            seen.append(p["token"])
            c = _cli("confirm", str(out), "--prompt", p["prompt"]["key"])   # another process
            assert c.returncode == 0, c.stderr
        rc = proc.wait(60)
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0, stderr
    assert f"*** a person is needed: {first['prompt']['action']}" in stderr
    assert _records(out) == STEPS
    ev = _events(out)
    asked = [e["key"] for e in ev if e["event"] == "prompt"]
    # the killed run and the resumed one asked the first setting; the resumed one every other once
    assert asked == [first["prompt"]["key"]] + [f"joint/arc={v:g}" for v in wanted]
    assert [(e["key"], e["how"]) for e in ev if e["event"] == "confirmed"] == \
        [(f"joint/arc={v:g}", "btfrig confirm") for v in wanted]


def test_a_confirmation_the_reading_disagrees_with_is_asked_again(tmp_path, monkeypatch):
    """In process: the person's hand lands 2 deg past the first mark (beyond the arc's 0.3 deg);
    the engine reads the emulated arc after the confirmation and asks again."""
    from btfrig.acquisition.control import OperatorPrompter
    from btfrig.job import load_job
    from btfrig.scanning.create import create_scan_from_job
    from btfrig.scanning.run import scan
    from btfrig.sim.emulators.manual import SimulatedOperator

    init = SimulatedOperator.__init__

    def missing_once(self, joints, attended=True, misses=None):
        init(self, joints, attended, {"arc": [2.0]})

    monkeypatch.setattr(SimulatedOperator, "__init__", missing_once)
    folder = create_scan_from_job(tmp_path / "scan", load_job(manual_job(tmp_path, wait_s=60.0)), oracle=True)
    out = folder.root
    stop = threading.Event()
    details = []

    def person():                          # confirms every prompt it sees, once
        token = None
        while not stop.is_set():
            p = _prompt(out)
            if p is not None and p["token"] != token:
                token = p["token"]
                details.append(p["prompt"])
                assert main(["confirm", str(out)]) == 0
            time.sleep(0.02)

    t = threading.Thread(target=person)
    t.start()
    try:
        summary = scan(folder, progress=False,
                       prompter=OperatorPrompter(out, resume="again", wait_s=60.0, poll_s=0.02, interactive=False))
    finally:
        stop.set()
        t.join(10)
    assert summary.steps_captured == STEPS
    wanted = settings(out)
    first = wanted[0]
    ev = _events(out)
    mism = [e for e in ev if e["event"] == "manual_mismatch"]
    assert [(m["key"], m["problem"]) for m in mism] == [
        (f"joint/arc={first:g}", f"arc reads {first + 2:g} deg, +2 deg from {first:g} (tolerance 0.3 deg)")]
    keys = [p["key"] for p in details]
    assert keys == [f"joint/arc={first:g}"] * 2 + [f"joint/arc={v:g}" for v in wanted[1:]]
    assert details[1]["detail"].endswith(f"asked again: arc reads {first + 2:g} deg, +2 deg from {first:g} "
                                         "(tolerance 0.3 deg)")
    recs = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
    assert all(abs(r["axes"]["arc"] - json.loads((out / "manifest.json").read_text())["step_joints"][str(r["step"])]["arc"])
               < 1e-6 for r in recs)


def test_enter_at_the_scans_terminal_confirms_a_manual_joint(tmp_path):
    """The scan runs on a terminal (a pseudo-terminal: its stdin is a tty), so it waits without a
    limit; Enter there confirms each setting."""
    import pty

    job = manual_job(tmp_path)
    out = tmp_path / "scan"
    master, slave = pty.openpty()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "btfrig.cli", "scan", str(job), "--out", str(out), "--quiet",
                                 "--oracle-calibration"], cwd=ROOT, stdin=slave, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            seen = []
            while proc.poll() is None:
                p = _prompt(out)
                if p is None or (seen and seen[-1] == p["token"]):
                    time.sleep(0.05)
                    continue
                seen.append(p["token"])
                time.sleep(0.3)
                assert proc.poll() is None                 # on a terminal it waits past prompt_wait_s = 0
                os.write(master, b"\n")                    # the operator presses Enter
            rc = proc.wait(60)
            stderr = proc.stderr.read()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        os.close(master)
        os.close(slave)
    assert rc == 0, stderr
    wanted = settings(out)
    assert "press Enter here, or run `btfrig confirm" in stderr
    assert len(seen) == len(wanted) == 2 and _records(out) == STEPS
    conf = [(e["key"], e["how"]) for e in _events(out) if e["event"] == "confirmed"]
    assert conf == [(f"joint/arc={v:g}", "terminal") for v in wanted]


def test_without_a_terminal_the_scan_waits_prompt_wait_s_then_stops_resumably(tmp_path):
    job = manual_job(tmp_path, wait_s=1.5)
    out = tmp_path / "scan"
    t0 = time.monotonic()
    r = _cli("scan", str(job), "--out", str(out), "--quiet", "--oracle-calibration")
    assert r.returncode == 7, r.stderr
    assert time.monotonic() - t0 >= 1.5
    wanted = settings(out)
    action = ACTION.format(value=wanted[0])
    assert f"{action}: a person must do this and confirm it, and this run has no terminal (waited 1.5 s)" in r.stderr
    (unanswered,) = [e for e in _events(out) if e["event"] == "prompt_unanswered"]
    assert unanswered["key"] == f"joint/arc={wanted[0]:g}" and unanswered["waited_s"] >= 1.5
    assert _records(out) == 0 and _prompt(out)["prompt"]["key"] == f"joint/arc={wanted[0]:g}"
