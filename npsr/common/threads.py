"""Thread counts that hold up on a busy machine.

Torch's intra-op threads meet at a barrier after each parallel region, so one thread that another
process keeps off its core stalls all of them: on a loaded CPU fewer threads finish sooner
(docs/design.md, "Threads under load"). ``free_cores`` counts the cores that no other runnable
task holds now, from the kernel's count of runnable tasks; ``limited_threads`` runs a block with at
most that many torch threads (and BLAS threads) and puts the counts back afterwards.
"""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from typing import Iterator


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def _runnable() -> int | None:
    """Runnable tasks on the machine now (this one included), or None where the kernel does not say."""
    try:
        with open("/proc/loadavg") as f:
            return int(f.read().split()[3].split("/")[0])
    except (OSError, IndexError, ValueError):
        return None


def _own_runnable() -> int:
    """This process's threads that are runnable now (torch's idle workers may still be spinning)."""
    count = 0
    try:
        for t in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{t}/stat") as f:
                count += f.read().rsplit(")", 1)[1].split()[0] == "R"
    except (OSError, IndexError):
        return 1
    return max(1, count)


def free_cores(samples: int = 3, interval: float = 0.005) -> int:
    """Cores not held by other processes' runnable tasks (at least 1; all of them where this cannot
    be read). The fewest other tasks over ``samples`` readings ``interval`` seconds apart counts."""
    cores = _cores()
    seen = []
    for i in range(samples):
        own = _own_runnable()
        r = _runnable()
        if r is None:
            return cores
        seen.append(r - own)  # this process's own threads are not competition
        if i + 1 < samples:
            time.sleep(interval)
    return max(1, cores - max(0, min(seen)))


THREAD_ENV = {"OMP_NUM_THREADS": r"[1-9][0-9]{0,5}(,[1-9][0-9]{0,5})*",  # OpenMP's: a count per nesting level
              "MKL_NUM_THREADS": r"[1-9][0-9]{0,5}", "OPENBLAS_NUM_THREADS": r"[1-9][0-9]{0,5}"}


def check_thread_env() -> None:
    """Refuse a thread count in the environment that torch's and numpy's libraries would not read (OpenMP
    prints a line and ignores it, MKL's makes torch take one thread): before they are loaded."""
    import re
    from npsr.errors import NpsrError
    for name, pattern in THREAD_ENV.items():
        value = os.environ.get(name)
        if value is None or (not value.strip() and name != "OMP_NUM_THREADS"):
            continue
        if not re.fullmatch(pattern, value.strip()):
            raise NpsrError(f"{name} must be a whole number of threads above 0, got {value!r}: fix it or unset it")


def cap_at_cores(count: int, name: str = "`threads`") -> int:
    """``count``, or the cores this process may run on (``os.sched_getaffinity``) where it asks for
    more, with a warning that names ``name``: threads past the cores only wait for one another at
    torch's barriers (and thousands of them cannot even be started)."""
    cores = _cores()
    if count > cores:
        import warnings
        warnings.warn(f"{name} {count} is more than the {cores} cores this process may use: using {cores}", stacklevel=2)
        return cores
    return count


@contextmanager
def limited_threads(threads: int | str | None) -> Iterator[int]:
    """Run the block with ``threads`` torch threads, and as many BLAS threads for numpy and scipy
    ("auto": ``free_cores``, never more than torch's own setting; None: both settings untouched; a
    count above the cores is cut to them, ``cap_at_cores``); yields the count used."""
    import torch
    before = torch.get_num_threads()
    if threads is None:
        yield before
        return
    if threads == "auto":
        n = min(before, free_cores())
    else:
        from npsr.common.checks import check_count
        n = cap_at_cores(check_count("`threads`", threads, 1, 4096))
    from threadpoolctl import threadpool_limits
    torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n, user_api="blas"):  # numpy's and scipy's BLAS meet at barriers too
            yield n
    finally:
        torch.set_num_threads(before)
