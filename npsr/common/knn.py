"""Nearest-neighbour queries: the one KD-tree helper of every stage (scipy's cKDTree, all threads).

Units are those of the points given; nothing is normalised here. ``knn`` and ``within`` take
the points or a ``tree`` of them, so that several queries of a large cloud build one tree.
``gather_rows`` reads a tensor at neighbour lists.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

WORKERS = -1  # query threads: all


def tree(points: np.ndarray | cKDTree) -> cKDTree:
    """A KD-tree of the (N, D) points, to pass to ``knn`` or ``within`` in their place (a tree is
    returned as it is). Split at the sliding midpoint, not the median: a third faster to build, and
    the queries' answers are the same exact neighbours."""
    return points if isinstance(points, cKDTree) else cKDTree(np.asarray(points), balanced_tree=False)


def knn(points: np.ndarray | cKDTree, queries: np.ndarray | None = None, k: int = 1,
        max_distance: float = np.inf, workers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(distances, indices) of the ``k`` nearest of the (N, D) ``points`` (or their ``tree``) to
    each (Q, D) query (the points themselves by default, each its own first neighbour): (Q,) each
    for k = 1, else (Q, k). A neighbour farther than ``max_distance`` reads distance inf and index N.
    ``workers``: query threads (default ``WORKERS``; 1 for a few thousand queries, which threads slow down)."""
    t = tree(points)
    q = t.data if queries is None else queries
    return t.query(q, k=k, distance_upper_bound=max_distance, workers=WORKERS if workers is None else workers)


def neighbours(points: np.ndarray, k: int) -> np.ndarray:
    """(N, k) indices of each point's k nearest neighbours (itself included; k is capped at N),
    int32 when N allows (half the memory of a large cloud's answers)."""
    k = min(k, len(points))
    dtype = np.int32 if len(points) < 2 ** 31 else np.int64
    out = np.empty((len(points), k), dtype=dtype)
    for rows, idx in neighbour_chunks(points, k):
        out[rows] = idx
    return out


def neighbour_chunks(points: np.ndarray, k: int, chunk: int = 1 << 18):
    """(rows, (len(rows), k) indices) for consecutive row ranges of ``neighbours(points, k)``: one
    tree, queried ``chunk`` points at a time, so that memory holds one chunk's answers."""
    k = min(k, len(points))
    t = tree(points)
    for start in range(0, len(points), chunk):
        rows = slice(start, min(start + chunk, len(points)))
        yield rows, t.query(points[rows], k=k, workers=WORKERS)[1].reshape(-1, k)


def nearest(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(M,) index of the nearest of the (N, D) points to each of the (M, D) queries."""
    return knn(points, queries)[1]


def within(points: np.ndarray | cKDTree, queries: np.ndarray, radius: float, workers: int | None = None) -> np.ndarray:
    """(M,) mask: whether some of the points (or their ``tree``) lies within ``radius`` of each query
    (``workers`` as in ``knn``)."""
    return np.isfinite(knn(points, queries, max_distance=radius, workers=workers)[0])


def pairs_within(points: np.ndarray, radius: float) -> np.ndarray:
    """(P, 2) index pairs i < j of points at most ``radius`` apart."""
    return tree(points).query_pairs(radius, output_type="ndarray")


def gather_rows(a: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(N, K, ...) rows of the (M, ...) tensor ``a`` at the (N, K) indices, such as neighbour lists
    (``index_select``: several times faster on the CPU than indexing with a tensor)."""
    return torch.index_select(a, 0, idx.reshape(-1)).reshape(*idx.shape, *a.shape[1:])
