"""Checks of user input, each failing with one clear NpsrError line."""
from __future__ import annotations

import os

import numpy as np

from .errors import NpsrError

MIN_POINTS = 10


def check_cloud(points, normals) -> tuple[np.ndarray, np.ndarray]:
    """Validate an oriented cloud; returns float64 (N, 3) points and unit normals."""
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64) if normals is not None else None
    if n is None:
        raise NpsrError("the point cloud has no normals: use --estimate-normals (estimate_normals in Python) or a file with nx ny nz")
    if p.ndim != 2 or p.shape[1] != 3:
        raise NpsrError(f"points must have shape (N, 3), got {p.shape}")
    if n.ndim != 2 or n.shape[1] != 3:
        raise NpsrError(f"normals must have shape (N, 3), got {n.shape}")
    if len(p) != len(n):
        raise NpsrError(f"points and normals have different lengths ({len(p)} and {len(n)})")
    if len(p) < MIN_POINTS:
        raise NpsrError(f"too few points: {len(p)} (need at least {MIN_POINTS})")
    if not np.isfinite(p).all():
        raise NpsrError(f"points contain NaN or inf ({int((~np.isfinite(p)).any(axis=1).sum())} points)")
    if not np.isfinite(n).all():
        raise NpsrError(f"normals contain NaN or inf ({int((~np.isfinite(n)).any(axis=1).sum())} points)")
    length = np.linalg.norm(n, axis=1)
    if (length < 1e-12).any():
        raise NpsrError(f"{int((length < 1e-12).sum())} normals have zero length")
    if float((p.max(axis=0) - p.min(axis=0)).max()) <= 0:
        raise NpsrError("all points are identical: nothing to reconstruct")
    return p, n / length[:, None]


def available_memory() -> int:
    """Bytes of memory available now (MemAvailable), or the physical memory where that is unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


BUDGET_ENV = "NPSR_MEMORY_BUDGET"  # GiB; the default budget is the memory available now


def memory_budget(budget: float | None = None) -> tuple[int, str]:
    """(bytes, where the number came from): ``budget`` GiB, else $NPSR_MEMORY_BUDGET GiB, else MemAvailable."""
    if budget is not None:
        src = "--max-memory"
    elif os.environ.get(BUDGET_ENV):
        try:
            budget = float(os.environ[BUDGET_ENV])
        except ValueError:
            raise NpsrError(f"{BUDGET_ENV} must be a number of GiB, got {os.environ[BUDGET_ENV]!r}") from None
        src = BUDGET_ENV
    else:
        return available_memory(), "available memory"
    if not budget > 0:
        raise NpsrError(f"the memory budget must be a positive number of GiB, got {budget}")
    return int(budget * 2 ** 30), src


def estimate_bytes(resolution: int, width: int, proj_hidden: int, in_channels: int, autograd: bool = False,
                   blocks: int = 4, batch: int = 1) -> int:
    """Peak bytes of one float32 reconstruction at resolution^3, beyond the loaded process.

    Inference keeps the input grid, one (width,) feature buffer and a few one-channel
    grids (rasteriser spectra, the output, marching cubes): 4 (in + width + 12) bytes a
    voxel, a bound on the peak measured by bench/highres.py. With autograd every block's
    activations are kept.
    """
    per_voxel = in_channels + width + 12
    if autograd:
        per_voxel += blocks * 4 * width + 2 * proj_hidden
    return int(batch * resolution ** 3 * 4 * per_voxel + 64 * 2 ** 20)


def check_resolution(resolution, width: int = 16, proj_hidden: int = 32, in_channels: int = 5,
                     budget: float | None = None, autograd: bool = False, batch: int = 1) -> int:
    """A positive multiple of 8 whose grid fits in the memory budget (GiB; see ``memory_budget``)."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise NpsrError(f"resolution must be an integer, got {resolution!r}")
    r = int(resolution)
    if r <= 0 or r % 8:
        raise NpsrError(f"resolution must be a positive multiple of 8, got {r}")
    have, src = memory_budget(budget)
    need = estimate_bytes(r, width, proj_hidden, in_channels, autograd, batch=batch)
    if need > have:
        fits = [q for q in range(8, r, 8) if estimate_bytes(q, width, proj_hidden, in_channels, autograd, batch=batch) <= have]
        way_out = f"use --resolution {fits[-1]} or lower" if fits else "free some memory"
        raise NpsrError(f"resolution {r} needs about {need / 2**30:.1f} GiB but the budget is {have / 2**30:.1f} GiB "
                        f"({src}); {way_out}, or --voxel-size to reconstruct in windows")
    return r
