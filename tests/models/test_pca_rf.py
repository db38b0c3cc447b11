import json

import numpy as np
import pytest
from btfrig.models import metrics, pca_rf, registry, sizes
from btfrig.models.base import ModelError
from btfrig.models.synthetic import make_btf


@pytest.fixture(scope="module")
def small():
    return make_btf(9, 9, 8, 8, seed=1)


def test_full_rank_reconstructs_exactly(small):
    btf, vd, ld = small
    m = pca_rf.fit(btf, 9, vd, ld)
    rec = m.reconstruct()
    assert rec.dtype == np.float32 and rec.shape == btf.shape
    assert np.max(np.abs(rec - btf)) < 1e-5
    assert metrics.mae_lab(btf, rec) < 1e-3


def test_low_rank_field_exact_with_k_equal_rank():
    rng = np.random.default_rng(0)
    nv, nl, h, w = 3, 7, 6, 5
    basis = rng.random((nv, 2, h * w * 3))
    coef = rng.random((nv, nl, 2))
    mu = rng.random((nv, 1, h * w * 3))
    btf = (np.einsum("vlk,vkp->vlp", coef, basis) + mu).reshape(nv, nl, h, w, 3).astype(np.float32)
    m2 = pca_rf.fit(btf, 2)
    assert np.max(np.abs(m2.reconstruct() - btf)) < 1e-5
    m1 = pca_rf.fit(btf, 1)
    assert np.max(np.abs(m1.reconstruct() - btf)) > 1e-3


def test_error_decreases_with_k(small):
    btf, vd, ld = small
    errs = [metrics.mae_lab(btf, pca_rf.fit(btf, k).reconstruct()) for k in (1, 2, 4, 8)]
    assert all(a > b for a, b in zip(errs, errs[1:])), errs


def test_stored_bytes_matches_table6(small):
    btf, vd, ld = small
    for k in (1, 3, 5):
        m = pca_rf.fit(btf, k, vd, ld)
        nv, nl, h, w, _ = btf.shape
        assert m.stored_bytes == 4 * sizes.pca_rf(3, h, w, nl, nv, k)
        assert m.params["table6_bytes_float32"] == m.stored_bytes
        assert m.compression_ratio == pytest.approx(btf.nbytes / m.stored_bytes)


def test_evaluate_matches_reconstruct(small):
    btf, vd, ld = small
    m = pca_rf.fit(btf, 4, vd, ld)
    rec = m.reconstruct()
    np.testing.assert_allclose(m.evaluate(5, 2), rec[5, 2], atol=1e-6)
    assert m.evaluate(0, 0).shape == (8, 8, 3)
    with pytest.raises(IndexError):
        m.evaluate(9, 0)


def test_save_load_roundtrip(small, tmp_path):
    btf, vd, ld = small
    m = pca_rf.fit(btf, 3, vd, ld)
    m.save(tmp_path / "m")
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["method"] == "pca-rf" and doc["stored_bytes"] == m.stored_bytes
    m2 = pca_rf.load(tmp_path / "m")
    m3 = registry.load(tmp_path / "m")
    np.testing.assert_array_equal(m2.reconstruct(), m.reconstruct())
    np.testing.assert_array_equal(m3.evaluate(1, 1), m.evaluate(1, 1))
    np.testing.assert_array_equal(m2.view_dirs, vd)


def test_k_larger_than_rank_and_constant_btf():
    btf = np.full((2, 4, 3, 3, 3), 0.25, dtype=np.float32)
    m = pca_rf.fit(btf, 10)
    assert m.meta["n_components"] == 4 and m.meta["n_components_requested"] == 10
    rec = m.reconstruct()
    assert np.all(np.isfinite(rec)) and np.max(np.abs(rec - 0.25)) < 1e-7


def test_single_view_single_light():
    btf, _, _ = make_btf(1, 1, 4, 4)
    m = pca_rf.fit(btf, 3)
    assert np.max(np.abs(m.reconstruct() - btf)) < 1e-6


def test_bad_input_errors():
    with pytest.raises(ModelError):
        pca_rf.fit(np.zeros((2, 2, 3, 3)), 1)
    bad = np.zeros((2, 2, 3, 3, 3), np.float32)
    bad[0, 0, 0, 0, 0] = np.nan
    with pytest.raises(ModelError, match="non-finite"):
        pca_rf.fit(bad, 1)
    with pytest.raises(ModelError):
        pca_rf.fit(np.zeros((2, 2, 3, 3, 3), np.float32), 0)


def test_the_lapack_routines_are_scipys_own_loaded_without_scipy_linalgs_package():
    import subprocess
    import sys

    code = ("import sys\n"
            "import btfrig.models.pca_rf as m\n"
            "print(sorted(n for n in ('scipy.linalg', 'scipy.linalg.blas', 'numpy.f2py', 'numpy.testing')"
            " if n in sys.modules))\n"
            "import scipy.linalg.blas as b, scipy.linalg.lapack as la\n"
            "print(m.dsyrk is b.dsyrk, m.ssyrk is b.ssyrk, m.dsyevr is la.dsyevr, m.ssyevr is la.ssyevr)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert out.split("\n")[:2] == ["[]", "True True True True"]


def test_the_per_view_products_run_on_one_blas_thread_and_the_pools_are_restored(small, monkeypatch):
    """The fit's small per-view products alternate between SciPy's and numpy's OpenBLAS, whose
    idle threads spin while the other works (12-20 s of wall against 0.5 s on an 81 x 81 x 25 x 25
    cube at load 33): every library runs one thread inside the fit, its own count after it."""
    from threadpoolctl import threadpool_info

    before = {i["filepath"]: i["num_threads"] for i in threadpool_info()}
    seen = []
    real = pca_rf._leading

    def leading(*a, **k):
        seen.append({i["filepath"]: i["num_threads"] for i in threadpool_info()})
        return real(*a, **k)

    monkeypatch.setattr(pca_rf, "_leading", leading)
    btf, vd, ld = small
    m = pca_rf.fit(btf, 3, vd, ld)
    assert len(seen) == btf.shape[0] and all(set(s.values()) == {1} for s in seen), seen[:1]
    assert {i["filepath"]: i["num_threads"] for i in threadpool_info()} == before
    monkeypatch.undo()
    ref = pca_rf.fit(btf, 3, vd, ld)
    np.testing.assert_allclose(m.reconstruct(), ref.reconstruct(), rtol=0, atol=1e-6)
