"""The accuracy axis of a trade-off study: end-to-end error against the true BTF.

The BTF a configuration gives a user is its measured images (or a model fitted to them)
interpolated to any (view, light) pair ([FH09] sec. 7.4, :func:`btfrig.models.interp.interpolate_sparse`;
PTM RF evaluates its polynomial at the light itself; the angular basis of
:mod:`btfrig.models.basis_interp` its basis at the pair and the nine-weight interpolation of its
residual). Its error is measured over the domain the job
covers: ``n_views`` evaluation views spread over the job's view elevations (a Fibonacci lattice
turned by a seeded azimuth) with ``n_lights`` lights each drawn uniformly in solid angle over the
job's light elevations (seeded), rendered exactly by the simulator
(:func:`btfrig.sim.truth.truth_btf`) at the study's reference resolution (its finest). The error
is the mean Delta E*_ab in CIE Lab ([FH09] Table 5) over those pairs and their texels, with the
perfect diffuse white lit from the zenith as the Lab white, so every configuration is judged on
the same pairs against one scale. A coarser rectification is interpolated to the reference texel
grid first: detail it cannot hold counts as error.

A second accuracy is scored *at the measured directions* (:func:`measured_design`: as many pairs,
spread over the configuration's measured views and lights, the truth rendered there): what the
rig and the processing got right, apart from what the reconstruction between the directions adds.
The same reconstruction is asked at those directions, so for the measured BTF it is the measured
image itself and for a model its fit there.

Only the images the evaluation reads are measured: the views with a non-zero interpolation weight
at an evaluation view (the view weights are those of the configuration's whole view table), with
every light of the configuration at those views. For a method fitted per view (PCA RF, PTM RF)
that is exactly the full scan's model at those views; PCA BTF and LPCA BTF are fitted to those
views only (the report says so).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from btfrig.core.checked import read_npy
from btfrig.core.directions import dirs_to_vectors
from btfrig.core.io import read_regular_file
from btfrig.study.measure import MAX_STUDY_ARRAY_BYTES


def fibonacci_cap(n: int, max_theta_deg: float, phi0_deg: float) -> np.ndarray:
    """``n`` (theta, phi) directions of equal solid angle on the cap theta <= max_theta."""
    zmin = np.cos(np.radians(max_theta_deg))
    k = np.arange(n) + 0.5
    z = 1.0 - k / n * (1.0 - zmin)
    phi = (np.degrees(k * np.pi * (3.0 - np.sqrt(5.0))) + phi0_deg) % 360.0
    return np.column_stack([np.degrees(np.arccos(z)), phi])


def eval_design(max_view_theta: float, max_light_theta: float, n_views: int, n_lights: int,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(views (E, 2), lights (E, L, 2)): the evaluation pairs (see the module docstring)."""
    rng = np.random.default_rng(seed)
    views = fibonacci_cap(n_views, max_view_theta, float(rng.uniform(0, 360)))
    zmin = np.cos(np.radians(max_light_theta))
    z = rng.uniform(zmin, 1.0, (n_views, n_lights))
    phi = rng.uniform(0.0, 360.0, (n_views, n_lights))
    lights = np.stack([np.degrees(np.arccos(z)), phi], axis=-1)
    return views, lights


def needed_views(view_dirs: np.ndarray, eval_views: np.ndarray) -> np.ndarray:
    """Indices of the views of a table with a non-zero interpolation weight at an evaluation view."""
    from btfrig.models.interp import barycentric_table

    idx, w = barycentric_table(view_dirs, eval_views)
    return np.unique(idx[w > 0])


def measured_design(view_dirs, light_dirs, pairs, n_views: int, n_lights: int) -> list[tuple[int, list[int]]]:
    """The measured pairs a configuration's accuracy *at the measured directions* is scored at:
    up to ``n_views`` of its measured views and, at each, up to ``n_lights`` of the lights measured
    there, both spread over their tables (:func:`btfrig.core.directions.spread_subset`), so the
    count matches the hemisphere's evaluation and configurations measuring the same pairs share
    them (and their truth). ``pairs``: [view, light, ...] rows. Returns [(view, [lights])]."""
    from btfrig.core.directions import spread_subset

    vd = np.asarray(view_dirs, float)
    ld = np.asarray(light_dirs, float)
    by_view: dict[int, set] = {}
    for row in pairs:
        by_view.setdefault(int(row[0]), set()).add(int(row[1]))
    views = sorted(by_view)
    if not views:
        return []
    out = []
    for i in sorted(int(j) for j in spread_subset(vd[views], n_views)):
        ls = sorted(by_view[views[i]])
        out.append((views[i], [ls[j] for j in sorted(int(x) for x in spread_subset(ld[ls], n_lights))]))
    return out


