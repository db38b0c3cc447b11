"""The study's evaluation task (btfrig.study.evaluate.evaluate) on images put in its cache by hand:
the measured row is the nine-weight interpolation scored against the truth, the basis-interp row
evaluates its model at the pairs with the weights of the configuration's whole view table; the
accuracy at the measured directions is scored apart from the hemisphere's, and the fronts and
the recommendation take either."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))

from test_basis_interp import LIGHTS, VIEWS, _glossy  # noqa: E402


def _task(tmp_path, method, gain=1.0):
    from btfrig.study.measure import ImageCache, dir_key

    btf = _glossy(VIEWS, LIGHTS, h=4, w=4, seed=8)
    cache = ImageCache(tmp_path / "cache")
    n = len(LIGHTS)
    for v in range(len(VIEWS)):
        arrays = {"images": gain * btf[v], "valid": np.ones((n, 4, 4), bool),
                  **{k: np.zeros(n) for k in ("reg_px", "dir_err_deg", "blurred", "exposure_sum_s", "capture_s",
                                              "rectify_s")}, "frames": np.ones(n)}
        cache.store(cache.folder("s", "c", "r", VIEWS[v]), [(dir_key(l), "settled") for l in LIGHTS], arrays)
    ev = np.array([[20.0, 40.0], [45.0, 200.0]])
    el = np.array([[[25.0, 220.0], [40.0, 10.0], [10.0, 100.0]], [[35.0, 30.0], [50.0, 190.0], [20.0, 300.0]]])
    truth = []
    for e in range(len(ev)):
        p = tmp_path / f"truth-{e}.npy"
        np.save(p, np.stack([_glossy(ev[e:e + 1], el[e, j:j + 1], h=4, w=4, seed=8)[0, 0] for j in range(3)]))
        truth.append(str(p))
    return {"view_dirs": VIEWS.tolist(), "light_dirs": LIGHTS.tolist(),
            "pairs": [[v, l, "settled"] for v in range(len(VIEWS)) for l in range(n)],
            "views_present": list(range(len(VIEWS))), "cache": str(tmp_path / "cache"), "scene_key": "s",
            "cap_key": "c", "rect_key": "r", "method": method, "k": 0, "clusters": 0,
            "eval_views": ev.tolist(), "eval_lights": el.tolist(), "truth": truth, "white": 1.0}, gain * btf, ev, el


@pytest.mark.parametrize("method", ["measured", "basis-interp"])
def test_the_evaluation_scores_the_reconstruction_against_the_truth(tmp_path, method):
    from btfrig.models import metrics, registry
    from btfrig.models.interp import interpolate_sparse
    from btfrig.study.evaluate import evaluate

    task, btf, ev, el = _task(tmp_path, method)
    out = evaluate(task)
    qv, ql = np.repeat(ev, 3, axis=0), el.reshape(-1, 2)
    if method == "measured":
        pred = interpolate_sparse(btf, np.ones(btf.shape[:2], bool), VIEWS, LIGHTS, qv, ql)
    else:
        pred = registry.fit_method("basis-interp", btf, VIEWS, LIGHTS).evaluate_pairs(qv, ql)
    truth = np.concatenate([np.load(p) for p in task["truth"]])
    per = [metrics.mae_lab(truth[i], pred[i], 1.0) for i in range(len(qv))]
    np.testing.assert_allclose(out["mae_per_pair"], per, rtol=1e-5)
    assert out["mae"] == pytest.approx(np.mean(per), rel=1e-5)
    if method == "basis-interp":
        nine = interpolate_sparse(btf, np.ones(btf.shape[:2], bool), VIEWS, LIGHTS, qv, ql)
        assert out["mae"] < 0.1 * np.mean([metrics.mae_lab(truth[i], nine[i], 1.0) for i in range(len(qv))])


def test_the_accuracy_at_the_measured_directions_is_scored_apart(tmp_path):
    """Measured images 5 % too bright: at the measured directions the error is that gain's, exactly
    (the interpolation at a measured pair is the measured image), for the measured row and for
    basis-interp (which reproduces its images); PCA RF k = 1 (the cube has rank 2 per view) adds its fit error there."""
    from btfrig.models import metrics
    from btfrig.study.evaluate import evaluate, measured_design

    truth_btf = _glossy(VIEWS, LIGHTS, h=4, w=4, seed=8)
    design = measured_design(VIEWS, LIGHTS, [[v, l] for v in range(9) for l in range(9)], 2, 4)
    assert [len(ls) for _, ls in design] == [4, 4] and len({v for v, _ in design}) == 2
    assert design[0][0] == 0                                  # spread from the pole
    measured_eval = []
    for v, ls in design:
        path = tmp_path / f"m-{v}.npy"
        np.save(path, truth_btf[v, ls])
        measured_eval.append([v, ls, str(path)])
    expect = np.mean([metrics.mae_lab(truth_btf[v, l], 1.05 * truth_btf[v, l], 1.0) for v, ls in design for l in ls])
    out = {}
    for method in ("measured", "basis-interp", "pca-rf"):
        task, _, _, _ = _task(tmp_path / method, method, gain=1.05)
        task["measured_eval"], task["k"] = measured_eval, (1 if method == "pca-rf" else 0)
        out[method] = evaluate(task)
        assert len(out[method]["mae_measured_per_pair"]) == 8
    assert out["measured"]["mae_measured"] == pytest.approx(expect, rel=1e-5)
    assert out["basis-interp"]["mae_measured"] == pytest.approx(expect, rel=1e-3)
    assert out["pca-rf"]["mae_measured"] > 1.01 * expect
    # the hemisphere's error is another figure: the reconstruction between the directions adds to it
    assert out["measured"]["mae"] > 2 * out["measured"]["mae_measured"]
    # without measured_eval there is no such figure (an older task)
    task, _, _, _ = _task(tmp_path / "old", "measured")
    assert evaluate(task)["mae_measured"] is None


def test_fronts_and_recommendations_on_either_accuracy():
    from btfrig.study.results import pareto_front, recommend

    rows = [{"key": "a", "hours": 1.0, "mae": 9.0, "mae_measured": 1.0},
            {"key": "b", "hours": 2.0, "mae": 5.0, "mae_measured": 1.5},
            {"key": "c", "hours": 3.0, "mae": 4.0, "mae_measured": 0.5},
            {"key": "d", "hours": 0.5, "mae": 12.0, "mae_measured": None}]
    assert [r["key"] for r in pareto_front(rows)] == ["d", "a", "b", "c"]
    assert [r["key"] for r in pareto_front(rows, "measured")] == ["a", "c"]
    assert recommend(rows, None, 5.0)[0]["key"] == "b"
    rec, why = recommend(rows, None, 1.2, at="measured")
    assert rec["key"] == "a" and "at the measured directions" in why
    assert recommend(rows, 2.5, None, at="measured")[0]["key"] == "a"
    none, why = recommend(rows, None, 0.1, at="measured")
    assert none is None and "at the measured directions 0.50 (> 0.1)" in why
    with pytest.raises(ValueError, match="unknown accuracy"):
        pareto_front(rows, "texel")


def test_the_views_measured_are_those_the_evaluation_reads_among_the_reached_ones(tmp_path):
    """A rig that reaches only some of the schedule's views: the evaluation interpolates between the
    reached views alone, so every reached view with a weight at an evaluation view is measured
    (it was chosen from the whole view table: a reached view of another triangle was left out,
    and the evaluation stopped with 'view ... has no measured image')."""
    from itertools import combinations

    from conftest import ROOT, SMALL_SCENE, rings, schedule_doc, toml_text

    from btfrig.job import job_from_files
    from btfrig.models.interp import barycentric_table
    from btfrig.study.measuring import Measurement
    from btfrig.study.study import StudyGrid, StudyOptions

    (tmp_path / "scene.toml").write_text(toml_text(SMALL_SCENE))
    (tmp_path / "schedule.toml").write_text(toml_text(schedule_doc(
        "views", rings([0.0, 30.0, 60.0], [1, 4, 6]), rings([15.0, 45.0], [1, 2]))))
    job = job_from_files(ROOT / "configs" / "sim-rig.toml", tmp_path / "schedule.toml", tmp_path / "scene.toml")
    opts = StudyOptions(quick=True, progress=False, skip=("sampling", "bracket", "settle", "resolution", "refine",
                                                           "calib", "model", "adaptive"), joint=0, eval_views=2)
    grid = StudyGrid.build(job, opts)
    n_views = len(job.schedule.tables()[0])
    checked = 0
    for gone in combinations(range(n_views), 2):
        m = Measurement(grid, tmp_path / "cache")
        reached = [v for v in range(n_views) if v not in gone]
        m.planner.plan = lambda sch, settle, _r=reached: {
            "estimated_s": 1.0, "breakdown": {}, "steps": [[v, l, 0.1] for v in _r for l in range(3)],
            "unreachable": 3 * len(gone), "bracket": [0.02, 0.08], "planning_s": 0.0}
        p = m.prepare(*grid.configs[0])
        assert p.views_present == reached
        measured = {v for v, _, _, _ in p.pairs}
        idx, w = barycentric_table(p.vd[reached], grid.eval_views)
        read = {reached[int(i)] for i in idx[w > 0]}
        assert read <= measured, (gone, read - measured)
        checked += 1
    assert checked == n_views * (n_views - 1) // 2


def _with_pair_truth(task, tmp_path, btf):
    """The decomposition's inputs: the true image of every measured pair, one file each."""
    paths = []
    for v, l, _ in task["pairs"]:
        p = tmp_path / "pairs" / f"{v}-{l}.npy"
        p.parent.mkdir(parents=True, exist_ok=True)
        np.save(p, btf[v, l])
        paths.append(str(p))
    return {**task, "pair_truth": paths, "decomp_cache": str(tmp_path / "decomposition")}


