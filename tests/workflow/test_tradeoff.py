"""btfrig tradeoff on a tiny configuration: the sweep runs, its table is well formed, the
recommendation respects the budget or target it was given on that table, the job file it writes
validates and plans (the adaptive scan itself: test_adaptive.py)."""

import csv
import json
import math
from pathlib import Path

from dataclasses import replace

import numpy as np
import pytest
from btfrig.study.results import pareto_front, recommend, to_toml, write_recommendation
from btfrig.study.study import Study, StudyOptions, parse_hours
from conftest import ROOT

from btfrig.cli import main
from btfrig.job import load_job

SCENE = {"name": "tradeoff-tiny", "seed": 3, "effects": ["specular", "sensor_noise", "saturation"],
         "sample": {"size_mm": [40.0, 40.0], "material": {
             "specular": 0.15, "roughness": 0.3,
             "diffuse": {"kind": "blobs", "base": [0.6, 0.45, 0.3], "alt": [0.2, 0.3, 0.5], "scale_mm": 6.0}}},
         "camera": {"resolution": [240, 240], "focal_px": 1400.0, "distance_mm": 600.0}}
SCHEDULE = {"name": "tiny", "views": {"kind": "rings", "theta_deg": [0.0, 40.0], "n_phi": [1, 2]},
            "lights": {"kind": "rings", "theta_deg": [7.5, 45.0], "n_phi": [1, 2], "phi0_deg": 30.0},
            "exposure": {"bracket_s": [0.01, 0.04, 0.16]}, "output": {"resolution_px": 8, "dtype": "float32"}}


