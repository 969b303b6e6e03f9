"""Evaluation on a folder of watertight meshes: npsr against DPSR, ConvONet conventions.

For every mesh: normalise to the unit box (bounding box centred, longest edge 1),
draw input clouds (Poisson-disk samples with face normals; fixed seeds) for each
condition, reconstruct with each method at each resolution, and score with
``npsr.metrics`` (100 000 samples per surface). Rows go to ``results.csv`` as they
are made (a rerun skips rows already there); ``summary.md`` holds the means.
"""
from __future__ import annotations

import csv
import logging
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from .errors import NpsrError
from .io import VOXEL_FORMATS, read_voxels
from .metrics import compare_meshes
from .occupancy import mesh_from_field
from .grid import to_unit_cube
from .sampling import corrupt, poisson_disk_sample

MESH_EXTS = (".stl", ".obj", ".off", ".ply", ".glb")
FIELDS = ["shape", "condition", "method", "resolution", "chamfer_l1", "fscore@0.01", "fscore@0.015", "fscore@0.02",
          "normal_consistency", "watertight", "seconds"]


@dataclass(frozen=True)
class Condition:
    name: str
    points: int
    noise: float = 0.0      # unit-box units
    outliers: float = 0.0


DEFAULT_CONDITIONS = (Condition("3k_noise0.005", 3000, 0.005), Condition("1k_clean", 1000, 0.0))


def find_meshes(folder: str | Path, voxels: bool = False) -> list[Path]:
    """Mesh files under ``folder`` (and voxel files: binvox, .mat, .npz, .npy, if ``voxels``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NpsrError(f"not a folder: {folder}")
    exts = MESH_EXTS + (VOXEL_FORMATS if voxels else ())
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in exts and p.is_file())


def load_shape(path: Path) -> trimesh.Trimesh | None:
    """A mesh file (watertight only) or the first grid of a voxel file, in the unit box; None if unusable."""
    if path.suffix.lower() not in VOXEL_FORMATS:
        return load_watertight(path)
    try:
        grids = read_voxels(path)
    except NpsrError:
        return None
    if not grids or grids[0].sum() == 0:
        return None
    r = grids[0].shape[0]
    m = mesh_from_field(grids[0].astype(np.float32), 0.5, lo=0.0, hi=float(r))
    m.vertices = to_unit_cube(m.vertices)[0]
    return m


def load_watertight(path: Path) -> trimesh.Trimesh | None:
    """The mesh in the unit box, or None when it is not a watertight triangle mesh."""
    try:
        m = trimesh.load(str(path), force="mesh", process=False)
    except Exception:
        return None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) < 4:
        return None
    # geometry only: texture seams must not split the surface
    m = trimesh.Trimesh(vertices=m.vertices, faces=m.faces, process=True)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    if not m.is_watertight or m.area <= 0:
        return None
    # outward winding for every body: an inverted body would give inward normals to every method's input
    trimesh.repair.fix_normals(m, multibody=True)
    m.vertices = to_unit_cube(m.vertices)[0]
    return m


def case_seed(name: str, cond: Condition) -> int:
    """The input seed of a shape (its path under the folder) in a condition: the same in every run."""
    return zlib.crc32(f"{name}/{cond.name}".encode())


def make_input(gt: trimesh.Trimesh, cond: Condition, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p, n = poisson_disk_sample(gt, cond.points, rng, smooth_normals=False)
    return corrupt(p, n, rng, noise=cond.noise, outliers=cond.outliers)


def _done(csv_path: Path) -> set[tuple[str, str, str, str]]:
    if not csv_path.exists():
        return set()
    with open(csv_path) as f:
        return {(r["shape"], r["condition"], r["method"], r["resolution"]) for r in csv.DictReader(f)}


def summarise(csv_path: Path) -> str:
    """Markdown table of means per condition, method and resolution."""
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    groups: dict[tuple[str, str, int], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["condition"], r["method"], int(r["resolution"])), []).append(r)
    lines = ["| condition | method | resolution | shapes | Chamfer-L1 | F-score@1% | normal consistency | watertight | median s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (c, m, res), rs in sorted(groups.items()):
        mean = lambda k: np.mean([float(r[k]) for r in rs])
        wt = sum(r["watertight"] == "True" for r in rs)
        lines.append(f"| {c} | {m} | {res} | {len(rs)} | {mean('chamfer_l1'):.4f} | {mean('fscore@0.01'):.3f} | "
                     f"{mean('normal_consistency'):.3f} | {wt}/{len(rs)} | {np.median([float(r['seconds']) for r in rs]):.2f} |")
    return "\n".join(lines) + "\n"


def run_evaluation(folder, out, resolutions=(64, 128), weights=None, limit: int | None = None,
                   methods=("npsr", "dpsr"), conditions=DEFAULT_CONDITIONS, voxels: bool = False) -> Path:
    """Score ``methods`` on every usable shape of ``folder``; rows go to ``out/results.csv`` (resumable)."""
    from .checks import check_resolution
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    for r in resolutions:  # a bad grid would score every shape as a failure
        check_resolution(r)
    paths = find_meshes(folder, voxels)  # first: a bad folder writes nothing
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "results.csv"
    done = _done(csv_path)
    from .methods import make_method
    impl = {m: make_method(m, weights) for m in methods}
    new = not csv_path.exists()
    f = open(csv_path, "a", newline="")
    w = csv.DictWriter(f, fieldnames=FIELDS)
    if new:
        w.writeheader()
    used, skipped = 0, []
    for path in tqdm(paths, desc="shapes", unit="shape"):
        if limit is not None and used >= limit:
            break
        name = str(path.relative_to(folder))
        gt = load_shape(path)
        if gt is None:
            skipped.append(name)
            continue
        used += 1
        for cond in conditions:
            seed = case_seed(name, cond)
            pts = nrm = None
            for method in methods:
                for res in resolutions:
                    if (name, cond.name, method, str(res)) in done:
                        continue
                    if pts is None:
                        pts, nrm = make_input(gt, cond, seed)
                    t = time.perf_counter()
                    try:
                        mesh = impl[method].reconstruct(pts, nrm, res)
                    except NpsrError:
                        mesh = None
                    dt = time.perf_counter() - t
                    s = compare_meshes(mesh, gt)
                    w.writerow({"shape": name, "condition": cond.name, "method": method, "resolution": res,
                                "chamfer_l1": f"{s.chamfer_l1:.6f}", "fscore@0.01": f"{s.fscore[0.01]:.5f}",
                                "fscore@0.015": f"{s.fscore[0.015]:.5f}", "fscore@0.02": f"{s.fscore[0.02]:.5f}",
                                "normal_consistency": f"{s.normal_consistency:.5f}",
                                "watertight": bool(mesh is not None and mesh.is_watertight), "seconds": f"{dt:.3f}"})
                    f.flush()
    f.close()
    summary = summarise(csv_path)
    (out / "summary.md").write_text(summary)
    if skipped:
        (out / "skipped.txt").write_text("\n".join(skipped) + "\n")
    print(summary)
    print(f"{used} shapes scored, {len(skipped)} skipped (not watertight); rows in {csv_path}")
    return csv_path