def perfect_white(scene) -> float:
    """The HDR value of a perfect diffuse white lit from the zenith by one of the scene's lights
    (the simulator's unit: full-scale fraction per second)."""
    from btfrig.sim.truth import hdr_unit_scale

    return float(scene.lights.intensity * hdr_unit_scale(scene))


def _resize(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    if img.shape[:2] == shape:
        return img
    return cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _view_weights(view_dirs, present, eval_views):
    from btfrig.models.interp import barycentric_table

    have = np.flatnonzero(present)
    idx, w = barycentric_table(view_dirs[have], eval_views)
    return have[idx], w


def _basis_interp_sparse(btf, mask, vd, ld):
    """``basis-interp`` on a cube that is not a view x light product: the lobes and the parallax
    chosen by :func:`btfrig.models.basis_interp.fit`'s cross-validation on the lights measured at
    every view (when at least three are; else none: the nine-weight interpolation), then
    :func:`~btfrig.models.basis_interp.fit_sparse` on every measured image."""
    from btfrig.models import basis_interp

    common = np.flatnonzero(mask.all(axis=0))
    exponents, parallax = (), 0.0
    if len(common) >= 3:
        m0 = basis_interp.fit(btf[:, common], vd, ld[common])
        exponents, parallax = m0.exponents, m0.shift
    return basis_interp.fit_sparse(btf, mask, vd, ld, exponents, parallax=parallax)


def _predictor(method: str, cube, mask, vd, ld, present, task: dict):
    """(predict(q_v, q_l) -> images, fit seconds, views fitted): configuration ``method``'s
    reconstruction from the images ``cube`` holds where ``mask`` is set (for a model: fitted to
    the measured views, an image missing there interpolated first)."""
    from btfrig.models.interp import ViewRows, interpolate_sparse

    nv = len(vd)
    fit_s = 0.0
    fitted_views = 0
    if method == "measured":
        def predict(q_v, q_l):
            return interpolate_sparse(cube, mask, vd, ld, q_v, q_l, views_present=present)
    else:
        from btfrig.models.registry import fit_method

        views = np.flatnonzero(mask.any(axis=1))
        sub = cube.data[cube.slot[views]]           # a copy (fancy indexing)
        for i, v in enumerate(views):           # an image that could not be registered: interpolated
            holes = ~mask[v]
            if holes.any():
                sub[i, holes] = interpolate_sparse(cube, mask, vd, ld, np.repeat(vd[v:v + 1], holes.sum(), 0),
                                                   ld[holes], views_present=present)
        t1 = time.perf_counter()
        full = np.zeros_like(mask)
        full[views] = True
        if method == "basis-interp" and not mask[views].all():
            # not a view x light product (the [specular] densification, an adaptive scan): the basis
            # fitted to the measured images alone, its residual interpolated over them
            model = _basis_interp_sparse(cube.data[cube.slot[views]], mask[views], vd[views], ld)
            full = mask.copy()
        else:
            model = fit_method(method, sub, vd[views], ld, k=task.get("k") or None,
                               clusters=task.get("clusters") or None, seed=0)
        fit_s = time.perf_counter() - t1
        fitted_views = len(views)
        if getattr(model, "evaluates_pairs", False):
            # the model evaluates the query pair itself; its residual is interpolated with the
            # weights of the configuration's whole view table (as the measured rows are), mapped
            # to the fitted views
            from btfrig.models.interp import sparse_weights

            local = np.full(nv, -1, np.int64)
            local[views] = np.arange(len(views))

            def predict(q_v, q_l):
                gv, gl, gw = sparse_weights(full, vd, ld, q_v, q_l, views_present=present)
                return model.evaluate_pairs(q_v, q_l, (local[gv], gl, gw))
        elif model.direct_light:
            local_of = {int(v): i for i, v in enumerate(views)}

            def predict(q_v, q_l):
                vi, w = _view_weights(vd, present, q_v)
                lvec = dirs_to_vectors(q_l)
                out = np.zeros((len(q_v),) + sub.shape[2:], np.float32)
                for r in range(len(q_v)):
                    for j in range(3):
                        if w[r, j] > 0:
                            out[r] += np.float32(w[r, j]) * model.evaluate_light_vector(local_of[int(vi[r, j])], lvec[r])
                return out
        else:
            rec = ViewRows(nv, np.asarray(model.reconstruct(), np.float32), views)

            def predict(q_v, q_l):
                return interpolate_sparse(rec, full, vd, ld, q_v, q_l, views_present=present)
    return predict, fit_s, fitted_views


#: The reconstruction the error decomposition counts as the best available: the angular basis
#: with its interpolated residual (:mod:`btfrig.models.basis_interp`, docs/models.md).
BEST_RECONSTRUCTION = "basis-interp"

#: Part of the decomposition cache's key: a change to the reconstructions it runs is a new version
#: (2: basis-interp of a sampling that is not a view x light product fitted to its images alone;
#: 3: one file per reconstruction, the best one shared by the models of the same pairs;
#: 4: basis-interp's height field).
DECOMPOSITION_VERSION = 4

#: The parts of a configuration's error over the hemisphere (:func:`evaluate`'s ``err_*``).
ERROR_PARTS = ("sampling", "reconstruction", "measurement")


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def _decompose(task: dict, mask, vd, ld, present, per_pair, score, q_v, q_l) -> dict:
    """The error over the hemisphere split into what the samples allow, what the configuration's
    reconstruction adds and what its measurement adds, pair by pair at the evaluation pairs:

    * ``true``: the configuration's reconstruction (its model, fitted the same way) from the
      simulator's *true* images at the directions it measured (``task["pair_truth"]``: one image
      per measured pair, at the study's reference resolution), scored like the row;
    * ``best``: :data:`BEST_RECONSTRUCTION` from those true images, scored the same way;
    * sampling = ``best``; reconstruction = ``true`` - ``best``; measurement = the row's error -
      ``true`` (bracket, settle, resolution, registration, calibration: everything between the
      truth at a measured direction and the image the row holds there).

    The three add up to the row's error at every pair. Reconstruction is negative where the
    configuration's reconstruction beats the best available one on these samples. Only the pairs
    the row holds are used (an image that could not be registered is a hole in both). The two
    true-image errors depend only on the measured pairs and the model, so they are cached under
    ``task["decomp_cache"]``, one file per reconstruction: rows that differ by a measurement knob
    share them, and every model of the same pairs shares the best one."""
    from btfrig.core.io import read_json_object, write_json_atomic
    from btfrig.core.limits import MAX_DOCUMENT_BYTES
    from btfrig.models.interp import ViewRows
    from btfrig.study.measure import digest

    pairs, paths = task["pairs"], task["pair_truth"]
    if len(pairs) != len(paths):
        raise ValueError(f"{len(pairs)} measured pairs but {len(paths)} true images for the error decomposition")
    el = np.asarray(task["eval_lights"], float)
    E, L = el.shape[:2]
    nv, nl = len(vd), len(ld)
    held = [(int(v), int(l), path) for (v, l, _), path in zip(pairs, paths) if mask[int(v), int(l)]]
    method, k, clusters = task["method"], task.get("k") or 0, task.get("clusters") or 0
    common = [np.round(vd, 9).tolist(), np.round(ld, 9).tolist(), np.flatnonzero(present).tolist(), sorted(held),
              task["eval_views"], task["eval_lights"], task["truth"], DECOMPOSITION_VERSION]
    root = Path(task["decomp_cache"]) if task.get("decomp_cache") else None
    cube = None
    t0 = time.perf_counter()

    def true_error(name, kk, cc) -> list:
        """The error at the evaluation pairs of reconstruction ``name`` from the true images,
        cached by what it depends on (the best one is shared by every model of the same pairs)."""
        nonlocal cube
        path = root / f"{digest([name, kk, cc, *common])}.json" if root is not None else None
        if path is not None and path.exists():
            try:
                got = read_json_object(path, MAX_DOCUMENT_BYTES).get("per_pair")
                if isinstance(got, list) and len(got) == E * L:
                    return got
            except (OSError, ValueError):
                pass
        if cube is None:
            views = sorted({x[0] for x in held})
            for v, l, p in held:
                img = read_npy(read_regular_file(Path(p), MAX_STUDY_ARRAY_BYTES), p)
                if cube is None:
                    cube = ViewRows(nv, np.full((len(views), nl) + img.shape, np.nan, np.float32), views)
                cube.data[cube.slot[v], l] = img
            if cube is None:
                raise RuntimeError("no true image at this configuration's measured directions")
        predict, _, _ = _predictor(name, cube, mask, vd, ld, present, {"k": kk, "clusters": cc})
        pred = predict(q_v, q_l)
        out = [x for e in range(E) for x in score(pred, task["truth"][e], range(e * L, (e + 1) * L))]
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, {"method": name, "k": kk, "clusters": cc, "per_pair": out})
        return out

    same = true_error(method, k, clusters)
    doc = {"true": same, "best": same if method == BEST_RECONSTRUCTION else true_error(BEST_RECONSTRUCTION, 0, 0)}
    doc["seconds"] = time.perf_counter() - t0
    same = np.asarray(doc["true"], float)
    best = np.asarray(doc["best"], float)
    if not (np.all(np.isfinite(same)) and np.all(np.isfinite(best))):
        raise FloatingPointError("the error of a reconstruction from the true images is not finite")
    parts = {"sampling": best, "reconstruction": same - best, "measurement": per_pair - same}
    out = {"mae_true": float(same.mean()), "mae_true_se": _se(same), "mae_true_per_pair": same.tolist(),
           "mae_best": float(best.mean()), "mae_best_per_pair": best.tolist(), "decomp_s": float(doc.get("seconds", 0.0))}
    for name in ERROR_PARTS:
        out[f"err_{name}"] = float(parts[name].mean())
        out[f"err_{name}_se"] = _se(parts[name])
    return out


