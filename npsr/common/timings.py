"""Per-stage wall times of a run (``npsr reconstruct --timings``), counted from the process's start.

``StageClock`` is called with a stage's name as each stage starts, like ``progress.Stages``; the
time up to the next call (or ``stop``) is that stage's, and a name called again adds to its time
(the windows and the network alternate, window by window). The time before the first stage, from
the start of the process (interpreter start-up and imports included), is ``start-up``, so the
stages add up to the whole run.
"""
from __future__ import annotations

import os
import time

_IMPORTED = time.perf_counter()   # the fallback start where the process's own start cannot be read


def process_seconds() -> float:
    """Wall seconds since this process started (Linux: /proc/self/stat and /proc/uptime, to the clock
    tick); elsewhere, since this module was imported."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])   # field 22: start time after boot
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        age = uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _IMPORTED
    return max(age, time.perf_counter() - _IMPORTED, 0.0)


class StageClock:
    """Callable stage timer: ``clock("read")`` ends the running stage and starts "read"."""

    def __init__(self) -> None:
        self._origin = time.perf_counter() - process_seconds()   # the process's start, on perf_counter's scale
        self.times: dict[str, float] = {}       # wall seconds a stage
        self.cpu_times: dict[str, float] = {}   # CPU seconds a stage (all threads; start-up: the process's so far)
        self._name: str | None = "start-up"
        self._since, self._cpu_since = self._origin, 0.0

    def __call__(self, name: str | None) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        if self._name is not None:
            self.times[self._name] = self.times.get(self._name, 0.0) + now - self._since
            self.cpu_times[self._name] = self.cpu_times.get(self._name, 0.0) + cpu - self._cpu_since
        self._name, self._since, self._cpu_since = name, now, cpu

    def stop(self) -> float:
        """End the running stage; returns the seconds since the process started."""
        self(None)
        return self.total()

    def total(self) -> float:
        return time.perf_counter() - self._origin

    def table(self) -> str:
        """``stage_table`` of this clock, stopped first."""
        if self._name is not None:
            self.stop()
        return stage_table(self.times, self.total())


def stage_table(times: dict[str, float], total: float) -> str:
    """One line a stage in the order they ran: seconds and share of ``total``; then the total, the
    seconds since the process started."""
    width = max([len(k) for k in times] + [5])
    lines = [f"{name:<{width}}  {t:8.2f} s  {100 * t / max(total, 1e-9):5.1f} %" for name, t in times.items()]
    return "\n".join(lines + [f"{'total':<{width}}  {total:8.2f} s  (since the process started)"])
