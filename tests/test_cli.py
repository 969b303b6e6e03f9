"""The command line, driven as a user drives it: real files, real processes, exit codes."""
import subprocess
import sys

import numpy as np
import pytest

from npsr.cli import main
from npsr.io import write_cloud_ply

from conftest import sphere_cloud


def npsr(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "npsr", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def good_ply(tmp_path_factory):
    p, n = sphere_cloud(2000)
    path = tmp_path_factory.mktemp("in") / "sphere.ply"
    write_cloud_ply(p, n, path)
    return path


def test_help_lists_every_command():
    r = npsr("--help")
    assert r.returncode == 0
    for cmd in ("reconstruct", "demo", "train", "evaluate", "bench"):
        assert cmd in r.stdout


@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "off", "glb"])
def test_reconstruct_writes_every_format(tmp_path, good_ply, ext):
    out = tmp_path / f"out.{ext}"
    r = npsr("reconstruct", good_ply, "-o", out, "--resolution", 16, "--method", "dpsr")  # dpsr reads no --weights
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 0 and " s -> " in r.stdout


def test_reconstruct_with_weights(tmp_path, good_ply, tiny_weights):
    out = tmp_path / "o.ply"
    r = npsr("reconstruct", good_ply, "-o", out, "--resolution", 16, "--weights", tiny_weights)
    assert r.returncode in (0, 2), r.stderr  # a random tiny model may predict no surface
    if r.returncode == 0:
        assert out.exists()
    else:
        assert "no surface" in r.stderr and not out.exists()


