"""Training data: prepared samples (surface points + normals + occupancy), cached on disk.

A *record* is one shape in the model's box frame (longest edge ``extent`` = 0.8 of the
unit box, centred): ``points`` (M, 3) float32 Poisson-disk surface samples, ``normals``
(M, 3) float32, and ``occ{n}`` (n, n, n) uint8 soft occupancy (0..255) for each
training resolution. Records are made in parallel worker processes and cached as
``.npz`` files, so training reads ready samples and is not bound by preparation.
"""
from __future__ import annotations

import io
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from npsr.errors import NpsrError
from npsr.evaluation.evaluate import load_watertight
from npsr.field.grid import DEFAULT_EXTENT, centers
from npsr.common.atomic import write_atomic
from npsr.synthetic.occupancy import mesh_from_field, mesh_sdf_grid, occupancy_from_mesh, occupancy_from_sdf, ramp
from npsr.synthetic.sampling import poisson_disk_sample, uniform_sample
from npsr.synthetic.generated import generated_mesh, into_box

SURFACE_POINTS = 50_000


def _record(points: np.ndarray, normals: np.ndarray, occupancy, resolutions) -> dict[str, np.ndarray]:
    """Pack samples and the occupancy (a function n -> (n, n, n) in [0, 1]) at each resolution."""
    rec = {"points": points.astype(np.float32), "normals": normals.astype(np.float32)}
    for n in resolutions:
        rec[f"occ{n}"] = np.round(np.clip(occupancy(n), 0, 1) * 255).astype(np.uint8)
    return rec


def generated_record(seed: int, resolutions=(32, 64), points: int = SURFACE_POINTS, extent: float = DEFAULT_EXTENT,
                     mc_resolution: int = 128, width: float = 0.0) -> dict[str, np.ndarray]:
    """One procedural shape as a training record, deterministic in ``seed``; the occupancy is a ramp
    ``width`` box units wide (0: one voxel of each grid, ``occupancy_from_sdf``). The samples lie on
    the marching-cubes surface with its interpolated normals."""
    mesh, sdf_box, _ = generated_mesh(seed, extent, mc_resolution)
    rng = np.random.default_rng([seed, 1])
    pts, nrm = poisson_disk_sample(mesh, points, rng, smooth_normals=True)
    return _record(pts, nrm, lambda n: occupancy_from_sdf(sdf_box, n, width), resolutions)


def mesh_record(mesh: trimesh.Trimesh, seed: int, resolutions=(32, 64), points: int = SURFACE_POINTS,
                extent: float = DEFAULT_EXTENT, width: float = 0.0) -> dict[str, np.ndarray]:
    """A mesh file's shape, with face normals. A closed mesh gets the ramp target of a generated
    shape (``width`` box units, 0: one voxel; ``mesh_sdf_grid``); an open one the inside of its
    winding numbers, 0 or 1."""
    rng = np.random.default_rng(seed)
    mesh = mesh.copy()
    into_box(mesh, extent)
    if not mesh.is_watertight:
        pts, nrm = uniform_sample(mesh, points, rng)
        return _record(pts, nrm, lambda n: occupancy_from_mesh(mesh, n), resolutions)
    pts, nrm = poisson_disk_sample(mesh, points, rng, False)
    return _record(pts, nrm, lambda n: ramp(mesh_sdf_grid(mesh, n), n, width), resolutions)


def voxel_record(vox: np.ndarray, seed: int, resolutions=(32, 64), points: int = SURFACE_POINTS,
                 extent: float = DEFAULT_EXTENT) -> dict[str, np.ndarray]:
    """A solid voxel grid (r, r, r) as a record (paper 3.4): marching cubes on the voxels,
    Poisson-disk samples with barycentric normals, and occupancy resampled at each resolution."""
    from scipy.ndimage import map_coordinates
    rng = np.random.default_rng(seed)
    r = vox.shape[0]
    mesh = mesh_from_field(vox.astype(np.float32), 0.5, lo=0.0, hi=float(r))  # voxel-index units
    center, scale = into_box(mesh, extent)
    pts, nrm = poisson_disk_sample(mesh, points, rng, smooth_normals=True)
    grid = vox.astype(np.float32)

    def occupancy(n):
        idx = (centers(n) / scale + center - 0.5).T  # box frame -> voxel-index coordinates (centres at i)
        return map_coordinates(grid, idx, order=1, mode="constant", cval=0.0).reshape(n, n, n)

    return _record(pts, nrm, occupancy, resolutions)