def test_the_error_splits_into_sampling_reconstruction_and_measurement(tmp_path):
    """The three parts add up to the row's MAE at every pair; measured images that are the truth
    leave no measurement error (exactly), images 40 % too dark leave some; sampling is basis-interp from
    the true images (computed here independently), reconstruction the row's model's excess over
    it (0 for basis-interp itself, the nine weights' excess for the measured row); the true-image
    errors are cached by what they depend on and shared by rows that differ in measurement only."""
    from btfrig.models import metrics, registry
    from btfrig.models.interp import interpolate_sparse
    from btfrig.study.evaluate import evaluate

    truth_btf = _glossy(VIEWS, LIGHTS, h=4, w=4, seed=8)
    out, first = {}, None
    for method, gain in (("measured", 1.0), ("measured", 0.6), ("basis-interp", 0.6), ("pca-rf", 0.6)):
        task, _, ev, el = _task(tmp_path / f"{method}-{gain}", method, gain=gain)
        task = _with_pair_truth(task, tmp_path / "shared", truth_btf)
        task["k"] = 1 if method == "pca-rf" else 0
        first = first if out else task["truth"]               # the study's rows share the truth's files
        task["truth"] = first
        r = out[method, gain] = evaluate(task)
        parts = [np.asarray(r[f"err_{n}"]) for n in ("sampling", "reconstruction", "measurement")]
        assert sum(parts) == pytest.approx(r["mae"], rel=1e-9, abs=1e-9)
        assert r["err_measurement"] == pytest.approx(r["mae"] - r["mae_true"], abs=1e-12)
        assert all(r[f"err_{n}_se"] >= 0 for n in ("sampling", "reconstruction", "measurement"))
    qv, ql = np.repeat(ev, 3, axis=0), el.reshape(-1, 2)
    truth = np.concatenate([np.load(p) for p in task["truth"]])
    full = np.ones(truth_btf.shape[:2], bool)

    def mae_of(pred):
        return np.mean([metrics.mae_lab(truth[i], pred[i], 1.0) for i in range(len(qv))])

    best = mae_of(registry.fit_method("basis-interp", truth_btf, VIEWS, LIGHTS).evaluate_pairs(qv, ql))
    nine = mae_of(interpolate_sparse(truth_btf, full, VIEWS, LIGHTS, qv, ql))
    exact = out["measured", 1.0]
    assert exact["err_measurement"] == 0.0 and exact["err_measurement_se"] == 0.0
    assert exact["err_sampling"] == pytest.approx(best, rel=1e-5)
    assert exact["err_reconstruction"] == pytest.approx(nine - best, rel=1e-5) and nine - best > 1.0
    gained = out["measured", 0.6]
    assert gained["err_measurement"] > 0.1
    assert gained["mae_true_per_pair"] == exact["mae_true_per_pair"]          # the same pairs and model
    assert out["basis-interp", 0.6]["err_reconstruction"] == 0.0
    assert out["basis-interp", 0.6]["err_sampling"] == pytest.approx(best, rel=1e-5)
    assert out["pca-rf", 0.6]["err_reconstruction"] > 0.1
    # one cached figure per (pairs, reconstruction): the measured rows share theirs, every row the best one
    assert len(list((tmp_path / "shared" / "decomposition").glob("*.json"))) == 3
    # without the true images at the measured pairs there is no decomposition (an older task)
    task, _, _, _ = _task(tmp_path / "old", "measured")
    assert "err_sampling" not in evaluate(task)