def _bad_inputs(d):
    """(name, file, extra args) for bad inputs; every one must fail with one line and exit 2."""
    p, n = sphere_cloud(100)
    cases = []

    def npz(name, **arrays):
        np.savez(d / name, **arrays)
        return d / name

    def txt(name, text):
        (d / name).write_text(text)
        return d / name

    cases.append(("missing file", d / "nope.ply", []))
    cases.append(("unknown format", txt("cloud.abc", "1 2 3"), []))
    cases.append(("no normals npz", npz("nn.npz", points=p), []))
    cases.append(("no normals xyz", txt("nn.xyz", "\n".join(" ".join(map(str, r)) for r in p)), []))
    cases.append(("no normals, a scene", d / "nn.npz", ["--voxel-size", 0.2]))   # a traceback before, in the closed test
    cases.append(("nan points, a scene", npz("nan_s.npz", points=np.where(np.arange(100)[:, None] == 5, np.nan, p), normals=n),
                  ["--voxel-size", 0.2]))
    cases.append(("nan points", npz("nan.npz", points=np.where(np.arange(100)[:, None] == 5, np.nan, p), normals=n), []))
    cases.append(("inf normals", npz("inf.npz", points=p, normals=np.where(np.arange(100)[:, None] == 5, np.inf, n)), []))
    cases.append(("zero normals", npz("zero.npz", points=p, normals=np.zeros_like(n)), []))
    cases.append(("too few points", npz("few.npz", points=p[:5], normals=n[:5]), []))
    cases.append(("identical points", npz("same.npz", points=np.ones((50, 3)), normals=n[:50]), []))
    cases.append(("different lengths", npz("len.npz", points=p, normals=n[:50]), []))
    cases.append(("resolution not multiple of 8", npz("ok1.npz", points=p, normals=n), ["--resolution", "20"]))
    cases.append(("resolution zero", npz("ok2.npz", points=p, normals=n), ["--resolution", "0"]))
    cases.append(("resolution too large for memory", npz("ok3.npz", points=p, normals=n), ["--resolution", "8192"]))
    cases.append(("empty file", txt("empty.ply", ""), []))
    cases.append(("garbage ply", txt("garbage.ply", "ply\nformat ascii 1.0\nelement vertex 99999999999\nend_header\n1 2"), []))
    cases.append(("binary junk npy", txt("junk.npy", "\x00\x01garbage"), []))
    cases.append(("text in xyz", txt("words.xyz", "a b c d e f\n"), []))
    cases.append(("missing weights", npz("ok4.npz", points=p, normals=n), ["--weights", d / "none.safetensors"]))
    cases.append(("corrupt weights", npz("ok5.npz", points=p, normals=n), ["--weights", txt("bad.safetensors", "not weights")]))
    cases.append(("npz wrong key", npz("key.npz", pts=p, normals=n), []))
    ok = npz("ok6.npz", points=p, normals=n)
    head = "ply\nformat binary_little_endian 1.0\nelement vertex {}\n" + "".join(
        f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n"
    (d / "trunc.ply").write_bytes(head.format(100).encode() + np.zeros((10, 6), "<f4").tobytes())
    cases.append(("truncated binary ply", d / "trunc.ply", []))
    (d / "huge.ply").write_bytes(head.format(10 ** 9).encode() + np.zeros((10, 6), "<f4").tobytes())
    cases.append(("binary ply with a huge count", d / "huge.ply", []))
    cases.append(("zero threads", ok, ["--threads", "0"]))
    cases.append(("negative memory budget", ok, ["--max-memory", "-1"]))
    cases.append(("negative denoising passes", ok, ["--denoise", "-1"]))
    cases.append(("memory budget too small", ok, ["--max-memory", "0.05", "--resolution", "128"]))
    cases.append(("pickled weights", ok, ["--weights", _pickle_weights(d)]))
    cases.append(("weights with mismatched shapes", ok, ["--weights", _mismatched_weights(d)]))
    cases.append(("vertices only obj", txt("verts.obj", "\n".join(f"v {a} {b} {c}" for a, b, c in p)), []))
    return cases


def _pickle_weights(d):
    import torch
    torch.save({"lift.weight": torch.zeros(4, 7)}, d / "w.pt")
    return d / "w.pt"


def _mismatched_weights(d):
    import json
    from safetensors.torch import save_file
    from npsr.models.fno import FNO3d, FNOConfig
    sd = FNO3d(FNOConfig(width=4, modes=2, proj_hidden=4)).state_dict()
    meta = {"npsr_format": "npsr-fno-1", "npsr_config": json.dumps(FNOConfig(width=8, modes=2, proj_hidden=4).to_dict())}
    save_file({k: v.contiguous() for k, v in sd.items()}, str(d / "mismatch.safetensors"), metadata=meta)
    return d / "mismatch.safetensors"


def _bad_commands(d):
    """(name, argv, words in the message) beyond reconstruct's inputs: outputs, the other commands, the environment."""
    p, n = sphere_cloud(100)
    np.savez(d / "c.npz", points=p, normals=n)
    c = str(d / "c.npz")
    write_cloud_ply(p, n, d / "c.ply")
    (d / "bad.json").write_text("{not json")
    (d / "run" ).mkdir()
    (d / "run" / "ckpt.safetensors").write_bytes(b"torn")
    return [
        ("unknown output format", ["reconstruct", c, "-o", str(d / "x.xyz")], "unknown output format"),
        ("output overwrites the input", ["reconstruct", str(d / "c.ply"), "-o", str(d / "c.ply")], "input"),
        ("output is a directory", ["reconstruct", c, "-o", str(d / "run")], "is a directory"),
        ("output folder missing", ["reconstruct", c, "-o", str(d / "no" / "dir" / "m.ply")], "folder"),
        ("training config not JSON", ["train", "--config", str(d / "bad.json")], "config"),
        ("unknown --set key", ["train", "--set", "nope=1"], "nope"),
        ("--set without =", ["train", "--set", "steps"], "key=value"),
        ("torn checkpoint to resume", ["train", "--set", f"out={d / 'run'}", "--set", f"cache={d / 'cache'}"], "--no-resume"),
        ("evaluate a missing folder", ["evaluate", str(d / "nofolder")], "folder"),
        ("--weights with --method dpsr", ["reconstruct", c, "-o", str(d / "m.ply"), "--method", "dpsr", "--weights",
                                          str(d / "none.safetensors")], "drop --weights"),
    ] + ([] if _has_cuda() else [  # torch's own error, mid-run, before: dpsr did not check the device
        ("--device cuda without CUDA", ["reconstruct", c, "-o", str(d / "m.ply"), "--method", "dpsr", "--device", "cuda",
                                        "--resolution", "16"], "no CUDA device"),
    ])


def _has_cuda() -> bool:
    import torch
    return torch.cuda.is_available()


def test_other_bad_commands_fail_with_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # default output folders would land here, and be caught below
    cases = _bad_commands(tmp_path)
    cases.append(("memory budget variable not a number", ["reconstruct", str(tmp_path / "c.npz"), "-o", str(tmp_path / "m.ply")],
                  "NPSR_MEMORY_BUDGET"))
    for name, argv, words in cases:
        if name.startswith("memory budget variable"):
            monkeypatch.setenv("NPSR_MEMORY_BUDGET", "lots")
        code = main(argv)
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("npsr: error: "), (name, code, err)
        assert words in lines[0], (name, lines[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "c.npz", "c.ply", "run"]  # nothing was written


def test_bad_inputs_fail_with_one_line_and_exit_2(tmp_path, capsys):
    """In-process through the CLI entry point (fast); the real process is checked below."""
    for name, path, extra in _bad_inputs(tmp_path):
        out = tmp_path / f"out_{name.replace(' ', '_')}.ply"
        code = main(["reconstruct", str(path), "-o", str(out), *map(str, extra)])
        err = capsys.readouterr().err
        assert code == 2, (name, code, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("npsr: error: "), (name, err)
        assert not out.exists() and not list(tmp_path.glob("*.tmp")), name


@pytest.mark.parametrize("case", [0, 4, 14])
def test_bad_inputs_in_a_real_process(tmp_path, case):
    name, path, extra = _bad_inputs(tmp_path)[case]
    r = npsr("reconstruct", path, "-o", tmp_path / "o.ply", *extra)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, (name, r.stderr)


@pytest.mark.slow
def test_demo_runs_without_files(tmp_path, tiny_weights):
    r = npsr("demo", "--out-dir", tmp_path / "d", "--resolution", 32, "--points", 3000, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Chamfer-L1" in r.stdout and "F-score" in r.stdout
    assert (tmp_path / "d" / "demo.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "d" / "demo_mesh.ply").stat().st_size > 1000


def test_progress_names_the_stages_only_when_asked_or_on_a_terminal(tmp_path, good_ply, tiny_weights):
    """--progress always draws the stages on stderr; auto is silent when stderr is not a terminal
    (as here, a pipe), and the mesh is the same either way."""
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    loud = npsr("reconstruct", good_ply, "-o", a, "--resolution", 16, "--weights", tiny_weights, "--progress", "always")
    quiet = npsr("reconstruct", good_ply, "-o", b, "--resolution", 16, "--weights", tiny_weights)
    assert loud.returncode == 0 and quiet.returncode == 0, loud.stderr + quiet.stderr
    for name in ("read", "denoise", "field", "network", "mesh", "write", "7/7 stages"):
        assert name in loud.stderr, (name, loud.stderr)
    assert "stages" not in quiet.stderr
    assert a.read_bytes() == b.read_bytes()


def test_auto_progress_follows_the_expected_time():
    import io

    from npsr.common.progress import expected_seconds, show_progress

    class Tty(io.StringIO):
        def isatty(self):
            return True
    assert expected_seconds(25_000, 256) > expected_seconds(25_000, 128) > expected_seconds(1_000, 128)
    assert show_progress("auto", expected_seconds(25_000, 256), Tty())
    assert not show_progress("auto", expected_seconds(25_000, 64), Tty())
    assert not show_progress("auto", expected_seconds(25_000, 256), io.StringIO())  # not a terminal
    assert show_progress("always", 0.0, io.StringIO()) and not show_progress("never", 99.0, Tty())


@pytest.mark.parametrize("args", [["--help"], ["reconstruct", "cloud.ply", "-o", "out.ply", "--resolution", "7"],
                                  ["reconstruct", "missing.ply", "-o", "out.ply"]])
def test_help_and_argument_errors_load_no_heavy_library(tmp_path, args):
    """`npsr --help` and refused arguments answer before torch, scipy or trimesh load (issue 17: < 0.5 s)."""
    code = ("import sys\nfrom npsr.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('torch', 'scipy', 'trimesh', 'skimage') if m in sys.modules]\n"
            "print('HEAVY', heavy)\n")
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=tmp_path, capture_output=True, text=True)
    assert "HEAVY []" in out.stdout, out.stdout + out.stderr


def test_every_scene_kind_is_a_choice_of_the_command():
    from npsr.cli import build_parser
    from npsr.evaluation.scenes import SCENE_KINDS
    bench = next(a for a in build_parser()._subparsers._group_actions[0].choices["bench"]._actions if a.dest == "scenes")
    assert set(bench.choices) == set(SCENE_KINDS)


def test_a_reconstruct_process_leaves_at_once_with_its_output_whole(tmp_path, good_ply, tiny_weights):
    """``npsr reconstruct`` skips the interpreter's teardown (``cli.entry``): its lines still reach a
    pipe whole, its mesh is the one ``main`` writes, and its exit code stays (0, and 2 for an error)."""
    ok = npsr("reconstruct", good_ply, "-o", tmp_path / "a.ply", "--resolution", 16, "--weights", tiny_weights, "--timings")
    assert ok.returncode == 0 and ok.stdout.rstrip().endswith("a.ply") and "total" in ok.stderr.splitlines()[-1], ok.stderr
    assert main(["reconstruct", str(good_ply), "-o", str(tmp_path / "b.ply"), "--resolution", "16", "--weights",
                 str(tiny_weights)]) == 0
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    bad = npsr("reconstruct", tmp_path / "missing.ply", "-o", tmp_path / "c.ply")
    assert bad.returncode == 2 and bad.stderr.strip() == f"npsr: error: input file not found: {tmp_path / 'missing.ply'}"
