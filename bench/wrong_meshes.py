"""Inputs that gave wrong meshes with exit 0 (issue 52), invented anew, each checked against its truth.

    python bench/wrong_meshes.py runs/wrong_meshes.md [--only CLASS ...] [--timeout 300]

``CASES`` is a list of (class, name, builder): a builder writes its files into a folder and returns
(the arguments of ``python -m npsr``, the truth). The truth is "refuse" (exit 2 and one
``npsr: error:`` line is right), or a dict: the mesh's ``bounds`` (2, 3), ``volume`` and ``bodies``,
and ``note``, a phrase the warning must hold (None: no warning is due). A case is ``clean`` (refused in
one line where that is right, or the right mesh with the warning due), ``wrong`` (a mesh off its
truth, a missing warning, or a refusal of an input that has a right mesh), or ``traceback``.
``API`` holds in-process cases of the Python API: ``clean`` is an NpsrError naming the argument,
``traceback`` any other exception, ``wrong`` an answer. Classes: ``scene model`` (objects and
scenes mixed up), ``windows``, ``sensors``, ``strays``, ``api tensors``.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import trimesh

SPHERE_V = 4.0 / 3.0 * math.pi * 0.125   # the volume of a sphere of radius 0.5


def _sphere(n=2000, r=0.5, seed=0, centre=(0.0, 0.0, 0.0)):
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * r + centre, v.copy()


def _sphere_truth(r=0.5, centre=(0.0, 0.0, 0.0), note=None, bodies=1):
    c = np.asarray(centre, dtype=float)
    return dict(bounds=np.array([c - r, c + r]), volume=bodies * 4.0 / 3.0 * math.pi * r ** 3, bodies=bodies, note=note)


def _xyzn(d: Path, name: str, p, n) -> Path:
    np.savetxt(d / name, np.hstack([p, n]) if n is not None else p)
    return d / name


def _out(d: Path) -> str:
    return str(d / "out.ply")


CLOSED = "closed object"
STRAY = "lie far from the rest"

# ---- the scene model on a closed object, and scenes that must stay scenes --------------------------


def _closed_cli(points=2000, voxel=0.02, extra=(), centre=(0.0, 0.0, 0.0), est=False, note=CLOSED):
    def build(d: Path):
        p, n = _sphere(points, centre=centre)
        f = _xyzn(d, "s.xyz" if est else "s.xyzn", p, None if est else n)
        return ["reconstruct", str(f), "-o", _out(d), "--voxel-size", str(voxel), *(["--estimate-normals"] if est else []),
                *extra], _sphere_truth(centre=centre, note=note)
    return build


def _mesh_cli(mesh_fn, truth_fn, *extra):
    def build(d: Path):
        m = mesh_fn()
        m.export(d / "m.stl")
        return ["reconstruct", str(d / "m.stl"), "-o", _out(d), "--samples", "3000", *extra], truth_fn(m)
    return build


def _truth_of(m, note=CLOSED, bodies=1):
    return dict(bounds=m.bounds, volume=float(m.volume), bodies=bodies, note=note)


def _two_spheres(d: Path):
    p, n = _sphere(1500)
    q, m = _sphere(1500, seed=1, centre=(2.0, 0, 0))
    f = _xyzn(d, "two.xyzn", np.r_[p, q], np.r_[n, m])
    return (["reconstruct", str(f), "-o", _out(d), "--voxel-size", "0.03"],
            dict(bounds=np.array([[-0.5, -0.5, -0.5], [2.5, 0.5, 0.5]]), volume=2 * SPHERE_V, bodies=2, note=CLOSED))


def _open_scan(d: Path):
    """One side of a sphere, as a sensor sees it: a scan, which keeps the scene model (no note)."""
    p, n = _sphere(3000)
    keep = p[:, 2] > 0
    f = _xyzn(d, "cap.xyzn", p[keep], n[keep])
    return ["reconstruct", str(f), "-o", _out(d), "--voxel-size", "0.02", "--trim", "2"], dict(scene=True)


def _terrain(d: Path):
    xy = np.random.default_rng(0).uniform(-2, 2, (6000, 2))
    p = np.c_[xy, 0.1 * np.sin(2 * xy[:, 0])]
    n = np.c_[-0.2 * np.cos(2 * xy[:, 0]), np.zeros(len(xy)), np.ones(len(xy))]
    f = _xyzn(d, "ground.xyzn", p, n / np.linalg.norm(n, axis=1, keepdims=True))
    return ["reconstruct", str(f), "-o", _out(d), "--voxel-size", "0.05", "--trim", "2"], dict(scene=True)


def _room(d: Path):
    """The inside of a box room, normals into the room: a scene."""
    box = trimesh.creation.box((4.0, 3.0, 2.5))
    p, face = trimesh.sample.sample_surface_even(box, 8000, seed=0)
    f = _xyzn(d, "room.xyzn", p, -box.face_normals[face])
    return ["reconstruct", str(f), "-o", _out(d), "--voxel-size", "0.05", "--trim", "2"], dict(scene=True)


def _refuse_scene_model(mesh_fn, *extra):
    def build(d: Path):
        mesh_fn().export(d / "m.stl")
        return ["reconstruct", str(d / "m.stl"), "-o", _out(d), "--samples", "3000", "--model", "scene", *extra], "refuse"
    return build


def _box():
    return trimesh.creation.box((1.0, 0.6, 0.4))


def _torus():
    return trimesh.creation.torus(0.4, 0.12)


def _cylinder():
    return trimesh.creation.cylinder(0.3, 1.0)


# ---- windows ---------------------------------------------------------------------------------------

def _window(window, overlap, *extra, truth="refuse"):
    def build(d: Path):
        p, n = _sphere(2000)
        f = _xyzn(d, "s.xyzn", p, n)
        return (["reconstruct", str(f), "-o", _out(d), "--voxel-size", "0.02", "--window", str(window), "--overlap",
                 str(overlap), *extra], _sphere_truth() if truth == "sphere" else truth)
    return build


# ---- sensors -------------------------------------------------------------------------------------

def _pcd(d: Path, p, view):
    lines = ["VERSION 0.7", "FIELDS x y z", "SIZE 4 4 4", "TYPE F F F", "COUNT 1 1 1", f"WIDTH {len(p)}", "HEIGHT 1"]
    lines += [f"VIEWPOINT {view}"] if view else []
    lines += [f"POINTS {len(p)}", "DATA ascii"] + [" ".join(f"{v:.6f}" for v in q) for q in p]
    (d / "c.pcd").write_text("\n".join(lines) + "\n")
    return d / "c.pcd"


def _pcd_box(view, offset=(2.0, 0.5, 0.3)):
    def build(d: Path):
        box = _box()
        p, _ = trimesh.sample.sample_surface_even(box, 2000, seed=0)
        f = _pcd(d, p + offset, view)
        b = box.copy()
        b.apply_translation(offset)
        return ["reconstruct", str(f), "-o", _out(d), "--estimate-normals", "--resolution", "64"], _truth_of(b, note=None)
    return build


def _viewpoint(view, *extra):
    def build(d: Path):
        p, _ = _sphere(800)
        f = _xyzn(d, "s.xyz", p, None)
        return ["reconstruct", str(f), "-o", _out(d), "--estimate-normals", "--viewpoint", view, *extra], "refuse"
    return build


def _npz_sensors(kind):
    def build(d: Path):
        p, _ = _sphere(1500)
        s = {"on points": p.copy(), "far": p * 1e9}[kind]
        np.savez(d / "c.npz", points=p, viewpoints=s)
        return ["reconstruct", str(d / "c.npz"), "-o", _out(d), "--estimate-normals", "--resolution", "64"], _sphere_truth()
    return build


def _las_sensors_on_points(d: Path):
    from npsr.io import write_las
    p, _ = _sphere(1500)
    p = p * 10.0
    write_las(d / "c.las", p, sensors=p)
    return (["reconstruct", str(d / "c.las"), "-o", _out(d), "--estimate-normals", "--resolution", "64"],
            _sphere_truth(r=5.0))


# ---- strays --------------------------------------------------------------------------------------

def _strays(extra_points, *extra, note=STRAY, truth=None, grid=True):
    def build(d: Path):
        p, n = _sphere(2000)
        q = np.asarray(extra_points, dtype=float).reshape(-1, 3)
        f = _xyzn(d, "s.xyzn", np.r_[p, q], np.r_[n, np.tile([1.0, 0, 0], (len(q), 1))])
        return (["reconstruct", str(f), "-o", _out(d), *(["--resolution", "64"] if grid else []), *extra],
                truth or _sphere_truth(note=note))
    return build


def _strays_estimated(d: Path):
    p, _ = _sphere(2000)
    f = _xyzn(d, "s.xyz", np.r_[p, [[0.0, 1e4, 0.0]]], None)
    return ["reconstruct", str(f), "-o", _out(d), "--estimate-normals", "--resolution", "64"], _sphere_truth(note=STRAY)


def _far_body(d: Path):
    p, n = _sphere(2000)
    q, m = _sphere(300, r=0.1, seed=2, centre=(3.0, 0, 0))
    f = _xyzn(d, "s.xyzn", np.r_[p, q], np.r_[n, m])
    truth = dict(bounds=np.array([[-0.5, -0.5, -0.5], [3.1, 0.5, 0.5]]), volume=SPHERE_V + 4 / 3 * math.pi * 1e-3,
                 bodies=2, note=None)
    return ["reconstruct", str(f), "-o", _out(d), "--resolution", "128"], truth


CASES = [
    ("scene model", "sphere, voxel-size 0.02 (the issue's)", _closed_cli()),
    ("scene model", "sphere far from the origin", _closed_cli(centre=(1e4, -3e3, 50.0))),
    ("scene model", "sphere, x y z only, estimated", _closed_cli(est=True)),
    ("scene model", "sphere of 20 000 points, 125 voxels", _closed_cli(points=20000, voxel=0.008)),
    ("scene model", "box part STL, voxel-size 0.02", _mesh_cli(_box, _truth_of, "--voxel-size", "0.02")),
    ("scene model", "torus STL, voxel-size 0.02", _mesh_cli(_torus, _truth_of, "--voxel-size", "0.02")),
    ("scene model", "two spheres, voxel-size 0.03", _two_spheres),
    ("scene model", "--model scene, box part, one grid", _refuse_scene_model(_box)),
    ("scene model", "--model scene, cylinder, windows", _refuse_scene_model(_cylinder, "--voxel-size", "0.02")),
    ("scene model", "--model object --voxel-size keeps windows", _mesh_cli(_box, lambda m: _truth_of(m, note=None),
                                                                       "--voxel-size", "0.02", "--model", "object")),
    ("scene model", "open cap of a sphere stays a scene", _open_scan),
    ("scene model", "terrain stays a scene", _terrain),
    ("scene model", "room seen from inside stays a scene", _room),
    ("windows", "--window 8 --overlap 4", _window(8, 4)),
    ("windows", "--window 16 --overlap 8, dpsr", _window(16, 8, "--method", "dpsr")),
    ("windows", "--window 16 --overlap 8, --model object", _window(16, 8, "--model", "object")),
    ("windows", "--window 24 --overlap 12, dpsr", _window(24, 12, "--method", "dpsr", truth="sphere")),
    ("windows", "--window 32 --overlap 16, dpsr", _window(32, 16, "--method", "dpsr", truth="sphere")),
    ("sensors", "PCD default VIEWPOINT, closed box", _pcd_box("0 0 0 1 0 0 0")),
    ("sensors", "PCD without VIEWPOINT, closed box", _pcd_box(None)),
    ("sensors", "PCD VIEWPOINT all zeros, closed box", _pcd_box("0 0 0 0 0 0 0")),
    ("sensors", "--viewpoint 1e308 x3, scene", _viewpoint("1e308,1e308,1e308", "--voxel-size", "0.05")),
    ("sensors", "--viewpoint 1e300,0,0, object", _viewpoint("1e300,0,0")),
    ("sensors", "--viewpoint 2e4 away, scene", _viewpoint("0,-2e4,0", "--voxel-size", "0.05")),
    ("sensors", "NPZ viewpoints equal to the points", _npz_sensors("on points")),
    ("sensors", "NPZ viewpoints 1e9 times out", _npz_sensors("far")),
    ("sensors", "LAS sensor columns equal to the points", _las_sensors_on_points),
    ("strays", "one point 1e6 away", _strays([[1e6, 0, 0]])),
    ("strays", "five points together 1e5 away", _strays(1e5 + np.eye(5, 3))),
    ("strays", "three strays on three sides", _strays([[50, 0, 0], [0, -80, 0], [0, 0, 300]])),
    ("strays", "ten strays scattered 1e3 out", _strays(np.random.default_rng(1).normal(size=(10, 3)) * 1e3)),
    ("strays", "a stray with estimated normals", _strays_estimated),
    ("strays", "a stray with --voxel-size (routed)", _strays([[1e6, 0, 0]], "--voxel-size", "0.02", note=CLOSED, grid=False)),
    ("strays", "a far small body is kept", _far_body),
]


def _bodies(mesh) -> int:
    m = mesh.copy()
    m.merge_vertices()
    return len(m.split(only_watertight=False))


def judge(truth, rc: int, err: str, out: Path, stdout: str) -> tuple[str, str]:
    """(outcome, why) of one CLI run against its truth."""
    lines = [x for x in err.strip().splitlines() if x]
    if "Traceback" in err or rc not in (0, 2):
        return "traceback", lines[-1] if lines else f"exit {rc}"
    if truth == "refuse":
        ok = rc == 2 and len(lines) == 1 and lines[0].startswith("npsr: error: ")
        return ("clean" if ok else "wrong"), lines[-1] if lines else "exit 0: a mesh"
    if rc == 2:
        return "wrong", lines[-1]
    if truth.get("scene"):
        ok = "closed object" not in err and "the scene model" in stdout
        return ("clean" if ok else "wrong"), "kept the scene model" if ok else (lines[-1] if lines else stdout[-120:])
    mesh = trimesh.load(out, process=False)
    b, v, k = mesh.bounds, float(mesh.volume), _bodies(mesh)
    size = float(np.ptp(truth["bounds"], axis=0).max())
    problems = []
    if not np.allclose(b, truth["bounds"], atol=0.03 * size):
        problems.append(f"bounds {np.round(b, 3).tolist()}")
    if abs(v / truth["volume"] - 1) > 0.06:
        problems.append(f"volume {v:.4g} of {truth['volume']:.4g}")
    if k != truth["bodies"]:
        problems.append(f"{k} bodies of {truth['bodies']}")
    note = truth.get("note")
    if note and note not in err:
        problems.append(f"no warning saying '{note}'")
    return ("wrong", "; ".join(problems)) if problems else ("clean", f"right mesh ({k} bodies, volume {v:.4g})"
                                                             + (f"; {lines[-1][:100]}" if lines else ""))


def run_case(cls, name, build, folder: Path, timeout: float) -> dict:
    try:
        args, truth = build(folder)
    except Exception as e:  # noqa: BLE001 (a case that cannot be built is reported, not raised)
        return dict(cls=cls, name=name, outcome="not built", seconds=0.0, line=f"{type(e).__name__}: {e}")
    start = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "npsr", *args], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(cls=cls, name=name, outcome="hang", seconds=timeout, line="timeout")
    outcome, why = judge(truth, r.returncode, r.stderr, folder / "out.ply", r.stdout)
    return dict(cls=cls, name=name, outcome=outcome, seconds=time.perf_counter() - start, line=why[:240])


# ---- the API, in process -------------------------------------------------------------------------

def api_cases():
    import torch

    from npsr import DPSR, Reconstructor
    from npsr.normals.orientation import oriented_normals
    p, n = (torch.tensor(a, dtype=torch.float32) for a in _sphere(400))
    rec = Reconstructor.load(device="cpu")
    occ = rec.occupancy
    return [
        ("device 'meta'", "device", lambda: Reconstructor.load(device="meta")),
        ("device 'mps'", "device", lambda: Reconstructor.load(device="mps")),
        ("device torch.device('meta')", "device", lambda: DPSR(device=torch.device("meta"))),
        ("device 'xla'", "device", lambda: DPSR(device="xla")),
        ("device 'cpu:0x'", "device", lambda: Reconstructor.load(device="cpu:0x")),
        ("device 1.5", "device", lambda: DPSR(device=1.5)),
        ("occupancy, meta points", "points", lambda: occ(p.to("meta"), n, 16)),
        ("occupancy, meta normals", "normals", lambda: occ(p, n.to("meta"), 16)),
        ("occupancy, float16 NaN", "points", lambda: occ(torch.cat([p[:-1], torch.full((1, 3), math.nan)]).half(), n.half(), 16)),
        ("occupancy, inf normals", "normals", lambda: occ(p, n * math.inf, 16)),
        ("occupancy, (0, 3)", "points", lambda: occ(torch.zeros(0, 3), torch.zeros(0, 3), 16)),
        ("occupancy, (2, 0, 3) batch", "points", lambda: occ(torch.zeros(2, 0, 3), torch.zeros(2, 0, 3), 16)),
        ("occupancy, 9 points", "points", lambda: occ(p[:9], n[:9], 16)),
        ("occupancy, identical points", "points", lambda: occ(p[:1].repeat(50, 1), n[:50], 16)),
        ("occupancy, rounded int normals", "normals", lambda: occ(p, (n * 0.9).long(), 16)),
        ("occupancy, bool normals", "normals", lambda: occ(p, n > 0, 16)),
        ("occupancy, complex points", "points", lambda: occ(p.to(torch.complex64), n, 16)),
        ("occupancy, one zero normal", "normals", lambda: occ(p, torch.cat([n[:-1], torch.zeros(1, 3)]), 16)),
        ("DPSR occupancy, NaN grad points", "points", lambda: DPSR().occupancy((p * math.nan).requires_grad_(), n, 16)),
        ("oriented_normals, k='16'", "`k`", lambda: oriented_normals(p.numpy(), "16")),
        ("oriented_normals, k=np.float64(16)", "`k`", lambda: oriented_normals(p.numpy(), np.float64(16))),
        ("oriented_normals, k=None", "`k`", lambda: oriented_normals(p.numpy(), None)),
        ("oriented_normals, NaN points", "points", lambda: oriented_normals(np.r_[p.numpy()[:-1], [[math.nan] * 3]])),
        ("oriented_normals, inf tensor", "points", lambda: oriented_normals(p * math.inf)),
        ("oriented_normals, meta tensor", "points", lambda: oriented_normals(p.to("meta"))),
        ("oriented_normals, strings", "points", lambda: oriented_normals([["a", "b", "c"]] * 20)),
        ("oriented_normals, viewpoint on points", "viewpoint", lambda: oriented_normals(p.numpy(), 16, p.numpy(), True)),
        ("oriented_normals, viewpoint 'abc'", "viewpoint", lambda: oriented_normals(p.numpy(), 16, "abc", True)),
    ]


def run_api() -> list[dict]:
    from npsr.errors import NpsrError
    rows = []
    for name, arg, call in api_cases():
        start = time.perf_counter()
        try:
            call()
            outcome, line = "wrong", "accepted"
        except NpsrError as e:
            outcome, line = ("clean" if arg in str(e) else "wrong"), str(e)
        except Exception as e:  # noqa: BLE001 (what the case is looking for)
            outcome, line = "traceback", f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        rows.append(dict(cls="api tensors", name=name, outcome=outcome, seconds=time.perf_counter() - start, line=line[:240]))
    return rows


OUTCOMES = ("clean", "traceback", "wrong", "hang", "not built")


def report(rows: list[dict]) -> str:
    counts = Counter((r["cls"], r["outcome"]) for r in rows)
    classes = list(dict.fromkeys(r["cls"] for r in rows))
    out = ["# Wrong meshes without a word: a new round", "", f"{len(rows)} cases.", "",
           "| class | cases | " + " | ".join(OUTCOMES) + " |", "|---|---|" + "---|" * len(OUTCOMES)]
    for c in classes + ["all"]:
        sel = [r for r in rows if c in ("all", r["cls"])]
        out.append(f"| {c} | {len(sel)} | " + " | ".join(str(sum(counts[(k, o)] for k in classes if c in ("all", k)))
                                                      for o in OUTCOMES) + " |")
    out += ["", "| class | case | outcome | s | what it gave |", "|---|---|---|---|---|"]
    out += [f"| {r['cls']} | {r['name']} | {r['outcome']} | {r['seconds']:.1f} | {r['line'].replace('|', '/')} |" for r in rows]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", help="Markdown report to write")
    ap.add_argument("--only", nargs="+", help="these classes only")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds a case may run (default 300)")
    a = ap.parse_args(argv)
    rows = []
    if not a.only or "api tensors" in a.only:
        rows += run_api()
        for r in rows:
            print(f"{r['outcome']:>10}  api tensors / {r['name']}: {r['line'][:120]}", flush=True)
    with tempfile.TemporaryDirectory(prefix="npsr_wrong_") as tmp:
        for i, (cls, name, build) in enumerate(c for c in CASES if not a.only or c[0] in a.only):
            folder = Path(tmp) / str(i)
            folder.mkdir()
            rows.append(run_case(cls, name, build, folder, a.timeout))
            r = rows[-1]
            print(f"{r['outcome']:>10}  {r['seconds']:5.1f} s  {cls} / {name}: {r['line'][:140]}", flush=True)
    Path(a.report).parent.mkdir(parents=True, exist_ok=True)
    Path(a.report).write_text(report(rows))
    print(f"wrote {a.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