def write_job(folder: Path, schedule: dict = SCHEDULE, scene: dict = SCENE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scene.toml").write_text(to_toml(scene))
    (folder / "schedule.toml").write_text(to_toml(schedule))
    (folder / "job.toml").write_text(to_toml({"rig": str(ROOT / "configs" / "sim-rig.toml"),
                                              "schedule": "schedule.toml", "scene": "scene.toml",
                                              "executor": {"time_scale": 50.0, "retries": 1, "backoff_s": 0.1,
                                                           "min_free_mb": 10.0, "plan_budget_s": 0.2}}))
    return folder / "job.toml"


#: A few values of each knob (the job's own stays), two joint configurations.
TINY = StudyOptions(quick=True, joint=2, eval_views=2, eval_lights=6, settle_check_steps=2, workers=1,
                    progress=False, budget_h=1.0, plan_budget_s=0.05,
                    only={"sampling": ("lights-1/2", "adaptive", "regular"), "bracket": ("fixed-1",),
                          "model": ("measured", "pca-rf", "basis-interp"),
                          "calib": ()})    # this 240 px camera cannot see the board's corners: rows below


def by_key_csv(table):
    return {t["key"]: t for t in table}


def test_only_keeps_the_named_values_and_the_jobs(tmp_path):
    from btfrig.study.grid import StudyError

    job = load_job(write_job(tmp_path / "job"))
    full = Study(job, tmp_path / "a", StudyOptions(quick=True, progress=False, plan_budget_s=0.05))
    s = Study(job, tmp_path / "b", TINY)
    assert set(s.knobs.samplings) == {"job", "lights-1/2", "adaptive", "regular"} < set(full.knobs.samplings)
    assert set(s.knobs.brackets) == {"job", "fixed-1"} and s.knobs.settles == full.knobs.settles
    assert {m for m, _, _ in s.knobs.models} == {"measured", "pca-rf", "basis-interp"}
    assert {k for k, _ in s.configs} >= {"job", "sampling", "bracket", "settle", "resolution", "model", "joint"}
    assert all(c.sampling in s.knobs.samplings and c.bracket in s.knobs.brackets for _, c in s.configs)
    with pytest.raises(StudyError, match="no value"):
        Study(job, tmp_path / "c", StudyOptions(quick=True, progress=False, only={"bracket": ("fixed-9",)}))
    with pytest.raises(StudyError, match="unknown knob"):
        Study(job, tmp_path / "c", StudyOptions(quick=True, progress=False, only={"lens": (1,)}))


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A tiny study: a few values of each knob, measured for real on the simulated rig."""
    out = tmp_path_factory.mktemp("tradeoff")
    job = load_job(write_job(out / "job"))
    s = Study(job, out / "out", TINY)
    assert s.knobs.calib == [0]
    summary = s.run()
    return s, summary


@pytest.mark.slow
def test_the_sweep_runs_and_its_table_is_well_formed(study):
    s, summary = study
    rows = summary["rows"]
    assert len(rows) == len(s.configs) >= 8
    knobs = {r["knob"] for r in rows}
    assert {"job", "sampling", "bracket", "settle", "resolution", "refine", "model"} <= knobs
    for r in rows:
        assert r["images"] > 0 and r["night_h"] > 0 and r["hours"] >= r["night_h"]
        assert math.isfinite(r["mae"]) and r["mae"] > 0 and r["mae_se"] >= 0
        # the accuracy at the measured directions, apart: up to as many pairs as the hemisphere's
        # (2 views x up to 6 of the row's lights there)
        assert math.isfinite(r["mae_measured"]) and r["mae_measured"] > 0 and r["mae_measured_se"] >= 0
        assert 2 <= len(r["mae_measured_per_pair"]) <= len(r["mae_per_pair"])
        assert r["missing_images"] == 0 and r["measured_images"] > 0
    job = next(r for r in rows if r["knob"] == "job")
    half = next(r for r in rows if r["sampling"] == "lights-1/2" and r["knob"] == "sampling")
    one = next(r for r in rows if r["bracket"] == "fixed-1" and r["knob"] == "bracket")
    assert half["images"] < job["images"] and half["night_h"] < job["night_h"]
    assert one["night_h"] < job["night_h"]          # one exposure a step instead of three
    # the registration is judged against the truth: sub-pixel on this scene
    assert 0 < job["reg_px"] < 1.0 and job["dir_err_deg"] < 1.0
    # settle x 0.25 exposes while the camera rings, the job's settle times mostly do not
    short = next(r for r in rows if r["knob"] == "settle")
    assert short["blurred"] > job["blurred"]
    with open(Path(summary["csv"])) as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows) and float(table[0]["mae"]) == pytest.approx(rows[0]["mae"])
    doc = json.loads((s.out / "tradeoff.json").read_text())
    assert doc["job_row"] == job["key"] and set(doc["pareto_front"]) <= {r["key"] for r in rows}
    for f in summary["figures"]:
        assert Path(f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (s.out / "report.md").read_text()
    assert "## Pareto front" in report and "## Recommendation" in report and "## Settle time" in report
    assert "## Pareto front at the measured directions" in report and "figures/pareto-measured.png" in report
    assert set(doc["pareto_front_measured"]) <= {r["key"] for r in rows}
    # the measured images at their own directions are better than the reconstruction between them
    assert job["mae_measured"] < job["mae"]
    # where the error comes from: the three parts add up to each row's MAE, pair by pair, from the
    # true-image errors the table keeps; basis-interp is the best reconstruction, so its row has none
    assert "## Where the error comes from" in report and "figures/error-parts.png" in report
    assert any(f.endswith("error-parts.png") for f in summary["figures"])
    for r in doc["rows"]:
        true, best = np.asarray(r["mae_true_per_pair"]), np.asarray(r["mae_best_per_pair"])
        assert len(true) == len(best) == len(r["mae_per_pair"])
        assert r["err_sampling"] == pytest.approx(best.mean(), rel=1e-12)
        assert r["err_reconstruction"] == pytest.approx((true - best).mean(), rel=1e-9, abs=1e-12)
        assert r["err_measurement"] == pytest.approx((np.asarray(r["mae_per_pair"]) - true).mean(), rel=1e-9,
                                                     abs=1e-12)
        assert r["err_sampling"] + r["err_reconstruction"] + r["err_measurement"] == pytest.approx(r["mae"], rel=1e-9)
        if r["method"] == "basis-interp":
            assert r["err_reconstruction"] == 0.0
    assert float(by_key_csv(table)[job["key"]]["err_measurement"]) == pytest.approx(job["err_measurement"])
    assert "## Adaptive against regular" in report and "over the hemisphere" in report
    frame = {k["knob"]: k["status"] for k in doc["knobs"]}
    assert frame["registration refinement"] == "swept"
    assert frame["calibration effort (board poses)"].startswith("not available")
    assert "| calibration effort (board poses) |" in report
    front = pareto_front(rows)
    for r in rows:                         # nothing beats a front row on both axes
        for f in front:
            assert not (r["hours"] < f["hours"] and r["mae"] < f["mae"])
    # comparisons are paired over the evaluation pairs, from the per-pair errors the table keeps
    n_pairs = s.eval_views.shape[0] * s.eval_lights.shape[1]
    stored = {r["key"]: np.asarray(r["mae_per_pair"], float) for r in doc["rows"]}
    ref = stored[job["key"]]
    assert len(ref) == n_pairs and ref.mean() == pytest.approx(job["mae"], rel=1e-12)
    by_key = {t["key"]: t for t in table}
    for r in doc["rows"]:
        if r["key"] == job["key"]:
            assert r["vs_job_diff"] is None
            continue
        d = stored[r["key"]] - ref
        assert r["vs_job_diff"] == pytest.approx(d.mean(), rel=1e-12, abs=1e-12)
        assert r["vs_job_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(n_pairs), rel=1e-12, abs=1e-12)
        assert r["vs_job_pairs"] == n_pairs and float(by_key[r["key"]]["vs_job_diff"]) == pytest.approx(r["vs_job_diff"])
        assert r["vs_job_verdict"] == ("within noise" if abs(d.mean()) < 2 * d.std(ddof=1) / np.sqrt(n_pairs)
                                       else "beyond noise") or (r["vs_job_verdict"] == "identical" and not d.any())
    (cmp,) = doc["adaptive_vs_regular"]
    a = next(r for r in doc["rows"] if r["label"] == cmp["adaptive"])
    g = next(r for r in doc["rows"] if r["label"] == cmp["regular"])
    d = stored[a["key"]] - stored[g["key"]]
    assert cmp["paired"]["diff"] == pytest.approx(d.mean(), rel=1e-12, abs=1e-12) and cmp["paired"]["n"] == n_pairs
    assert cmp["paired"]["se"] == pytest.approx(d.std(ddof=1) / np.sqrt(n_pairs), rel=1e-12)
    assert f"adaptive - regular = {cmp['paired']['diff']:+.2f} +- {cmp['paired']['se']:.2f} (paired over {n_pairs} pairs)" \
        in report
    noisy = [r for r in doc["rows"] if r["knob"] not in ("job", "joint") and r["vs_job_verdict"] == "within noise"]
    hint = "`--eval-views 4 --eval-lights 12`"          # twice the study's 2 x 6: half the SE
    assert report.count(hint) == bool(noisy) + (cmp["paired"]["verdict"] == "within noise")
    # the settle rows on the emulated devices: the images were captured and scored
    assert [c["settle"] for c in summary["settle_check"]] == s.knobs.settles
    assert all(c["emulated"]["images"] > 0 and c["emulated"]["mae"] > 0 for c in summary["settle_check"])
    # ... on the study's scale: the emulated images (rectified with the oracle's radiometry, so in
    # reflectance) and the in-process ones (HDR units) of the same steps agree within a few Delta E
    for c in summary["settle_check"]:
        assert abs(c["emulated"]["mae"] - c["in_process"]["mae"]) < 0.5 * c["in_process"]["mae"] + 1.0, c


@pytest.mark.slow
def test_the_recommendation_respects_budget_and_target(study, tmp_path):
    s, summary = study
    rows = summary["rows"]
    hours = sorted(r["hours"] for r in rows)
    budget = hours[len(hours) // 2]
    rec, _ = recommend(rows, budget, None)
    assert rec["hours"] <= budget
    assert all(r["mae"] >= rec["mae"] for r in rows if r["hours"] <= budget)
    target = sorted(r["mae"] for r in rows)[len(rows) // 2]
    rec, _ = recommend(rows, None, target)
    assert rec["mae"] <= target
    assert all(r["hours"] >= rec["hours"] for r in rows if r["mae"] <= target)
    both, _ = recommend(rows, budget, target)
    assert both is None or (both["hours"] <= budget and both["mae"] <= target)
    none, why = recommend(rows, hours[0] / 2, None)
    assert none is None and "cheapest" in why
    # the run's own budget (1 h: every tiny night fits) picked the lowest error and wrote its job
    assert summary["recommendation"]["mae"] == pytest.approx(min(r["mae"] for r in rows if r["hours"] <= 1.0))
    job = load_job(summary["recommendation"]["path"])
    assert job.scene is not None and job.schedule.output.resolution_px in s.knobs.resolutions


@pytest.mark.slow
def test_the_written_job_file_validates_and_plans(study, tmp_path, capsys):
    s, summary = study
    row = next(r for r in summary["rows"] if r["knob"] == "settle")       # settle changed: a rig file too
    rec = write_recommendation(s, row, "test", tmp_path)
    path = Path(rec["path"])
    job = load_job(path)
    assert job.rig.gantry.axes[0].settle_s == pytest.approx(s.job.rig.gantry.axes[0].settle_s * row["settle"])
    assert (tmp_path / "recommended-rig.toml").exists()
    assert main(["plan", str(path), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["steps"] == row["images"]
    adaptive = next(r for r in summary["rows"] if r["sampling"] == "adaptive")
    job = load_job(write_recommendation(s, adaptive, "test", tmp_path / "a")["path"])
    assert job.schedule.adaptive is not None and job.schedule.adaptive.images == s.knobs.samplings["adaptive"].images


def test_paired_differences_and_their_verdicts():
    from btfrig.study.results import paired_difference, paired_text

    rng = np.random.default_rng(1)
    base = rng.uniform(5, 15, 400)
    a = {"label": "a", "mae_per_pair": base.tolist()}
    shifted = base + 0.5 + rng.normal(0, 1.0, 400)          # +0.5 against an SE of 0.05: beyond noise
    p = paired_difference({"label": "b", "mae_per_pair": shifted.tolist()}, a)
    d = shifted - base
    assert p["diff"] == pytest.approx(d.mean()) and p["se"] == pytest.approx(d.std(ddof=1) / 20.0)
    assert p["n"] == 400 and p["verdict"] == "beyond noise"
    noisy = base + 0.02 + rng.normal(0, 1.0, 400)
    assert paired_difference({"mae_per_pair": noisy.tolist()}, a)["verdict"] == "within noise"
    assert paired_difference(a, a)["verdict"] == "identical"
    assert paired_difference({"mae": None}, a) is None and paired_text(None) == "-"
    assert paired_text(p, "b", "a").startswith(f"b - a = +{p['diff']:.2f} +- {p['se']:.2f} (paired over 400 pairs)")
    with pytest.raises(ValueError, match="same evaluation pairs"):
        paired_difference({"label": "c", "mae_per_pair": base[:10].tolist()}, a)


def test_budget_parsing_and_toml_round_trip():
    import tomllib

    assert parse_hours("6h") == 6.0 and parse_hours("90m") == 1.5 and parse_hours("3600s") == 1.0
    assert parse_hours("2") == 2.0
    for bad in ("-1h", "soon", "nanh", "0"):
        with pytest.raises(Exception):
            parse_hours(bad)
    doc = {"a": 1, "b": [1.5, 2.0], "t": {"x": "y", "n": {"z": True}}, "arr": [{"p": 1}, {"p": 2}], "skip": None}
    back = tomllib.loads(to_toml(doc))
    assert back == {k: v for k, v in doc.items() if v is not None}


@pytest.mark.slow
def test_the_sweep_on_a_dask_cluster_gives_the_single_process_table(study, tmp_path):
    """A few of the tiny study's configurations measured and scored again on a LocalCluster of 2
    workers (the nights' plans reused: the planner's search is time-budgeted): the same rows."""
    import shutil

    from distributed import LocalCluster

    s, summary = study
    keep = [(k, c) for k, c in s.configs if k in ("job", "model") or (k == "sampling" and c.sampling == "lights-1/2")]
    assert len(keep) >= 3
    out = tmp_path / "dask"
    shutil.copytree(s.out / "cache" / "plans", out / "cache" / "plans")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        opts = replace(TINY, joint=0, settle_check_steps=0, workers=None, scheduler=cluster.scheduler_address)
        d = Study(s.job, out, opts, configs=keep)
        assert d.knobs == s.knobs
        res = d.run()
    assert res["parallel"]["scheduler"] == "distributed" and res["parallel"]["workers"] == 2
    assert summary["parallel"]["scheduler"] == "this process"
    one = {r["key"]: r for r in summary["rows"]}
    assert len(res["rows"]) == len(keep)
    for r in res["rows"]:
        ref = one[r["key"]]
        for col in ("images", "night_h", "measured_images", "missing_images", "mae", "mae_se", "reg_px",
                    "dir_err_deg", "blurred"):
            assert r[col] == pytest.approx(ref[col], rel=1e-9, abs=1e-12), (r["label"], col)
    # --scheduler with --workers is refused, as for fit and rectify (the same helper)
    assert main(["tradeoff", str(s.job.path), "--out", str(tmp_path / "x"), "--scheduler", "tcp://127.0.0.1:9",
                 "--workers", "2", "--dry-run", "--quiet"]) == 2


@pytest.mark.slow
def test_the_calibration_effort_rows_solve_the_camera_from_the_board_poses(demo_calibration, tmp_path):
    """The demo rig's board photographs (the session's calibration, taken through the drivers and
    emulators) solved at 1, 3 and every pose; the study's images rectified with each camera."""
    job, _, folder, _ = demo_calibration
    small = job.schedule.model_copy(update={
        "views": job.schedule.views.model_validate({"kind": "rings", "theta_deg": [0.0], "n_phi": [1]}),
        "lights": job.schedule.lights.model_validate({"kind": "rings", "theta_deg": [15.0, 45.0], "n_phi": [1, 1]}),
        "exposure": job.schedule.exposure.model_copy(update={"bracket_s": [job.schedule.exposure.bracket_s[1]]}),
        "output": job.schedule.output.model_copy(update={"resolution_px": 16})})
    job = replace(job, schedule=small)
    s = Study(job, tmp_path, StudyOptions(quick=True, joint=0, eval_views=1, eval_lights=4, settle_check_steps=0,
                                          workers=1, progress=False, plan_budget_s=0.05, calibration=folder))
    every = s.calib_total
    assert every >= 16 and every in s.knobs.calib and s.calib_job_poses == every
    base = s.knobs.base
    s = s.with_configs([("job", base)] + [("calib", replace(base, calib_poses=n)) for n in (1, 3, every)])
    summary = s.run()
    assert summary["calibration"]["capture"]["source"].startswith("the calibration")     # not photographed again
    rows = {r["calib_poses"]: r for r in summary["rows"]}
    # one pose (the pole, fronto-parallel) cannot separate focal length and distance: refused, said so
    assert rows[1]["mae"] is None and "fronto-parallel" in rows[1]["refused"]
    assert rows[1]["key"] not in summary["pareto_front"]
    assert [rows[n]["hours"] for n in (0, 3, every)] == sorted(rows[n]["hours"] for n in (0, 3, every))
    assert 0 < rows[1]["calib_h"] < rows[3]["calib_h"] < rows[every]["calib_h"]
    for n in (3, every):
        r = rows[n]
        assert r["hours"] == pytest.approx(rows[0]["hours"] + r["calib_h"], rel=1e-9)    # the calibration alone
        assert 0 < r["cam_err_px"] <= r["cam_err_max_px"] < 0.5 and r["cam_unc_px"] > 0
        assert math.isfinite(r["mae"]) and r["measured_images"] == rows[0]["measured_images"] > 0
        assert r["mae"] == pytest.approx(rows[0]["mae"], rel=0.1)       # sub-pixel camera error: like the truth
        assert 0 < r["reg_px"] < 1.0
    assert rows[every]["cam_unc_px"] < rows[3]["cam_unc_px"]
    assert len({r["key"] for r in summary["rows"]}) == 4
    report = (s.out / "report.md").read_text()
    assert "## Calibration effort" in report and "(job's calibration)" in report and "not measured" in report
    with open(Path(summary["csv"])) as f:
        table = {int(t["calib_poses"]): t for t in csv.DictReader(f)}
    assert float(table[3]["cam_err_px"]) == pytest.approx(rows[3]["cam_err_px"]) and table[1]["refused"]


