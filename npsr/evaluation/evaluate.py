"""Evaluation on a folder of watertight meshes: npsr against DPSR, ConvONet conventions.

For every mesh: normalise to the unit box (bounding box centred, longest edge 1),
draw input clouds (Poisson-disk samples with face normals; fixed seeds) for each
condition, reconstruct with each method at each resolution, and score with
``npsr.evaluation.metrics`` (100 000 samples per surface). Rows go to ``results.csv`` as they
are made, each line whole (a rerun skips rows already there and drops a torn last
line); ``summary.md`` holds the means of ``aggregate``, the one aggregation that the
tables of ``npsr.evaluation.bench`` use too. Every report file is written by ``write_report``
(atomically: a reader never sees half a file).
"""
from __future__ import annotations

import csv
import logging
import os
import sys
import time
import warnings
import zlib
from dataclasses import dataclass
from io import StringIO
from pathlib import Path
from typing import BinaryIO

import numpy as np
import trimesh
from tqdm import tqdm

from npsr.errors import NpsrError, OpenCloudWarning
from npsr.io import MESH_FORMATS, VOXEL_FORMATS, check_folder, read_voxels, write_atomic
from npsr.evaluation.metrics import compare_meshes
from npsr.synthetic.occupancy import mesh_from_field
from npsr.field.grid import to_unit_cube
from npsr.synthetic.sampling import VIEW_DISTANCE, corrupt, occlude, poisson_disk_sample, random_viewpoints, uneven_keep

FIELDS = ["shape", "condition", "method", "resolution", "chamfer_l1", "fscore@0.01", "fscore@0.015", "fscore@0.02",
          "normal_consistency", "watertight", "seconds"]
NUMERIC = ("chamfer_l1", "fscore@0.01", "fscore@0.015", "fscore@0.02", "normal_consistency", "seconds")


@dataclass(frozen=True)
class Condition:
    name: str
    points: int
    noise: float = 0.0      # unit-box units
    outliers: float = 0.0
    views: int = 0          # > 0: only the points seen from this many sensor positions (holes from occlusion)
    density: float = 1.0    # > 1: the density falls by this factor across the shape


COVERAGE_OVERSAMPLE = 8  # a condition with holes or uneven density draws this many times its points, then thins them

DEFAULT_CONDITIONS = (Condition("3k_noise0.005", 3000, 0.005), Condition("1k_clean", 1000, 0.0))


def shape_formats(voxels: bool = False) -> tuple[str, ...]:
    """The extensions of the shape files read: ``npsr.io.MESH_FORMATS``, and ``VOXEL_FORMATS`` if ``voxels``."""
    return MESH_FORMATS + (VOXEL_FORMATS if voxels else ())


