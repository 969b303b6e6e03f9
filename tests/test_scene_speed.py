"""What keeps a scene fast: windows only where there are points, the network skipped for windows
with too few, batched fields equal to single ones, and the stage times of ``--timings``."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import torch

from npsr.common.timings import StageClock, process_seconds, stage_table
from npsr.reconstruct import DPSR, Reconstructor
from npsr.scenes import sliding
from npsr.scenes.sliding import reconstruct_scene, scene_voxels
from npsr.scenes.windows import WINDOW_POINTS, unique_cells
import pytest

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)


def _plane(centre, size: float, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    p = np.c_[rng.uniform(-size / 2, size / 2, (count, 2)), np.zeros(count)] + centre
    return p, np.tile([0.0, 0.0, 1.0], (count, 1))


class Counting(DPSR):
    """DPSR that records the windows it is asked for."""

    def __init__(self):
        super().__init__()
        self.windows = []

    def fields(self, clouds, resolution, sigma, stage=lambda name: None):
        self.windows += [len(p) for p, _ in clouds]
        return super().fields(clouds, resolution, sigma, stage)


def test_windows_only_where_points_are():
    """Two patches 60 voxels apart: a field is made for each block that holds points, none for the
    empty blocks between and around them."""
    rng = np.random.default_rng(0)
    a, na = _plane((0, 0, 0), 2.0, 600, rng)
    b, nb = _plane((6.0, 6.0, 0), 2.0, 600, rng)
    p, n = np.r_[a, b], np.r_[na, nb]
    voxel, window, overlap = 0.1, 32, 8
    method = Counting()
    reconstruct_scene(method, p, n, voxel, window, overlap, trim=3.0, progress=False)
    stride = window - overlap
    _, g = scene_voxels(p, voxel)
    holding = unique_cells(np.floor(g).astype(np.int64) // stride)
    span = np.floor(g.max(axis=0) / stride) - np.floor(g.min(axis=0) / stride) + 1
    assert len(method.windows) == len(holding) < np.prod(span) / 2
    assert min(method.windows) >= WINDOW_POINTS


def test_a_window_with_too_few_points_skips_the_network(monkeypatch):
    """A block holding 5 points gets an empty field without a pass of the method."""
    rng = np.random.default_rng(1)
    a, na = _plane((0, 0, 0), 2.0, 800, rng)
    lone = np.array([[5.0, 5.0, 0.0]]) + rng.normal(0, 0.01, (WINDOW_POINTS // 2, 3))
    p, n = np.r_[a, lone], np.r_[na, np.tile([0.0, 0.0, 1.0], (len(lone), 1))]
    method = Counting()
    saved = []
    real_put = sliding._WindowFields.put
    monkeypatch.setattr(sliding._WindowFields, "put", lambda self, b, field: (saved.append(float(np.abs(field).max())),
                                                                             real_put(self, b, field)))
    reconstruct_scene(method, p, n, 0.1, 32, 8, trim=3.0, progress=False)
    assert len(saved) == len(method.windows) + 1 and saved.count(0.0) == 1
    assert WINDOW_POINTS // 2 not in method.windows


def test_batched_fields_are_the_single_fields():
    """A batch of windows through the network at once gives each window's own field (float round-off)."""
    torch.manual_seed(0)
    rec = Reconstructor.load(model="scene", device="cpu")
    clouds = []
    for s in range(3):
        rng = np.random.default_rng(s)
        p = rng.uniform(-0.4, 0.4, (300, 3)).astype(np.float32)
        p[:, 2] = 0.1 * s
        clouds.append((torch.as_tensor(p), torch.as_tensor(np.tile(np.float32([0, 0, 1]), (300, 1)))))
    with torch.inference_mode():
        batch = rec.fields(clouds, 24, 0.02)
        single = torch.cat([rec.field(p, n, 24, 0.02) for p, n in clouds])
    assert batch.shape == (3, 24, 24, 24)
    assert torch.allclose(batch, single, atol=1e-5)


def test_window_batch_is_one_on_the_cpu_and_bounded_by_memory():
    rec = Reconstructor.load(model="scene", device="cpu")
    assert sliding.window_batch(rec, 96) == 1
    rec.device = torch.device("cuda")  # only the batch size is read
    assert sliding.window_batch(rec, 96) == sliding.WINDOW_BATCH
    rec.max_memory = 0.3  # GiB: a 96^3 window needs about 120 MiB, so a quarter of the budget holds none
    assert sliding.window_batch(rec, 96) == 1


def test_stage_clock_adds_up_from_the_process_start():
    clock = StageClock()
    clock("read")
    time.sleep(0.02)
    clock("network")
    time.sleep(0.01)
    clock("read")
    time.sleep(0.02)
    total = clock.stop()
    assert list(clock.times) == ["start-up", "read", "network"]
    assert clock.times["read"] >= 0.04 and clock.times["network"] >= 0.01
    assert clock.times["start-up"] > 0 and abs(sum(clock.times.values()) - total) < 1e-3
    assert total <= process_seconds() + 0.02   # the process start is read to the clock tick (10 ms)
    lines = stage_table(clock.times, total).splitlines()
    assert lines[1].startswith("read") and lines[-1].startswith("total") and "since the process started" in lines[-1]


def test_cli_timings_cover_the_run(tmp_path):
    """``npsr reconstruct --timings``: a line a stage of the scene's run, and a total since the process
    started that is at least the stages' sum and the wall time the run took."""
    rng = np.random.default_rng(2)
    p, n = _plane((0, 0, 0), 4.0, 3000, rng)
    np.savez(tmp_path / "patch.npz", points=p, normals=n)
    started = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "npsr", "reconstruct", str(tmp_path / "patch.npz"), "-o", str(tmp_path / "m.ply"),
                        "--method", "dpsr", "--voxel-size", "0.1", "--window", "32", "--overlap", "8", "--trim", "3",
                        "--timings"], capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - started
    assert r.returncode == 0, r.stderr
    rows = {line.split()[0]: float(line.split()[1]) for line in r.stderr.splitlines() if " s " in line}
    for stage in ("start-up", "import", "read", "plan", "model", "denoise", "windows", "network", "extract", "trim", "write"):  # dpsr: no refine
        assert stage in rows, (stage, r.stderr)
    assert rows["total"] >= sum(v for k, v in rows.items() if k != "total") - 0.05
    assert 0.5 * wall < rows["total"] <= wall + 0.05


def test_fields_in_memory_or_on_disk_give_the_same_mesh(monkeypatch):
    """Windows kept in memory (the default where they fit) and written to the temporary folder (a tight
    budget, or torchrun) mesh to the same vertices and faces."""
    rng = np.random.default_rng(3)
    p, n = _plane((0, 0, 0), 4.0, 3000, rng)
    memory = reconstruct_scene(DPSR(), p, n, 0.1, 32, 8, trim=3.0, progress=False)
    monkeypatch.setattr(sliding, "IN_MEMORY_SHARE", 0.0)
    disk = reconstruct_scene(DPSR(), p, n, 0.1, 32, 8, trim=3.0, progress=False)
    assert np.array_equal(memory.vertices, disk.vertices) and np.array_equal(memory.faces, disk.faces)
