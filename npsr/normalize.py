"""Normalisation of a cloud into the model's padded unit box, and back.

The grid always covers the box ``[-0.5, 0.5]^3``. A cloud is centred on its
bounding-box centre and scaled so that its longest edge is ``extent`` (0.8 by
default, i.e. a margin of 0.1 box units on each side, so that the periodic
spectral operators never wrap the shape onto itself).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

DEFAULT_EXTENT = 0.8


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
        lo, hi = p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64)
        edge = float((hi - lo).max())
        scale = extent / edge if edge > 0 else 1.0
        return UnitBox(center=(lo + hi) / 2.0, scale=scale)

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
    lo = points.min(dim=0).values
    hi = points.max(dim=0).values
    center = (lo + hi) / 2
    edge = (hi - lo).max().clamp_min(1e-12)
    return (points - center) * (extent / edge)


def to_unit_cube(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Evaluation convention: centre the bounding box, longest edge 1 ([-0.5, 0.5]^3).

    Returns (normalised vertices, center, scale) with ``out = (v - center) * scale``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    edge = float((hi - lo).max())
    scale = 1.0 / edge if edge > 0 else 1.0
    center = (lo + hi) / 2
    return (v - center) * scale, center, scale