def find_meshes(folder: str | Path, voxels: bool = False) -> list[Path]:
    """Shape files under ``folder``, sorted: meshes, and voxel files if ``voxels`` (``shape_formats``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NpsrError(f"not a folder: {folder}")
    exts = shape_formats(voxels)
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


def usable_shapes(folder: str | Path, limit: int | None = None, paths: list[Path] | None = None):
    """(name under ``folder``, ``load_shape`` mesh) of the first ``limit`` usable shapes of ``paths``
    (default: ``find_meshes(folder)``), the shapes ``npsr bench --limit`` scores."""
    folder = Path(folder)
    used = 0
    for path in find_meshes(folder) if paths is None else paths:
        if limit is not None and used >= limit:
            return
        gt = load_shape(path)
        if gt is not None:
            used += 1
            yield str(path.relative_to(folder)), gt


def case_seed(name: str, cond: Condition) -> int:
    """The input seed of a shape (its path under the folder) in a condition: the same in every run."""
    return zlib.crc32(f"{name}/{cond.name}".encode())


def make_input(gt: trimesh.Trimesh, cond: Condition, seed: int, with_clean: bool = False):
    """The (N, 3) points and (N, 3) true normals of ``cond`` on ``gt``, and with ``with_clean`` also
    the (N, 3) points before their noise (where the sampler put them)."""
    rng = np.random.default_rng(seed)
    if cond.views or cond.density > 1:  # thin a denser sample, then keep the count
        p, n = poisson_disk_sample(gt, COVERAGE_OVERSAMPLE * cond.points, rng, smooth_normals=False)
        keep = uneven_keep(p, cond.density, rng) if cond.density > 1 else np.ones(len(p), dtype=bool)
        if cond.views:
            keep &= occlude(p, random_viewpoints(cond.views, np.zeros(3), VIEW_DISTANCE, rng))
        idx = np.flatnonzero(keep)
        idx = np.sort(rng.choice(idx, size=min(cond.points, len(idx)), replace=False))
        p, n = p[idx], n[idx]
    else:
        p, n = poisson_disk_sample(gt, cond.points, rng, smooth_normals=False)
    noisy, n = corrupt(p, n, rng, noise=cond.noise, outliers=cond.outliers)
    return (noisy, n, p) if with_clean else (noisy, n)


def _line(values) -> bytes:
    """One CSV line (``csv`` defaults: minimal quoting, ``\\r\\n`` at the end), UTF-8."""
    buf = StringIO()
    csv.writer(buf).writerow(values)
    return buf.getvalue().encode()


def _write_whole(f, data: bytes) -> None:
    """All of ``data`` to the unbuffered file ``f``: one write (repeated only if the system writes less)."""
    view = memoryview(data)
    while view:
        view = view[f.write(view):]


def open_results(csv_path: Path) -> tuple[set[tuple[str, str, str, str]], BinaryIO]:
    """``results.csv`` made ready to append whole rows: (the (shape, condition, method, resolution)
    keys already there, the file open unbuffered in ``"ab"`` mode).

    A new or empty file gets the header. A last line without its newline (a run killed while
    writing by an older npsr, or a full disk) is cut off, with a note: it is scored again.
    A file with other columns is refused, untouched.
    """
    data = csv_path.read_bytes() if csv_path.exists() else b""
    keep = data[:data.rfind(b"\n") + 1]
    rows = list(csv.reader(StringIO(keep.decode("utf-8", errors="replace"), newline="")))
    if rows and rows[0] != FIELDS:
        raise NpsrError(f"{csv_path} has other columns than npsr's results ({', '.join(rows[0][:4])}, ...); "
                        f"use another `out`")
    if len(keep) < len(data):
        os.truncate(csv_path, len(keep))
        print(f"npsr: note: dropped a torn last line of {csv_path}; it is scored again", file=sys.stderr)
    f = open(csv_path, "ab", buffering=0)
    if not rows:
        try:
            _write_whole(f, _line(FIELDS))
        except BaseException:
            f.close()
            raise
    idx = [FIELDS.index(k) for k in ("shape", "condition", "method", "resolution")]
    done = {tuple(r[i] for i in idx) for r in rows[1:] if len(r) == len(FIELDS)}
    return done, f


def append_row(f, row: dict) -> None:
    """One results row (a dict of ``FIELDS``) as one whole line, in one write."""
    _write_whole(f, _line([row[k] for k in FIELDS]))


def read_results(csv_path: Path) -> list[dict[str, str]]:
    """The rows of ``results.csv`` as dicts of strings (keys: ``FIELDS``)."""
    with open(csv_path, encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def aggregate(rows) -> dict[tuple[str, str, int], dict[str, float]]:
    """Means per (condition, method, resolution) of results rows (``read_results``).

    Each group: the mean of every ``NUMERIC`` column (seconds in s, the rest in unit-box
    units or fractions), ``median_seconds``, ``n`` (rows) and ``watertight`` (rows whose
    mesh was watertight). ``summarise`` and the tables of ``npsr.evaluation.bench`` both read these.
    """
    groups: dict[tuple[str, str, int], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["condition"], r["method"], int(r["resolution"])), []).append(r)
    return {k: {c: float(np.mean([float(r[c]) for r in rs])) for c in NUMERIC}
            | {"median_seconds": float(np.median([float(r["seconds"]) for r in rs])), "n": len(rs),
               "watertight": sum(r["watertight"] == "True" for r in rs)} for k, rs in groups.items()}


def summarise(csv_path: Path) -> str:
    """Markdown table of the means (``aggregate``) per condition, method and resolution."""
    lines = ["| condition | method | resolution | shapes | Chamfer-L1 | F-score@1% | normal consistency | watertight | median s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (c, m, res), g in sorted(aggregate(read_results(csv_path)).items()):
        lines.append(f"| {c} | {m} | {res} | {g['n']} | {g['chamfer_l1']:.4f} | {g['fscore@0.01']:.3f} | "
                     f"{g['normal_consistency']:.3f} | {g['watertight']}/{g['n']} | {g['median_seconds']:.2f} |")
    return "\n".join(lines) + "\n"


def write_report(out: Path, name: str, data: str | bytes) -> Path:
    """A report file ``out/name`` (text as UTF-8, or bytes), written atomically (``npsr.io.write_atomic``)."""
    path = Path(out) / name
    write_atomic(path, data.encode() if isinstance(data, str) else data)
    return path


def run_evaluation(folder, out, resolutions=(64, 128), weights=None, limit: int | None = None,
                   methods=("npsr", "dpsr"), conditions=DEFAULT_CONDITIONS, voxels: bool = False) -> Path:
    """Score ``methods`` on every usable shape of ``folder`` (at most ``limit`` shapes scored);
    rows go to ``out/results.csv`` (resumable), the means to ``out/summary.md``."""
    from npsr.models.fno import check_model_grid
    from npsr.methods.baselines import Truth
    from npsr.methods import check_method, check_weights_read, make_method
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    for r in resolutions:  # a bad grid would score every shape as a failure
        check_model_grid(r)
    for m in methods:  # a missing Open3D would score every shape as a failure
        check_method(m)
    check_weights_read(methods, weights)
    paths = find_meshes(folder, voxels)  # first: a bad folder writes nothing
    if not paths:
        raise NpsrError(f"no shape files under {folder} (looked for {', '.join(shape_formats(voxels))})")
    out = check_folder(out, "`out`")
    impl = {m: make_method(m, weights) for m in methods}
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "results.csv"
    used, skipped = 0, []
    # the bar counts scored shapes, out of those that can still be scored
    todo = lambda: len(paths) - len(skipped) if limit is None else min(limit, len(paths) - len(skipped))
    done, f = open_results(csv_path)
    with f, tqdm(total=todo(), desc="shapes", unit="shape") as bar:
        for path in paths:
            if limit is not None and used >= limit:
                break
            name = str(path.relative_to(folder))
            gt = load_shape(path)
            if gt is None:
                skipped.append(name)
                bar.total = todo()
                bar.set_postfix(skipped=len(skipped))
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
                            with warnings.catch_warnings():  # its holes are the condition: the closed mesh is scored
                                warnings.simplefilter("ignore", OpenCloudWarning)
                                mesh = gt if isinstance(impl[method], Truth) else impl[method].reconstruct(pts, nrm, res)
                        except NpsrError:
                            mesh = None
                        dt = time.perf_counter() - t
                        s = compare_meshes(mesh, gt)
                        append_row(f, {"shape": name, "condition": cond.name, "method": method, "resolution": res,
                                       "chamfer_l1": f"{s.chamfer_l1:.6f}", "fscore@0.01": f"{s.fscore[0.01]:.5f}",
                                       "fscore@0.015": f"{s.fscore[0.015]:.5f}", "fscore@0.02": f"{s.fscore[0.02]:.5f}",
                                       "normal_consistency": f"{s.normal_consistency:.5f}",
                                       "watertight": bool(mesh is not None and mesh.is_watertight), "seconds": f"{dt:.3f}"})
            bar.update(1)
    summary = summarise(csv_path)
    write_report(out, "summary.md", summary)
    if skipped:
        write_report(out, "skipped.txt", "\n".join(skipped) + "\n")
    print(summary)
    print(f"{used} shapes scored, {len(skipped)} skipped (not watertight); rows in {csv_path}")
    return csv_path
