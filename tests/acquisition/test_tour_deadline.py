"""The order search stops at its CPU deadline within a few steps, however long one step takes
(a virtual clock: each improvement step advances it by 0.1 s)."""

from __future__ import annotations

from collections import deque

import numpy as np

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
