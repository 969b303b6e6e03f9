"""Distributed training: torchrun with 2 CPU processes (gloo) follows the one-process run."""
import json
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest
from safetensors.numpy import load_file

from npsr.training.train import TrainConfig, train

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)


def _cfg(tmp_path, out, cache):
    return TrainConfig(out=str(tmp_path / out), cache=str(cache), shapes=3, walled=0, val_shapes=1, steps=6, batch=4, resolution=32,
                       val_every=100, ckpt_every=3, max_points=3000, workers=1, threads=2, surface_points=4000).override(
        ["model.width=4", "model.modes=3", "model.proj_hidden=4", "model.dropout=0.0"])


def _losses(out):
    return [json.loads(line)["loss"] for line in (out / "log.jsonl").read_text().splitlines()]


def test_two_gloo_processes_give_the_one_process_trajectory(tmp_path, train_cache):
    train(_cfg(tmp_path, "one", train_cache))
    cfg = _cfg(tmp_path, "two", train_cache)
    (tmp_path / "two.json").write_text(json.dumps(asdict(cfg)))
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
                        "-m", "npsr", "train", "--config", str(tmp_path / "two.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    one, two = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert len(one) == len(two) == 6
    assert json.loads((tmp_path / "two" / "log.jsonl").read_text().splitlines()[0])["processes"] == 2
    assert two == pytest.approx(one, rel=1e-4, abs=1e-7)
    a = load_file(str(tmp_path / "one" / "model.safetensors"))
    b = load_file(str(tmp_path / "two" / "model.safetensors"))
    assert all(np.allclose(a[k], b[k], rtol=1e-4, atol=1e-6) for k in a)
    assert json.loads((tmp_path / "two" / "ckpt.json").read_text())["step"] == 6  # one writer, a whole checkpoint
