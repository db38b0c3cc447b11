"""The basis-interp reconstruction's own held-out error on a sparse scan (models/sampling.py):
leave-one-out over the measured lights of each view equals refitting the sparse basis without the
image; the lobes a sparse scan takes are chosen on log(1 + Delta E), so a lobe that fixes a few
highlights while adding error to most images is not taken; the adaptive estimate scores that
model's residuals and falls back to the PCA RF estimate where no lobe passes."""

import numpy as np
import pytest
from btfrig.models import basis_interp
from btfrig.models.base import ModelError
from btfrig.models.metrics import linear_rgb_to_lab
from btfrig.models.sampling import _choose_lobes, basis_held_out, choose_sparse_lobes, estimate_errors
from btfrig.models.synthetic import hemisphere_dirs

from btfrig.core.directions import dirs_to_vectors

VIEWS = np.array([[0, 0], [30, 0], [30, 120], [30, 240], [50, 60]], float)
LIGHTS = hemisphere_dirs(40, max_theta=70.0)
WHITE = np.array([1.0, 1.0, 1.0])


def _cube(n=None, ks=0.03, seed=0, h=4, w=4):
    """Radiance of a textured flat sample: cos(theta_i) (albedo + ks (n + 2) / 2 cos(theta_h)^n),
    at every pair of VIEWS x LIGHTS (n None: Lambertian)."""
    rng = np.random.default_rng(seed)
    albedo = rng.uniform(0.1, 0.5, (h, w, 3))
    v, l = dirs_to_vectors(VIEWS), dirs_to_vectors(LIGHTS)
    hv = v[:, None] + l[None]
    cos_h = hv[..., 2] / np.linalg.norm(hv, axis=-1)
    lobe = np.zeros_like(cos_h) if n is None else ks * (n + 2) / 2 * cos_h ** n
    rho = albedo + lobe[..., None, None, None] * rng.uniform(0.5, 1.5, (h, w, 1))
    return (basis_interp.light_cosine(LIGHTS, True)[None, :, None, None, None] * rho).astype(np.float32)


def _mask(per_view=12, seed=3):
    rng = np.random.default_rng(seed)
    m = np.zeros((len(VIEWS), len(LIGHTS)), bool)
    for v in range(len(VIEWS)):
        m[v, rng.choice(len(LIGHTS), per_view, replace=False)] = True
    return m


def test_the_held_out_error_is_the_sparse_fit_without_the_image():
    """Each held-out error is basis_interp.fit_sparse refitted without that image and evaluated at
    its pair from the view's other lights (a rank-one downdate of the Gram matrix gives the same
    coefficients), for a lobe set and for the nine weights."""
    btf, mask = _cube(n=64.0), _mask()
    pairs, per = basis_held_out(btf, mask, VIEWS, LIGHTS, [(), (64.0,)], white=WHITE)
    assert len(pairs) == mask.sum() and set(per) == {(), (64.0,)}
    for n in (0, 17, 41):
        v, l = pairs[n]
        m = mask.copy()
        m[v, l] = False
        others = np.flatnonzero(m[v])
        from btfrig.models.interp import barycentric_table

        idx, w = barycentric_table(LIGHTS[others], LIGHTS[l:l + 1])
        weights = (np.full((1, 3), v), others[idx], w)
        for exps in per:
            fit = basis_interp.fit_sparse(btf, m, VIEWS, LIGHTS, exps)
            pred = np.maximum(fit.evaluate_pairs(VIEWS[v:v + 1], LIGHTS[l:l + 1], weights)[0], 0.0)
            d = linear_rgb_to_lab(btf[v, l], WHITE) - linear_rgb_to_lab(pred, WHITE)
            assert per[exps][n] == pytest.approx(np.sqrt(np.sum(d * d, axis=-1)).mean(), rel=1e-4, abs=1e-5)
    # the sample is that lobe: held out, the basis predicts it (the nine weights blur the highlight)
    assert per[(64.0,)].mean() < 0.05 * per[()].mean() and per[()].mean() > 1.0