def _write_generated(args) -> str:
    path, seed, resolutions, points, width = args
    if not os.path.exists(path):
        buf = io.BytesIO()
        np.savez(buf, **generated_record(seed, resolutions, points, width=width))
        write_atomic(path, buf.getvalue())
    return path


def _cache_tag(resolutions, points: int, width: float) -> str:
    """The part of a cached record's name that says how it was made: grids, samples and ramp width."""
    tag = "-".join(str(r) for r in resolutions) + ("" if points == SURFACE_POINTS else f"_p{points}")
    return tag + (f"_w{width:g}" if width > 0 else "")


def _make_missing(write, jobs: list[tuple], workers: int, desc: str, unit: str) -> list[Path]:
    """Run ``write`` on every job whose file (its first field) is missing, in ``workers`` processes;
    returns the files of all jobs."""
    todo = [j for j in jobs if not os.path.exists(j[0])]
    if todo and workers <= 1:
        for j in tqdm(todo, desc=desc, unit=unit):
            write(j)
    elif todo:
        # fresh interpreters: a fork of a process whose torch thread pool has run hangs in torch's ops
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            list(tqdm(ex.map(write, todo), total=len(todo), desc=desc, unit=unit))
    return [Path(j[0]) for j in jobs]


def prepare_generated(cache: str | Path, seeds: Sequence[int], resolutions=(32, 64), workers: int = 2,
                      points: int = SURFACE_POINTS, width: float = 0.0) -> list[Path]:
    """Make (or reuse) the cached records of generated shapes with the given seeds (occupancy ramp
    ``width`` box units wide, 0: one voxel; ``generated_record``)."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    tag = _cache_tag(resolutions, points, width)
    jobs = [(str(cache / f"gen_{tag}_{s:06d}.npz"), s, tuple(resolutions), points, width) for s in seeds]
    return _make_missing(_write_generated, jobs, workers, "preparing shapes", "shape")


def read_mesh_list(path: str | Path, root: str | Path | None = None) -> list[str]:
    """The mesh paths of a list of validation meshes, one a line; ``#`` starts a comment. With
    ``root``, every path must name a file under it. An unreadable list, an empty list or a missing
    file is an NpsrError naming it."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise NpsrError(f"cannot read the validation mesh list {path}: {e}") from None
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            if root is not None and not (Path(root) / line).is_file():
                raise NpsrError(f"{path}:{i}: validation mesh {Path(root) / line} does not exist")
            out.append(line)
    if not out:
        raise NpsrError(f"the validation mesh list {path} names no mesh")
    return out


def _write_mesh(args) -> str:
    path, source, seed, resolutions, points, width = args
    if not os.path.exists(path):
        mesh = load_watertight(Path(source))  # the bench's reading: merged, outward, closed
        if mesh is None:
            raise NpsrError(f"validation mesh {source} is not a closed triangle mesh")
        buf = io.BytesIO()
        np.savez(buf, **mesh_record(mesh, seed, resolutions, points, width=width))
        write_atomic(path, buf.getvalue())
    return path


def prepare_meshes(cache: str | Path, root: str | Path, names: Sequence[str], resolutions=(32, 64), workers: int = 2,
                   points: int = SURFACE_POINTS, width: float = 0.0) -> list[Path]:
    """Make (or reuse) the cached records of the closed meshes ``root / name`` (``mesh_record``).
    A record is keyed, and its samples seeded, by the file's content, not by its name or place in
    the list."""
    import hashlib
    cache, root = Path(cache), Path(root)
    cache.mkdir(parents=True, exist_ok=True)
    tag = _cache_tag(resolutions, points, width)
    jobs = []
    for name in names:
        src = root / name
        if not src.is_file():
            raise NpsrError(f"validation mesh {src} does not exist")
        digest = hashlib.sha1(src.read_bytes()).hexdigest()[:16]
        jobs.append((str(cache / f"mesh_{tag}_{digest}.npz"), str(src), int(digest[:8], 16), tuple(resolutions),
                     points, width))
    return _make_missing(_write_mesh, jobs, workers, "preparing meshes", "mesh")


def load_records(paths: list[Path]) -> list[dict[str, np.ndarray]]:
    """Load cached records into memory."""
    out = []
    for p in paths:
        with np.load(p) as z:
            out.append({k: z[k] for k in z.files})
    return out
