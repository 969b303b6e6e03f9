"""Merging a cloud denser than the grid can use, before any neighbour query.

The splat spreads each point over the 8 voxels around it, so points much closer together than a
voxel add nothing the grid can show, and every per-point stage (the neighbour query, the orientation
check, denoising, the level) costs in proportion to them. A cloud of more than ``MERGE_ABOVE`` n^2
points is merged to one point per occupied cell of the (``CELLS`` n)^3 grid and per octant of the
normal (so the two sides of a thin wall stay apart): the mean position and the mean normal.
Smaller clouds pass unchanged.
"""
from __future__ import annotations

import numpy as np

CELLS = 2          # merge cells per voxel edge
MERGE_ABOVE = 8    # clouds of more than this many points per n^2 voxels are merged


def merge_dense(points: np.ndarray, normals: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) box-unit points and (N, 3) unit normals for an n^3 grid -> (M, 3) points and (M, 3) unit
    normals, M <= N: the means per merge cell and normal octant, or the inputs where N <= MERGE_ABOVE n^2."""
    if len(points) <= MERGE_ABOVE * n * n:
        return points, normals
    m = CELLS * n
    cell = np.clip(np.floor((points + 0.5) * m), 0, m - 1).astype(np.int64)
    octant = (normals > 0) @ np.array([1, 2, 4])
    key = ((cell[:, 0] * m + cell[:, 1]) * m + cell[:, 2]) * 8 + octant
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    mean = lambda a: np.stack([np.bincount(inverse, weights=a[:, i]) for i in range(3)], axis=1)
    p = mean(points) / count[:, None]
    nm = mean(normals)
    length = np.linalg.norm(nm, axis=1, keepdims=True)
    cancelled = length[:, 0] <= 1e-12          # normals that sum to nothing: the cell's first one stands
    nm = nm / np.maximum(length, 1e-300)
    if cancelled.any():
        first = np.empty(len(count), dtype=np.int64)
        first[inverse[::-1]] = np.arange(len(inverse))[::-1]
        nm[cancelled] = normals[first[cancelled]]
    return p, nm
