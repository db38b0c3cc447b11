"""Reconstruction between the measured directions: the angular basis with interpolated residual
(``basis-interp``, :mod:`btfrig.models.basis_interp`) against the nine-weight interpolation of
[FH09] sec. 7.4 (the study's ``measured`` row), the reconstruction alone.

The simulator's true images of the demo schedule (9 views x 9 lights, ``configs/schedules/demo-9x9.toml``)
stand in for the measurements (no sensor noise, no registration), so both reconstructions see the
same images; they are scored as the trade-off study scores a row (:mod:`btfrig.study.evaluate`):
mean Delta E*_ab against the truth at ``E x L`` evaluation pairs over the hemisphere (views on a
Fibonacci cap to the schedule's 60 degrees, lights uniform in solid angle to 60 degrees, seeded),
the perfect diffuse white lit from the zenith as white. Both at the same pairs, so their
difference is paired: mean and standard error of the per-pair differences.

With ``--limits`` (default) two more figures bound what any view or light interpolation can do
here, from the truth: ``view only`` blends the exact images of the three neighbouring measured
views at the query light (the error of the view interpolation alone), ``light only`` interpolates
the lights of the exact query view (the error a perfect view interpolation would leave); on a
relief, ``view only`` again with the parallax undone by the simulator's true height field.

At the Bonn 81 x 81 (``--schedule bonn81 --needed-views``) only the views the evaluation views
interpolate from are measured, as the study holds them. ``--one-height``: where ``basis-interp``
fits a height field, the same fit with its one height too, paired against it. Times are CPU
(user + sys of this process).

    uv run python benchmarks/bench_recon.py [--scenes flat,fabric,lacquered-wood,hard] [--res 32]
                                            [--eval 4x24] [--no-limits] [--schedule NAME]
                                            [--needed-views] [--one-height] [--cache DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def paired(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.asarray(a, float) - np.asarray(b, float)
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d)))


def parallax_undone(scene, res: int, vd, qv, vi, vw, at_light) -> np.ndarray:
    """The view interpolation of the exact images with the relief's parallax undone by the
    simulator's true height field: a surface point of height h seen at reference-plane point x
    from view v lies at x + h tan(theta_v) (cos phi_v, sin phi_v) on the ground, so the image of
    neighbour view j is resampled at x + h(x) (t_q - t_j) (t = tan theta (cos phi, sin phi);
    Lanczos, h at x taken for the point's own height) before the blend. What undoing the parallax
    perfectly can give the view interpolation."""
    import cv2

    from btfrig.core.directions import dirs_to_vectors
    from btfrig.formats.btfzarr import texel_grid
    from btfrig.sim.render import AlbedoMaps

    maps = AlbedoMaps(scene)
    o = 4
    g, pitch = texel_grid(tuple(scene.sample.size_mm), res, o)
    h = maps.height.height_at(g).astype(np.float32)
    h = cv2.resize(h, (h.shape[1] // o, h.shape[0] // o), interpolation=cv2.INTER_AREA)

    def tvec(d):
        v = dirs_to_vectors(np.asarray(d, float).reshape(-1, 2))
        return v[:, :2] / v[:, 2:3]

    yy, xx = np.mgrid[0:h.shape[0], 0:h.shape[1]].astype(np.float32)
    tq, tv = tvec(qv), tvec(vd)
    out = np.zeros((len(qv),) + at_light.shape[2:], np.float32)
    for r in range(len(qv)):
        for j in range(3):
            if vw[r, j] <= 0:
                continue
            dt = tq[r] - tv[vi[r, j]]
            mx = xx + h * np.float32(dt[0] / pitch)          # +x along columns
            my = yy - h * np.float32(dt[1] / pitch)          # rows run towards -y
            out[r] += np.float32(vw[r, j]) * cv2.remap(at_light[vi[r, j], r], mx, my, cv2.INTER_LANCZOS4,
                                                       borderMode=cv2.BORDER_REFLECT)
    return out


def run_scene(name: str, res: int, n_views: int, n_lights: int, limits: bool, schedule: str = "demo-9x9",
              needed: bool = False, cache=None, one_height: bool = False) -> dict:
    import tomllib

    from btfrig.acquisition.schedule import Schedule
    from btfrig.core.directions import Direction, direction_table
    from btfrig.core.resources import config_path
    from btfrig.models.interp import barycentric_table, interpolate_sparse
    from btfrig.models.metrics import linear_rgb_to_lab
    from btfrig.models.registry import fit_method
    from btfrig.sim.scene import load_scene
    from btfrig.sim.truth import truth_btf
    from btfrig.study.evaluate import eval_design, needed_views, perfect_white

    scene = load_scene(config_path(f"scenes/{name}.toml"))
    sched = Schedule.model_validate(tomllib.loads(config_path(f"schedules/{schedule}.toml").read_text()))
    views, lights = sched.tables()
    ev, el = eval_design(max(v.theta_deg for v in views), max(l.theta_deg for l in lights), n_views, n_lights)
    if needed:          # the views the evaluation views interpolate from, as the study holds them (ViewRows)
        views = [views[int(i)] for i in needed_views(direction_table(views), ev)]
    vd, ld = direction_table(views), direction_table(lights)
    t0 = time.process_time()
    render = _cached_render(cache, f"{name}-{schedule}-{res}-{n_views}x{n_lights}-{int(needed)}")
    cube = render("cube", lambda: truth_btf(scene, views, lights, res))
    truth = render("truth", lambda: np.concatenate([
        truth_btf(scene, [Direction(*ev[e])], [Direction(*x) for x in el[e]], res)[0] for e in range(n_views)]))
    render_s = time.process_time() - t0
    white = perfect_white(scene)
    qv, ql = np.repeat(ev, n_lights, axis=0), el.reshape(-1, 2)

    def per_pair(pred):
        d = linear_rgb_to_lab(truth, white) - linear_rgb_to_lab(pred, white)
        return np.sqrt(np.sum(d * d, axis=-1)).mean(axis=(-2, -1))

    nine = per_pair(interpolate_sparse(cube, np.ones(cube.shape[:2], bool), vd, ld, qv, ql))
    t1 = time.process_time()
    model = fit_method("basis-interp", cube, vd, ld)
    fit_s = time.process_time() - t1
    new = per_pair(model.evaluate_pairs(qv, ql))
    diff, se = paired(new, nine)
    cv = model.meta["report"]["cross_validation"]
    field = model.meta["report"].get("height", {})
    out = {"scene": name, "resolution_px": res, "images": int(cube.shape[0] * cube.shape[1]),
           "pairs": int(len(qv)), "nine_weight": float(nine.mean()), "basis_interp": float(new.mean()),
           "ratio": float(nine.mean() / max(new.mean(), 1e-12)), "paired_diff": diff, "paired_se": se,
           "exponents": list(model.exponents), "parallax_texels": model.parallax, "cv_decision": cv["decision"], "fit_s": round(fit_s, 2),
           "render_s": round(render_s, 1), "height_field": "height" in model.arrays,
           "height_decision": field.get("decision"), "height_sd_texels": field.get("sd")}
    if one_height and "height" in model.arrays:     # the same fit with one height: what the field adds
        t3 = time.process_time()
        one = fit_method("basis-interp", cube, vd, ld, exponents=model.exponents, height=False)
        out["one_height_fit_s"] = round(time.process_time() - t3, 2)
        e1 = per_pair(one.evaluate_pairs(qv, ql))
        out["one_height"] = float(e1.mean())
        out["field_vs_one_height"], out["field_vs_one_height_se"] = paired(new, e1)
    if limits:
        t2 = time.process_time()
        at_light = render("at_light", lambda: truth_btf(scene, views, [Direction(*x) for x in ql], res))  # (nv, q, ...)
        vi, vw = barycentric_table(vd, qv)
        view_only = np.zeros_like(truth)
        for j in range(3):
            view_only += vw[:, j, None, None, None] * at_light[vi[:, j], np.arange(len(qv))]
        at_view = render("at_view", lambda: np.concatenate([truth_btf(scene, [Direction(*ev[e])], lights, res)
                                                             for e in range(n_views)]))       # (E, nl, ...)
        light_only = np.concatenate([
            interpolate_sparse(at_view[e:e + 1], np.ones((1, len(lights)), bool),
                               ev[e:e + 1], ld, np.repeat(ev[e:e + 1], n_lights, 0), el[e])
            for e in range(n_views)])
        out["view_only"] = float(per_pair(view_only).mean())
        if scene.sample.height.kind != "flat":
            out["view_only_parallax_undone"] = float(per_pair(parallax_undone(scene, res, vd, qv, vi, vw,
                                                                              at_light)).mean())
        out["light_only"] = float(per_pair(light_only).mean())
        out["limit_ratio_perfect_view"] = float(nine.mean() / max(out["light_only"], 1e-12))
        out["limits_s"] = round(time.process_time() - t2, 1)
    return out


def _cached_render(cache, key: str):
    """``render(name, make)``: the array ``make()`` renders, kept as DIR/key-name.npy when a
    cache folder is given (the truth is deterministic: a second run reuses it)."""
    from pathlib import Path

    from btfrig.core.checked import read_npy
    from btfrig.core.io import atomic_path, read_regular_file

    def render(name, make):
        if cache is None:
            return make()
        path = Path(cache) / f"{key}-{name}.npy"
        if path.exists():
            return read_npy(read_regular_file(path, 1 << 34), path)
        Path(cache).mkdir(parents=True, exist_ok=True)
        a = np.ascontiguousarray(make(), np.float32)
        with atomic_path(path, ".npy") as tmp:
            np.save(tmp, a)
        return a
    return render


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="flat,fabric,lacquered-wood,hard")
    ap.add_argument("--res", type=int, default=32, help="texels per side (default 32)")
    ap.add_argument("--eval", default="4x24", help="evaluation views x lights (default 4x24, the --quick study's)")
    ap.add_argument("--no-limits", action="store_true", help="skip the truth-based limits (view only, light only)")
    ap.add_argument("--schedule", default="demo-9x9", help="measured directions: configs/schedules/NAME.toml "
                    "(default demo-9x9)")
    ap.add_argument("--needed-views", action="store_true", help="measure only the views the evaluation views "
                    "interpolate from, as the study holds a large schedule (the Bonn 81 x 81)")
    ap.add_argument("--cache", default=None, help="keep the rendered truth in this folder (reused by a rerun)")
    ap.add_argument("--one-height", action="store_true", help="where a height field is fitted, fit again with "
                    "the one height and report the paired difference")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    e, l = (int(x) for x in args.eval.lower().split("x"))
    rows = []
    for name in args.scenes.split(","):
        r = run_scene(name, args.res, e, l, not args.no_limits, args.schedule, args.needed_views, args.cache,
                      args.one_height)
        rows.append(r)
        if not args.json:
            lim = (f" | limits: view only {r['view_only']:.3f}"
                   + (f" (parallax undone by the true height: {r['view_only_parallax_undone']:.3f})"
                      if "view_only_parallax_undone" in r else "")
                   + f", light only (perfect view interpolation) {r['light_only']:.3f} -> at most "
                   f"{r['limit_ratio_perfect_view']:.2f}x by the views alone" if "view_only" in r else "")
            print(f"{name:15s} {r['images']} images, {r['pairs']} pairs, {r['resolution_px']} px: nine-weight "
                  f"{r['nine_weight']:.3f} | basis-interp {r['basis_interp']:.3f} (lobes {r['exponents']}, parallax "
                  f"{r['parallax_texels']:.2f} texels{', height field' if r['height_field'] else ''}) | "
                  f"{r['ratio']:.2f}x, paired {r['paired_diff']:+.3f} +- {r['paired_se']:.3f}{lim} | fit "
                  f"{r['fit_s']:.1f} s, render {r['render_s']:.0f} s", flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
