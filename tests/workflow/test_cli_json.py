"""With --json, every command prints one JSON document on stdout and nothing else (progress bars
and notes go to stderr): each command's stdout is parsed whole."""

import json

import pytest

from conftest import SMALL_SCENE, merged, rings, schedule_doc, sim_job, toml_text

from btfrig.cli import build_parser, main
from btfrig.core.resources import config_path

def every_command() -> set[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    names = set()
    for name, sp in sub.choices.items():
        inner = [a for a in sp._actions if a.__class__.__name__ == "_SubParsersAction"]
        names |= {f"{name} {n}" for n in inner[0].choices} if inner else {name}
    return names


def json_of(capsys, argv, code=0):
    rc = main(argv)
    out = capsys.readouterr().out
    assert rc == code, (argv, out)
    return json.loads(out)        # the whole of stdout is one document


@pytest.mark.slow
def test_every_command_prints_one_json_document(tmp_path, capsys):
    job = sim_job(tmp_path, scene=merged(SMALL_SCENE, name="json-test"),
                  schedule=schedule_doc("json-2x2", rings([0.0, 30.0], [1, 1]), rings([7.5, 45.0], [1, 1], 45.0),
                                        bracket_s=(0.01, 0.04), resolution_px=16),
                  executor={"time_scale": 50.0, "min_free_mb": 10})
    scan, done = tmp_path / "scan", set()

    def run(argv, code=0):
        done.add(" ".join(a for a in argv[:2] if not a.startswith(("-", "/"))) if argv[0] == "sim" else argv[0])
        return json_of(capsys, argv, code)

    assert run(["plan", str(job), "--json"])["steps"] == 4
    assert run(["scan", str(job), "--out", str(scan), "--json", "--oracle-calibration"])["steps_captured"] == 4   # progress bar on
    assert run(["status", str(scan), "--json"])["complete"] is True
    assert run(["watch", str(scan), "--json", "--no-preview"])["steps_done"] == 4
    assert run(["rectify", str(scan), "--json"])["shape"] == [2, 2, 16, 16, 3]
    assert run(["export", str(scan), "--format", "exr", "-o", str(tmp_path / "exr"), "--json"])["images"] == 4
    back = run(["import", str(tmp_path / "exr"), "-o", str(tmp_path / "back.zarr"), "--json"])   # progress bar on
    assert back["format"] == "exr" and back["shape"] == [2, 2, 16, 16, 3]
    fit = run(["fit", str(scan), "--method", "pca-rf", "--k", "2", "--json"])
    assert fit["method"] == "pca-rf" and fit["mae_lab"] < 5
    assert run(["report", str(scan), "--json"])["mae_lab_model_vs_measured"] == pytest.approx(fit["mae_lab"], rel=1e-3)
    assert run(["verify", str(scan), "--json"])["ok"] is True
    assert run(["render", str(scan / "models" / "pca-rf"), "--light", "20,45", "--view", "10,0",
                "-o", str(tmp_path / "r.exr"), "--json"])["shape"] == [16, 16, 3]
    assert run(["synth", str(scan / "models" / "pca-rf"), "--size", "24x20", "-o", str(tmp_path / "syn"),
                "--json"])["size"] == [24, 20]
    cmp = run(["compare", str(scan), "--methods", "pca-rf,ptm-rf", "-o", str(tmp_path / "cmp"), "--json"])
    assert [r["method"] for r in cmp["methods"]] == ["pca-rf", "ptm-rf"]
    assert run(["rechunk", str(scan), "--for", "pixelwise", "--json"])["chunks"] == [2, 2, 16, 16, 3]
    assert run(["devices", str(config_path("sim-rig.toml")), "--json", "--time-scale", "40"])["ok"] is True
    assert run(["sim", "info", str(tmp_path / "scene.toml"), "--json"])["name"] == "json-test"
    assert run(["sim", "render", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "one"), "--size", "48",
                "--json"])["dng_round_trip_exact"] is True
    rows = run(["sim", "cost", str(tmp_path / "scene.toml"), "--size", "32", "--repeat", "1", "--json"])
    assert rows[0]["set"] == "none" and all(r["resolution"] == 32 and r["render_s"] > 0 for r in rows)
    est = run(["tradeoff", str(job), "--out", str(tmp_path / "tradeoff"), "--quick", "--dry-run", "--joint", "0",
               "--settle-check-steps", "0", "--plan-budget", "0.05", "--json"])
    assert est["configurations"] > 5 and est["estimate"]["wall_s"] > 0
    queue = tmp_path / "q.toml"
    queue.write_text(toml_text({"name": "q", "root": "runs"}) + "[[jobs]]\n" + toml_text(
        {"job": str(job), "name": "one", "sample": "a swatch", "stages": ["scan"], "oracle_calibration": True}))
    doc = run(["queue", "status", str(queue), "--json"], code=3)               # (3: not done yet)
    assert [j["name"] for j in doc["jobs"]] == ["one"] and not doc["jobs"][0]["done"]
    # an error is one document too, {"error", "exit_code"}, and the message is also on stderr
    assert main(["status", str(tmp_path / "nothing"), "--json"]) == 2
    cap = capsys.readouterr()
    assert json.loads(cap.out) == {"error": cap.err.strip().removeprefix("btfrig: "), "exit_code": 2}
    assert "no manifest.json" in cap.err
    # the demo is parsed in tests/workflow/test_pipeline.py::test_demo_end_to_end, the calibration
    # commands in tests/calibration/test_calibrate_rig.py (a calibration of the demo rig, shared),
    # notify in tests/workflow/test_night.py (against local mail and HTTP servers), pause and
    # continue (a running scan) in tests/workflow/test_pause_cli.py, confirm (a waiting prompt) in
    # tests/workflow/test_prompts.py, compare-rigs (two rigs measured) in tests/workflow/test_compare_rigs.py
    assert every_command() - done == {"demo", "calibrate camera", "calibrate geometry", "calibrate rig", "notify",
                                      "pause", "continue", "confirm", "compare-rigs"}