def test_calibration_pose_subsets_are_spread_and_nested():
    from btfrig.calibration.capture import view_rings
    from btfrig.core.directions import angle_between, dirs_to_vectors, spread_subset
    from btfrig.study.calib import pose_counts

    views = np.array([(d.theta_deg, d.phi_deg) for d in view_rings()], float)
    six, ten = list(spread_subset(views, 6)), list(spread_subset(views, 10))
    assert six == ten[:6] and len(set(ten)) == 10 and views[six[0]][0] == 0.0
    v = dirs_to_vectors(views)

    def closest(idx):
        return min(angle_between(v[i], v[j]) for a, i in enumerate(idx) for j in idx[a + 1:])

    assert closest(six) > 2 * closest(list(range(6)))         # spread, not the plan's first six
    every = list(spread_subset(views, 99))
    assert every == list(spread_subset(views, len(views))) and sorted(every) == list(range(len(views)))
    poles = [i for i in range(len(views)) if views[i][0] == 0.0]
    assert len(poles) == 2 and every[-1] == poles[1]      # the plan's second pose at the pole: last, once
    assert pose_counts(26, True, 26) == [2, 26] and pose_counts(26, False, 20) == [1, 2, 3, 6, 10, 16, 20, 26]


@pytest.mark.slow
def test_skipped_knobs_are_held_at_the_jobs_setting(tmp_path, capsys):
    """``--skip``: the named knobs leave the one-knob sweep and the joint grid (held at the job's
    setting), ``adaptive`` drops only the adaptive scan and its equal-count regular subset, the
    report's knob frame says so, and an unknown name is a usage error naming it."""
    from btfrig.study.knobs import joint_configs, one_knob_configs
    from btfrig.study.results import knob_frame

    job = load_job(write_job(tmp_path / "job"))
    full = Study(job, tmp_path / "a", StudyOptions(quick=True, progress=False, plan_budget_s=0.05))
    assert {"adaptive", "regular"} <= set(full.knobs.samplings)
    s = Study(job, tmp_path / "b", StudyOptions(quick=True, progress=False, plan_budget_s=0.05,
                                                skip=("adaptive", "settle", "model")))
    k = s.knobs
    assert set(k.samplings) == set(full.knobs.samplings) - {"adaptive", "regular"}
    assert k.settles == [k.base.settle] and k.models == [("measured", 0, 0)]
    assert k.brackets.keys() == full.knobs.brackets.keys() and k.resolutions == full.knobs.resolutions
    knobs_swept = {knob for knob, _ in one_knob_configs(k)}
    assert "settle" not in knobs_swept and "model" not in knobs_swept and "bracket" in knobs_swept
    for c in joint_configs(k, 8, 0):
        assert c.settle == k.base.settle and c.method == "measured" and c.sampling in k.samplings
    assert {c.settle for _, c in s.configs} == {k.base.settle}
    frame = {name: status for name, _, status in knob_frame(s)}
    assert frame["settle time"] == frame["model"] == "held at the job's setting (--skip)"
    assert "without the adaptive scan" in frame["angular sampling"]
    with pytest.raises(SystemExit) as exc:
        main(["tradeoff", str(tmp_path / "job" / "job.toml"), "--out", str(tmp_path / "c"), "--skip", "adaptiv"])
    assert exc.value.code == 2 and "unknown knob adaptiv" in capsys.readouterr().err


