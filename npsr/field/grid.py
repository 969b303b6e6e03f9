"""The grid and the box: one convention shared by every stage.

The model's grid covers the box ``[-0.5, 0.5]^3`` with n^3 voxels, array axes (x, y, z);
voxel ``i`` (per axis) has its centre at ``-0.5 + (i + 0.5) / n``. A cloud enters the box
through ``UnitBox``: centred on its bounding-box centre and scaled so that its longest edge is
``extent`` (0.8 by default, a margin of 0.1 box units on each side; docs/design.md says why).
Evaluation uses the same fit with extent 1 (``to_unit_cube``). Metric grids (scenes, voxel
files) follow the same centre rule with an origin and a voxel size (``cell_centres``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

DEFAULT_EXTENT = 0.8


def fit_bounds(lo, hi, extent: float):
    """(centre, scale) that map the bounding box [lo, hi] ((3,) each) to one centred on the origin
    whose longest edge is ``extent``: ``box = (x - centre) * scale``. numpy (scale a float; 1 for a
    point-like box) or torch (differentiable; the edge is clamped at 1e-12)."""
    centre = (lo + hi) / 2
    if isinstance(lo, torch.Tensor):
        return centre, extent / (hi - lo).max().clamp_min(1e-12)
    edge = float((hi - lo).max())
    return centre, (extent / edge if edge > 0 else 1.0)


@dataclass(frozen=True)
class UnitBox:
    """Affine map ``x -> (x - center) * scale`` into the grid box.

    Attributes:
        center: (3,) bounding-box centre, input units.
        scale: box units per input unit (a float).
    """

    center: np.ndarray
    scale: float

    @staticmethod
    def fit(points: np.ndarray | torch.Tensor, extent: float = DEFAULT_EXTENT) -> "UnitBox":
        """Fit the map to points of shape (N, 3)."""
        p = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
        centre, scale = fit_bounds(p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64), extent)
        return UnitBox(center=centre, scale=scale)

    def forward(self, x):
        """Input coordinates (..., 3) -> box coordinates (..., 3). numpy or torch."""
        if isinstance(x, torch.Tensor):
            c = torch.as_tensor(self.center, dtype=x.dtype, device=x.device)
            return (x - c) * self.scale
        return (np.asarray(x, dtype=np.float64) - self.center) * self.scale

    def inverse(self, y):
        """Box coordinates (..., 3) -> input coordinates (..., 3). numpy or torch."""
        if isinstance(y, torch.Tensor):
            c = torch.as_tensor(self.center, dtype=y.dtype, device=y.device)
            return y / self.scale + c
        return np.asarray(y, dtype=np.float64) / self.scale + self.center


def normalize_torch(points: torch.Tensor, extent: float = DEFAULT_EXTENT) -> torch.Tensor:
    """Differentiable version of ``UnitBox.fit(points).forward(points)`` for (N, 3) tensors."""
    centre, scale = fit_bounds(points.min(dim=0).values, points.max(dim=0).values, extent)
    return (points - centre) * scale


def to_unit_cube(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Evaluation convention: centre the bounding box, longest edge 1 ([-0.5, 0.5]^3).

    Returns (normalised vertices, center, scale) with ``out = (v - center) * scale``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    centre, scale = fit_bounds(v.min(axis=0), v.max(axis=0), 1.0)
    return (v - centre) * scale, centre, scale


def index_to_box(index, n: int):
    """Voxel indices (any shape; integer or fractional) of the n^3 grid -> box coordinates of
    their centres, ``(i + 0.5) / n - 0.5``. numpy or torch."""
    return (index + 0.5) / n - 0.5


def box_to_index(points, n: int):
    """Box coordinates (any shape) -> fractional voxel indices, the inverse of ``index_to_box``."""
    return (points + 0.5) * n - 0.5


def cell_centres(index, origin, size):
    """Centres ``origin + (index + 0.5) * size`` of the cells of a grid with that origin (its
    lower corner) and cell size; the box grid is origin -0.5, size 1 / n. numpy or torch."""
    return origin + (index + 0.5) * size


def centers(n: int) -> np.ndarray:
    """Voxel centres of the n^3 grid, box units: (n^3, 3) float64, x slowest."""
    c = index_to_box(np.arange(n), n)
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1).reshape(-1, 3)


def grid_centers(n: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Voxel centres of the n^3 grid, box units: (n, n, n, 3) in ``dtype``."""
    c = index_to_box(torch.arange(n, device=device, dtype=dtype), n)
    return torch.stack(torch.meshgrid(c, c, c, indexing="ij"), dim=-1)


def border_layer(field: torch.Tensor) -> torch.Tensor:
    """The voxels of the outer layer of an (n, n, n) grid, as one 1-D tensor (edges and corners
    repeated): the level far outside every surface in the padded box."""
    return torch.cat([field[0].ravel(), field[-1].ravel(), field[:, 0].ravel(), field[:, -1].ravel(),
                      field[:, :, 0].ravel(), field[:, :, -1].ravel()])
