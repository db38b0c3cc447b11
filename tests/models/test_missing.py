"""Invalid texels (clipped, unmeasured) are left out of every fit and metric, or taken as lower bounds."""

from __future__ import annotations

import numpy as np
import pytest

from btfrig.models.errors import ModelError
from btfrig.models.metrics import REFLECTANCE_WHITE, default_white, mae_lab, mae_lab_per_view
from btfrig.models.registry import fit_method
from btfrig.models.synthetic import make_btf


def corrupted(seed=0, fraction=0.0):
    btf, vd, ld = make_btf(9, 9, 8, 8, seed=seed, specular=0.0)
    valid = np.ones(btf.shape[:4], bool)
    bad = btf.copy()
    bad[4, 3, 2, 5] = 1e6                       # one clipped texel, stored huge
    valid[4, 3, 2, 5] = False
    if fraction:
        rng = np.random.default_rng(seed)
        m = rng.random(valid.shape) < fraction
        bad[m] = 50.0
        valid &= ~m
    return btf, bad, valid, vd, ld


def test_ptm_rf_ignores_a_clipped_texel():
    clean, bad, valid, vd, ld = corrupted()
    ref = fit_method("ptm-rf", clean, vd, ld).reconstruct()
    naive = fit_method("ptm-rf", bad, vd, ld).reconstruct()
    assert np.abs(naive).max() > 1e4               # without the mask the texel ruins its series
    got = fit_method("ptm-rf", bad, vd, ld, valid=valid)
    rec = got.reconstruct()
    assert np.abs(rec).max() < 2 * np.abs(clean).max()
    assert got.meta["invalid"]["texels"] == 1
    # the valid texels' fit matches a fit of the clean data (one sample of 81 is imputed)
    assert np.sqrt(np.mean((rec[valid] - ref[valid]) ** 2)) < 0.01 * np.sqrt(np.mean(ref ** 2))


def test_pca_btf_imputes_missing_texels_from_the_valid_ones():
    clean, bad, valid, vd, ld = corrupted(seed=1, fraction=0.03)
    model = fit_method("pca-btf", bad, vd, ld, k=6, valid=valid)
    rec = model.reconstruct()
    ref = fit_method("pca-btf", clean, vd, ld, k=6).reconstruct()
    err_missing = np.sqrt(np.mean((rec[~valid] - clean[~valid]) ** 2))
    err_clean = np.sqrt(np.mean((ref[~valid] - clean[~valid]) ** 2))
    assert err_missing < 2 * err_clean
    assert model.meta["invalid"]["em_iterations"] > 1


def test_pca_rf_fit_of_the_valid_texels_is_not_pulled_by_the_invalid_ones():
    clean, bad, valid, vd, ld = corrupted(seed=1, fraction=0.03)
    rec = fit_method("pca-rf", bad, vd, ld, k=3, valid=valid).reconstruct()
    naive = fit_method("pca-rf", bad, vd, ld, k=3).reconstruct()
    ref = fit_method("pca-rf", clean, vd, ld, k=3).reconstruct()
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    assert np.abs(rec).max() < 2 * np.abs(clean).max() < np.abs(naive).max()
    assert rms(rec[valid] - clean[valid]) < 2 * rms(ref[valid] - clean[valid]) < rms(naive[valid] - clean[valid])


def test_lower_bound_mode_keeps_a_clipped_value_as_a_floor():
    clean, _, valid, vd, ld = corrupted()
    low = clean.copy()
    low[4, 3, 2, 5] = clean[4, 3, 2, 5] * 3      # clipped at 3x the truth: a valid floor
    omit = fit_method("pca-rf", low, vd, ld, k=4, valid=valid, invalid="omit").reconstruct()
    floor = fit_method("pca-rf", low, vd, ld, k=4, valid=valid, invalid="lower-bound").reconstruct()
    assert floor[4, 3, 2, 5].mean() > omit[4, 3, 2, 5].mean()
    with pytest.raises(ModelError, match="invalid-texel mode"):
        fit_method("pca-rf", low, vd, ld, k=4, valid=valid, invalid="drop")


def test_bad_masks_are_refused():
    clean, bad, valid, vd, ld = corrupted()
    with pytest.raises(ModelError, match="valid must have shape"):
        fit_method("pca-rf", bad, vd, ld, valid=valid[0])
    with pytest.raises(ModelError, match="every texel of the BTF is invalid"):
        fit_method("pca-rf", bad, vd, ld, valid=np.zeros_like(valid))


def test_metrics_leave_invalid_texels_out_and_the_white_is_not_a_clipped_texel():
    clean, bad, valid, vd, ld = corrupted()
    est = clean * 1.02
    assert default_white(bad) == pytest.approx(1e6, rel=1e-3)
    assert default_white(bad, valid) == pytest.approx(default_white(clean), rel=0.05)
    ref = mae_lab(clean, est, REFLECTANCE_WHITE)
    assert mae_lab(bad, est, REFLECTANCE_WHITE, valid=valid) == pytest.approx(ref, rel=0.01)
    assert mae_lab(bad, est, REFLECTANCE_WHITE) > 5 * ref
    per = mae_lab_per_view(bad, est, REFLECTANCE_WHITE, valid=valid)
    np.testing.assert_allclose(per, mae_lab_per_view(clean, est, REFLECTANCE_WHITE), rtol=0.02)
    with pytest.raises(ValueError, match="no valid texel"):
        mae_lab(bad, est, 1.0, valid=np.zeros_like(valid))
