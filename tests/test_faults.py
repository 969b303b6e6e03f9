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
from npsr.training.train import TrainConfig, train

from conftest import sphere_cloud

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "npsr", *map(str, args)], capture_output=True, text=True, timeout=300,
                          env=ENV, **kw)


@pytest.mark.slow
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
    return TrainConfig(out=str(tmp_path / out), cache=str(cache), shapes=3, walled=0, val_shapes=1, steps=steps, batch=2, resolution=32,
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


@pytest.mark.slow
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
    monkeypatch.setattr("npsr.common.atomic.os.fsync", _no_space)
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
    monkeypatch.setattr("npsr.common.atomic.os.fsync", _no_space)
    code = main(["train", "--config", str(cfg_file)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("npsr:")]
    assert code == 2 and len(err) == 1 and "no space left" in err[0], err
    assert (tmp_path / "full" / "ckpt.safetensors").read_bytes() == before  # the last checkpoint is intact


# ---------------------------------------------------------------------------------------------
# Bad inputs and faults through the CLI (issue 19): each gives exactly one ``npsr: error:`` line,
# exit code 2, no traceback, no output file and no leftover temporary file.

def _weights_with(d, name, change=None, tensors=None, meta=None):
    """A copy of a tiny model's weights file with its config changed, or its tensors replaced."""
    import torch
    from safetensors.torch import save_file
    from npsr.models.fno import FNO3d, FNOConfig
    torch.manual_seed(0)
    cfg = FNOConfig(width=4, modes=2, proj_hidden=4, dropout=0.0).to_dict()
    sd = {k: v.contiguous() for k, v in FNO3d(FNOConfig(**cfg)).state_dict().items()}
    cfg.update(change or {})
    if tensors is not None:
        sd = {k: tensors(v) for k, v in sd.items()}
    m = {"npsr_format": "1", "npsr_config": json.dumps(cfg)} if meta is None else meta
    save_file(sd, str(d / name), metadata=m)
    return d / name


def _pcd(path, viewpoint):
    p, _ = sphere_cloud(100)
    head = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100\nHEIGHT 1\n"
            f"VIEWPOINT {viewpoint}\nPOINTS 100\nDATA ascii\n")
    path.write_text(head + "\n".join(" ".join(f"{v:.6f}" for v in r) for r in p) + "\n")


def _npy_header_only(path, shape):
    """An .npy file whose header claims ``shape`` float64, followed by a few bytes."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": shape})
        f.write(b"\0" * 64)


def _zip_bomb(path, rows):
    """An npz whose ``points`` are ``rows`` x 3 float64 zeros, deflated (about 1000:1)."""
    import zipfile
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key in ("points",):
            with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (rows, 3)})
                chunk = b"\0" * (1 << 22)
                left = rows * 24
                while left > 0:
                    f.write(chunk[:left])
                    left -= len(chunk)


def _checkpoint(d, name, width=4, modes=2, step=3, edit=None, nan=False):
    """A real training checkpoint of a tiny model (``train.save_checkpoint``), its metadata edited."""
    import torch
    from safetensors.torch import load_file, save_file
    from npsr.models.fno import FNO3d
    from npsr.training.train import save_checkpoint
    out = d / name
    out.mkdir()
    cfg = TrainConfig(out=str(out), cache=str(d / "cache")).override(
        [f"model.width={width}", f"model.modes={modes}", "model.proj_hidden=4"])
    model = FNO3d(cfg.model)
    opt = torch.optim.Adam(model.parameters())
    model(torch.zeros(1, cfg.model.in_channels, 8, 8, 8)).mean().backward()
    opt.step()
    save_checkpoint(out, model, opt, step, cfg)
    if edit or nan:
        from npsr.common.tensorfile import read_metadata
        meta = json.loads(read_metadata(out / "ckpt.safetensors")["npsr_ckpt"])
        t = load_file(str(out / "ckpt.safetensors"))
        if nan:
            t["model.lift.weight"][0, 0] = float("nan")
        edit and edit(meta)
        save_file(t, str(out / "ckpt.safetensors"), metadata={"step": "3", "npsr_ckpt": json.dumps(meta)})
    return out


TINY = ["--set", "model.width=4", "--set", "model.modes=2", "--set", "model.proj_hidden=4"]
R = ["--resolution", "32"]
V = ["--voxel-size", "0.05"]
# (id, argv after the command with {ok} the good cloud, {d} the folder, {w} tiny weights, {o} the output;
#  words the message must hold; environment)
FAULTS = [
    # argparse's own errors, now one line
    ("resolution-abc", "reconstruct {ok} -o {o} --resolution abc", "--resolution", {}),
    ("threads-abc", "reconstruct {ok} -o {o} --threads abc", "--threads", {}),
    ("denoise-float", "reconstruct {ok} -o {o} --denoise 1.5", "--denoise", {}),
    ("device-choice", "reconstruct {ok} -o {o} --device tpu", "--device", {}),
    ("unknown-option", "reconstruct {ok} -o {o} --bogus 1", "--bogus", {}),
    ("missing-output", "reconstruct {ok}", "--output", {}),
    ("no-command", "", "COMMAND", {}),
    ("demo-seed-abc", "demo --seed abc --out-dir {d}/demo_abc", "--seed", {}),
    # resolutions: refused at once, whatever their size
    ("resolution-huge", "reconstruct {ok} -o {o} --resolution 99999999999999999999992", "largest grid", {}),
    ("resolution-1e9", "reconstruct {ok} -o {o} --resolution 1000000000", "largest grid", {}),
    ("resolution-negative", "reconstruct {ok} -o {o} --resolution -8", "multiple of 8", {}),
    ("resolution-over-budget", "reconstruct {ok} -o {o} --resolution 512 --max-memory 1", "use --resolution", {}),
    # windows
    ("window-0", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 0", "--window", {}),
    ("window-20", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 20", "--window", {}),
    ("window-huge", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 99999999999999999992", "--window", {}),
    ("window-over-budget", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 512 --max-memory 1", "use --window", {}),
    ("resolution-with-voxel-size", "reconstruct {ok} -o {o} --voxel-size 0.05 --resolution 256", "--resolution", {}),
    ("threshold-with-voxel-size", "reconstruct {ok} -o {o} --voxel-size 0.05 --threshold otsu", "--threshold", {}),
    ("window-without-voxel-size", "reconstruct {ok} -o {o} --window 32", "add --voxel-size", {}),
    ("overlap-without-voxel-size", "reconstruct {ok} -o {o} --overlap 8", "add --voxel-size", {}),
    ("overlap-odd", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 32 --overlap 3", "--overlap", {}),
    ("overlap-too-big", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 32 --overlap 24", "--overlap", {}),
    ("overlap-0", "reconstruct {ok} -o {o} --voxel-size 0.05 --window 32 --overlap 0", "--overlap", {}),
    ("voxel-size-tiny", "reconstruct {ok} -o {o} --voxel-size 1e-300 --window 32 --overlap 8 --weights {w}", "too small", {}),
    ("voxel-size-1e-9", "reconstruct {ok} -o {o} --voxel-size 1e-9 --window 32 --overlap 8 --weights {w}", "too small", {}),
    ("voxel-size-1e-5", "reconstruct {ok} -o {o} --voxel-size 1e-5 --window 32 --overlap 8 --weights {w}",
     "no window", {}),
    ("voxel-size-1e9", "reconstruct {ok} -o {o} --voxel-size 1e9 --window 32 --overlap 8 --weights {w}", "too large", {}),
    ("voxel-size-0", "reconstruct {ok} -o {o} --voxel-size 0", "--voxel-size", {}),
    ("voxel-size-negative", "reconstruct {ok} -o {o} --voxel-size -1", "--voxel-size", {}),
    ("voxel-size-nan", "reconstruct {ok} -o {o} --voxel-size nan", "--voxel-size", {}),
    ("voxel-size-inf", "reconstruct {ok} -o {o} --voxel-size inf", "--voxel-size", {}),
    ("voxel-size-finer-than-points", "reconstruct {ok} -o {o} --voxel-size 0.002 --weights {w}", "points' spacing", {}),
    ("trim-negative-one-grid", "reconstruct {ok} -o {o} --trim -5", "--trim", {}),
    ("trim-negative", "reconstruct {ok} -o {o} --voxel-size 0.05 --trim -5", "--trim", {}),
    ("trim-nan", "reconstruct {ok} -o {o} --voxel-size 0.05 --trim nan", "--trim", {}),
    # the other options
    ("max-memory-inf", "reconstruct {ok} -o {o} --max-memory inf", "--max-memory", {}),
    ("max-memory-1e400", "reconstruct {ok} -o {o} --max-memory 1e400", "--max-memory", {}),
    ("max-memory-nan", "reconstruct {ok} -o {o} --max-memory nan", "--max-memory", {}),
    ("max-memory-0", "reconstruct {ok} -o {o} --max-memory 0", "--max-memory", {}),
    ("budget-env-inf", "reconstruct {ok} -o {o}", "NPSR_MEMORY_BUDGET", {"NPSR_MEMORY_BUDGET": "inf"}),
    ("budget-env-nan", "reconstruct {ok} -o {o}", "NPSR_MEMORY_BUDGET", {"NPSR_MEMORY_BUDGET": "nan"}),
    ("budget-env-negative", "reconstruct {ok} -o {o}", "NPSR_MEMORY_BUDGET", {"NPSR_MEMORY_BUDGET": "-3"}),
    ("k-2", "reconstruct {ok} -o {o} --estimate-normals --k 2", "--k", {}),
    ("k-0", "reconstruct {ok} -o {o} --k 0", "--k", {}),
    ("samples-0", "reconstruct {ok} -o {o} --samples 0", "--samples", {}),
    ("threads-negative", "reconstruct {ok} -o {o} --threads -1", "--threads", {}),
    ("denoise-1000", "reconstruct {ok} -o {o} --denoise 1000", "--denoise", {}),
    ("viewpoint-2-numbers", "reconstruct {ok} -o {o} --estimate-normals --viewpoint 1,2", "--viewpoint", {}),
    ("viewpoint-nan", "reconstruct {ok} -o {o} --estimate-normals --viewpoint 1,2,nan", "--viewpoint", {}),
    ("k-without-estimate", "reconstruct {ok} -o {o} --k 32", "--k sets the neighbours of estimated normals", {}),
    ("orient-without-estimate", "reconstruct {ok} -o {o} --orient propagation", "add --estimate-normals", {}),
    ("estimator-without-estimate", "reconstruct {ok} -o {o} --estimator pca", "add --estimate-normals", {}),
    ("viewpoint-without-estimate", "reconstruct {ok} -o {o} --viewpoint 0,0,0", "--estimate-normals", {}),
    # outputs refused before the work
    ("output-a-directory", "reconstruct {ok} -o {d}/adir.ply", "directory", {}),
    ("output-name-too-long", "reconstruct {ok} -o {d}/" + "n" * 250 + ".ply", "too long", {}),
    ("output-read-only-folder", "reconstruct {ok} -o {ro}/m.ply", "cannot write", {}),
    ("output-is-the-weights", "reconstruct {ok} -o {d}/wout.ply --weights {d}/wout.ply --resolution 32", "input", {}),
    ("output-stl-far-from-origin", "reconstruct {far} -o {d}/far.stl --method dpsr --resolution 32",
     "float32", {}),
    # clouds
    ("points-1e-310", "reconstruct {d}/tiny_scale.npz -o {o}", "across", {}),
    ("points-1e200", "reconstruct {d}/huge_scale.npz -o {o}", "from the origin", {}),
    ("pcd-viewpoint-2-values", "reconstruct {d}/view2.pcd -o {o} --estimate-normals", "VIEWPOINT", {}),
    ("pcd-viewpoint-nan", "reconstruct {d}/viewnan.pcd -o {o} --estimate-normals", "VIEWPOINT", {}),
    ("npz-viewpoints-shape-2", "reconstruct {d}/view2.npz -o {o} --estimate-normals", "viewpoints", {}),
    ("npz-viewpoints-n-by-2", "reconstruct {d}/viewn2.npz -o {o} --estimate-normals", "viewpoints", {}),
    ("npz-viewpoints-nan", "reconstruct {d}/viewnan.npz -o {o} --estimate-normals", "viewpoints", {}),
    ("ply-face-out-of-range", "reconstruct {d}/badface.ply -o {o}", "out of range", {}),
    ("npy-claims-1e12-points", "reconstruct {d}/claim.npy -o {o}", "claims 1000000000000 points", {}),
    ("npy-claims-10m-points", "reconstruct {d}/claim10m.npy -o {o} --max-memory 1", "claims 10000000 points", {}),
    ("ply-claims-10m-points", "reconstruct {d}/claim10m.ply -o {o} --max-memory 1", "claims 10000000 points", {}),
    ("pcd-inflated", "reconstruct {d}/inflated.pcd -o {o}", "points", {}),
    ("npz-zip-bomb", "reconstruct {d}/bomb.npz -o {o} --max-memory 1", "claims 1000000 points", {}),
    ("npz-member-header-lies", "reconstruct {d}/lies.npz -o {o}", "zip entry", {}),
    ("npz-not-a-zip", "reconstruct {d}/notzip.npz -o {o}", "zip", {}),
    ("kitti-odd-size", "reconstruct {d}/odd.bin -o {o} --estimate-normals", "16 bytes", {}),
    ("points-over-budget", "reconstruct {d}/c30k.npz -o {o} --resolution 8 --max-memory 0.07", "with 30000 points", {}),
    # weights
    ("weights-input-kind", "reconstruct {ok} -o {o} --weights {d}/w_kind.safetensors", "input_kind", {}),
    ("weights-width-negative", "reconstruct {ok} -o {o} --weights {d}/w_wneg.safetensors", "width", {}),
    ("weights-width-huge", "reconstruct {ok} -o {o} --weights {d}/w_whuge.safetensors", "width", {}),
    ("weights-modes-huge", "reconstruct {ok} -o {o} --weights {d}/w_mhuge.safetensors", "modes", {}),
    ("weights-modes-40", "reconstruct {ok} -o {o} --weights {d}/w_m40.safetensors", "shape", {}),
    ("weights-extent-0", "reconstruct {ok} -o {o} --weights {d}/w_e0.safetensors", "extent", {}),
    ("weights-extent-5", "reconstruct {ok} -o {o} --weights {d}/w_e5.safetensors", "extent", {}),
    ("weights-extent-negative", "reconstruct {ok} -o {o} --weights {d}/w_eneg.safetensors", "extent", {}),
    ("weights-extent-nan", "reconstruct {ok} -o {o} --weights {d}/w_enan.safetensors", "extent", {}),
    ("weights-extent-tiny", "reconstruct {ok} -o {o} --weights {d}/w_etiny.safetensors", "extent", {}),
    ("weights-sigma-1e6", "reconstruct {ok} -o {o} --weights {d}/w_s1e6.safetensors", "sigma", {}),
    ("weights-sigma-negative", "reconstruct {ok} -o {o} --weights {d}/w_sneg.safetensors", "sigma", {}),
    ("weights-sigma-nan", "reconstruct {ok} -o {o} --weights {d}/w_snan.safetensors", "sigma", {}),
    ("weights-no-smoothing", "reconstruct {ok} -o {o} --weights {d}/w_s0.safetensors", "smoothing", {}),
    ("weights-dropout-2", "reconstruct {ok} -o {o} --weights {d}/w_drop.safetensors", "dropout", {}),
    ("weights-block", "reconstruct {ok} -o {o} --weights {d}/w_block.safetensors", "block", {}),
    ("weights-config-not-object", "reconstruct {ok} -o {o} --weights {d}/w_list.safetensors", "config", {}),
    ("weights-bool-tensors", "reconstruct {ok} -o {o} --weights {d}/w_bool.safetensors", "dtype BOOL", {}),
    ("weights-int8-tensors", "reconstruct {ok} -o {o} --weights {d}/w_i8.safetensors", "dtype I8", {}),
    ("weights-nan-tensor", "reconstruct {ok} -o {o} --weights {d}/w_nan.safetensors", "non-finite", {}),
    # training configs, refused before any shape is generated
    *[(f"train-{s.replace('=', '-')}", f"train --set out={{d}}/run_x --set cache={{d}}/cache --set {s}", words, {})
      for s, words in [("steps=abc", "steps"), ("steps=-1", "steps"), ("steps=0", "steps"), ("lr=NaN", "lr"),
                       ("lr=-1", "lr"), ("lr=Infinity", "lr"), ("model.width=0", "model.width"), ("batch=0", "batch"),
                       ("ckpt_every=0", "ckpt_every"), ("shapes=0", "shapes"), ("val_every=0", "val_every"),
                       ("model.modes=100", "model.modes"), ("model.modes=0", "model.modes"),
                       ("resolution=12", "resolution"), ("seed=-1", "seed"), ("max_points=50", "max_points"),
                       ("model.extent=0", "model.extent"), ("model.input_kind=bogus", "model.input_kind"),
                       ("model.dropout=1.5", "model.dropout"), ("clean_prob=2", "clean_prob"), ("threads=0", "threads"),
                       ("model=5", "model"), ("steps.x=1", "steps.x"), ("model.sigma=1e6", "model.sigma")]],
    ("train-resolution-over-budget", "train --set out={d}/run_x --set cache={d}/cache --set resolution=256",
     "use resolution", {"NPSR_MEMORY_BUDGET": "2"}),
    ("train-too-big-for-memory", "train --set out={d}/run_x --set cache={d}/cache --set model.modes=60 "
     "--set model.width=1000", "needs about", {}),
    ("train-config-a-list", "train --config {d}/list.json", "config", {}),
    ("train-config-steps-text", "train --config {d}/steps_text.json", "steps", {}),
    ("train-out-is-a-file", "train --set out={d}/c.npz --set cache={d}/cache", "not a folder", {}),
    ("resume-other-width", "train --set out={d}/ck_width --set cache={d}/cache " + " ".join(TINY).replace("width=4", "width=8"),
     "model.width", {}),
    ("resume-other-modes", "train --set out={d}/ck_modes --set cache={d}/cache " + " ".join(TINY).replace("modes=2", "modes=3"),
     "model.modes", {}),
    ("resume-step-not-int", "train --set out={d}/ck_step --set cache={d}/cache " + " ".join(TINY), "step", {}),
    ("resume-no-adam-steps", "train --set out={d}/ck_adam --set cache={d}/cache " + " ".join(TINY), "adam_steps", {}),
    ("resume-nan-weights", "train --set out={d}/ck_nan --set cache={d}/cache " + " ".join(TINY), "NaN", {}),
    # demo, evaluate, bench
    ("demo-seed-negative", "demo --seed -1 --out-dir {d}/demo_a/b", "--seed", {}),
    ("demo-points-5", "demo --points 5 --out-dir {d}/demo_b", "--points", {}),
    ("demo-resolution-12", "demo --resolution 12 --out-dir {d}/demo_c", "--resolution", {}),
    ("demo-out-dir-a-file", "demo --out-dir {d}/c.npz", "not a folder", {}),
    ("demo-bad-weights", "demo --out-dir {d}/demo_d --weights {d}/w_e0.safetensors --resolution 32", "extent", {}),
    ("evaluate-resolution-7", "evaluate {d}/meshes --resolution 7 --out {d}/ev", "multiple of 8", {}),
    ("evaluate-resolution-12", "evaluate {d}/meshes --resolution 12 --out {d}/ev", "multiple of 8", {}),
    ("bench-resolution-7", "bench {d}/meshes --resolution 7 --out {d}/be", "multiple of 8", {}),
    ("evaluate-no-meshes", "evaluate {d}/no_meshes --resolution 32 --out {d}/ev", "no shape files", {}),
    ("bench-no-meshes", "bench {d}/no_meshes --resolution 32 --points 500 --out {d}/be", "no shape files", {}),
    ("evaluate-out-is-a-file", "evaluate {d}/meshes --resolution 32 --out {d}/c.npz", "--out", {}),
    ("bench-out-is-a-file", "bench {d}/meshes --resolution 32 --points 500 --out {d}/c.npz", "--out", {}),
    ("bench-points-huge", "bench {d}/meshes --resolution 32 --points 99999999999 --out {d}/be", "--points", {}),
    ("bench-noise-nan", "bench {d}/meshes --resolution 32 --points 500 --noise nan --out {d}/be", "--noise must", {}),
    ("bench-outliers-1", "bench {d}/meshes --resolution 32 --points 500 --outliers 1 --out {d}/be", "--outliers must", {}),
    ("bench-density-0.5", "bench {d}/meshes --resolution 32 --points 500 --density 0.5 --out {d}/be", "--density must", {}),
    ("evaluate-weights-unread", "evaluate {d}/meshes --resolution 32 --method dpsr --weights {d}/none.safetensors "
     "--out {d}/ev", "--weights", {}),
    ("bench-weights-unread", "bench {d}/meshes --resolution 32 --points 500 --method dpsr --weights {w} --out {d}/be",
     "--weights", {}),
    ("bench-scenes-weights-unread", "bench --scenes room --limit 1 --method dpsr --weights {w} --out {d}/be", "--weights", {}),
    ("evaluate-method-twice", "evaluate {d}/meshes --resolution 32 --method dpsr dpsr --out {d}/ev", "--method", {}),
    ("evaluate-resolution-twice", "evaluate {d}/meshes --resolution 32 32 --method dpsr --out {d}/ev", "--resolution", {}),
    ("bench-points-twice", "bench {d}/meshes --resolution 32 --points 500 500 --method dpsr --out {d}/be", "--points", {}),
    ("bench-noise-twice", "bench {d}/meshes --resolution 32 --points 500 --noise 0 0.0 --method dpsr --out {d}/be",
     "--noise", {}),
    ("bench-scenes-method-twice", "bench --scenes room --limit 1 --method dpsr dpsr --out {d}/be", "--method", {}),
    ("ablate-set-typo", "ablate --out {d}/abl --cache {d}/cache --set stepz=3", "stepz", {}),
    ("ablate-out-is-a-file", "ablate --out {d}/c.npz --cache {d}/cache", "--out", {}),
    ("bench-scenes-out-is-a-file", "bench --scenes street --limit 1 --out {d}/c.npz", "--out", {}),
    ("bench-out-under-a-file", "bench {d}/meshes --resolution 32 --points 500 --out {d}/c.npz/be", "--out", {}),
    ("train-out-under-a-file", "train --set out={d}/c.npz/run --set cache={d}/cache", "c.npz is a file", {}),
    ("train-cache-is-a-file", "train --set out={d}/run_x --set cache={d}/c.npz", "cache", {}),
    ("demo-out-dir-under-a-file", "demo --out-dir {d}/c.npz/demo", "c.npz is a file", {}),
]


@pytest.fixture(scope="module")
def faults_dir(tmp_path_factory, tiny_weights):
    """Every file the FAULTS cases name, made once."""
    import trimesh
    d = tmp_path_factory.mktemp("faults")
    p, n = sphere_cloud(100)
    np.savez(d / "c.npz", points=p, normals=n)
    (d / "adir.ply").mkdir()
    np.savez(d / "c30k.npz", **dict(zip(("points", "normals"), sphere_cloud(30000))))
    np.savez(d / "tiny_scale.npz", points=p * 1e-310, normals=n)
    np.savez(d / "huge_scale.npz", points=p * 1e200, normals=n)
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    np.savez(d / "far.npz", points=m.vertices * 1.0 + 1e7, normals=m.vertex_normals)
    _pcd(d / "view2.pcd", "0 0")
    _pcd(d / "viewnan.pcd", "0 0 nan 1 0 0 0")
    np.savez(d / "view2.npz", points=p, viewpoints=np.zeros(2))
    np.savez(d / "viewn2.npz", points=p, viewpoints=np.zeros((100, 2)))
    np.savez(d / "viewnan.npz", points=p, viewpoints=np.full(3, np.nan))
    ply = ("ply\nformat ascii 1.0\nelement vertex 100\nproperty float x\nproperty float y\nproperty float z\n"
           "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
    (d / "badface.ply").write_text(ply + "\n".join(" ".join(map(str, r)) for r in p) + "\n3 0 1 2\n3 3 4 100\n")
    _npy_header_only(d / "claim.npy", (10 ** 12, 6))
    _npy_header_only(d / "claim10m.npy", (10 ** 7, 6))
    (d / "claim10m.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10000000\n"
                                     + b"".join(b"property float %s\n" % k for k in (b"x", b"y", b"z", b"nx", b"ny", b"nz"))
                                     + b"end_header\n" + b"\0" * 64)
    (d / "inflated.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 268435456\n"
                                     b"HEIGHT 1\nPOINTS 268435456\nDATA binary_compressed\n"
                                     + np.array([12, 3 * 4 * 268435456], "<u4").tobytes() + b"\x1f" + b"\0" * 11)
    _zip_bomb(d / "bomb.npz", 10 ** 6)
    import zipfile
    with zipfile.ZipFile(d / "lies.npz", "w") as zf:
        with zf.open("points.npy", "w") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (10 ** 6, 3)})
            f.write(b"\0" * 240)
    (d / "notzip.npz").write_bytes(b"not a zip archive at all")
    (d / "odd.bin").write_bytes(b"\0" * 100)
    for name, change in [("kind", {"input_kind": "bogus"}), ("wneg", {"width": -3}), ("whuge", {"width": 10 ** 9}),
                         ("mhuge", {"modes": 10 ** 6}), ("m40", {"modes": 40}), ("e0", {"extent": 0}), ("e5", {"extent": 5}),
                         ("eneg", {"extent": -0.8}), ("enan", {"extent": float("nan")}), ("etiny", {"extent": 1e-300}), ("s1e6", {"sigma": 1e6}),
                         ("sneg", {"sigma": -1}), ("snan", {"sigma": float("nan")}), ("drop", {"dropout": 2}),
                         ("s0", {"sigma": 0.0, "sigma_voxels": 0.0, "sigma_noise": 0.0}), ("block", {"block": "mlp"})]:
        _weights_with(d, f"w_{name}.safetensors", change)
    import torch
    _weights_with(d, "w_list.safetensors", meta={"npsr_format": "1", "npsr_config": "[1, 2]"})
    _weights_with(d, "w_bool.safetensors", tensors=lambda t: t > 0)
    _weights_with(d, "w_i8.safetensors", tensors=lambda t: t.to(torch.int8))
    _weights_with(d, "w_nan.safetensors", tensors=lambda t: t * float("nan"))
    import shutil
    shutil.copy(tiny_weights, d / "wout.ply")  # weights under a mesh's name: never the output
    (d / "list.json").write_text("[1, 2]")
    (d / "steps_text.json").write_text(json.dumps({"steps": "abc"}))
    _checkpoint(d, "ck_width")
    _checkpoint(d, "ck_modes")
    _checkpoint(d, "ck_step", edit=lambda m: m.update(step="abc"))
    _checkpoint(d, "ck_adam", edit=lambda m: m.pop("adam_steps"))
    _checkpoint(d, "ck_nan", nan=True)
    (d / "meshes").mkdir()
    (d / "no_meshes").mkdir()
    (d / "no_meshes" / "notes.txt").write_text("no shape here\n")
    trimesh.creation.icosphere(subdivisions=1).export(d / "meshes" / "s.obj")
    ro = d / "readonly"
    ro.mkdir()
    ro.chmod(0o500)
    return d, ("/proc" if os.geteuid() == 0 else str(ro))  # root may write anywhere outside /proc


def _temp_leftovers(*folders):
    return [p for f in folders for p in f.rglob("*") if ".npsr-" in p.name or p.name.startswith("npsr_scene_")]


@pytest.mark.parametrize("case", FAULTS, ids=[c[0] for c in FAULTS])
def test_a_fault_gives_one_error_line_and_exit_2(case, faults_dir, tiny_weights, tmp_path, monkeypatch, capsys):
    import tempfile
    name, template, words, env = case
    d, ro = faults_dir
    monkeypatch.delenv("NPSR_MEMORY_BUDGET", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    out = tmp_path / "out.ply"
    before = sorted(p.name for p in d.iterdir())
    argv = template.format(ok=d / "c.npz", d=d, w=tiny_weights, o=out, ro=ro, far=d / "far.npz").split()
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if not line.startswith("npsr: warning:")]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("npsr: error: "), (name, code, err)
    assert words in lines[0], (name, lines[0])
    assert "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob("*.stl"))
    assert sorted(p.name for p in d.iterdir()) == before, name  # nothing made: no output, no demo folder
    assert not _temp_leftovers(d, tmp_path), name


@pytest.mark.parametrize("argv", [["reconstruct", "{c}", "-o", "{d}/o.ply", "--voxel-size", "0.05", "--window", "512"],
                                  ["train", "--set", "out={d}/run", "--set", "resolution=256"],
                                  ["train", "--set", "out={d}/run", "--set", "fine_resolution=256"]])
def test_a_grid_over_budget_names_its_own_way_out(argv, tmp_path, monkeypatch, capsys):
    """A window or a training grid over the budget is cut by its own option; windows are no way out there."""
    p, n = sphere_cloud(100)
    np.savez(tmp_path / "c.npz", points=p, normals=n)
    monkeypatch.setenv("NPSR_MEMORY_BUDGET", "2")
    assert main([a.format(c=tmp_path / "c.npz", d=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    option = argv[-2] if argv[0] == "reconstruct" else argv[-1].split("=")[0]
    assert f"use {option} " in err and "voxel-size" not in err and "voxel_size" not in err, err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["c.npz"]


def test_training_into_an_existing_folder_keeps_files_it_did_not_make(tmp_path, train_cache, capsys):
    cfg = _cfg(tmp_path, "run", train_cache, steps=1)
    out = tmp_path / "run"
    out.mkdir()
    notes = {".notes.tmp": b"my notes", ".ckpt.safetensors.tmp": b"someone else's", "x.npsr-1.tmp": b"other",
             ".model.safetensors.npsr-abcd1234.tmp": b"named like a torn write, but no run made it"}
    for name, data in notes.items():
        (out / name).write_bytes(data)
    from dataclasses import asdict
    (tmp_path / "c.json").write_text(json.dumps(asdict(cfg)))
    assert main(["train", "--config", str(tmp_path / "c.json")]) == 0, capsys.readouterr().err
    assert all((out / name).read_bytes() == data for name, data in notes.items())  # a kill's torn writes: test_hostile_env
    assert (out / "model.safetensors").exists()


def test_a_second_run_into_a_busy_out_folder_is_refused_before_any_work(tmp_path, train_cache, capsys):
    cfg = _cfg(tmp_path, "run", train_cache, steps=1)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from npsr.io import hold_folder; "
                               "f = hold_folder(sys.argv[1], 'out'); print('held', flush=True); time.sleep(60)",
                               str(tmp_path / "run")], stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert holder.stdout.readline() == "held\n"
        from dataclasses import asdict
        (tmp_path / "c.json").write_text(json.dumps(asdict(cfg)))
        assert main(["train", "--config", str(tmp_path / "c.json")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"out {tmp_path / 'run'} is in use by another run (pid {holder.pid})" in err, err
        assert [q.name for q in (tmp_path / "run").iterdir()] == [".npsr.lock"]  # nothing of the run was written
    finally:
        holder.kill()
        holder.wait()
    train(cfg)  # a killed holder leaves no stale lock
    assert (tmp_path / "run" / "model.safetensors").exists()


def test_a_non_finite_loss_stops_training_with_the_step_named(tmp_path, train_cache, monkeypatch, capsys):
    import torch
    import npsr.training.train as tr
    cfg = _cfg(tmp_path, "nan", train_cache, steps=4)
    from dataclasses import asdict
    (tmp_path / "c.json").write_text(json.dumps(asdict(cfg)))
    real, calls = tr._loss, []

    def loss(pred, target):
        calls.append(1)
        value = real(pred, target)
        return value * torch.tensor(float("nan")) if len(calls) == 2 else value
    monkeypatch.setattr(tr, "_loss", loss)
    code = main(["train", "--config", str(tmp_path / "c.json")])
    cap = capsys.readouterr()
    err = [line for line in cap.err.replace("\r", "\n").splitlines() if line.startswith("npsr:")]
    assert code == 2 and len(err) == 1 and "step 2" in err[0] and "loss" in err[0], cap
    meta = json.loads((tmp_path / "nan" / "ckpt.json").read_text())
    assert meta["step"] == 1  # the checkpoint of step 1 is kept; nothing of step 2 was saved


def test_overwriting_an_output_keeps_its_mode(tmp_path):
    import trimesh
    from npsr.io import write_mesh
    out = tmp_path / "m.ply"
    out.write_bytes(b"old")
    out.chmod(0o600)
    write_mesh(trimesh.creation.icosphere(subdivisions=1), out)
    assert (out.stat().st_mode & 0o777) == 0o600 and out.read_bytes()[:3] == b"ply"


def _far_sphere(offset):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    return trimesh.Trimesh(m.vertices + offset, m.faces, process=False)


@pytest.mark.parametrize("ext", ["ply", "glb", "off"])
def test_a_sphere_far_from_the_origin_keeps_its_vertices_in_every_format(tmp_path, ext):
    import trimesh
    from npsr.io import write_mesh
    mesh = _far_sphere(1e7)
    counts = {}
    for e in ("obj", ext):
        write_mesh(mesh, tmp_path / f"m.{e}")
        back = trimesh.load(tmp_path / f"m.{e}", force="mesh", process=False)
        counts[e] = len(np.unique(np.asarray(back.vertices), axis=0))
        assert np.abs(np.asarray(back.vertices) - mesh.vertices).max() < 1e-6
    assert counts[ext] == counts["obj"] == len(mesh.vertices)


def test_stl_refuses_a_mesh_that_float32_would_collapse(tmp_path):
    from npsr import NpsrError
    from npsr.io import write_mesh
    with pytest.raises(NpsrError, match=r"STL stores float32.*or \.glb \(float32 about the mesh's centre\)"):
        write_mesh(_far_sphere(1e7), tmp_path / "m.stl")
    assert not list(tmp_path.iterdir())
    write_mesh(_far_sphere(1e7), tmp_path / "m.glb")  # the format it names takes the same mesh
    write_mesh(_far_sphere(10.0), tmp_path / "m.stl")  # near the origin float32 is enough


def test_normals_of_length_1e300_are_normalised_not_zeroed(tmp_path, capsys):
    p, n = sphere_cloud(2000)
    meshes = []
    for scale in (1.0, 1e300):
        np.savez(tmp_path / "c.npz", points=p, normals=n * scale)
        out = tmp_path / f"m{len(meshes)}.ply"
        assert main(["reconstruct", str(tmp_path / "c.npz"), "-o", str(out), "--method", "dpsr", "--resolution", "32"]) == 0
        meshes.append(out.read_bytes())
    assert meshes[0] == meshes[1]


def test_windows_without_room_in_tmpdir_are_refused_first(tmp_path, tiny_weights, monkeypatch, capsys):
    import shutil
    from collections import namedtuple
    np.savez(tmp_path / "c.npz", **dict(zip(("points", "normals"), sphere_cloud(2000))))
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10 ** 6, 10 ** 6 - 4064, 4064))
    code = main(["reconstruct", str(tmp_path / "c.npz"), "-o", str(tmp_path / "m.ply"), "--voxel-size", "0.02",
                 "--window", "32", "--overlap", "8", "--weights", str(tiny_weights)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "temporary folder" in err[0] and "GiB free" in err[0], err


def test_a_full_tmpdir_during_the_windows_is_a_clear_error(tmp_path, tiny_weights, monkeypatch, capsys):
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    np.savez(tmp_path / "c.npz", **dict(zip(("points", "normals"), sphere_cloud(2000))))
    monkeypatch.setattr("npsr.scenes.sliding.np.save", _no_space)
    monkeypatch.setattr("npsr.scenes.sliding.IN_MEMORY_SHARE", 0.0)  # the window fields go to disk, not stay in memory
    code = main(["reconstruct", str(tmp_path / "c.npz"), "-o", str(tmp_path / "m.ply"), "--voxel-size", "0.02",
                 "--window", "32", "--overlap", "8", "--weights", str(tiny_weights)])
    err = [line for line in capsys.readouterr().err.replace("\r", "\n").splitlines() if line.startswith("npsr:")]
    assert code == 2 and len(err) == 1 and "No space left" in err[0] and "TMPDIR" in err[0], err
    assert not list((tmp_path / "tmp").iterdir()) and not (tmp_path / "m.ply").exists()


def test_sigterm_during_windows_leaves_nothing_in_tmpdir(tmp_path, tiny_weights):
    np.savez(tmp_path / "c.npz", **dict(zip(("points", "normals"), sphere_cloud(20000))))
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "npsr", "reconstruct", str(tmp_path / "c.npz"), "-o",
                             str(tmp_path / "m.ply"), "--voxel-size", "0.002", "--window", "32", "--overlap", "8",
                             "--weights", str(tiny_weights), "--threads", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**ENV, "TMPDIR": str(tmp), "NPSR_MEMORY_BUDGET": "0.3"})  # the fields on disk, not in memory
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp.glob("npsr_scene_*/*.npy")):
        time.sleep(0.005)
    assert list(tmp.glob("npsr_scene_*/*.npy")), "no window was written"
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 128 + signal.SIGTERM and "npsr: terminated" in err and "Traceback" not in err, err
    assert not list(tmp.glob("npsr_scene_*")) and not list(tmp.rglob("*.npy")) and not (tmp_path / "m.ply").exists()


_PEAKS = """
import sys
from npsr.cli import main
peak = lambda: int([l.split()[1] for l in open("/proc/self/status") if l.startswith("VmHWM")][0]) / 1024
from npsr import Reconstructor
import npsr.io, trimesh, scipy.spatial  # noqa: E401,F401
Reconstructor.load()  # what the command loads before it reads a file (a missing file is refused before this)
main(["reconstruct", sys.argv[1] + "/none.npy", "-o", sys.argv[1] + "/m.ply"])
print(peak())
for name, extra in [("ten_million.npy", ["--max-memory", "1"]), ("bomb.npz", ["--max-memory", "1"]), ("inflated.pcd", [])]:
    print(main(["reconstruct", sys.argv[1] + "/" + name, "-o", sys.argv[1] + "/m.ply", *extra]))
print(peak())
"""


def test_big_claims_are_refused_before_they_are_allocated(tmp_path):
    """10 M real points and a zip-bomb npz at --max-memory 1, and an inflated PCD: refused with at most
    200 MiB of peak RSS (VmHWM, this process image's own) beyond that of the same command on a missing
    file, in one process that has loaded what the command loads (the interpreter, torch, the model)."""
    big = np.lib.format.open_memmap(tmp_path / "ten_million.npy", "w+", np.float32, (10 ** 7, 6))
    rng = np.random.default_rng(0)
    for i in range(0, 10 ** 7, 10 ** 6):
        big[i:i + 10 ** 6] = rng.random((10 ** 6, 6), dtype=np.float32) - 0.5
    big.flush()
    del big
    _zip_bomb(tmp_path / "bomb.npz", 2 * 10 ** 7)  # 480 MB of points in about 2 MB
    assert (tmp_path / "bomb.npz").stat().st_size < 2 ** 22
    (tmp_path / "inflated.pcd").write_bytes(
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 268435456\nHEIGHT 1\n"
        b"POINTS 268435456\nDATA binary_compressed\n" + np.array([12, 12 * 268435456], "<u4").tobytes() + b"\x1f" + b"\0" * 11)
    assert (tmp_path / "inflated.pcd").stat().st_size <= 200
    r = subprocess.run([sys.executable, "-c", _PEAKS, str(tmp_path)], capture_output=True, text=True, env=ENV, timeout=120)
    base, *codes, peak = r.stdout.split()
    errors = r.stderr.strip().splitlines()
    assert codes == ["2", "2", "2"] and len(errors) == 4 and "Traceback" not in r.stderr, r.stderr
    assert "claims 10000000 points" in errors[1] and "claims 20000000 points" in errors[2] and "points" in errors[3], errors
    assert float(peak) - float(base) < 200, (base, peak)


@pytest.mark.parametrize("path", ["estimate-normals", "voxel-size"])
def test_same_mesh_bytes_with_1_or_2_threads_for_estimated_normals_and_windows(tmp_path, path, capsys):
    import torch
    rng = np.random.default_rng(1)
    p, n = sphere_cloud(3000 if path == "estimate-normals" else 6000, seed=1)
    p = p * [1.0, 0.7, 0.5] + 0.002 * rng.standard_normal(p.shape)
    if path == "estimate-normals":
        np.save(tmp_path / "in.npy", p)
        args = [str(tmp_path / "in.npy"), "--estimate-normals", "--resolution", "40"]
    else:
        write_cloud_ply(p, n, tmp_path / "in.ply")
        args = [str(tmp_path / "in.ply"), "--voxel-size", "0.012", "--window", "40", "--overlap", "8"]
    before = torch.get_num_threads()
    outs = []
    try:
        for i, threads in enumerate([1, 2]):
            out = tmp_path / f"o{i}.ply"
            assert main(["reconstruct", *args, "-o", str(out), "--threads", str(threads)]) == 0, capsys.readouterr().err
            outs.append(out.read_bytes())
    finally:
        torch.set_num_threads(before)
    assert len(outs[0]) > 10_000 and outs[0] == outs[1]


@pytest.mark.parametrize("output", ["adir.ply", "n" * 250 + ".ply", "{ro}/m.ply", "far.stl"])
def test_an_unwritable_output_is_refused_before_the_reconstruction(output, faults_dir, monkeypatch, capsys):
    from npsr.reconstruct import DPSR

    def never(*a, **k):
        raise AssertionError("the reconstruction ran")
    monkeypatch.setattr(DPSR, "reconstruct", never)
    d, ro = faults_dir
    target = output.format(ro=ro)
    code = main(["reconstruct", str(d / ("far.npz" if output == "far.stl" else "c.npz")), "-o",
                 target if target.startswith("/") else str(d / target), "--method", "dpsr", "--resolution", "32"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("npsr: error: "), err
