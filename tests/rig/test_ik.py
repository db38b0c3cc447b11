"""Vectorised inverse kinematics against the scalar inverse: every candidate reproduces its
directions, and the set contains a solution as fast to reach from home as the scalar choice."""

import numpy as np
import pytest
from btfrig.rig.config import load_rig_config
from btfrig.rig.errors import UnreachableError
from btfrig.rig.ik import forward_dirs, solve_candidates, _angle, _sph
from btfrig.rig.kinematics import Kinematics
from conftest import ROOT

from btfrig.core.directions import Direction


@pytest.mark.parametrize("rig", ["sim", "bonn03", "yale03"])
def test_candidates_match_the_scalar_inverse(rig):
    kin = Kinematics(load_rig_config(ROOT / "configs" / f"{rig}-rig.toml"))
    m = kin.motion
    rng = np.random.default_rng(11)
    n = 150
    V = np.c_[rng.uniform(0, kin.k.max_view_theta_deg, n), rng.uniform(0, 360, n)]
    L = np.c_[rng.uniform(0, kin.k.max_light_theta_deg, n), rng.uniform(0, 360, n)]
    V[:10, 0] = 0.0                     # view poles (a free family)
    L[10:15, 0] = 0.0                   # light poles
    C = solve_candidates(kin, V, L, m)
    rows = C.rows()
    # every candidate: forward model reproduces the request, inside the limits
    v_s, l_s, cam, lig = forward_dirs(kin, C.joints, C.led)
    assert np.all(_angle(v_s, _sph(V[C.step, 0], V[C.step, 1])) <= kin.k.view_tolerance_deg + 1e-9)
    assert np.all(_angle(l_s, _sph(L[C.step, 0], L[C.step, 1])) <= kin.k.light_tolerance_deg + 1e-9)
    J = C.joints
    assert np.all(np.isnan(J) | ((J >= m.lo - 1e-9) & (J <= m.hi + 1e-9)))
    for i in range(n):
        try:
            pose = kin.inverse(Direction(*V[i]), Direction(*L[i]))
        except UnreachableError:
            assert rows[i + 1] == rows[i], i
            continue
        assert rows[i + 1] > rows[i], i
        cj = C.joints[rows[i]:rows[i + 1]]
        best = float(m.cost(m.home[None, :], np.where(np.isnan(cj), m.home, cj)).min())
        if V[i, 0] > 0:                 # off the pole the scalar choice is among the candidates
            assert best <= pose.move_time_s + 1e-6, i
