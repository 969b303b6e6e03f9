"""The benchmarks' one timer: the median wall time of repeated calls after a warm-up."""
from __future__ import annotations

import math
import statistics
import time


def median_seconds(f, repeats: int, once_after: float = math.inf) -> float:
    """Median seconds of ``repeats`` calls of ``f`` after one warm-up call; a warm-up longer than
    ``once_after`` seconds is returned alone (large cases are timed once)."""
    t = time.perf_counter()
    f()
    first = time.perf_counter() - t
    if first > once_after:
        return first
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)
