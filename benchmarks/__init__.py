"""btfrig's benchmarks: one runner (``uv run python -m benchmarks``, see ``__main__``) over
modules that each expose ``run(size, repeats) -> list[Figure]``.

A :class:`Figure` is one timed operation on a stated input, repeated, with the peer a user would
pick instead measured side by side in the same run (``ratio`` = peer median / our median: above 1
we are faster). Use :func:`timed` to measure both.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass, field

SIZES = ("tiny", "default", "full")


@dataclass
class Figure:
    name: str                         # "<benchmark>.<operation>", unique in a run
    input: str                        # what was measured on, in words and numbers
    times: list[float]                # seconds, one per repeat
    peer: str | None = None           # what a user would use instead
    peer_times: list[float] | None = None
    extra: dict = field(default_factory=dict)   # errors, sizes, notes (JSON-able)

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def spread(self) -> float:
        """max - min over the repeats (0 for one repeat)."""
        return max(self.times) - min(self.times)

    @property
    def peer_median(self) -> float | None:
        return statistics.median(self.peer_times) if self.peer_times else None

    @property
    def ratio(self) -> float | None:
        pm = self.peer_median
        return pm / self.median if pm is not None and self.median > 0 else None

    def as_dict(self) -> dict:
        d = asdict(self)
        d.update({"repeats": len(self.times), "median_s": self.median, "spread_s": self.spread,
                  "peer_median_s": self.peer_median, "ratio": self.ratio})
        return d


def timed(fn, repeats: int, warmup: bool = False, clock=time.perf_counter):
    """Run ``fn()`` ``repeats`` times; returns (last result, list of seconds by ``clock``: wall time,
    or ``time.process_time`` for the CPU time of the whole process, every thread counted)."""
    if warmup:
        fn()
    out, times = None, []
    for _ in range(max(1, repeats)):
        t0 = clock()
        out = fn()
        times.append(clock() - t0)
    return out, times