def test_a_reader_that_goes_away_is_not_a_crash():
    """`btfrig plan JOB --json --steps | head -c 100`: the pipe closes under the program, which
    ends with 141 (as one killed by SIGPIPE) and no traceback, not as a bug (70). The reader is
    gone before the program writes (its end of the pipe closed before the start), so the outcome
    does not depend on how much of the document fits in the pipe's buffer."""
    import os
    import subprocess
    import sys

    r, w = os.pipe()
    os.close(r)
    try:
        proc = subprocess.run([sys.executable, "-m", "btfrig.cli", "plan", str(config_path("demo-scan.toml")),
                               "--json", "--steps", "--plan-budget", "0.1"], stdout=w, stderr=subprocess.PIPE,
                              timeout=120)
    finally:
        os.close(w)
    err = proc.stderr.decode()
    assert proc.returncode == 141, err
    assert "Traceback" not in err and "internal error" not in err


def error_doc(capsys, argv, code):
    with_json = main(argv) if code != "usage" else None
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert set(doc) == {"error", "exit_code"} and doc["error"] and out.err
    return with_json, doc


@pytest.mark.parametrize("argv,code", [
    (["verify", "/nonexistent/scan", "--json"], 2),
    (["import", "/nonexistent/x.zip", "-o", "/tmp/never.zarr", "--json"], 2),
    (["export", "/nonexistent/scan", "--format", "exr", "-o", "/tmp/never", "--json"], 2),
    (["rechunk", "/nonexistent/btf.zarr", "--for", "pixelwise", "--json"], 2),
    (["fit", "/nonexistent/scan", "--method", "pca-rf", "--json"], 2),
    (["scan", "--json"], 2),                                       # a handler's own refusal
    (["plan", "/nonexistent/job.toml", "--json"], 2),
])
def test_a_failing_command_with_json_prints_an_error_document(argv, code, capsys):
    rc, doc = error_doc(capsys, argv, code)
    assert rc == code and doc["exit_code"] == code


def test_a_usage_error_with_json_prints_an_error_document(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["rechunk", "x", "--for", "nowhere", "--json"])
    assert exc.value.code == 2
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["exit_code"] == 2 and "invalid choice: 'nowhere'" in doc["error"] and "invalid choice" in out.err
