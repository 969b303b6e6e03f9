"""The benchmarks' one timer (the median wall time of repeated calls after a warm-up) and their one
competing load (a CPU-bound process beside the timing, as on a busy laptop)."""
from __future__ import annotations

import math
import statistics
import subprocess
import sys
import time
from contextlib import contextmanager
from typing import Iterator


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


@contextmanager
def busy_core(on: bool = True) -> Iterator[None]:
    """Run the block beside one CPU-bound process (a pure-Python busy loop), or alone if not ``on``;
    the process is stopped afterwards, whatever the block raises."""
    if not on:
        yield
        return
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it take its core
        yield
    finally:
        busy.kill()
        busy.wait()
