"""Occupancy grid -> watertight mesh: Otsu threshold, marching cubes on the soft field (paper 3.3)."""
from __future__ import annotations

import numpy as np
import trimesh
from skimage.filters import threshold_otsu

from .occupancy import mesh_from_field


def threshold(occ: np.ndarray, method: str = "otsu") -> float:
    """The level at which to cut an occupancy grid: "otsu" (paper), "iso" (0.5) or "mean"."""
    if method == "otsu":
        x = occ.astype(np.float32).ravel()
        t = float(threshold_otsu(x))
        lo, hi = x[x <= t], x[x > t]
        # Otsu's optimum satisfies t = (mean below + mean above) / 2; taking that midpoint
        # keeps the level centred when the histogram is (nearly) two spikes, where the
        # between-class variance is flat and skimage returns the lowest bin
        return 0.5 * (float(lo.mean()) + float(hi.mean())) if len(lo) and len(hi) else t
    if method == "iso":
        return 0.5
    if method == "mean":
        return float(occ.mean())
    raise ValueError(f"unknown threshold method {method!r}")


def extract_mesh(occ: np.ndarray, level: float | None = None, method: str = "otsu") -> trimesh.Trimesh:
    """Watertight mesh of ``occ`` (n, n, n) in box units ([-0.5, 0.5]^3), inside where occ > level.

    Raises ValueError when the field is constant (no surface at any level).
    """
    occ = np.asarray(occ, dtype=np.float32)
    if not np.isfinite(occ).all():
        raise ValueError("occupancy grid has non-finite values")
    if occ.max() - occ.min() < 1e-8:
        raise ValueError("occupancy grid is constant: no surface")
    if level is None:
        level = threshold(occ, method)
    return mesh_from_field(occ, level)
