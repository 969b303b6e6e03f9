"""Faults: determinism across runs and thread counts, SIGKILL then resume, torn writes, a full disk."""
import errno
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from safetensors.numpy import load_file

from npsr.cli import main
from npsr.io import write_atomic, write_cloud_ply
from npsr.train import TrainConfig, train

from conftest import sphere_cloud

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "npsr", *map(str, args)], capture_output=True, text=True, timeout=300,
                          env=ENV, **kw)


def test_same_mesh_bytes_run_after_run_and_with_1_or_2_threads(tmp_path):
    p, n = sphere_cloud(3000)
    p = p * [1.0, 0.7, 0.5]  # an ellipsoid, so that the mesh is not symmetric
    src = tmp_path / "in.ply"
    write_cloud_ply(p, n, src)
    outs = []
    for i, threads in enumerate([1, 2, 1, 2]):
        out = tmp_path / f"o{i}.ply"
        r = _run("reconstruct", src, "-o", out, "--resolution", 48, "--threads", threads)
        assert r.returncode == 0, r.stderr
        outs.append(out.read_bytes())
    assert len(outs[0]) > 10_000
    assert all(o == outs[0] for o in outs[1:])


def _cfg(tmp_path, out, cache, steps=10) -> TrainConfig:
    return TrainConfig(out=str(tmp_path / out), cache=str(cache), shapes=3, val_shapes=1, steps=steps, batch=2,
                       val_every=5, ckpt_every=1, max_points=3000, workers=1, threads=1, surface_points=4000).override(
        ["model.width=4", "model.modes=3", "model.proj_hidden=4"])


def _losses(out):
    """The last logged loss of every step (a resumed run logs the steps after its checkpoint again)."""
    rows = {}
    for line in (out / "log.jsonl").read_text().splitlines():
        row = json.loads(line)
        rows[row["step"]] = row["loss"]
    return [rows[k] for k in sorted(rows)]


def _kill_when(proc, path, rows, extra_s):
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if path.exists() and len(path.read_text().splitlines()) >= rows:
            time.sleep(extra_s)
            break
        time.sleep(0.01)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    return proc.returncode


def test_sigkill_at_any_moment_then_resume_gives_the_same_run(tmp_path, train_cache):
    whole = _cfg(tmp_path, "whole", train_cache)
    train(whole)
    killed = _cfg(tmp_path, "killed", train_cache)
    cfg_file = tmp_path / "killed.json"
    from dataclasses import asdict
    cfg_file.write_text(json.dumps(asdict(killed)))
    log = tmp_path / "killed" / "log.jsonl"
    codes = []
    for rows, extra in [(1, 0.0), (3, 0.013), (6, 0.031)]:  # kills land in steps, writes and validation
        proc = subprocess.Popen([sys.executable, "-m", "npsr", "train", "--config", str(cfg_file)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
        codes.append(_kill_when(proc, log, rows, extra))
    assert -signal.SIGKILL in codes  # at least one run was really killed mid-way
    r = _run("train", "--config", cfg_file)
    assert r.returncode == 0, r.stderr
    assert not list((tmp_path / "killed").glob(".*.tmp"))
    assert _losses(tmp_path / "killed") == pytest.approx(_losses(tmp_path / "whole"), rel=1e-6, abs=1e-8)
    a = load_file(str(tmp_path / "whole" / "model.safetensors"))
    b = load_file(str(tmp_path / "killed" / "model.safetensors"))
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


_WRITER = """
import sys
from npsr.io import write_atomic
i = 0
while True:
    write_atomic(sys.argv[1], bytes([i % 2]) * (8 << 20))
    i += 1
    print(i, flush=True)
"""


def test_a_kill_during_a_write_never_leaves_a_torn_file(tmp_path):
    target = tmp_path / "ckpt.bin"
    for delay in (0.05, 0.17, 0.33):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(target)], stdout=subprocess.PIPE, env=ENV)
        proc.stdout.readline()  # one whole write done
        time.sleep(delay)
        proc.kill()
        proc.wait()
        data = target.read_bytes()
        assert len(data) == 8 << 20 and data in (b"\0" * (8 << 20), b"\1" * (8 << 20))


def _no_space(*_):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_is_a_clear_error_and_replaces_nothing(tmp_path, monkeypatch, capsys):
    p, n = sphere_cloud(2000)
    src = tmp_path / "in.ply"
    write_cloud_ply(p, n, src)
    out = tmp_path / "out.ply"
    write_atomic(out, b"old mesh")
    monkeypatch.setattr("npsr.io.os.fsync", _no_space)
    code = main(["reconstruct", str(src), "-o", str(out), "--resolution", "16", "--method", "dpsr"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no space left" in err[0], err
    assert out.read_bytes() == b"old mesh" and not list(tmp_path.glob(".*.tmp"))


def test_a_full_disk_stops_training_with_a_clear_message(tmp_path, train_cache, monkeypatch, capsys):
    cfg = _cfg(tmp_path, "full", train_cache, steps=3)
    train(cfg, stop_at=1)
    before = (tmp_path / "full" / "ckpt.safetensors").read_bytes()
    cfg_file = tmp_path / "full.json"
    from dataclasses import asdict
    cfg_file.write_text(json.dumps(asdict(cfg)))
    monkeypatch.setattr("npsr.io.os.fsync", _no_space)
    code = main(["train", "--config", str(cfg_file)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("npsr:")]
    assert code == 2 and len(err) == 1 and "no space left" in err[0], err
    assert (tmp_path / "full" / "ckpt.safetensors").read_bytes() == before  # the last checkpoint is intact
