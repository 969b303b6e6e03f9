"""Denoising an oriented cloud along its normals, before it is rasterised.

Each point moves along its own normal to a weighted median of its neighbours' offsets, a
bilateral filter on the cloud (in the spirit of Fleishman et al. 2003, on points):

    p_i <- p_i + n_i * median_w(o_ij),   j over the k nearest neighbours (i included)
    o_ij = (p_j - p_i) . (n_i + n_j) / 2               the offset of p_j across p_i's surface
    w_ij = exp(-|p_j - p_i|^2 / (2 h_i^2)) * max(0, n_i . n_j)^sharpness

``h_i`` is the mean distance to the k - 1 others. Averaging over both normals makes the offset
exact on planes and spheres (zero for noise-free points), so a clean smooth surface does not
shrink; the normal term keeps neighbours across a sharp edge or a thin wall out of the median,
and the median (not the mean) keeps points on their own face where two parallel faces lie
within reach of each other (a step, a pocket's floor under its rim). Units are those of the
points (the filter is scale-free). Only the positions move. Why the model needs it, and what
it gains, are in docs/design.md ("Denoising before the field") and experiments/.
"""
from __future__ import annotations

import numpy as np
import torch

from npsr.common.knn import neighbours as knn_neighbours

DENOISE_K = 16          # neighbours per point, the point itself included
DENOISE_ITERATIONS = 3  # passes in the shipped default
DENOISE_SHARPNESS = 32.0  # exponent of the normal term: cos 15 deg -> 0.33, cos 30 deg -> 0.01
CHUNK = 1 << 17           # points a pass moves at once when no gradient is wanted


def denoise(points: torch.Tensor, normals: torch.Tensor, iterations: int = DENOISE_ITERATIONS,
            k: int = DENOISE_K, sharpness: float = DENOISE_SHARPNESS, neighbours: np.ndarray | None = None) -> torch.Tensor:
    """(N, 3) points moved along their (N, 3) unit normals; returns a new (N, 3) tensor.

    The neighbours are found once, on the detached input, with a KD-tree, unless ``neighbours``
    ((N, >= k) indices from ``knn.neighbours`` of the same points) are given; the result
    is differentiable with respect to both inputs. ``iterations=0`` returns ``points`` unchanged.
    """
    if points.dim() != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise ValueError(f"points and normals must both be (N, 3), got {tuple(points.shape)} and {tuple(normals.shape)}")
    k = min(k, len(points))
    if iterations <= 0 or k < 2:
        return points
    # found once: the points move by about the noise; (N, k), column 0 is the point itself
    if neighbours is None:
        neighbours = knn_neighbours(points.detach().cpu().double().numpy(), k)
    idx = torch.as_tensor(np.ascontiguousarray(neighbours[:, :k]), device=points.device)  # int32 for large clouds
    p = points
    if torch.is_grad_enabled() and (points.requires_grad or normals.requires_grad):
        every = slice(0, len(p))
        terms = _normal_terms(normals, idx, every, sharpness)  # the normals do not move: once for all passes
        for _ in range(iterations):
            p = p + normals * _move(p, every, *terms)[:, None]
        return p
    chunks = [slice(s, s + CHUNK) for s in range(0, len(p), CHUNK)]
    # one chunk: its normal terms serve every pass; more: recomputed per chunk, so memory holds one chunk's
    kept = _normal_terms(normals, idx, chunks[0], sharpness) if len(chunks) == 1 else None
    for _ in range(iterations):  # without autograd, rows in chunks: (chunk, k, 3) at a time, into one new tensor
        out = torch.empty_like(p)
        for rows in chunks:
            terms = kept if kept is not None else _normal_terms(normals, idx[rows], rows, sharpness)
            out[rows] = p[rows] + normals[rows] * _move(p, rows, *terms)[:, None]
        p = out
    return p


def _normal_terms(normals: torch.Tensor, idx: torch.Tensor, rows: slice, sharpness: float):
    """What a pass needs of the (unchanging) normals for the points ``rows`` with (M, k) neighbours
    ``idx``: (the (M, k) int64 indices, (3, M, k) ``n_i + n_j`` by component, (M, k) normal weights).

    Component planes, not (M, k, 3) rows: torch's sums over a last axis of 3 are several times
    slower than three contiguous products, which add in the same order (the same bits)."""
    idx = idx.long()
    nc = normals.T.contiguous()                                          # (3, N)
    nj, ni = nc[:, idx], nc[:, rows, None]                               # (3, M, k), (3, M, 1)
    dot = ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2]
    return idx, ni + nj, dot.clamp_min(0) ** sharpness


def _move(p: torch.Tensor, rows: slice, idx: torch.Tensor, nsum: torch.Tensor, wn: torch.Tensor) -> torch.Tensor:
    """(M,) moves along the normals of the points ``rows``, given their ``_normal_terms``."""
    pc = p.T                                                             # (3, N)
    diff = pc[:, idx] - pc[:, rows, None]                                # (3, M, k)
    d2 = diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]       # (M, k)
    h = d2.detach()[:, 1:].sqrt().mean(1, keepdim=True).clamp_min(1e-12)
    offset = (diff[0] * nsum[0] + diff[1] * nsum[1] + diff[2] * nsum[2]) / 2
    return _weighted_median(offset, torch.exp(-0.5 * d2 / h ** 2) * wn)


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N,) weighted medians of the rows of (N, k) values ``x`` with (N, k) weights ``w`` >= 0."""
    xs, order = x.sort(dim=1)
    cw = w.gather(1, order).cumsum(1)
    first = (cw >= 0.5 * cw[:, -1:]).float().argmax(dim=1, keepdim=True)  # first index past half the weight
    return xs.gather(1, first)[:, 0]
