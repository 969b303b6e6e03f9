"""Thread counts under load (npsr.common.threads)."""
import os
import subprocess
import sys
import time

import pytest
import torch

from npsr.common import threads
from npsr.errors import NpsrError


def test_free_cores_subtracts_the_other_runnable_tasks(monkeypatch):
    monkeypatch.setattr(threads, "_cores", lambda: 8)
    monkeypatch.setattr(threads, "_own_runnable", lambda: 1)
    readings = iter([4, 3, 5])                     # this process included: 3, 2 and 4 others
    monkeypatch.setattr(threads, "_runnable", lambda: next(readings))
    assert threads.free_cores(interval=0) == 6      # the fewest others count
    monkeypatch.setattr(threads, "_runnable", lambda: 40)
    assert threads.free_cores(interval=0) == 1      # never below one
    monkeypatch.setattr(threads, "_runnable", lambda: None)
    assert threads.free_cores(interval=0) == 8      # unknown: all cores


def test_a_busy_process_takes_a_core():
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert threads.free_cores() <= max(1, threads._cores() - 1)
    finally:
        busy.kill()
        busy.wait()


def test_limited_threads_restores_and_checks(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setattr(threads, "free_cores", lambda: 1)
    from threadpoolctl import threadpool_info
    blas = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    with threads.limited_threads("auto") as n:
        assert n == 1 and torch.get_num_threads() == 1
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")  # numpy's BLAS too
    assert torch.get_num_threads() == before
    assert [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"] == blas
    with threads.limited_threads(None) as n:
        assert n == before
    with pytest.raises(NpsrError, match="threads"):
        with threads.limited_threads(0):
            pass
    assert torch.get_num_threads() == before


def test_import_npsr_asks_torch_for_huge_pages_unless_told_otherwise():
    """``import npsr`` sets THP_MEM_ALLOC_ENABLE=1 for torch's allocator, and keeps a value the user set."""
    code = "import os, npsr; print(os.environ.get('THP_MEM_ALLOC_ENABLE'))"
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    for given, expected in ((None, "1"), ("0", "0")):
        e = env if given is None else env | {"THP_MEM_ALLOC_ENABLE": given}
        out = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == expected