def test_basis_interp_of_a_sampling_that_is_not_a_product_is_fitted_to_its_images_alone(tmp_path):
    """Lights missing at some views (the [specular] densification's or an adaptive scan's shape):
    the row's basis-interp is the sparse fit (lobes chosen on the lights every view has, the
    residual interpolated over the measured images), not a dense fit to holes filled by the nine
    weights first, which took those interpolated images as measurements."""
    from btfrig.models import basis_interp, metrics
    from btfrig.models.interp import sparse_weights
    from btfrig.study.evaluate import evaluate

    task, btf, ev, el = _task(tmp_path, "basis-interp")
    drop = {(1, 4), (2, 6), (3, 7), (5, 5), (6, 8), (8, 3)}
    task["pairs"] = [p for p in task["pairs"] if (p[0], p[1]) not in drop]
    out = evaluate(task)
    mask = np.ones(btf.shape[:2], bool)
    for v, l in drop:
        mask[v, l] = False
    common = np.flatnonzero(mask.all(axis=0))
    m0 = basis_interp.fit(btf[:, common], VIEWS, LIGHTS[common])
    m = basis_interp.fit_sparse(btf, mask, VIEWS, LIGHTS, m0.exponents, parallax=m0.parallax)
    qv, ql = np.repeat(ev, 3, axis=0), el.reshape(-1, 2)
    pred = m.evaluate_pairs(qv, ql, sparse_weights(mask, VIEWS, LIGHTS, qv, ql))
    truth = np.concatenate([np.load(p) for p in task["truth"]])
    np.testing.assert_allclose(out["mae_per_pair"], [metrics.mae_lab(truth[i], pred[i], 1.0) for i in range(len(qv))],
                               rtol=1e-5)


