"""A trade-off study's rows reconstructed from the simulator's *true* images at the pairs each
measures: the error decomposition's sampling and reconstruction parts (docs/tradeoff.md, "Where
the error comes from") without measuring anything, only the truth rendered (the evaluation pairs'
and every measured pair's, in the study's cache, which a later ``btfrig tradeoff`` on the same
folder reuses). For a job whose measuring does not fit the time at hand (a Bonn 81 x 81 night).

    uv run python benchmarks/study_truth_parts.py JOB.toml DIR [--skip KNOB,...] [--sampling NAME,...]
                                                   [--eval-views N] [--eval-lights N] [--workers N]

Prints one JSON line per row (its planned night, the pairs used, the row's model from the true
images and the best reconstruction from them, each +- its SE over the evaluation pairs) and
writes ``DIR/truth_parts.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("job")
    ap.add_argument("out")
    ap.add_argument("--skip", default="bracket,settle,resolution,refine,calib,adaptive")
    ap.add_argument("--sampling", default=None, help="the sampling values to keep (the job's stays)")
    ap.add_argument("--eval-views", type=int, default=None)
    ap.add_argument("--eval-lights", type=int, default=None)
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args(argv)

    from btfrig.core.checked import read_npy
    from btfrig.core.io import read_regular_file, write_json_atomic
    from btfrig.job import load_job
    from btfrig.models.metrics import linear_rgb_to_lab
    from btfrig.study.evaluate import _decompose, _resize, eval_task
    from btfrig.study.measure import MAX_STUDY_ARRAY_BYTES
    from btfrig.study.measuring import _truth
    from btfrig.study.parallel import task_runner
    from btfrig.study.study import Study, StudyOptions

    only = {"sampling": tuple(x for x in args.sampling.split(",") if x)} if args.sampling else None
    opts = StudyOptions(quick=True, skip=tuple(x for x in args.skip.split(",") if x), only=only, joint=0,
                        settle_check_steps=0, eval_views=args.eval_views, eval_lights=args.eval_lights,
                        workers=args.workers, progress=False)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    s = Study(load_job(Path(args.job)), out, opts)
    m = s.measurement
    prepared = [p for p in m.prepare_all() if p.refused is None and p.pairs]
    t0, c0 = time.perf_counter(), time.process_time()
    with task_runner(opts.workers, None, True) as run:
        m.run_tasks(run, _truth, m.truth_tasks() + m.pair_truth_tasks(prepared), "truth")
    truth_s = time.perf_counter() - t0
    rows = []
    for p in prepared:
        t1, c1 = time.perf_counter(), time.process_time()
        task = eval_task(m, p)
        mask = np.zeros((len(p.vd), len(p.ld)), bool)
        for v, l, _, _ in p.pairs:
            mask[v, l] = True
        present = np.zeros(len(p.vd), bool)
        present[p.views_present] = True
        el = np.asarray(task["eval_lights"])
        E, L = el.shape[:2]
        q_v, q_l = np.repeat(np.asarray(task["eval_views"]), L, axis=0), el.reshape(-1, 2)
        white = float(task["white"])

        def score(pred, truth_path, idx):           # as the study's evaluation scores a row
            truth = read_npy(read_regular_file(Path(truth_path), MAX_STUDY_ARRAY_BYTES), truth_path)
            res = []
            for j, r in enumerate(idx):
                d = linear_rgb_to_lab(truth[j], white) - linear_rgb_to_lab(_resize(pred[r], truth.shape[1:3]), white)
                res.append(float(np.sqrt(np.sum(d * d, axis=-1)).mean()))
            return res

        parts = _decompose(task, mask, p.vd, p.ld, present, np.zeros(E * L), score, q_v, q_l)
        row = {"label": p.label, "images": len(p.plan["steps"]), "night_h": p.plan["estimated_s"] / 3600,
               "pairs_used": int(mask.sum()), "mae_true": parts["mae_true"], "mae_true_se": parts["mae_true_se"],
               "mae_best": parts["mae_best"], "mae_best_se": parts["err_sampling_se"],
               "err_reconstruction": parts["err_reconstruction"],
               "err_reconstruction_se": parts["err_reconstruction_se"],
               "seconds": time.perf_counter() - t1, "cpu_s": time.process_time() - c1}
        rows.append(row)
        print(json.dumps(row), flush=True)
    write_json_atomic(out / "truth_parts.json", {"rows": rows, "truth_s": truth_s,
                                                 "cpu_s": time.process_time() - c0})
    return 0


if __name__ == "__main__":
    sys.exit(main())