def test_a_sparse_scan_takes_the_lobe_its_images_support():
    btf, mask = _cube(n=64.0), _mask()
    exps, info = choose_sparse_lobes(btf, mask, VIEWS, LIGHTS, white=WHITE)
    assert 64.0 in exps or 128.0 in exps or 32.0 in exps, info
    assert info["log_paired_diff"] < -3 * info["log_paired_se"] and info["held_out_images"] == mask.sum()
    # a Lambertian sample: no lobe beats the nine weights, which are exact up to the light cosine
    exps, info = choose_sparse_lobes(_cube(n=None), mask, VIEWS, LIGHTS, white=WHITE)
    assert exps == (), info
    with pytest.raises(ModelError, match="empty lobe set"):
        choose_sparse_lobes(btf, mask, VIEWS, LIGHTS, [(64.0,)], white=WHITE)


def test_a_lobe_that_fixes_a_few_highlights_and_harms_the_rest_is_not_taken():
    """Mean Delta E would take it (3 images at 120 -> 5 outweigh 30 images at 1 -> 6), the log
    scale does not; a lobe that helps most images a little is taken."""
    base = np.array([120.0] * 3 + [1.0] * 30)
    broad = np.array([5.0] * 3 + [6.0] * 30)
    narrow = np.array([60.0] * 3 + [0.8] * 30) + np.linspace(0, 0.01, 33)
    assert broad.mean() < base.mean()
    exps, info = _choose_lobes(np.zeros((33, 2), int), {(): base, (128.0,): broad})
    assert exps == () and info["scores"][1]["mae_lab"] < info["scores"][0]["mae_lab"]
    exps, info = _choose_lobes(np.zeros((33, 2), int), {(): base, (128.0,): broad, (512.0,): narrow})
    assert exps == (512.0,) and info["log_paired_diff"] < 0
    # a gain many SE beyond noise but of 0.2 % of the error is not taken
    tiny = base * 0.998 - np.linspace(0, 1e-4, 33)
    exps, info = _choose_lobes(np.zeros((33, 2), int), {(): base, (512.0,): tiny})
    assert exps == () and info["best"] == [512.0] and -info["log_paired_diff"] > 10 * info["log_paired_se"]


def test_the_basis_estimate_scores_that_models_residuals_or_falls_back():
    btf, mask = _cube(n=64.0), _mask()
    rep: dict = {}
    est = estimate_errors(btf, mask, VIEWS, LIGHTS, model="basis-interp", white=WHITE, report=rep)
    pca = estimate_errors(btf, mask, VIEWS, LIGHTS, model="pca-rf", white=WHITE)
    assert rep["model"] == "basis-interp" and rep["lobes"] and np.all(est[mask] == 0)
    # the basis explains the highlight: its estimate is a fraction of the PCA RF's
    assert est[~mask].mean() < 0.35 * pca[~mask].mean() and np.all(np.isfinite(est))
    lam = _cube(n=None)
    rep = {}
    est = estimate_errors(lam, mask, VIEWS, LIGHTS, model="basis-interp", white=WHITE, report=rep)
    assert rep == {**rep, "model": "pca-rf", "lobes": []}
    np.testing.assert_array_equal(est, estimate_errors(lam, mask, VIEWS, LIGHTS, model="pca-rf", white=WHITE))
    with pytest.raises(ModelError, match="held-out only"):
        estimate_errors(btf, mask, VIEWS, LIGHTS, model="basis-interp", estimate="bootstrap")


def test_the_adaptive_passes_record_the_estimates_lobes():
    from btfrig.acquisition.schedule import AdaptiveSpec
    from btfrig.scanning.adaptive import adaptive_passes

    btf = _cube(n=64.0)
    first = [(v, l) for v in range(len(VIEWS)) for l in range(0, len(LIGHTS), 5)]
    spec = AdaptiveSpec(images=len(first) + 10, passes=2, model="basis-interp")
    _, measured, passes = adaptive_passes(spec, VIEWS, LIGHTS, first, lambda i, pairs: {p: btf[p] for p in pairs},
                                          cosine=True)
    assert measured.sum() == len(first) + 10 and [len(p.pairs) for p in passes] == [len(first), 5, 5]
    assert passes[0].lobes is None and all(p.lobes for p in passes[1:])
    assert passes[1].as_dict()["lobes"] == passes[1].lobes