def test_the_decomposition_renders_the_truth_of_every_measured_pair_once(tmp_path):
    """The truth tasks of the decomposition: every measured pair's image, one file each, a view's
    missing lights in one task, none when a file is already there or with decompose off (and the
    evaluation task then has no pair_truth)."""
    from dataclasses import replace

    from conftest import ROOT, SMALL_SCENE, rings, schedule_doc, toml_text

    from btfrig.job import job_from_files
    from btfrig.study.evaluate import eval_task
    from btfrig.study.measuring import Measurement
    from btfrig.study.study import StudyGrid, StudyOptions

    (tmp_path / "scene.toml").write_text(toml_text(SMALL_SCENE))
    (tmp_path / "schedule.toml").write_text(toml_text(schedule_doc(
        "views", rings([0.0, 30.0], [1, 4]), rings([15.0, 45.0], [1, 2]))))
    job = job_from_files(ROOT / "configs" / "sim-rig.toml", tmp_path / "schedule.toml", tmp_path / "scene.toml")
    opts = StudyOptions(quick=True, progress=False, skip=("sampling", "bracket", "settle", "resolution", "refine",
                                                           "calib", "model", "adaptive"), joint=0, eval_views=2)
    grid = StudyGrid.build(job, opts)
    m = Measurement(grid, tmp_path / "cache")
    m.planner.plan = lambda sch, settle: {"estimated_s": 1.0, "breakdown": {}, "steps": [[v, l, 0.1] for v in range(5)
                                                                                        for l in range(3)],
                                          "unreachable": 0, "bracket": [0.02], "planning_s": 0.0}
    p = m.prepare(*grid.configs[0])
    tasks = m.pair_truth_tasks([p, p])
    assert sorted(len(t["lights"]) for t in tasks) == [3] * len({v for v, _, _, _ in p.pairs})
    paths = [x for t in tasks for x in t["paths"]]
    assert sorted(paths) == sorted(m.pair_truth(p)) and len(set(paths)) == len(p.pairs)
    assert all(t["resolution_px"] == grid.res_ref for t in tasks)
    Path(paths[0]).parent.mkdir(parents=True)
    np.save(paths[0], np.zeros((2, 2, 3), np.float32))
    assert sum(len(t["paths"]) for t in m.pair_truth_tasks([p])) == len(p.pairs) - 1
    assert eval_task(m, p)["pair_truth"] == m.pair_truth(p)
    off = Measurement(replace(grid, opts=replace(grid.opts, decompose=False)), tmp_path / "cache")
    assert off.pair_truth_tasks([p]) == [] and "pair_truth" not in eval_task(off, p)
