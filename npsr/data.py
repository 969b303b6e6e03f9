"""Training data: prepared samples (surface points + normals + occupancy), cached on disk.

A *record* is one shape in the model's box frame (longest edge ``extent`` = 0.8 of the
unit box, centred): ``points`` (M, 3) float32 Poisson-disk surface samples, ``normals``
(M, 3) float32, and ``occ{n}`` (n, n, n) uint8 soft occupancy (0..255) for each
training resolution. Records are made in parallel worker processes and cached as
``.npz`` files, so training reads ready samples and is not bound by preparation.
"""
from __future__ import annotations

import io
import os
from concurrent.futures import ProcessPoolExecutor
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from .grid import DEFAULT_EXTENT, centers, fit_bounds
from .io import write_atomic
from .occupancy import mesh_from_field, occupancy_from_mesh, occupancy_from_sdf
from .sampling import poisson_disk_sample, uniform_sample
from .shapes import WALLED_SEED0, random_shape, random_walled_shape

SURFACE_POINTS = 50_000


def _into_box(mesh: trimesh.Trimesh, extent: float) -> tuple[np.ndarray, float]:
    """Move and scale ``mesh`` in place into the box frame; returns (center, scale), box = (x - center) * scale."""
    center, scale = fit_bounds(*mesh.bounds, extent)
    mesh.apply_translation(-center)
    mesh.apply_scale(scale)
    return center, scale


def _record(points: np.ndarray, normals: np.ndarray, occupancy, resolutions) -> dict[str, np.ndarray]:
    """Pack samples and the occupancy (a function n -> (n, n, n) in [0, 1]) at each resolution."""
    rec = {"points": points.astype(np.float32), "normals": normals.astype(np.float32)}
    for n in resolutions:
        rec[f"occ{n}"] = np.round(np.clip(occupancy(n), 0, 1) * 255).astype(np.uint8)
    return rec


def generated_mesh(seed: int, extent: float = DEFAULT_EXTENT, mc_resolution: int = 128):
    """One procedural shape, deterministic in ``seed``, in the box frame.

    Returns (mesh, sdf_box, description): the marching-cubes surface of the SDF
    (longest edge ``extent``, centred), the SDF in the same frame, and what it is made of.
    """
    rng = np.random.default_rng(seed)
    for _ in range(20):
        spec = random_walled_shape(rng) if seed >= WALLED_SEED0 else random_shape(rng)
        # surface by marching cubes on the SDF over [-1, 1]^3
        field = -spec.sdf(centers(mc_resolution) * 2.0).reshape((mc_resolution,) * 3)
        if (field > 0).mean() < 0.002:
            continue
        mesh = mesh_from_field(field, 0.0, lo=-1.0, hi=1.0)
        if mesh.area > 0 and len(mesh.faces) >= 50:
            break
    center, scale = _into_box(mesh, extent)

    def sdf_box(y):
        return spec.sdf(y / scale + center) * scale

    return mesh, sdf_box, spec.description


def generated_record(seed: int, resolutions=(32, 64), points: int = SURFACE_POINTS, extent: float = DEFAULT_EXTENT,
                     mc_resolution: int = 128, width: float = 0.0) -> dict[str, np.ndarray]:
    """One procedural shape as a training record, deterministic in ``seed``; the occupancy is a ramp
    ``width`` box units wide (0: one voxel of each grid, ``occupancy_from_sdf``)."""
    mesh, sdf_box, _ = generated_mesh(seed, extent, mc_resolution)
    rng = np.random.default_rng([seed, 1])
    pts, nrm = poisson_disk_sample(mesh, points, rng, smooth_normals=True)
    return _record(pts, nrm, lambda n: occupancy_from_sdf(sdf_box, n, width), resolutions)


def mesh_record(mesh: trimesh.Trimesh, seed: int, resolutions=(32, 64), points: int = SURFACE_POINTS,
                extent: float = DEFAULT_EXTENT) -> dict[str, np.ndarray]:
    """A mesh file's shape (open meshes too, via winding numbers)."""
    rng = np.random.default_rng(seed)
    mesh = mesh.copy()
    _into_box(mesh, extent)
    pts, nrm = uniform_sample(mesh, points, rng) if not mesh.is_watertight else poisson_disk_sample(mesh, points, rng, False)
    return _record(pts, nrm, lambda n: occupancy_from_mesh(mesh, n), resolutions)


def voxel_record(vox: np.ndarray, seed: int, resolutions=(32, 64), points: int = SURFACE_POINTS,
                 extent: float = DEFAULT_EXTENT) -> dict[str, np.ndarray]:
    """A solid voxel grid (r, r, r) as a record (paper 3.4): marching cubes on the voxels,
    Poisson-disk samples with barycentric normals, and occupancy resampled at each resolution."""
    from scipy.ndimage import map_coordinates
    rng = np.random.default_rng(seed)
    r = vox.shape[0]
    mesh = mesh_from_field(vox.astype(np.float32), 0.5, lo=0.0, hi=float(r))  # voxel-index units
    center, scale = _into_box(mesh, extent)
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


def prepare_generated(cache: str | Path, seeds: Sequence[int], resolutions=(32, 64), workers: int = 2,
                      points: int = SURFACE_POINTS, width: float = 0.0) -> list[Path]:
    """Make (or reuse) the cached records of generated shapes with the given seeds (occupancy ramp
    ``width`` box units wide, 0: one voxel)."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    tag = "-".join(str(r) for r in resolutions) + ("" if points == SURFACE_POINTS else f"_p{points}")
    tag += f"_w{width:g}" if width > 0 else ""
    jobs = [(str(cache / f"gen_{tag}_{s:06d}.npz"), s, tuple(resolutions), points, width) for s in seeds]
    todo = [j for j in jobs if not os.path.exists(j[0])]
    if todo and workers <= 1:
        for j in tqdm(todo, desc="preparing shapes", unit="shape"):
            _write_generated(j)
    elif todo:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            list(tqdm(ex.map(_write_generated, todo, chunksize=4), total=len(todo), desc="preparing shapes", unit="shape"))
    return [Path(j[0]) for j in jobs]


def load_records(paths: list[Path]) -> list[dict[str, np.ndarray]]:
    """Load cached records into memory."""
    out = []
    for p in paths:
        with np.load(p) as z:
            out.append({k: z[k] for k in z.files})
    return out