def evaluate(task: dict) -> dict:
    """Error of one configuration (a worker task; see the module docstring).

    ``task``: ``view_dirs``, ``light_dirs`` (the configuration's tables), ``pairs`` [[v, l, since
    key], ...] measured, ``cache``, ``scene_key``, ``cap_key``, ``rect_key``, ``method``, ``k``,
    ``clusters``, ``eval_views`` (E, 2), ``eval_lights`` (E, L, 2), ``truth`` (E paths of .npy),
    ``white``. Returns the error figures (``mae_per_pair``: the error at every evaluation pair, view
    by view, so that two configurations can be compared pair by pair) and the per-image
    measurement statistics."""
    from btfrig.models.interp import interpolate_sparse
    from btfrig.models.interp import ViewRows
    from btfrig.models.metrics import linear_rgb_to_lab
    from btfrig.study.measure import ImageCache, dir_key

    t0 = time.perf_counter()
    vd = np.asarray(task["view_dirs"], float)
    ld = np.asarray(task["light_dirs"], float)
    nv, nl = len(vd), len(ld)
    cache = ImageCache(Path(task["cache"]))
    mask = np.zeros((nv, nl), bool)
    cube = None
    stats = {k: [] for k in ("reg_px", "dir_err_deg", "blurred", "exposure_sum_s", "frames", "capture_s", "rectify_s")}
    by_view: dict[int, list] = {}
    for v, l, sk in task["pairs"]:
        by_view.setdefault(int(v), []).append((int(l), sk))
    missing = 0
    for v, items in by_view.items():
        entries = cache.entries(task["scene_key"], task["cap_key"], task["rect_key"], vd[v])
        for l, sk in items:
            hit = entries.get((dir_key(ld[l]), sk))
            if hit is None:
                missing += 1
                continue
            arr = cache.load(hit[0])
            img = arr["images"][hit[1]]
            if cube is None:
                cube = ViewRows(nv, np.full((len(by_view), nl) + img.shape, np.nan, np.float32), sorted(by_view))
            cube.data[cube.slot[v], l] = img
            mask[v, l] = True
            for k in stats:
                stats[k].append(float(arr[k][hit[1]]))
    if cube is None:
        raise RuntimeError("no measured image of this configuration is in the cache")
    present = np.zeros(nv, bool)
    present[np.asarray(task.get("views_present", range(nv)), int)] = True
    ev = np.asarray(task["eval_views"], float)
    el = np.asarray(task["eval_lights"], float)
    E, L = el.shape[:2]
    q_v = np.repeat(ev, L, axis=0)
    q_l = el.reshape(-1, 2)
    method = task["method"]
    predict, fit_s, fitted_views = _predictor(method, cube, mask, vd, ld, present, task)
    white = float(task["white"])

    def score(pred, truth_path, rows):
        truth = read_npy(read_regular_file(Path(truth_path), MAX_STUDY_ARRAY_BYTES), truth_path)
        shape = truth.shape[1:3]
        out = []
        for j, r in enumerate(rows):
            d = linear_rgb_to_lab(truth[j], white) - linear_rgb_to_lab(_resize(pred[r], shape), white)
            out.append(float(np.sqrt(np.sum(d * d, axis=-1)).mean()))
        return out

    pred = predict(q_v, q_l)
    per_pair = np.asarray([x for e in range(E) for x in score(pred, task["truth"][e], range(e * L, (e + 1) * L))])
    if not np.all(np.isfinite(per_pair)):
        raise FloatingPointError("the error of a configuration is not finite")
    # the accuracy at the measured directions: what the rig and processing got right, the same
    # reconstruction asked at directions it measured (an interpolation there is the measured image)
    at_measured = task.get("measured_eval") or []
    per_measured = np.zeros(0)
    if at_measured:
        m_v = np.concatenate([np.repeat(vd[int(v):int(v) + 1], len(ls), 0) for v, ls, _ in at_measured])
        m_l = np.concatenate([ld[np.asarray(ls, int)] for _, ls, _ in at_measured])
        pm = predict(m_v, m_l)
        starts = np.cumsum([0] + [len(ls) for _, ls, _ in at_measured])
        per_measured = np.asarray([x for i, (_, ls, path) in enumerate(at_measured)
                                   for x in score(pm, path, range(starts[i], starts[i + 1]))])
        if not np.all(np.isfinite(per_measured)):
            raise FloatingPointError("the error of a configuration at its measured directions is not finite")

    predict = None                         # the model's memory, before the truth's is read
    parts = _decompose(task, mask, vd, ld, present, per_pair, score, q_v, q_l) if task.get("pair_truth") else {}

    def mean(k):
        x = np.asarray(stats[k], float)
        x = x[np.isfinite(x)]
        return float(x.mean()) if len(x) else None

    def se(x):
        return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0

    return {"mae": float(per_pair.mean()), "mae_se": se(per_pair),
            "mae_measured": float(per_measured.mean()) if len(per_measured) else None,
            "mae_measured_se": se(per_measured) if len(per_measured) else None,
            "mae_measured_per_pair": per_measured.tolist(),
            "mae_per_eval_view": per_pair.reshape(E, L).mean(axis=1).tolist(), "mae_per_pair": per_pair.tolist(),
            "measured_images": int(mask.sum()), "missing_images": missing, "fitted_views": fitted_views,
            "fit_s": fit_s, "eval_s": time.perf_counter() - t0, **parts,
            **{f"{k}_mean": mean(k) for k in stats}}


def eval_task(m, p) -> dict:
    """The evaluation task of a measured configuration ``p`` (a :class:`~btfrig.study.measuring.Prepared`
    of the study's measuring ``m``): what :func:`evaluate` reads."""
    return {"view_dirs": p.vd.tolist(), "light_dirs": p.ld.tolist(), "pairs": [[v, l, sk] for v, l, _, sk in p.pairs],
            "views_present": p.views_present, "cache": str(m.cache.root), "scene_key": m.grid.scene_key,
            "cap_key": p.cap_key, "rect_key": p.rect_key, "method": p.cfg.method, "k": p.cfg.k,
            "clusters": p.cfg.clusters, "eval_views": m.grid.eval_views.tolist(),
            "eval_lights": m.grid.eval_lights.tolist(),
            "truth": [str(m.truth_path(e)) for e in range(len(m.grid.eval_views))], "white": m.grid.white,
            "measured_eval": m.measured_eval(p),
            **({"pair_truth": m.pair_truth(p), "decomp_cache": str(m.cache_dir / "decomposition")}
               if m.grid.opts.decompose else {})}
