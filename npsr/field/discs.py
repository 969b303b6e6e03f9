"""Tangent discs: each point stands for a disc of its tangent plane, not for a dot.

A sparse cloud splatted as dots gives the Poisson field a dimple or a bump at every point and a
sag between them: a cube from 1 000 points comes out with beaded edges and dented faces, and a
thin wall as lace. Each point p with unit normal n stands for the patch of surface around it, so
here it becomes ``RING`` points on a circle of radius r in the plane through p normal to n, plus p
itself, each carrying 1 / (``RING`` + 1) of its value (its area-weighted normal). The radius is
``scale`` times the point's spacing, the distance to its ``SPACING_K``-th nearest neighbour, so a
sparse cloud's discs fill the gaps between its points; a disc narrower than the rasteriser's
smoothing stays a dot (radius 0), so a dense cloud's field is as before. The ring of point i starts at angle i x the golden angle, so that
neighbouring rings do not line up (deterministic: no random numbers).

The rasteriser's field reads the discs, and the refinement measures a vertex's distance to each
point's disc (``refine.vertex_moves``); the denoising, the area weights and the level read the
points themselves (docs/design.md, "Tangent discs").

Shapes: (N, 3) points, values and normals in box units -> (N + RING x M, 3) of each, M the points
with a disc: the points first, then ring point j of each of those; differentiable in points,
values and normals (the radius is detached).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from npsr.common.knn import knn

RING = 6                                  # points on each disc's circle (besides its centre)
SPACING_K = 4                             # a point's spacing: the distance to this many-th nearest neighbour
GOLDEN = math.pi * (3.0 - math.sqrt(5.0))  # radians between the rings of consecutive points


def disc_radius(points: torch.Tensor, scale: float, neighbours: np.ndarray | None = None,
                floor: float = 0.0) -> torch.Tensor:
    """(N,) radius, box units, of the discs of the (N, 3) points: ``scale`` times the distance to
    each point's ``SPACING_K``-th nearest neighbour, and 0 (a dot) where that is under ``floor``
    (a disc narrower than the rasteriser's smoothing adds nothing to the field). ``neighbours``:
    (N, > SPACING_K) ranked ``knn.neighbours`` of these points or of the same points before a
    small move (denoising): the distance to the neighbour ranked ``SPACING_K``-th there, in place
    of a query of their own. Detached, in the points' dtype
    and device."""
    p = points.detach()
    if len(p) <= SPACING_K:
        return p.new_zeros(len(p))
    if neighbours is None:
        d = torch.as_tensor(knn(p.cpu().double().numpy(), k=SPACING_K + 1)[0][:, SPACING_K])
    else:
        if np.ndim(neighbours) != 2 or len(neighbours) != len(p) or np.shape(neighbours)[1] <= SPACING_K:
            raise ValueError(f"neighbours must be ({len(p)}, > {SPACING_K}) indices, got {tuple(np.shape(neighbours))}")
        # the neighbour ranked SPACING_K-th before the denoising moved the points a little (one gather)
        far = torch.as_tensor(np.asarray(neighbours)[:, SPACING_K], dtype=torch.int64, device=p.device)
        d = (p[far] - p).norm(dim=1)
    r = (scale * d).to(p)
    return torch.where(r < floor, torch.zeros_like(r), r)


def tangent_discs(points: torch.Tensor, values: torch.Tensor, normals: torch.Tensor, radius: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The disc points of (N, 3) ``points`` with unit (N, 3) ``normals`` and (N,) ``radius``, and
    the (N, C) ``values`` of each point shared among its disc: ((N + RING x M, 3) points, (N + RING
    x M, C) values), the points first, then ring point j of each of the M points whose radius is
    positive. A point of radius 0 is a dot: it keeps its whole value and gets no ring."""
    keep = (radius > 0).detach()
    idx = keep.nonzero()[:, 0]
    u = normals[idx] / normals[idx].norm(dim=1, keepdim=True).clamp_min(1e-12)
    axis = torch.zeros_like(u)
    use_y = u[:, 0].detach().abs() > 0.9           # any direction not along the normal
    axis[:, 0] = (~use_y).to(u.dtype)
    axis[:, 1] = use_y.to(u.dtype)
    t1 = torch.linalg.cross(u, axis)
    t1 = t1 / t1.norm(dim=1, keepdim=True).clamp_min(1e-12)
    t2 = torch.linalg.cross(u, t1)
    start = idx.to(points.dtype) * GOLDEN
    r = radius[idx].to(points)[:, None]
    centre = points[idx]
    ring = [centre + r * (torch.cos(start + 2 * math.pi * j / RING)[:, None] * t1
                          + torch.sin(start + 2 * math.pi * j / RING)[:, None] * t2) for j in range(RING)]
    share = values[idx] / (RING + 1)
    own = torch.where(keep[:, None], values / (RING + 1), values)
    return torch.cat([points, *ring]), torch.cat([own, share.repeat(RING, 1)])
