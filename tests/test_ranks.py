"""Windows shared by processes under torchrun: the same mesh, byte for byte, as one process."""
import pytest
import os
import re
import subprocess
import sys

import numpy as np


def _sphere_file(tmp_path):
    """8 000 points of a half sphere: an open cloud, which one process too meshes in windows (a closed
    object's cloud would be routed to one grid of the object model)."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(16000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p = p[p[:, 2] > 0][:8000]
    path = tmp_path / "sphere.xyz"
    np.savetxt(path, np.c_[p, p])
    return path


def _run(args, env_extra=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env_extra or {})}
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)


@pytest.mark.slow
def test_two_processes_give_the_mesh_of_one(tmp_path):
    cloud = _sphere_file(tmp_path)
    # --model object: a closed sphere keeps its windows (the default would move it to one grid in one process)
    scene = ["reconstruct", str(cloud), "--voxel-size", "0.05", "--window", "32", "--overlap", "8", "--model", "object"]
    one = _run([sys.executable, "-m", "npsr", *scene, "-o", str(tmp_path / "one.ply")])
    assert one.returncode == 0, one.stderr
    two = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
                "-m", "npsr", *scene, "-o", str(tmp_path / "two.ply")])
    assert two.returncode == 0, two.stderr
    assert "shared by 2 processes" in two.stdout and two.stdout.count("->") == 2  # one summary line, rank 0's
    assert (tmp_path / "one.ply").read_bytes() == (tmp_path / "two.ply").read_bytes()


@pytest.mark.slow
def test_a_single_grid_under_torchrun_is_refused_by_one_line_and_exit_2_on_each_rank(tmp_path):
    cloud = _sphere_file(tmp_path)
    r = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
              "-m", "npsr", "reconstruct", str(cloud), "-o", str(tmp_path / "m.ply")])
    ours = [line for line in r.stderr.splitlines() if line.startswith("npsr:")]
    assert r.returncode == 1 and len(ours) == 1 and "add --voxel-size" in ours[0], r.stderr  # rank 0's line only
    assert re.findall(r"exitcode\s+:\s+(-?\d+) \(pid", r.stderr) == ["2", "2"], r.stderr  # torchrun's report of both ranks
    assert not (tmp_path / "m.ply").exists()
