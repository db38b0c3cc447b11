"""Sparse direction interpolation: the nine weights of [FH09] sec. 7.4 for a full table, per-view
light sets for a sparse one, cosine (reflectance) interpolation exact for a Lambertian surface;
farthest-point subsets of a direction table."""

import numpy as np
import pytest
from btfrig.models.errors import ModelError
from btfrig.models.interp import barycentric_table, barycentric_weights, interpolate_sparse, nine_weights, sparse_weights

from btfrig.core.directions import dirs_to_vectors, spread_subset

VIEWS = np.array([[0, 0], [30, 0], [30, 90], [30, 180], [30, 270], [60, 45]], float)
LIGHTS = np.array([[10, 0], [40, 30], [40, 150], [40, 270], [70, 100], [70, 300]], float)


def _merge(triples):
    out = {}
    for v, l, w in triples:
        if w > 0:
            out[(int(v), int(l))] = out.get((int(v), int(l)), 0.0) + float(w)
    return out


def test_full_table_gives_the_nine_weights():
    q_v = np.array([[20.0, 10.0], [45.0, 200.0], [30.0, 90.0]])
    q_l = np.array([[30.0, 60.0], [55.0, 280.0], [40.0, 150.0]])
    vi, li, w = sparse_weights(np.ones((6, 6), bool), VIEWS, LIGHTS, q_v, q_l)
    assert np.allclose(w.sum(axis=1), 1.0) and (w >= 0).all()
    for r in range(3):
        a = _merge(nine_weights(VIEWS, LIGHTS, q_v[r], q_l[r]))
        b = _merge(zip(vi[r], li[r], w[r]))
        assert a.keys() == b.keys() and all(abs(a[k] - b[k]) < 1e-12 for k in a)
    assert _merge(zip(vi[2], li[2], w[2])) == {(2, 2): 1.0}     # a measured pair is itself
    for q in np.column_stack([np.linspace(0, 89, 20), np.linspace(0, 359, 20)]):
        i1, w1 = barycentric_weights(LIGHTS, q)
        i2, w2 = barycentric_table(LIGHTS, q[None])
        assert np.array_equal(i1, i2[0]) and np.allclose(w1, w2[0])


def test_sparse_views_use_their_own_lights_and_never_read_the_unmeasured():
    rng = np.random.default_rng(0)
    btf = rng.random((6, 6, 2, 2, 3)).astype(np.float32)
    measured = np.ones((6, 6), bool)
    measured[1, [0, 2]] = False          # view 1 lacks two lights
    measured[5] = False                  # view 5 was not measured at all
    btf[~measured] = np.nan
    vi, li, w = sparse_weights(measured, VIEWS, LIGHTS, [[25.0, 20.0]], [[20.0, 10.0]], views_present=None)
    assert all(measured[v, l] for v, l in zip(vi[0], li[0]))
    out = interpolate_sparse(btf, measured, VIEWS, LIGHTS, [[25.0, 20.0], [10.0, 300.0]], [[20.0, 10.0], [50.0, 60.0]])
    assert np.isfinite(out).all()
    # with the whole view table present, a query needing the unmeasured view 5 is refused
    with pytest.raises(ModelError, match="no measured image"):
        interpolate_sparse(btf, measured, VIEWS, LIGHTS, [[58.0, 45.0]], [[20.0, 10.0]], views_present=np.ones(6, bool))


def test_cosine_interpolation_is_exact_for_a_lambertian_surface():
    albedo = np.array([0.2, 0.5, 0.7], np.float32)
    cos = dirs_to_vectors(LIGHTS)[:, 2].astype(np.float32)
    btf = np.broadcast_to(cos[None, :, None, None, None] * albedo, (6, 6, 1, 1, 3)).copy()
    q_l = np.array([[25.0, 80.0], [55.0, 200.0]])
    out = interpolate_sparse(btf, np.ones((6, 6), bool), VIEWS, LIGHTS, [[20.0, 0.0]] * 2, q_l)
    want = dirs_to_vectors(q_l)[:, 2, None] * albedo
    assert np.allclose(out[:, 0, 0], want, rtol=1e-5)
    plain = interpolate_sparse(btf, np.ones((6, 6), bool), VIEWS, LIGHTS, [[20.0, 0.0]] * 2, q_l, cosine=False)
    assert not np.allclose(plain[:, 0, 0], want, rtol=1e-3)


def test_spread_subset_is_nested_and_spread():
    d = np.column_stack([np.degrees(np.arccos(np.linspace(1, 0.1, 200))), np.arange(200) * 137.5 % 360])
    a, b = spread_subset(d, 10), spread_subset(d, 25)
    assert list(b[:10]) == list(a) and len(set(b)) == 25
    v = dirs_to_vectors(d[b])
    ang = np.degrees(np.arccos(np.clip(v @ v.T, -1, 1))) + 1e3 * np.eye(25)
    rng = np.random.default_rng(1)
    r = dirs_to_vectors(d[rng.choice(200, 25, replace=False)])
    ang_r = np.degrees(np.arccos(np.clip(r @ r.T, -1, 1))) + 1e3 * np.eye(25)
    assert ang.min() > 1.5 * ang_r.min()          # farther apart than a random subset
    assert spread_subset(d, 500).size == 200
    # a repeated direction (two poses at the pole, a direction listed twice) is never taken twice
    # before every other direction, and no index is taken twice
    rep = np.vstack([[[0.0, 0.0], [0.0, 180.0]], d[1:21], d[5:6]])
    every = spread_subset(rep, len(rep))
    assert sorted(every) == list(range(len(rep))) and every[0] == 0
    assert set(every[-2:]) == {1, len(rep) - 1}
    start = spread_subset(rep, len(rep), chosen=[3])
    assert start[0] == 3 and sorted(start) == list(range(len(rep)))