@pytest.mark.slow
def test_the_cost_estimate_counts_the_work_the_run_measures_and_not_the_cached(study):
    """Before measuring, the study counted exactly the frames and rectified images its tasks then
    measured (besides the folder it sampled); asked again on the filled cache it counts none, and
    the adaptive scans' recorded passes are found measured."""
    s, summary = study
    est, measured, sampled = summary["estimate"], summary["tasks_s"]["measure"], summary["costs_s"]["sampled"]
    assert est["frames"] == measured["frames"] > 0 and sampled["frames"] > 0
    assert est["rectified"] == measured["rectified"] and est["renders"] == measured["renders"]
    assert est["total_s"] > est["wall_s"] > 0 and est["phases_s"]["measure"] > 0
    again = s.estimate(costs=summary["costs_s"])
    assert again["frames"] == again["rectified"] == again["renders"] == again["truth_images"] == 0
    assert again["adaptive_images"] > 0 and again["adaptive_measured"] == 0    # the recorded passes are cached
    assert again["phases_s"]["measure"] == 0
    # the settle check's scans on the emulated devices are cached: only the truth of its pairs is left
    steps = sum(c["steps"] for c in summary["settle_check"])
    assert again["phases_s"]["settle check"] == pytest.approx(steps * summary["costs_s"]["truth_s"])
    assert again["wall_s"] < est["wall_s"]


