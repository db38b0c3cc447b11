"""The order search stops at its CPU deadline within a few steps, however long one step takes, and
leaves the time its last exact assignment needs (virtual clocks)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from btfrig.acquisition import tour


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _SlowPath:
    """A path whose every improvement step costs 0.1 s of the clock and changes nothing."""

    def __init__(self, clock):
        self.clock = clock
        self.calls = 0

    def improve(self, a, nb, nbd):
        self.calls += 1
        self.clock.t += 0.1
        return []


def test_the_local_search_stops_within_16_steps_of_its_deadline(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(tour.time, "process_time", clock)
    path = _SlowPath(clock)
    n = 1000
    queue = deque(range(n))
    work = [0]
    tour._local_search(path, np.zeros((n, 0), int), np.zeros((n, 0)), queue, np.ones(n, bool), work,
                       limit=10**9, deadline=1.0)
    assert "wall clock" in work
    # past the deadline after 10 steps (1.0 s), stopped at the next multiple of 16: 1.6 s at most
    # (it checked every 256 steps: 25.6 s, 24.6 s late)
    assert path.calls == 16 and clock.t <= 1.6 + 1e-9


@pytest.mark.slow
def test_the_large_search_leaves_time_for_its_first_assignment(monkeypatch):
    # the large graphs' search (forced here on a 56-node graph) ends a round with the exact
    # assignment, 10 ms per node on this virtual clock: the first round's search must stop early
    # enough for it (the assignment's time was guessed as half the setup's, 0 here: the search ran
    # to the deadline and the assignment ended 0.44 s past it)
    from pathlib import Path

    from btfrig.acquisition.planner import group_nodes, solve_steps
    from btfrig.acquisition.schedule import Schedule
    from btfrig.core.config import validate_config
    from btfrig.rig.config import load_rig_config
    from btfrig.rig.kinematics import Kinematics

    kin = Kinematics(load_rig_config(Path(__file__).resolve().parents[2] / "configs" / "sim-rig.toml"))
    sched = validate_config({"name": "g", "views": {"kind": "uniform", "n": 8, "max_theta_deg": 70.0},
                             "lights": {"kind": "uniform", "n": 8, "max_theta_deg": 70.0},
                             "exposure": {"bracket_s": [0.01]}}, Schedule)
    C, _, _ = solve_steps(kin, sched.steps())
    _, cands, coefs = group_nodes(C, C.solved())
    g = tour.Graph(kin.motion, kin.motion.home.copy(), cands, coefs, 0.0)
    assert g.n == 56
    clock = _Clock()

    def tick():
        clock.t += 1e-3                       # every look at the clock: the work goes on
        return clock.t

    real_assign = tour.assign

    def slow_assign(graph, order):
        clock.t += 0.01 * len(order)
        return real_assign(graph, order)

    monkeypatch.setattr(tour.time, "process_time", tick)
    monkeypatch.setattr(tour, "assign", slow_assign)
    monkeypatch.setattr(tour, "DENSE_MAX", 10)
    best = tour.solve(g, 100.0, deadline_cpu=1.0)
    assert best.stats["stopped_by"] == "wall clock" and sorted(best.order) == list(range(g.n))
    assert clock.t <= 1.0, clock.t
