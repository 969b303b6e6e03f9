"""Occupancy grid -> watertight mesh: a threshold, then marching cubes on the soft field (paper 3.3).

Thresholds: "otsu" (the paper), "iso" (0.5), "mean", and "points": the median of the field at
the input points that lie between Otsu's two class means, so that the surface passes through
the points as DPSR's does (points in the flat parts of the field, such as outliers far from
the surface, are left out; with fewer than 16 points in between it falls back to Otsu).
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from skimage.filters import threshold_otsu

from .occupancy import mesh_from_field
from .rasterize import sample_grid


def _otsu(x: np.ndarray) -> tuple[float, float, float]:
    """(level, mean below, mean above) of Otsu's split of the values ``x``."""
    t = float(threshold_otsu(x))
    lo, hi = x[x <= t], x[x > t]
    if not (len(lo) and len(hi)):
        return t, t, t
    # Otsu's optimum satisfies t = (mean below + mean above) / 2; taking that midpoint keeps the
    # level centred when the histogram is (nearly) two spikes, where the between-class variance
    # is flat and skimage returns the lowest bin
    a, b = float(lo.mean()), float(hi.mean())
    return 0.5 * (a + b), a, b


def threshold(occ: np.ndarray, method: str = "otsu", points: np.ndarray | None = None) -> float:
    """The level at which to cut an occupancy grid: "otsu", "iso", "mean" or "points" (needs ``points``)."""
    if method == "iso":
        return 0.5
    if method == "mean":
        return float(occ.mean())
    if method not in ("otsu", "points"):
        raise ValueError(f"unknown threshold method {method!r}")
    level, lo, hi = _otsu(occ.astype(np.float32).ravel())
    if method == "points":
        if points is None:
            raise ValueError('the "points" threshold needs the input points')
        v = sample_grid(torch.as_tensor(occ, dtype=torch.float32)[None],
                        torch.as_tensor(points, dtype=torch.float32)[None])[0].numpy()
        v = v[(v > lo) & (v < hi)]
        level = float(np.median(v)) if len(v) >= 16 else level
    # rounded, so that the round-off of the field (thread counts, devices) does not move the mesh
    return round(level, 5)


def extract_mesh(occ: np.ndarray, level: float | None = None, method: str = "otsu",
                 points: np.ndarray | None = None) -> trimesh.Trimesh:
    """Watertight mesh of ``occ`` (n, n, n) in box units ([-0.5, 0.5]^3), inside where occ > level
    (default: ``threshold(occ, method, points)``; ``points`` (N, 3) box units).

    Raises ValueError when the field is constant (no surface at any level).
    """
    occ = np.asarray(occ, dtype=np.float32)
    if not np.isfinite(occ).all():
        raise ValueError("occupancy grid has non-finite values")
    if occ.max() - occ.min() < 1e-8:
        raise ValueError("occupancy grid is constant: no surface")
    if level is None:
        level = threshold(occ, method, points)
    return mesh_from_field(occ, level)