def test_tasks_are_dealt_to_the_first_free_worker():
    from btfrig.study.cost import dealt_wall

    assert dealt_wall([3.0, 1.0, 1.0, 1.0], 2)[0] == 3.0
    assert dealt_wall([1.0, 1.0, 1.0, 3.0], 2)[0] == 4.0
    assert dealt_wall([2.0, 2.0], 1, [1.0])[0] == 5.0


@pytest.mark.slow
def test_configurations_with_the_same_night_share_one_plan(study):
    """A configuration that differs in its rectified resolution alone is the job's night: one
    plan in the cache, the same planned hours."""
    s, summary = study
    base = s.knobs.base
    res = next(c for k, c in s.configs if k == "resolution")
    assert s.planner.path(s.knobs.schedule_of(res), res.settle) == s.planner.path(s.knobs.schedule_of(base), base.settle)
    rows = {r["key"]: r for r in summary["rows"]}
    assert rows[res.key()]["night_h"] == rows[base.key()]["night_h"]


def test_view_rows_interpolate_as_the_dense_cube():
    """The evaluation holds only the measured views (``ViewRows``); interpolating from it equals
    interpolating from the dense (views x lights) cube, and a view it does not hold is an error."""
    from btfrig.models.interp import ViewRows, interpolate_sparse

    rng = np.random.default_rng(5)
    vd = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 120.0], [30.0, 240.0], [60.0, 60.0], [60.0, 180.0]])
    ld = np.array([[15.0, 0.0], [15.0, 180.0], [45.0, 90.0], [45.0, 270.0], [70.0, 0.0]])
    held = [0, 1, 2, 3]
    mask = np.zeros((len(vd), len(ld)), bool)
    mask[held] = rng.random((len(held), len(ld))) < 0.8
    mask[held, 0] = True
    dense = np.full((len(vd), len(ld), 4, 4, 3), np.nan, np.float32)
    dense[mask] = rng.random((int(mask.sum()), 4, 4, 3)).astype(np.float32)
    rows = ViewRows(len(vd), dense[held].copy(), held)
    assert rows.shape == dense.shape
    present = np.zeros(len(vd), bool)
    present[held] = True
    q_v = np.array([[10.0, 30.0], [25.0, 100.0], [20.0, 300.0]])
    q_l = np.array([[20.0, 45.0], [40.0, 200.0], [60.0, 10.0]])
    a = interpolate_sparse(dense, mask, vd, ld, q_v, q_l, views_present=present)
    b = interpolate_sparse(rows, mask, vd, ld, q_v, q_l, views_present=present)
    assert np.all(np.isfinite(a)) and np.array_equal(a, b)
    with pytest.raises(IndexError, match=r"\[4\]"):
        rows[np.array([4]), np.array([0])]
