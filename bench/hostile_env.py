"""Hostile environments, options, launches and signals, as a user who tries to break npsr would make them.

    python bench/hostile_env.py runs/hostile_env.md [--only CLASS ...] [--cases NAME ...] [--timeout 120]

The cases of ``bench/hostile_inputs.py``'s style: ``CASES`` is a list of (class, name, builder), but a
builder here writes its files into a folder and returns a ``Run``: the arguments of ``npsr``, the
environment, an optional launcher (torchrun), a signal to send mid-run and to what, and what must
hold after (``expect``: a clean refusal, a mesh, or a clean end by the signal; no scratch folder left
in the case's TMPDIR; the case's own ``check`` of the folders). ``bench/hostile_inputs.py`` runs these
cases too. Each case is counted ``clean``, ``traceback`` (a Python traceback of npsr's, or a kill),
``hang`` (the timeout; for a signal case, no exit within ``PROMPT_S`` of the signal) or ``wrong``
(anything else: another exit code, more than one line, a leftover, no mesh).

Classes (issue 52): ``environment`` (variables npsr or its libraries read), ``options`` (thread counts,
memory budgets, training run fields), ``torchrun`` (refusals, launches and signals under torchrun),
``signals`` (signals and closed streams mid-run), ``leftovers`` (what a refused run leaves).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

PROMPT_S = 20.0  # seconds a process may take to end after a signal
TORCH_OWN = ("torchelastic_", "torchinductor_")  # torch's own folders in TMPDIR: torchrun's logs, the compile cache
                                                  # (made by torch.optim on import), not npsr's scratch
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2"]
NPSR = ["-m", "npsr"]


@dataclass
class Run:
    """One case's run: ``python -m npsr ARGV`` (after ``launcher``, e.g. torchrun) in ``env`` (None
    unsets a variable), with ``signal`` = (name, when, target) sent mid-run: when is "window" (a
    window file in TMPDIR), "file:GLOB" (a file in the case's folder) or "after:S"; target is "self",
    "group" (the whole process group, as a terminal's Ctrl-C) or "rank1" (torchrun's second worker).
    ``expect``: "error" (exit 2 and one ``npsr: error:`` line), "ok" (exit 0, ``output`` written, only
    ``npsr: warning:`` lines) or "signal" (the exit of that signal and one line)."""
    argv: list[str]
    env: dict[str, str | None] = field(default_factory=dict)
    expect: str = "error"
    launcher: list[str] = field(default_factory=list)
    signal: tuple[str, str, str] | None = None
    output: Path | None = None
    check: Callable[[], str] | None = None  # "" when all holds, else what is wrong
    preexec: Callable[[], None] | None = None
    stdout: object = subprocess.PIPE
    stderr: object = subprocess.PIPE
    setup: Callable[[], Callable[[], None]] | None = None  # made just before the run; returns its own cleanup


def _sphere(n=2000, r=0.5, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * r, v.copy()


def _cloud(d: Path, n=2000) -> Path:
    p, nrm = _sphere(n)
    np.savez(d / "c.npz", points=p, normals=nrm)
    return d / "c.npz"


def _grid(d: Path, *extra) -> list[str]:
    return ["reconstruct", str(_cloud(d)), "-o", str(d / "m.ply"), "--method", "dpsr", "--resolution", "32", *extra]


def _windows(d: Path, n=2000, voxel="0.05", *extra) -> list[str]:
    return ["reconstruct", str(_cloud(d, n)), "-o", str(d / "m.ply"), "--voxel-size", voxel, "--window", "32", "--overlap",
            "8", "--method", "dpsr", "--threads", "1", *extra]


def _long_windows(d: Path) -> list[str]:
    """A windowed run of some seconds: time to send a signal after its first window."""
    return _windows(d, 20000, "0.004")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _world(rank="1", port=None, timeout="3", **more) -> dict[str, str]:
    return {"WORLD_SIZE": "2", "RANK": rank, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port or _free_port()),
            "NPSR_RENDEZVOUS_TIMEOUT": timeout, **more}


def _nothing_in(folder: Path, *allowed: str) -> Callable[[], str]:
    def check():
        extra = sorted(p.name for p in folder.iterdir() if p.name not in allowed) if folder.exists() else []
        return f"left {extra} in {folder.name}" if extra else ""
    return check


def _absent(path: Path) -> Callable[[], str]:
    return lambda: f"left {path.name}" if path.exists() else ""


# ---- builders -------------------------------------------------------------------------------------

def env_case(env: dict, expect="error", argv=_grid) -> Callable[[Path], Run]:
    def build(d: Path) -> Run:
        return Run(argv(d), env=dict(env), expect=expect, output=d / "m.ply" if expect == "ok" else None)
    return build


def _listener(port: int):
    """A plain TCP listener on ``port`` (not torch's store): connections are made, and never answered."""
    def setup():
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen(8)
        return s.close
    return setup


def _port_case(rank: str):
    def build(d: Path) -> Run:
        port = _free_port()
        return Run(_windows(d), env=_world(rank, port), setup=_listener(port))
    return build


def _train_cfg(d: Path, out: Path, **fields) -> Path:
    cfg = {"out": str(out), "cache": str(d / "cache"), "shapes": 1, "walled": 0, "val_shapes": 1, "steps": 2, "batch": 2,
           "resolution": 32, "val_every": 100, "ckpt_every": 1, "max_points": 2000, "workers": 1, "threads": 1,
           "surface_points": 2000, "model": {"width": 4, "modes": 3, "proj_hidden": 4}, **fields}
    (d / "cfg.json").write_text(json.dumps(cfg))
    return d / "cfg.json"


def _bad_init(d: Path) -> str:
    (d / "notes.txt").write_text("not weights\n")
    return str(d / "notes.txt")


def train_case(fields: dict | Callable[[Path], dict], out="run/a", expect="error", prepare=None, check=None, env=None):
    def build(d: Path) -> Run:
        f = fields(d) if callable(fields) else dict(fields)
        if prepare:
            prepare(d)
        cfg = _train_cfg(d, d / out, **f)
        return Run(["train", "--config", str(cfg)], env=dict(env or {}), expect=expect,
                   check=(check(d) if check else _absent(d / out.split("/")[0])))
    return build


def option_case(argv: Callable[[Path], list[str]], expect="error"):
    def build(d: Path) -> Run:
        return Run(argv(d), expect=expect, output=d / "m.ply" if expect == "ok" else None)
    return build


def torchrun_case(argv: Callable[[Path], list[str]], expect="error", env=None, nproc=2, sig=None, check=None):
    def build(d: Path) -> Run:
        launcher = [*TORCHRUN[:-1], f"--nproc-per-node={nproc}"]
        return Run(argv(d), env=dict(env or {}), expect=expect, launcher=launcher, signal=sig,
                   output=d / "m.ply" if expect == "ok" else None, check=check(d) if check else None)
    return build


SMALL_BUDGET = {"NPSR_MEMORY_BUDGET": "0.3"}  # GiB: the windows' fields go to the scratch folder, not to memory


def signal_case(sig: str, when="window", target="self", argv=_long_windows, preexec=None, expect="signal", check=None,
                env=SMALL_BUDGET, **kw):
    def build(d: Path) -> Run:
        return Run(argv(d), env=dict(env), signal=(sig, when, target), expect=expect, preexec=preexec,
                   output=d / "m.ply" if expect == "ok" else None, check=check(d) if check else None, **kw)
    return build


def _cpu_limit(seconds: int):
    def limit():
        resource.setrlimit(resource.RLIMIT_CPU, (seconds, seconds + 30))
    return limit


def _ignore_hup():
    signal.signal(signal.SIGHUP, signal.SIG_IGN)


def _forged_lock(d: Path):
    """An out folder whose lock file lists a file outside it, and a user's file named like a temporary one."""
    out = d / "mine"
    out.mkdir()
    (d / "victim.npsr-0123abcd.tmp").write_text("outside\n")
    (out / ".npsr.lock").write_text("1\n../victim.npsr-0123abcd.tmp\n/etc/hostname\n")
    (out / ".model.safetensors.npsr-deadbeef.tmp").write_text("the user's\n")


def _forged_intact(d: Path):
    def check():
        lost = [p.name for p in (d / "victim.npsr-0123abcd.tmp", d / "mine" / ".model.safetensors.npsr-deadbeef.tmp")
                if not p.exists()]
        return f"deleted {lost}" if lost else ""
    return check


def _user_temp(d: Path):
    out = d / "mine"
    out.mkdir()
    (out / ".ckpt.json.npsr-0badc0de.tmp").write_text("the user's\n")


def _user_temp_intact(d: Path):
    def check():
        names = sorted(p.name for p in (d / "mine").iterdir())
        return "" if names == [".ckpt.json.npsr-0badc0de.tmp"] else f"mine holds {names}"
    return check


def _checkpointed(d: Path):
    def check():
        run = d / "run"
        torn = [p.name for p in run.rglob("*.tmp")] if run.exists() else ["no run folder"]
        if not (run / "ckpt.json").exists():
            torn.append("no checkpoint")
        return f"run: {torn}" if torn else ""
    return check


# ---- the cases --------------------------------------------------------------------------------------

E, O, T, S, L = "environment", "options", "torchrun", "signals", "leftovers"

CASES = [
    # torchrun's variables, set by hand
    (E, "world-size-arabic-digit", env_case({"WORLD_SIZE": "\u0662"})),
    (E, "world-size-hex", env_case({"WORLD_SIZE": "0x2"})),
    (E, "world-size-70000", env_case({"WORLD_SIZE": "70000"})),
    (E, "world-size-two-numbers", env_case({"WORLD_SIZE": "2 2"})),
    (E, "rank-plus-one", env_case(_world("+1"), argv=_windows)),
    (E, "local-rank-negative", env_case(_world("1", LOCAL_RANK="-1"), argv=_windows)),
    (E, "master-port-0", env_case({**_world("1"), "MASTER_PORT": "0"}, argv=_windows)),
    (E, "master-port-65536", env_case({**_world("1"), "MASTER_PORT": "65536"}, argv=_windows)),
    (E, "master-addr-with-a-space", env_case({**_world("1"), "MASTER_ADDR": "local host"}, argv=_windows)),
    (E, "master-addr-unresolvable-rank-1", env_case({**_world("1"), "MASTER_ADDR": "nosuchhost.invalid"}, argv=_windows)),
    (E, "master-addr-unresolvable-rank-0", env_case({**_world("0"), "MASTER_ADDR": "nosuchhost.invalid"}, argv=_windows)),
    (E, "master-port-taken-rank-0", _port_case("0")),
    (E, "master-port-not-a-store-rank-1", _port_case("1")),
    (E, "rendezvous-timeout-negative", env_case(_world("1", timeout="-5"), argv=_windows)),
    (E, "rendezvous-timeout-nan", env_case(_world("1", timeout="nan"), argv=_windows)),
    (E, "rendezvous-timeout-1e9", env_case(_world("1", timeout="1e9"), argv=_windows)),
    (E, "agent-store-but-no-agent", env_case(_world("0", TORCHELASTIC_USE_AGENT_STORE="True"), argv=_windows)),
    # npsr's budget and the variables of its libraries
    (E, "budget-1e-12", env_case({"NPSR_MEMORY_BUDGET": "1e-12"})),
    (E, "budget-blank", env_case({"NPSR_MEMORY_BUDGET": "   "}, expect="ok")),
    (E, "budget-minus-zero", env_case({"NPSR_MEMORY_BUDGET": "-0"})),
    (E, "budget-1048577", env_case({"NPSR_MEMORY_BUDGET": "1048577"})),
    (E, "budget-inf-for-train", train_case({}, env={"NPSR_MEMORY_BUDGET": "inf"})),
    (E, "tmpdir-missing", env_case({"TMPDIR": "/nonexistent/tmp"}, expect="ok", argv=_windows)),
    (E, "tmpdir-a-file", env_case({"TMPDIR": "/etc/hostname"}, expect="ok", argv=_windows)),
    (E, "omp-threads-abc", env_case({"OMP_NUM_THREADS": "abc"})),  # libgomp would print a line and ignore it
    (E, "omp-threads-100000", env_case({"OMP_NUM_THREADS": "100000"}, expect="ok")),
    (E, "openblas-threads-100000", env_case({"OPENBLAS_NUM_THREADS": "100000"}, expect="ok")),
    (E, "pythonwarnings-error", env_case({"PYTHONWARNINGS": "error"}, argv=lambda d: _grid(d, "--threads", "999"))),
    (E, "tqdm-mininterval-abc", env_case({"TQDM_MININTERVAL": "abc"}, expect="ok", argv=lambda d: _grid(d, "--progress", "always"))),
    (E, "home-unset", env_case({"HOME": None}, expect="ok")),
    (E, "cuda-visible-devices-abc", env_case({"CUDA_VISIBLE_DEVICES": "abc"}, argv=lambda d: _grid(d, "--device", "cuda"))),
    # thread counts, budgets and training run fields as options
    (O, "threads-3000", option_case(lambda d: _grid(d, "--threads", "3000"), expect="ok")),
    (O, "threads-4097", option_case(lambda d: _grid(d, "--threads", "4097"))),
    (O, "threads-20-digits", option_case(lambda d: _grid(d, "--threads", "99999999999999999999"))),
    (O, "threads-with-a-space", option_case(lambda d: _grid(d, "--threads", " 8"), expect="ok")),
    (O, "max-memory-1e-9", option_case(lambda d: _grid(d, "--max-memory", "1e-9"))),
    (O, "max-memory-1048577", option_case(lambda d: _grid(d, "--max-memory", "1048577"))),
    (O, "max-memory-minus-inf", option_case(lambda d: _grid(d, "--max-memory", "-inf"))),
    (O, "train-threads-5000", train_case({"threads": 5000})),
    (O, "train-workers-0", train_case({"workers": 0})),
    (O, "train-loader-workers-100000", train_case({"loader_workers": 100000})),
    (O, "ablate-set-threads-0", option_case(lambda d: ["ablate", "--out", str(d / "abl"), "--steps", "1", "--cache",
                                                       str(d / "cache"), "--set", "threads=0"])),
    # under torchrun (2 processes unless said)
    (T, "evaluate-refused", torchrun_case(lambda d: ["evaluate", str(d)])),
    (T, "bench-scenes-refused", torchrun_case(lambda d: ["bench", "--scenes", "street", "--out", str(d / "b")],
                                              check=lambda d: _absent(d / "b"))),
    (T, "missing-input", torchrun_case(lambda d: ["reconstruct", str(d / "none.xyz"), "-o", str(d / "m.ply"), "--voxel-size",
                                                  "0.1"])),
    (T, "max-memory-1e308", torchrun_case(lambda d: _windows(d, 2000, "0.05", "--max-memory", "1e308"))),
    (T, "rendezvous-timeout-abc", torchrun_case(_windows, env={"NPSR_RENDEZVOUS_TIMEOUT": "abc"})),
    (T, "one-process-one-grid", torchrun_case(_grid, expect="ok", nproc=1)),
    (T, "sigint-group-mid-windows", torchrun_case(_long_windows, expect="signal", sig=("SIGINT", "window", "group"))),
    (T, "sigterm-torchrun-mid-windows", torchrun_case(_long_windows, expect="signal", sig=("SIGTERM", "window", "self"))),
    (T, "sighup-group-mid-windows", torchrun_case(_long_windows, expect="signal", sig=("SIGHUP", "window", "group"))),
    (T, "sigkill-rank-1-mid-windows", torchrun_case(_long_windows, expect="signal", sig=("SIGKILL", "window", "rank1"))),
    (T, "sigterm-rank-1-mid-windows", torchrun_case(_long_windows, expect="signal", sig=("SIGTERM", "window", "rank1"))),
    # signals and closed streams in one process
    (S, "sigusr1-mid-windows", signal_case("SIGUSR1")),
    (S, "sigusr2-mid-windows", signal_case("SIGUSR2")),
    (S, "sigalrm-mid-windows", signal_case("SIGALRM")),
    (S, "cpu-limit-sigxcpu", signal_case("SIGXCPU", when="none", preexec=_cpu_limit(8))),
    (S, "sigint-twice", signal_case("SIGINT+SIGINT")),
    (S, "sigquit-then-sigterm", signal_case("SIGQUIT+SIGTERM")),
    (S, "sighup-ignored-by-nohup", signal_case("SIGHUP", preexec=_ignore_hup, expect="ok",
                                               argv=lambda d: _windows(d, 20000, "0.01"))),
    (S, "sighup-during-training-data", signal_case("SIGHUP", when="file:run/.npsr.lock",
                                                   argv=lambda d: ["train", "--config", str(_train_cfg(d, d / "run"))],
                                                   check=lambda d: _absent(d / "run"))),
    (S, "sigterm-after-a-checkpoint", signal_case("SIGTERM", when="file:run/ckpt.json",
                                                  argv=lambda d: ["train", "--config", str(_train_cfg(d, d / "run", steps=2000))],
                                                  check=_checkpointed)),
    (S, "stdout-a-closed-pipe", signal_case("none", when="none", argv=_grid, expect="error", stdout="closed-pipe")),
    (S, "stdout-dev-full", signal_case("none", when="none", argv=_grid, expect="error", stdout="/dev/full")),
    (S, "stderr-closed", signal_case("none", when="none", argv=lambda d: _grid(d, "--threads", "999"), expect="ok",
                                     stderr="closed")),
    # what a refused run leaves
    (L, "train-bad-init-nested-out", train_case(lambda d: {"init": _bad_init(d)}, out="new/a/b")),
    (L, "ablate-bad-init-nested-out", option_case(lambda d: ["ablate", "--out", str(d / "abl" / "x"), "--steps", "1", "--cache",
                                                             str(d / "cache"), "--set", f"init={_bad_init(d)}"])),
    (L, "train-bad-init-existing-folder", train_case(lambda d: {"init": _bad_init(d)}, out="mine", prepare=_user_temp,
                                                     check=_user_temp_intact)),
    (L, "train-grid-over-budget", train_case({"resolution": 512})),
    (L, "train-forged-lock-journal", train_case(lambda d: {"init": _bad_init(d)}, out="mine", prepare=_forged_lock,
                                                check=_forged_intact)),
    (L, "demo-bad-points-nested-out", option_case(lambda d: ["demo", "--out-dir", str(d / "new" / "demo"), "--points", "5"])),
    (L, "train-out-under-a-file", train_case(lambda d: {}, out="notes.txt/run", prepare=_bad_init, check=lambda d: lambda: "")),
]


# ---- running a case ---------------------------------------------------------------------------------

def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [int(c) for t in os.listdir(f"/proc/{p}/task") for c in open(f"/proc/{p}/task/{t}/children").read().split()]
        except OSError:
            kids = []
        out += kids
        todo += kids
    return out


def _rank1(pid: int) -> int | None:
    for c in _descendants(pid):
        try:
            env = open(f"/proc/{c}/environ", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"RANK=1" in env and any(a.endswith(b"npsr") for a in open(f"/proc/{c}/cmdline", "rb").read().split(b"\0")):
            return c
    return None


def _wait_for(when: str, folder: Path, tmp: Path, proc, deadline: float) -> bool:
    if when.startswith("after:"):
        time.sleep(float(when[6:]))
        return proc.poll() is None
    while time.time() < deadline and proc.poll() is None:
        if when == "window" and list(tmp.glob("npsr_scene_*/*.npy")):  # a window written to the scratch folder
            return True
        if when.startswith("file:") and list(folder.glob(when[5:])):
            time.sleep(0.2)
            return True
        time.sleep(0.005)
    return False


_GLOG = re.compile(r"^[IWE]\d{4} ")
PROGRESS = re.compile(r"^(npsr( \w+)? +.*\d+/\d+ stages|[\w ]+: +\d+%\||resuming from step)")  # progress: npsr's stages, tqdm's bars
TORCHRUN_BANNER = re.compile(r"^(\*+|Setting OMP_NUM_THREADS environment variable .*)$")  # torchrun's note without OMP_NUM_THREADS


def _ours(stderr: str) -> list[str]:
    """stderr without torchrun's own lines (its log lines and the traceback of its ChildFailedError or
    SignalException, docs/cli.md)."""
    lines = stderr.splitlines()
    for i, line in enumerate(lines):
        if line == "Traceback (most recent call last):":
            block = lines[i + 1:]
            end = next((j for j, b in enumerate(block) if not b.startswith(" ")), len(block))
            if any("torch/distributed/run.py" in b or "distributed/launcher/api.py" in b for b in block[:end]):
                lines = lines[:i]
                break
    return [line for line in lines if line.strip() and not _GLOG.match(line) and not TORCHRUN_BANNER.match(line)]


def run_case(cls: str, name: str, run: Run, folder: Path, timeout: float) -> dict:
    """Run one ``Run`` and say how it went: dict(cls, name, outcome, rc, seconds, line)."""
    tmp = folder / "tmp"
    tmp.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1", TMPDIR=str(tmp))
    for k in ("NPSR_MEMORY_BUDGET", "WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    for k, v in run.env.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    cleanup = run.setup() if run.setup else None
    out_r = err_w = None
    stdout, stderr = run.stdout, run.stderr
    if stdout == "closed-pipe":
        out_r, stdout = os.pipe()
        os.close(out_r)
    elif stdout == "/dev/full":
        stdout = open("/dev/full", "w")
    if stderr == "closed":
        stderr, err_w = subprocess.DEVNULL, True
    argv = [*(run.launcher or [sys.executable]), *NPSR, *run.argv]

    def preexec():
        os.setsid()
        for s in (signal.SIGHUP, signal.SIGINT, signal.SIGQUIT):  # as from a terminal, even when this bench runs
            signal.signal(s, signal.SIG_DFL)                       # under nohup or in the background of a script
        if err_w:
            os.close(2)
        if run.preexec:
            run.preexec()
    start = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=stdout, stderr=stderr, text=True, env=env, preexec_fn=preexec, stdin=subprocess.DEVNULL)
    if isinstance(stdout, int):  # the pipe's write end is the child's alone
        try:
            os.close(stdout)
        except OSError:
            pass
    sent, signalled = [], None
    try:
        if run.signal and run.signal[1] != "none":
            names, when, target = run.signal
            if _wait_for(when, folder, tmp, proc, time.time() + timeout):
                pid = _rank1(proc.pid) if target == "rank1" else proc.pid
                for sig in names.split("+"):
                    if pid is None:
                        break
                    s = getattr(signal, sig)
                    os.killpg(proc.pid, s) if target == "group" else os.kill(pid, s)
                    sent.append(s)
                signalled = time.perf_counter()
        out, err = proc.communicate(timeout=max(1.0, timeout - (time.perf_counter() - start)) if signalled is None else PROMPT_S)
    except subprocess.TimeoutExpired:
        for pid in _descendants(proc.pid):  # torchrun starts each worker in a session of its own
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return dict(cls=cls, name=name, outcome="hang", rc=None, seconds=time.perf_counter() - start,
                    line=f"still running {PROMPT_S if signalled else timeout:g} s after " + ("the signal" if signalled else "its start"))
    finally:
        if cleanup:
            cleanup()
        if hasattr(stdout, "close"):
            stdout.close()
    seconds = time.perf_counter() - start
    rc, err = proc.returncode, err or ""
    err = err.replace("\r", "\n")  # tqdm redraws its bar in place
    lines = _ours(err) if run.launcher else [line for line in err.splitlines() if line.strip()]
    ours = [line for line in lines if not line.startswith("npsr: warning:") and not PROGRESS.match(line)]
    codes = [int(c) for c in re.findall(r"exitcode\s+:\s+(-?\d+) \(pid", err)]
    last = (ours or lines or [(out or "").strip()[-200:]])[-1][:240]
    row = dict(cls=cls, name=name, rc=rc, seconds=seconds, line=last)
    killed = signal.SIGKILL in sent  # the rank this case killed reports a negative code, as it should
    if "Traceback" in "\n".join(lines) or (rc is not None and rc < 0) or (any(c < 0 for c in codes) and not killed):
        return row | dict(outcome="traceback")
    wrong = []
    if run.expect == "error":
        if run.launcher:
            if rc != 1 or codes != [2] * len(codes) or not codes:
                wrong.append(f"torchrun exit {rc}, ranks {codes}")
        elif rc != 2:
            wrong.append(f"exit {rc}")
        if len(ours) != 1 or not ours[0].startswith("npsr: error: "):
            wrong.append(f"{len(ours)} lines")
    elif run.expect == "ok":
        if rc != 0 or ours:
            wrong.append(f"exit {rc}, {len(ours)} lines beyond warnings")
        if any(line.startswith("npsr: ") for line in (out or "").splitlines()):
            wrong.append("npsr's notes on stdout")
        if run.output is not None and not (run.output.exists() and run.output.stat().st_size > 0):
            wrong.append("no mesh")
    else:  # ended by the signal
        if not sent and run.signal[1] != "none":
            wrong.append("ended before the signal")
        if run.launcher:
            if rc != 1:
                wrong.append(f"torchrun exit {rc}")
        elif rc not in [128 + s for s in (sent or [getattr(signal, run.signal[0].split("+")[0])])]:
            wrong.append(f"exit {rc}")
        if len(ours) != 1 or not re.fullmatch(r"npsr: (interrupted|terminated by SIG\w+)", ours[0]):
            wrong.append(f"{len(ours)} lines")
    left = [p.name for p in tmp.iterdir() if not p.name.startswith(TORCH_OWN)]
    if left:
        wrong.append(f"left {left} in TMPDIR")
    if run.check:
        problem = run.check()
        if problem:
            wrong.append(problem)
    return row | dict(outcome="wrong" if wrong else "clean", line=("; ".join(wrong) + ": " if wrong else "") + last)


OUTCOMES = ("clean", "traceback", "hang", "wrong")


def report(rows: list[dict]) -> str:
    """Markdown: the counts per class, then one row per case."""
    classes = list(dict.fromkeys(r["cls"] for r in rows))
    out = ["# Hostile environments, options, launches and signals", "",
           f"{len(rows)} cases, each `python -m npsr ...` (or torchrun) in its own process group.", "",
           "| class | cases | " + " | ".join(OUTCOMES) + " |", "|---|---|" + "---|" * len(OUTCOMES)]
    for c in classes + ["all"]:
        sel = [r for r in rows if c in ("all", r["cls"])]
        out.append(f"| {c} | {len(sel)} | " + " | ".join(str(sum(r["outcome"] == o for r in sel)) for o in OUTCOMES) + " |")
    out += ["", "| class | case | outcome | exit | s | what was wrong, and the last line of stderr |", "|---|---|---|---|---|---|"]
    for r in rows:
        line = r["line"].replace("|", "\\|")
        out.append(f"| {r['cls']} | {r['name']} | {r['outcome']} | {r['rc']} | {r['seconds']:.1f} | {line} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", help="Markdown report to write")
    ap.add_argument("--only", nargs="+", help="these classes only")
    ap.add_argument("--cases", nargs="+", help="these cases only (by name)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds a case may run (default 120)")
    a = ap.parse_args(argv)
    cases = [c for c in CASES if (not a.only or c[0] in a.only) and (not a.cases or c[1] in a.cases)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="npsr_hostile_env_") as tmp:
        for cls, name, build in cases:
            folder = Path(tmp) / name
            folder.mkdir()
            rows.append(run_case(cls, name, build(folder), folder, a.timeout))
            r = rows[-1]
            print(f"{r['outcome']:>10}  {r['seconds']:5.1f} s  {cls} / {name}: {r['line'][:150]}", flush=True)
    Path(a.report).parent.mkdir(parents=True, exist_ok=True)
    Path(a.report).write_text(report(rows))
    print(f"wrote {a.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
