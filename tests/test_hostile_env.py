"""Hostile environments: torchrun's variables, the memory budget, thread counts, signals mid-run, and
the folders and files a refused or killed run leaves behind. Each case is met as a user meets it: the
CLI in this process (``npsr.cli.main``), or a real process sent a real signal."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict

import numpy as np
import pytest
import torch

from npsr.cli import main
from npsr.common import threads
from npsr.common.checks import memory_budget
from npsr.errors import NpsrError
from npsr.training.train import TrainConfig, train

from conftest import sphere_cloud

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
RANK_VARS = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT", "NPSR_RENDEZVOUS_TIMEOUT", "NPSR_MEMORY_BUDGET")


@pytest.fixture
def cloud(tmp_path, monkeypatch):
    for k in RANK_VARS:
        monkeypatch.delenv(k, raising=False)
    p, n = sphere_cloud(2000)
    np.savez(tmp_path / "c.npz", points=p, normals=n)
    return tmp_path / "c.npz"


def _one_error(capsys, code, words):
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("npsr: error: "), (code, err)
    assert all(w in lines[0] for w in words), lines[0]
    return lines[0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scene(cloud, out):
    return ["reconstruct", str(cloud), "-o", str(out), "--voxel-size", "0.05", "--window", "32", "--overlap", "8",
            "--method", "dpsr"]


# torchrun's variables: checked before any work, each error naming the variable

@pytest.mark.parametrize("env, words", [
    ({"WORLD_SIZE": "abc"}, ["WORLD_SIZE", "'abc'"]),
    ({"WORLD_SIZE": "0"}, ["WORLD_SIZE", "from 1"]),
    ({"WORLD_SIZE": "-2"}, ["WORLD_SIZE"]),
    ({"WORLD_SIZE": "1.5"}, ["WORLD_SIZE"]),
    ({"WORLD_SIZE": "99999999999"}, ["WORLD_SIZE"]),
    ({"WORLD_SIZE": "2", "RANK": "0"}, ["MASTER_ADDR", "not set", "torchrun"]),
    ({"WORLD_SIZE": "2"}, ["RANK", "not set"]),
    ({"WORLD_SIZE": "2", "RANK": "5", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29400"}, ["RANK", "0 to 1", "'5'"]),
    ({"WORLD_SIZE": "2", "RANK": "-1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29400"}, ["RANK"]),
    ({"WORLD_SIZE": "1", "RANK": "1"}, ["RANK", "0 to 0"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "7", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29400"}, ["LOCAL_RANK"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": " ", "MASTER_PORT": "29400"}, ["MASTER_ADDR"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1"}, ["MASTER_PORT", "must be set"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "70000"}, ["MASTER_PORT", "65535"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "http"}, ["MASTER_PORT"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29400",
      "NPSR_RENDEZVOUS_TIMEOUT": "soon"}, ["NPSR_RENDEZVOUS_TIMEOUT"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29400",
      "NPSR_RENDEZVOUS_TIMEOUT": "inf"}, ["NPSR_RENDEZVOUS_TIMEOUT"]),
    ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29400",
      "NPSR_RENDEZVOUS_TIMEOUT": "0"}, ["NPSR_RENDEZVOUS_TIMEOUT"]),
], ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()) if isinstance(v, dict) else None)
def test_a_bad_torchrun_variable_is_one_line_before_any_work(env, words, cloud, tmp_path, monkeypatch, capsys):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    t = time.monotonic()
    code = main(_scene(cloud, tmp_path / "m.ply"))
    _one_error(capsys, code, words)
    assert time.monotonic() - t < 10 and not (tmp_path / "m.ply").exists()


def test_an_empty_world_size_is_one_process(cloud, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "")
    monkeypatch.setenv("RANK", "")
    assert main(_scene(cloud, tmp_path / "m.ply")) == 0, capsys.readouterr().err
    assert "shared by" not in capsys.readouterr().out


@pytest.mark.parametrize("rank, words", [("1", ["rank 1 found no process 0", "within 1 s", "NPSR_RENDEZVOUS_TIMEOUT"]),
                                         ("0", ["only 1 of the 2 processes", "within 1 s"])])
def test_the_meeting_of_the_processes_is_bounded(rank, words, cloud, tmp_path, monkeypatch, capsys):
    """Rank 1 with no rank 0, and rank 0 with no rank 1: one line after NPSR_RENDEZVOUS_TIMEOUT, not a hang."""
    for k, v in {"WORLD_SIZE": "2", "RANK": rank, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port()),
                 "NPSR_RENDEZVOUS_TIMEOUT": "1"}.items():
        monkeypatch.setenv(k, v)
    t = time.monotonic()
    code = main(_scene(cloud, tmp_path / "m.ply"))
    _one_error(capsys, code, words)
    assert time.monotonic() - t < 8
    import torch.distributed as dist
    assert not dist.is_initialized()


@pytest.mark.slow  # a subprocess, torchrun or a training (CI runs -m slow)
def test_a_signal_reaches_a_process_waiting_for_the_others(cloud, tmp_path):
    """Rank 0 waiting for a rank 1 that never comes ends at once on SIGTERM, with one line (torch's own
    wait would hold the signal back until its timeout, and torchrun kills a worker after 30 s)."""
    port = _free_port()
    env = {**ENV, "WORLD_SIZE": "2", "RANK": "0", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port),
           "NPSR_RENDEZVOUS_TIMEOUT": "300"}
    proc = subprocess.Popen([sys.executable, "-m", "npsr", *_scene(cloud, tmp_path / "m.ply")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:  # until rank 0's store listens: then it waits for rank 1
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.05)
        time.sleep(0.3)
        t = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=20)[1]
        assert time.monotonic() - t < 5
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 128 + signal.SIGTERM and err.strip() == "npsr: terminated by SIGTERM", err


@pytest.mark.slow  # a subprocess, torchrun or a training (CI runs -m slow)
def test_a_command_that_shares_no_work_is_refused_under_torchrun_by_rank_0_alone(tmp_path):
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "-m", "npsr",
                        "demo", "--out-dir", str(tmp_path / "demo")], capture_output=True, text=True, env=ENV, timeout=300)
    ours = [line for line in r.stderr.splitlines() if line.startswith("npsr:")]
    assert len(ours) == 1 and "npsr demo runs in one process" in ours[0] and "without torchrun" in ours[0], r.stderr
    import re
    assert re.findall(r"exitcode\s+:\s+(-?\d+) \(pid", r.stderr) == ["2", "2"], r.stderr
    assert not (tmp_path / "demo").exists()


# the memory budget

@pytest.mark.parametrize("value", ["1e308", "1e400", "inf", "-inf", "nan", "-1", "0", "2e6", "abc", "4 GiB", "0x10"])
def test_a_bad_memory_budget_in_the_environment_is_one_line(value, cloud, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("NPSR_MEMORY_BUDGET", value)
    _one_error(capsys, main(_scene(cloud, tmp_path / "m.ply")), ["NPSR_MEMORY_BUDGET"])


@pytest.mark.parametrize("value", ["1e308", "inf", "nan", "2e6", "0", "-3"])
def test_a_bad_max_memory_is_one_line(value, cloud, tmp_path, capsys):
    code = main(["reconstruct", str(cloud), "-o", str(tmp_path / "m.ply"), "--method", "dpsr", "--resolution", "32",
                 "--max-memory", value])
    _one_error(capsys, code, ["--max-memory"])


def test_the_budget_is_bounded_in_the_api_too():
    with pytest.raises(NpsrError, match="max_memory.*1 PiB"):
        memory_budget(1e308)
    assert memory_budget(1024.0) == (2 ** 40, "`max_memory`")


# thread counts: capped at the cores, with a note

def test_threads_past_the_cores_are_capped_with_a_note(cloud, tmp_path, capsys):
    cores = len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    with pytest.warns(UserWarning, match=f"`threads` 4096 is more than the {cores} cores"):
        with threads.limited_threads(4096) as n:
            assert n == cores and torch.get_num_threads() == cores
    assert torch.get_num_threads() == before
    code = main(["reconstruct", str(cloud), "-o", str(tmp_path / "m.ply"), "--method", "dpsr", "--resolution", "32",
                 "--threads", "4096"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 0 and err == [f"npsr: warning: --threads 4096 is more than the {cores} cores this process may use: "
                                 f"using {cores}"], err


@pytest.mark.slow  # a subprocess, torchrun or a training (CI runs -m slow)
def test_training_threads_and_workers_past_the_cores_are_capped(tmp_path, train_cache):
    cores = len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    cfg = _cfg(tmp_path / "run", train_cache).override(["threads=4096", "workers=1024"])
    try:
        with pytest.warns(UserWarning) as seen:
            train(cfg)
        assert torch.get_num_threads() == cores
    finally:
        torch.set_num_threads(before)
    notes = sorted(str(w.message) for w in seen if "cores" in str(w.message))
    assert notes == [f"threads 4096 is more than the {cores} cores this process may use: using {cores}",
                     f"workers 1024 is more than the {cores} cores this process may use: using {cores}"], notes
    assert json.loads((tmp_path / "run" / "config.json").read_text())["workers"] == cores


# signals during a windowed run: the scratch folder goes, one line, exit 128 + the signal

def _default_signals() -> None:
    """The child's signals at their defaults: a test run from ``nohup`` or as a background job of a
    script inherits SIGHUP, or SIGINT and SIGQUIT, ignored, and npsr keeps an ignored signal ignored."""
    for name in ("SIGHUP", "SIGINT", "SIGQUIT", "SIGTERM"):
        signal.signal(getattr(signal, name), signal.SIG_DFL)


def _windowed(tmp_path, tiny_weights, voxel="0.002", preexec=_default_signals, half=False):
    p, n = sphere_cloud(40000 if half else 20000)
    keep = p[:, 2] > 0 if half else slice(None)  # half a sphere: an open cloud, meshed in windows at any voxel size
    np.savez(tmp_path / "c.npz", points=p[keep], normals=n[keep])
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "npsr", "reconstruct", str(tmp_path / "c.npz"), "-o", str(tmp_path / "m.ply"),
                             "--voxel-size", voxel, "--window", "32", "--overlap", "8", "--weights", str(tiny_weights),
                             "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**ENV, "TMPDIR": str(tmp), "NPSR_MEMORY_BUDGET": "0.3"}, preexec_fn=preexec)  # fields on disk
    mark = "npsr_scene_*" if half else "npsr_scene_*/*.npy"  # the scratch folder, or a window written in it
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp.glob(mark)):
        time.sleep(0.005)
    assert list(tmp.glob(mark)), "no window was written"
    return proc, tmp


@pytest.mark.slow
@pytest.mark.parametrize("signals", [("SIGHUP",), ("SIGQUIT",), ("SIGINT",), ("SIGTERM", "SIGHUP", "SIGTERM")])
def test_a_signal_during_the_windows_removes_the_scratch_folder(signals, tmp_path, tiny_weights):
    proc, tmp = _windowed(tmp_path, tiny_weights)
    for name in signals:  # more signals during the cleanup do not cut it short
        proc.send_signal(getattr(signal, name))
    out, err = proc.communicate(timeout=60)
    first = signal.Signals(proc.returncode - 128)  # signals pending together are handled lowest number first
    assert first.name in signals, (proc.returncode, err)
    line = "npsr: interrupted" if first == signal.SIGINT else f"npsr: terminated by {first.name}"
    assert err.strip().splitlines() == [line], err
    assert not list(tmp.iterdir()) and not (tmp_path / "m.ply").exists()


@pytest.mark.slow  # a subprocess, torchrun or a training (CI runs -m slow)
def test_a_sighup_that_nohup_ignores_stays_ignored(tmp_path, tiny_weights):
    proc, tmp = _windowed(tmp_path, tiny_weights, voxel="0.006", half=True,
                          preexec=lambda: (_default_signals(), signal.signal(signal.SIGHUP, signal.SIG_IGN)))
    proc.send_signal(signal.SIGHUP)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and "-> " in out, err
    assert (tmp_path / "m.ply").stat().st_size > 0 and not list(tmp.iterdir())


# leftovers: a refused run makes nothing; a run deletes only the temporary files a run made

def _cfg(out, cache, steps=1) -> TrainConfig:
    return TrainConfig(out=str(out), cache=str(cache), shapes=3, walled=0, val_shapes=1, steps=steps, batch=2, resolution=32,
                       val_every=5, ckpt_every=1, max_points=3000, workers=1, threads=1, surface_points=4000).override(
        ["model.width=4", "model.modes=3", "model.proj_hidden=4"])


def test_a_refused_training_leaves_no_folder_and_no_lock(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not weights\n")
    cfg = asdict(_cfg(tmp_path / "new" / "a" / "run", tmp_path / "new" / "cache"))  # refused before any data is read
    cfg["init"] = str(tmp_path / "notes.txt")
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    _one_error(capsys, main(["train", "--config", str(tmp_path / "c.json")]), ["notes.txt"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "notes.txt"]
    (tmp_path / "mine").mkdir()  # the user's own folder stays as it was, without a lock file in it
    (tmp_path / "mine" / ".log.jsonl.npsr-0badc0de.tmp").write_text("the user's\n")
    cfg["out"] = str(tmp_path / "mine")
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    _one_error(capsys, main(["train", "--config", str(tmp_path / "c.json")]), ["notes.txt"])
    assert [p.name for p in (tmp_path / "mine").iterdir()] == [".log.jsonl.npsr-0badc0de.tmp"]


def test_a_refused_ablation_leaves_no_folder(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not weights\n")
    code = main(["ablate", "--out", str(tmp_path / "abl" / "x"), "--steps", "1", "--cache", str(tmp_path / "abl" / "cache"),
                 "--set", f"init={tmp_path / 'notes.txt'}"])
    _one_error(capsys, code, ["notes.txt"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


_TORN = """
import json, os, sys
from npsr.training.train import TrainConfig, train
replace = os.replace
os.replace = lambda src, dst: os._exit(9) if str(dst).endswith("config.json") else replace(src, dst)  # killed mid-write
train(TrainConfig.from_dict(json.load(open(sys.argv[1]))))
"""


@pytest.mark.slow  # a subprocess, torchrun or a training (CI runs -m slow)
def test_a_kills_torn_write_goes_and_a_users_file_of_that_name_stays(tmp_path, train_cache, capsys):
    out = tmp_path / "run"
    cfg = _cfg(out, train_cache)
    (tmp_path / "c.json").write_text(json.dumps(asdict(cfg)))
    r = subprocess.run([sys.executable, "-c", _TORN, str(tmp_path / "c.json")], capture_output=True, text=True, env=ENV,
                       timeout=300)
    torn = [p.name for p in out.glob(".config.json.npsr-*.tmp")]
    assert r.returncode == 9 and len(torn) == 1, (r.returncode, r.stderr[-2000:])
    mine = out / ".config.json.npsr-0123abcd.tmp"  # named as npsr names its temporary files
    mine.write_bytes(b"the user's")
    assert main(["train", "--config", str(tmp_path / "c.json")]) == 0, capsys.readouterr().err
    assert not (out / torn[0]).exists() and mine.read_bytes() == b"the user's"
    assert (out / "model.safetensors").exists()
