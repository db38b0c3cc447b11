"""Adaptive against regular sampling, the sampling alone: the simulator's true images stand in for
the measurements (no sensor noise, no HDR merge, no registration), so the figures say what the
choice of (view, light) pairs can do; ``bench_adaptive.py`` runs the same comparison through the
drivers and device emulators.

Domain: ``bench_adaptive``'s 9 views x 188 lights. For each scene: the adaptive passes
(:func:`btfrig.scanning.adaptive.adaptive_passes`, the ``[adaptive]`` defaults) with ``per_view`` x 9
images, the regular subset with as many and with twice as many (farthest-point lights, the same at
every view); each reconstructed over the whole domain and compared with the truth (MAE in CIE Lab,
the perfect diffuse white lit from the zenith), by each reconstruction of ``--recon``:

* ``nine-weight``: the sparse direction interpolation ([FH09] sec. 7.4,
  :func:`btfrig.models.sampling.reconstruct_domain`);
* ``basis-interp``: the angular basis with its interpolated residual fitted to the sparse images
  (:func:`btfrig.models.basis_interp.fit_sparse`), its lobes chosen for each scan from that scan's
  own images (:func:`btfrig.models.sampling.choose_sparse_lobes`: leave-one-out over the measured
  lights of each view, a lobe set taken only if it beats the nine weights by more than a standard
  error of the paired held-out differences, else the nine weights), the parallax once per scene
  by :func:`btfrig.models.basis_interp.fit` on the first pass (the regular part every scan here
  shares).

The adaptive scan of each reconstruction chooses its pairs by that reconstruction's held-out error
(:func:`btfrig.models.sampling.estimate_errors`, ``model`` ``pca-rf``, the ``[adaptive]`` default,
for the nine weights, ``basis-interp`` for the basis: its lobes re-chosen after every pass); both
adaptive scans are scored by both reconstructions.
``--oracle`` adds what any choice could reach from the same first pass with that reconstruction:
a greedy choice, pair by pair, of the candidate that lowers the *true* error over the domain most
(``--candidates`` lights per view and step, drawn afresh each step, seeded; for ``basis-interp``
the lobes its adaptive scan ends with, the basis's
coefficients refitted after every choice and held fixed while the candidates are scored, so a
candidate's gain is that of its residual's interpolation).

    uv run python benchmarks/bench_adaptive_truth.py [--scenes lacquered-wood,fabric] [--res 16] [--per-view 8]
                                                     [--recon nine-weight,basis-interp] [--oracle] [--candidates 40]
                                                     [--oracle-recon basis-interp]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


class DomainRows:
    """A reconstruction of every (view, light) pair of a domain from the true images at a mask,
    row by row (a row: every light at one of the domain's views). At a domain view the view
    interpolation's weight is that view alone, so a row depends only on the pairs measured at
    its view (and, for the basis, on the coefficients): a candidate pair changes one row.

    ``exponents`` () is the nine-weight interpolation (``reconstruct_domain`` to float rounding),
    otherwise :func:`btfrig.models.basis_interp.fit_sparse` with those lobes and ``parallax``."""

    def __init__(self, truth, vd, ld, white, exponents=(), parallax=0.0):
        from btfrig.models.basis_interp import light_cosine, view_shift

        self.truth, self.vd, self.ld, self.white = truth, vd, ld, white
        self.exponents, self.parallax = tuple(exponents), float(parallax)
        self.cos = light_cosine(ld, True)
        self.rho = truth / self.cos[None, :, None, None, None].astype(np.float32)
        self.t = view_shift(vd)
        self.basis = np.zeros_like(self.rho)
        self._lab = None

    def refit(self, mask) -> None:
        """The basis's coefficients from the images at ``mask`` (nothing for the nine weights)."""
        if not self.exponents:
            return
        from btfrig.models.basis_interp import fit_sparse, move

        m = fit_sparse(self.truth, mask, self.vd, self.ld, self.exponents, parallax=self.parallax)
        nl = len(self.ld)
        for v in range(len(self.vd)):
            self.basis[v] = move(m._model(np.repeat(self.vd[v:v + 1], nl, 0), self.ld), self.parallax, (0.0, 0.0),
                                 self.t[v])

    def row(self, mask, v: int) -> np.ndarray:
        """Row ``v`` (n_lights, H, W, 3) reconstructed from the images at ``mask`` (row ``v`` of it):
        at the domain's own view the sparse weights are the barycentric weights of the lights
        measured there (:func:`btfrig.models.interp.barycentric_table`)."""
        from btfrig.models.basis_interp import move
        from btfrig.models.interp import barycentric_table

        ls = np.flatnonzero(mask[v])
        idx, w = barycentric_table(self.ld[ls], self.ld)
        resid = self.rho[v] - self.basis[v] if self.exponents else self.rho[v]
        out = self.basis[v].astype(np.float64)
        for k in range(w.shape[1]):
            out += w[:, k, None, None, None] * resid[ls[idx[:, k]]]
        return (out * self.cos[:, None, None, None]).astype(np.float32)

    def row_errors(self, mask, v: int) -> np.ndarray:
        """Row ``v``'s mean Delta E*_ab at each light (n_lights,)."""
        from btfrig.models.metrics import linear_rgb_to_lab

        if self._lab is None:
            self._lab = [linear_rgb_to_lab(self.truth[u], self.white) for u in range(len(self.vd))]
        d = self._lab[v] - linear_rgb_to_lab(self.row(mask, v), self.white)
        return np.sqrt(np.sum(d * d, axis=-1)).mean(axis=(-2, -1))

    def row_error(self, mask, v: int) -> float:
        return float(self.row_errors(mask, v).mean())

    def pair_errors(self, mask) -> np.ndarray:
        """Each domain pair's mean Delta E*_ab (n_views, n_lights) from the images at ``mask``
        (coefficients refitted to them): their mean is the domain's MAE."""
        self.refit(mask)
        return np.stack([self.row_errors(mask, v) for v in range(len(self.vd))])

    def score(self, mask) -> float:
        """The domain's MAE from the images at ``mask`` (coefficients refitted to them)."""
        return float(self.pair_errors(mask).mean())


def oracle(rows: DomainRows, first: np.ndarray, allowed: np.ndarray, budget: int, candidates: int,
           seed: int = 0) -> tuple[float, np.ndarray]:
    """The greedy true-error choice (see the module docstring) from the mask ``first`` up to
    ``budget`` images: (its domain MAE, its mask)."""
    rng = np.random.default_rng(seed)
    mask = first.copy()
    nv = len(rows.vd)
    rows.refit(mask)
    err = np.array([rows.row_error(mask, v) for v in range(nv)])
    while mask.sum() < budget:
        best = (0.0, None)
        for v in range(nv):
            free = np.flatnonzero(allowed[v] & ~mask[v])
            if not len(free):
                continue
            for l in rng.choice(free, min(candidates, len(free)), replace=False):
                mask[v, l] = True
                gain = err[v] - rows.row_error(mask, v)
                mask[v, l] = False
                if best[1] is None or gain > best[0]:
                    best = (gain, (v, int(l)))
        if best[1] is None:
            break
        mask[best[1]] = True
        rows.refit(mask)
        err = np.array([rows.row_error(mask, v) for v in range(nv)])
    return float(err.mean()), mask


def run_scene(name: str, res: int, per: int, recons: list[str], with_oracle, candidates: int,
              truth_cache: str | None = None) -> dict:
    from bench_adaptive import domain_schedule

    from btfrig.acquisition.schedule import AdaptiveSpec, Schedule, regular_light_subset
    from btfrig.scanning.adaptive import adaptive_passes
    from btfrig.core.directions import direction_table
    from btfrig.core.resources import config_path
    from btfrig.models import basis_interp
    from btfrig.models.metrics import mae_lab
    from btfrig.models.sampling import choose_sparse_lobes, reconstruct_domain
    from btfrig.sim.scene import load_scene
    from btfrig.sim.truth import truth_btf
    from btfrig.study.evaluate import perfect_white

    scene = load_scene(config_path(f"scenes/{name}.toml"))
    dom = Schedule.model_validate(domain_schedule("domain", {"adaptive": {"images": per * 9}}))
    views, lights = dom.tables()
    vd, ld = direction_table(views), direction_table(lights)
    nv, nl = len(views), len(lights)
    t0, c0 = time.perf_counter(), time.process_time()
    cached = Path(truth_cache) / f"truth-{name}-{res}.npy" if truth_cache else None
    if cached is not None and cached.exists():
        truth = np.load(cached)
    else:
        truth = truth_btf(scene, views, lights, res)
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            np.save(cached, truth)
    white = perfect_white(scene)

    def regular(n):
        m = np.zeros((nv, nl), bool)
        m[:, regular_light_subset(lights, n)] = True
        return m

    first_pairs = dom.first_pass_pairs()
    first = np.zeros((nv, nl), bool)
    for p in first_pairs:
        first[p] = True
    masks = {"regular": regular(per), "regular_2x": regular(2 * per)}
    passes, lobes_by_pass = {}, {}
    for recon in recons:               # each reconstruction's adaptive scan, by its own estimate
        spec = AdaptiveSpec(images=per * nv, model="pca-rf" if recon == "nine-weight" else "basis-interp")
        _, masks[f"adaptive:{recon}"], ps = adaptive_passes(spec, vd, ld, first_pairs,
                                                            lambda i, pairs: {p: truth[p] for p in pairs})
        passes[recon] = [len(p.pairs) for p in ps]
        lobes_by_pass[recon] = [p.lobes for p in ps[1:]]
    out = {"scene": name, "resolution_px": res, "images": {k: int(m.sum()) for k, m in masks.items()},
           "first_pass": int(first.sum()), "passes": passes, "estimate_lobes": lobes_by_pass, "recon": {}}
    parallax, m0 = 0.0, None
    if "basis-interp" in recons:
        fl = np.flatnonzero(first.any(axis=0))
        if not first[:, fl].all():
            raise SystemExit(f"{name}: the first pass is not a view x light product")
        m0 = basis_interp.fit(truth[:, fl], vd, ld[fl])
        parallax = m0.parallax
    pair_err = {}
    for recon in recons:
        if recon == "nine-weight":
            rows = DomainRows(truth, vd, ld, white)
            pe = {k: rows.pair_errors(m) for k, m in masks.items()}
            chosen = {}
        else:
            pe, chosen = {}, {"parallax_texels": parallax, "first_pass_lobes": list(m0.exponents), "lobes": {}}
            for k, m in masks.items():     # every scan's lobes from its own images
                exps, _ = choose_sparse_lobes(truth, m, vd, ld, white=white, max_side=res)
                chosen["lobes"][k] = list(exps)
                pe[k] = DomainRows(truth, vd, ld, white, exps, parallax).pair_errors(m)
            chosen["oracle_lobes"] = chosen["lobes"]["adaptive:basis-interp"]
            rows = DomainRows(truth, vd, ld, white, chosen["oracle_lobes"], parallax)     # the oracle's
        if recon == "nine-weight":             # the row-wise reconstruction is reconstruct_domain's
            ref = mae_lab(truth, reconstruct_domain(np.where(masks["regular"][..., None, None, None], truth, np.nan),
                                                    masks["regular"], vd, ld), white)
            assert abs(ref - pe["regular"].mean()) < 1e-3 * ref, (ref, pe["regular"].mean())
        r = {k: float(e.mean()) for k, e in pe.items()}
        own = r[f"adaptive:{recon}"]
        # paired over the domain's (view, light) pairs: regular less adaptive (SE of the pairs'
        # differences; the pairs of a view are not independent, so it is a lower bound)
        d = pe["regular"] - pe[f"adaptive:{recon}"]
        doc = {**chosen, "mae": r, "regular_over_adaptive": r["regular"] / own,
               "adaptive_over_regular_2x": own / r["regular_2x"],
               "paired_regular_minus_adaptive": [float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))]}
        pair_err[recon] = pe[f"adaptive:{recon}"]
        if recon in with_oracle:
            o, om = oracle(rows, first, np.ones((nv, nl), bool), int(masks[f"adaptive:{recon}"].sum()), candidates)
            doc["oracle"] = {"mae": o, "images": int(om.sum()), "regular_over_oracle": r["regular"] / o,
                             "candidates_per_view": candidates}
        out["recon"][recon] = doc
    if len(pair_err) == 2:
        d = pair_err["nine-weight"] - pair_err["basis-interp"]
        out["paired_adaptive_nine_minus_basis"] = [float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["cpu_s"] = round(time.process_time() - c0, 1)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="lacquered-wood,fabric")
    ap.add_argument("--res", type=int, default=16)
    ap.add_argument("--per-view", type=int, default=8)
    ap.add_argument("--recon", default="nine-weight,basis-interp")
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--oracle-recon", default=None, help="the reconstructions the oracle runs for (default: --recon's)")
    ap.add_argument("--candidates", type=int, default=40)
    ap.add_argument("--json", default=None, help="write the results there")
    ap.add_argument("--truth-cache", default=None, help="a folder keeping each scene's true domain (.npy) for a rerun")
    args = ap.parse_args(argv)
    recons = [r.strip() for r in args.recon.split(",") if r.strip()]
    bad = set(recons) - {"nine-weight", "basis-interp"}
    if bad:
        ap.error(f"--recon: unknown {sorted(bad)}")
    oracle_for = set()
    if args.oracle:
        oracle_for = set(recons) if args.oracle_recon is None else {r.strip() for r in args.oracle_recon.split(",")}
        if oracle_for - set(recons):
            ap.error(f"--oracle-recon: {sorted(oracle_for - set(recons))} not in --recon")
    results = []
    for name in args.scenes.split(","):
        r = run_scene(name, args.res, args.per_view, recons, oracle_for, args.candidates, args.truth_cache)
        results.append(r)
        for recon, d in r["recon"].items():
            m = d["mae"]
            line = (f"{name:15s} {recon:12s} adaptive {r['images'][f'adaptive:{recon}']} MAE "
                    f"{m[f'adaptive:{recon}']:.3f} | regular {r['images']['regular']} {m['regular']:.3f} | regular "
                    f"{r['images']['regular_2x']} {m['regular_2x']:.3f} | regular/adaptive "
                    f"{d['regular_over_adaptive']:.2f}x, adaptive/regular-2x {d['adaptive_over_regular_2x']:.2f}")
            other = [k for k in m if k.startswith("adaptive:") and k != f"adaptive:{recon}"]
            line += "".join(f" | {k} {m[k]:.3f}" for k in other)
            line += " | regular - adaptive {:+.3f} +- {:.3f}".format(*d["paired_regular_minus_adaptive"])
            if "oracle" in d:
                line += f" | oracle {d['oracle']['mae']:.3f} ({d['oracle']['regular_over_oracle']:.2f}x)"
            if "lobes" in d:
                line += (f" | lobes {d['lobes']} (first pass's fit: {d['first_pass_lobes']}), parallax "
                         f"{d['parallax_texels']:.2f}")
            print(line, flush=True)
        if "paired_adaptive_nine_minus_basis" in r:
            print("{}: adaptive (nine weights) - adaptive (basis-interp), each by its own reconstruction: {:+.3f} "
                  "+- {:.3f}".format(name, *r["paired_adaptive_nine_minus_basis"]), flush=True)
        print(f"{name}: passes {r['passes']}; estimate's lobes by pass {r['estimate_lobes']}; {r['seconds']:.0f} s "
              f"wall, {r['cpu_s']:.0f} s CPU", flush=True)
    if args.json:
        from btfrig.core.io import write_json_atomic

        write_json_atomic(Path(args.json), {"results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
