"""btfrig compare-rigs: one tiny schedule and scene through two rigs on the simulated rig. The
night is `btfrig plan`'s, the unreachable fraction and the aim errors follow from the rigs'
descriptions (the default rig's LEDs every 7.5 deg light a 42 deg request from 45; Yale03's arm
cannot light the pole view from 7.5 deg, 8 deg apart at least), both rigs are scored at the same
evaluation pairs and compared pair by pair; the output folder follows the one output rule, bad
arguments are refused naming what, and a signal at any step ends in 130 with a run that then
continues to the uninterrupted table."""

import json
import math
import os
import signal

import numpy as np
import pytest
from conftest import ROOT, SMALL_SCENE, rings, schedule_doc, toml_text

from btfrig.cli import main
from btfrig.core.lock import LockFile, lock_holder

RIGS = [ROOT / "configs" / "sim-rig.toml", ROOT / "configs" / "yale03-rig.toml"]
SCHEDULE = schedule_doc("compare-tiny", rings([0.0, 40.0], [1, 2]), rings([7.5, 42.0], [1, 2], 30.0),
                        bracket_s=(0.01, 0.04, 0.16), resolution_px=8)
FAST = ["--eval-views", "2", "--eval-lights", "6", "--plan-budget", "0.05", "--workers", "1", "--quiet"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("compare-files")
    (d / "scene.toml").write_text(toml_text({**SMALL_SCENE, "name": "compare-tiny"}))
    (d / "schedule.toml").write_text(toml_text(SCHEDULE))
    return d / "schedule.toml", d / "scene.toml"


def argv(files, out, *extra, rigs=RIGS):
    return ["compare-rigs", str(files[0]), str(files[1]), *map(str, rigs), "--out", str(out), *FAST, *extra]


@pytest.fixture(scope="module")
def compared(files, tmp_path_factory):
    """The comparison, uninterrupted, through the CLI with --json: (document, folder)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("compare") / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(argv(files, out, "--json")) == 0
    return json.loads(buf.getvalue()), out


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_each_rig_s_night_reach_aim_and_accuracy(files, compared, tmp_path, capsys):
    from btfrig.study.evaluate import eval_design

    doc, out = compared
    sim, yale = doc["rows"]
    assert [r["rig"] for r in doc["rows"]] == ["sim-rig", "yale03-rig"]
    # the night: what `btfrig plan` says of a job of that rig, schedule and scene
    for r, rig in zip(doc["rows"], RIGS):
        job = tmp_path / f"{rig.stem}.toml"
        job.write_text(toml_text({"rig": str(rig), "schedule": str(files[0]), "scene": str(files[1])}))
        assert main(["plan", str(job), "--json", "--plan-budget", "0.05"]) == 0
        plan = json.loads(capsys.readouterr().out)
        assert r["night_h"] * 3600.0 == pytest.approx(plan["estimated_s"], abs=6e-4)     # (plan rounds to ms)
        assert r["unreachable"] == len(plan["unreachable"])
    # 3 views x 3 lights; Yale03 cannot put its lamp 7.5 deg from the camera at the pole
    assert sim["steps"] == yale["steps"] == 9
    assert sim["unreachable_fraction"] == 0.0 and yale["unreachable_fraction"] == pytest.approx(1 / 9)
    assert "min_separation" in yale["unreachable_steps"][0]["reason"]
    assert yale["unreachable_steps"][0]["view"] == [0.0, 0.0] and yale["unreachable_steps"][0]["light"][0] == 7.5
    # the default rig's arcs hold LEDs every 7.5 deg: the 42 deg lights (6 of the 9 steps) are lit
    # from 45 deg, 3 deg off; the views are reached; Yale03's arm moves its lamp to the light
    assert sim["light_aim_max_deg"] == pytest.approx(3.0, abs=1e-6)
    assert sim["light_aim_rms_deg"] == pytest.approx(math.sqrt(6 * 9.0 / 9), abs=1e-6)
    assert sim["view_aim_max_deg"] < 0.05 and yale["view_aim_max_deg"] < 0.05 and yale["light_aim_max_deg"] < 0.05
    # accuracy: every rig at the same evaluation pairs, those of the schedule's domain
    ev, el = eval_design(40.0, 42.0, 2, 6, 0)
    assert np.allclose(doc["eval_views"], ev) and np.allclose(doc["eval_lights"], el) and doc["eval_pairs"] == 12
    assert sim["images"] == 9 and yale["images"] == 8           # what each rig reaches is measured
    for r in (sim, yale):
        assert len(r["mae_per_pair"]) == 12 and all(math.isfinite(x) for x in r["mae_per_pair"])
        assert r["mae"] == pytest.approx(np.mean(r["mae_per_pair"]))
        assert 0 < r["mae_measured"] < r["mae"]
        study = json.loads((out / "rigs" / r["rig"] / "tradeoff.json").read_text())
        assert len(study["rows"]) == 1 and study["rows"][0]["mae"] == r["mae"]     # a one-row study each
    d = np.subtract(yale["mae_per_pair"], sim["mae_per_pair"])
    assert yale["vs_first_diff"] == pytest.approx(d.mean()) and sim["vs_first_diff"] is None
    assert yale["vs_first_se"] == pytest.approx(d.std(ddof=1) / math.sqrt(12))
    # the table and the figure
    lines = (out / "compare-rigs.csv").read_text().splitlines()
    assert lines[0].startswith("rig,rig_file,steps") and [ln.split(",")[0] for ln in lines[1:]] == ["sim-rig", "yale03-rig"]
    import cv2

    img = cv2.imread(str(out / "compare-rigs.png"))
    assert img is not None and img.shape[1] > 800 and img.std() > 5
    assert json.loads((out / "compare-rigs.json").read_text())["rows"] == doc["rows"]
    assert not (out / ".lock").exists() or lock_holder(out / ".lock") is None


@pytest.mark.slow
def test_a_second_run_on_the_folder_measures_nothing_again(files, compared, capsys):
    doc, out = compared
    assert main(argv(files, out)) == 0                # the folder is continued: its cache is read
    text = capsys.readouterr().out
    assert "sim-rig" in text and "yale03-rig" in text and "+- " in text
    again = json.loads((out / "compare-rigs.json").read_text())
    assert [r["mae"] for r in again["rows"]] == [r["mae"] for r in doc["rows"]]
    assert again["seconds"] < doc["seconds"]


def test_bad_arguments_are_refused_naming_what_and_touch_nothing(files, tmp_path, capsys):
    out = tmp_path / "out"
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_bytes(b"\xff\x00 not = [toml")
    not_a_rig = tmp_path / "rig.toml"
    not_a_rig.write_text('name = "x"\n[lights]\nkind = 3\n')
    cases = [
        (["compare-rigs", str(files[0]), str(files[1]), "--out", str(out)], "RIG"),             # no rig
        (argv(files, out, "--eval-views", "0"), "--eval-views"),
        (argv(files, out, "--eval-lights", "nan"), "--eval-lights"),
        (argv(files, out, "--plan-budget", "inf"), "--plan-budget"),
        (argv(files, out, "--seed", "-1"), "--seed"),
        (["compare-rigs", str(tmp_path / "missing.toml"), str(files[1]), str(RIGS[0]), "--out", str(out)],
         "missing.toml"),
        (["compare-rigs", str(bad_toml), str(files[1]), str(RIGS[0]), "--out", str(out)], "bad.toml"),
        (["compare-rigs", str(files[0]), str(bad_toml), str(RIGS[0]), "--out", str(out)], "bad.toml"),
        (["compare-rigs", str(files[0]), str(files[1]), str(RIGS[0]), str(not_a_rig), "--out", str(out)], "rig.toml"),
        (["compare-rigs", str(files[0]), str(files[1]), str(tmp_path), "--out", str(out)], str(tmp_path)),
        # a rig file given as the scene, a scene as a rig
        (["compare-rigs", str(files[0]), str(RIGS[1]), str(RIGS[0]), "--out", str(out)], "yale03-rig.toml"),
        (["compare-rigs", str(files[0]), str(files[1]), str(files[1]), "--out", str(out)], "scene.toml"),
    ]
    for a, said in cases:
        try:
            code = main(a)
        except SystemExit as exc:                    # a usage error: argparse's exit 2
            code = exc.code
        err = capsys.readouterr().err
        assert code == 2, (a, code, err)
        assert said in err and "Traceback" not in err, (a, err)
        assert not out.exists(), a                   # nothing created for a refused command


@pytest.mark.parametrize("seed", range(6))
def test_any_bytes_in_its_input_files_are_refused_without_a_traceback(files, tmp_path, capsys, seed):
    """Mutated bytes of the schedule, the scene and a rig: exit 2 naming the file (or, for bytes
    that still validate, the run proceeds: stopped here before measuring), never a traceback."""
    import btfrig.study.compare_rigs as cr

    rng = np.random.default_rng(seed)
    srcs = [files[0], files[1], RIGS[0]]
    which = seed % 3
    raw = bytearray(srcs[which].read_bytes())
    for _ in range(1 + seed):
        i = int(rng.integers(len(raw)))
        raw[i:i + int(rng.integers(1, 8))] = bytes(rng.integers(0, 256, int(rng.integers(0, 6)), dtype=np.uint8))
    bad = tmp_path / f"mutated-{which}.toml"
    bad.write_bytes(bytes(raw))
    paths = [str(p) for p in srcs]
    paths[which] = str(bad)
    ran = []
    real = cr.compare_rigs
    cr.compare_rigs = lambda *a, **k: ran.append(a) or (_ for _ in ()).throw(SystemExit(9))
    try:
        code = main(["compare-rigs", *paths, "--out", str(tmp_path / "out"), "--quiet"])
    except SystemExit as exc:
        code = exc.code
    finally:
        cr.compare_rigs = real
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert code == 9 or (code == 2 and bad.name in err), (code, err)


def tree(p):
    return {str(f.relative_to(p)): f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}


def test_the_output_folder_follows_the_one_output_rule(files, tmp_path, capsys, monkeypatch):
    import btfrig.study.compare_rigs as cr

    ran = []
    doc = {"rows": [], "scene_name": "x", "eval_pairs": 0, "seconds": 0.0, "first_rig": None, "csv": "", "figure": ""}
    monkeypatch.setattr(cr, "compare_rigs", lambda *a, **k: ran.append(a[3]) or doc)
    # a symbolic link as the output: refused, its target untouched
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("keep")
    link = tmp_path / "link"
    link.symlink_to(target)
    for extra in ((), ("--force",)):
        assert main(argv(files, link, *extra)) == 2
        assert "symbolic link" in capsys.readouterr().err
    assert tree(target) == {"keep.txt": b"keep"}
    # a folder that is not a compare-rigs folder: refused, with --force too
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("precious")
    assert main(argv(files, mine)) == 2 and "already exists" in capsys.readouterr().err
    assert main(argv(files, mine, "--force")) == 2 and "not a compare-rigs folder" in capsys.readouterr().err
    assert tree(mine) == {"chapter1.tex": b"precious"}
    # the folder holding an input: refused, with --force too
    holder = files[0].parent
    before = tree(holder)
    for extra in ((), ("--force",)):
        assert main(argv(files, holder, *extra)) == 2
        assert "this command's input" in capsys.readouterr().err
    assert tree(holder) == before
    # a compare-rigs folder a live process holds: --force does not replace it (exit 5)
    done = tmp_path / "done"
    done.mkdir()
    (done / "compare-rigs.json").write_text(json.dumps({"format": "btfrig-compare-rigs", "version": 1}))
    (done / "cache").mkdir()
    (done / "cache" / "x.npy").write_bytes(b"cached")
    with LockFile(done / ".lock", f"compare-rigs folder {done}"):
        assert main(argv(files, done, "--force")) == 5
        assert f"in use by pid {os.getpid()}" in capsys.readouterr().err
        assert (done / "cache" / "x.npy").read_bytes() == b"cached"
    assert ran == []
    # nobody holds it: without --force it is continued (the cache kept), with --force replaced
    assert main(argv(files, done)) == 0 and ran == [done]
    assert (done / "cache" / "x.npy").read_bytes() == b"cached"
    assert main(argv(files, done, "--force")) == 0 and ran == [done, done]
    assert not (done / "cache").exists() and done.is_dir()


def _resolve(path):
    import importlib

    mod, attr = path.rsplit(".", 1)
    try:
        return importlib.import_module(mod), attr
    except ImportError:
        mod, cls = mod.rsplit(".", 1)
        return getattr(importlib.import_module(mod), cls), attr


# where the signal arrives: (function, call number); one folder, continued run after run
MOMENTS = [
    ("btfrig.study.compare_rigs.load_jobs", 1),                   # start-up: reading the files
    ("btfrig.core.outputs.claim_output", 1),                      # checking the output folder
    ("btfrig.scanning.plan.plan_schedule", 1),                    # planning the first rig's night
    ("btfrig.study.measuring.Measurement.run_tasks", 2),          # measuring the first rig's images
    ("btfrig.study.measure.ImageCache.store", 1),                 # storing a rectified batch
    ("btfrig.study.evaluate.evaluate", 1),                        # scoring the first rig
    ("btfrig.study.study.Study.run", 2),                          # the second rig's study
    ("btfrig.study.compare_rigs.plot", 1),                        # the figure
    ("btfrig.core.io.write_json_atomic", -1),                     # the document (its last write)
]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_signal_at_any_step_is_130_and_the_run_continues_to_the_same_table(files, compared, tmp_path,
                                                                             monkeypatch, capsys):
    want, _ = compared
    out = tmp_path / "out"
    for k, (where, nth) in enumerate(MOMENTS):
        sig = (signal.SIGINT, signal.SIGTERM)[k % 2]
        owner, name = _resolve(where)
        real = getattr(owner, name)
        calls = {"n": 0}

        def interrupting(*a, _real=real, _nth=nth, _calls=calls, _sig=sig, **kw):
            _calls["n"] += 1
            last = (_nth < 0 and str(a[0]).endswith("compare-rigs.json") and isinstance(a[1], dict)
                    and a[1].get("complete"))
            if _calls["n"] == _nth or last:
                _calls["hit"] = True
                os.kill(os.getpid(), _sig)
            return _real(*a, **kw)

        monkeypatch.setattr(owner, name, interrupting)
        code = main(argv(files, out))
        err = capsys.readouterr().err
        monkeypatch.setattr(owner, name, real)
        assert calls.get("hit"), f"{where} was not reached"
        assert code == 130, (where, code, err)
        assert "interrupted" in err and "Traceback" not in err, (where, err)
        if out.exists():
            assert not [p for p in out.rglob("*") if ".tmp" in p.name], where
            assert lock_holder(out / ".lock") is None, where
            assert json.loads((out / "compare-rigs.json").read_text())["format"] == "btfrig-compare-rigs"
    assert main(argv(files, out)) == 0
    got = json.loads((out / "compare-rigs.json").read_text())
    keys = ("rig", "steps", "unreachable", "night_h", "images", "mae", "mae_measured", "mae_per_pair",
            "light_aim_max_deg", "vs_first_diff")
    assert [{k: r[k] for k in keys} for r in got["rows"]] == [{k: r[k] for k in keys} for r in want["rows"]]
