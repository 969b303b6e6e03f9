"""Mesh vertices onto the points' tangent planes: the stage after marching cubes.

Marching cubes puts each vertex where the field crosses the level along a voxel edge. Where the
field steps from inside to outside within about a voxel (the network's does), those places are
quantised, and a smooth surface comes out in bands. ``refine_vertices`` moves each vertex along
the local normal of the cloud to the points' tangent planes near it (docs/design.md, "Vertices
onto the tangent planes"):

    d = sum_j w_j n_j . (v - p_j) / sum_j w_j,   w_j = exp(-|v - p_j|^2 / (H h)^2)

over the points p_j within ``RADIUS`` voxels (h) of the vertex v whose normals n_j are within 60
degrees of the vertex normal (the other side of a thin wall does not count). The move is shrunk
where d is not known well (a Wiener factor d^2 / (d^2 + ``SHRINK`` se^2), se the standard error of
the mean offset: noisy points; the scatter of a vertex with few points is blended with the mesh's
median one, ``PRIOR`` pseudo-points of it), and where the evidence is thin (W / (W + ``EVIDENCE``),
W the sum of the weights), then clamped to ``CLAMP`` voxels. A vertex with no such point stays where it is.
The faces are kept, so the mesh stays watertight. The same step serves every field method.

Shapes: vertices (V, 3) and points (N, 3) in box units, normals (N, 3) unit; float64.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .knn import knn, tree

RADIUS = 3.0      # voxels: the points that count lie within this of the vertex
WIDTH = 1.5       # voxels: the Gaussian width of their weights
CLAMP = 1.0       # voxels: the largest move
EVIDENCE = 1.0    # the weight at which a vertex takes half its move
SHRINK = 16.0     # the Wiener factor's weight on the squared standard error of the mean offset
PRIOR = 2.0       # pseudo-points of the mesh's typical scatter in each vertex's own
PRIOR_COUNT = 3.0  # vertices with at least this effective number of points set that typical scatter
NEIGHBOURS = 16   # at most this many points per vertex
AGREE = 0.5       # cos of the largest angle between a point's normal and the vertex normal
CHUNK = 1 << 16   # vertices per query (memory: CHUNK x NEIGHBOURS x 3 floats a few times over)


def _candidates(t, v: np.ndarray, k: int, voxel: float, neighbours: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distances, indices, vertex minus point), (len(v), k') and (len(v), k', 3), of the points that
    may count for each vertex: its ``k`` nearest within ``RADIUS`` voxels (a query), or the
    ``neighbours`` row of its nearest point (one nearest-point query). A point farther than
    ``RADIUS`` voxels reads distance inf and index N (the difference is then to any point)."""
    n = t.n
    if neighbours is None:
        d, j = knn(t, v, k=min(k, n), max_distance=RADIUS * voxel)
        d, j = d.reshape(len(v), -1), j.reshape(len(v), -1)
        return d, j, v[:, None] - np.take(t.data, j, axis=0, mode="clip")
    _, near = knn(t, v, k=1, max_distance=RADIUS * voxel)
    j = np.take(neighbours, near, axis=0, mode="clip")                        # (v, K); a vertex with none: clipped
    diff = v[:, None] - np.take(t.data, j, axis=0)
    d = np.sqrt(np.einsum("vkc,vkc->vk", diff, diff))
    d[(d > RADIUS * voxel) | (near == n)[:, None]] = np.inf
    return d, np.where(np.isfinite(d), j, n), diff


def vertex_moves(vertices: np.ndarray, vertex_normals: np.ndarray, points: np.ndarray, normals: np.ndarray,
                 voxel: float, neighbours: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) displacements of the (V, 3) vertices (with unit ``vertex_normals``) onto the tangent
    planes of the (N, 3) points with unit ``normals``; ``voxel`` is the grid spacing, same units.
    ``neighbours``: (N, K) indices of each point's K nearest (``knn.neighbours``, of these points or
    of the same points before a small move); then the points that count for a vertex are its nearest
    point's neighbours within ``RADIUS`` voxels, in place of a ``NEIGHBOURS``-nearest query."""
    t = tree(points)
    if neighbours is not None and (np.ndim(neighbours) != 2 or len(neighbours) != len(points)):
        raise ValueError(f"neighbours must be ({len(points)}, K) indices, got {np.shape(neighbours)}")
    mean, var, count, total = (np.zeros(len(vertices)) for _ in range(4))
    direction = np.zeros_like(vertices)
    for s in range(0, len(vertices), CHUNK):
        v, vn = vertices[s:s + CHUNK], vertex_normals[s:s + CHUNK]
        d, j, diff = _candidates(t, v, NEIGHBOURS, voxel, neighbours)
        # a missing neighbour reads distance inf (weight 0) and index N (clipped: any point will do)
        nj = np.take(normals, j, axis=0, mode="clip")                        # (v, k, 3)
        w = np.exp(-np.square(d * (1.0 / (WIDTH * voxel))))
        w *= np.einsum("vkc,vc->vk", nj, vn) > AGREE
        W = w.sum(axis=1)
        safe = np.maximum(W, 1e-300)
        off = np.einsum("vkc,vkc->vk", nj, diff)                             # signed, to each plane
        wo = w * off
        m = wo.sum(axis=1) / safe
        sl = slice(s, s + len(v))
        mean[sl], total[sl] = m, W
        var[sl] = np.maximum((wo * off).sum(axis=1) / safe - np.square(m), 0.0)
        count[sl] = np.square(W) / np.maximum(np.square(w).sum(axis=1), 1e-300)  # the effective number of points
        direction[sl] = np.einsum("vk,vkc->vc", w, nj)
    # a vertex with few points cannot measure their scatter: it borrows the mesh's typical one
    measured = count >= PRIOR_COUNT
    typical = float(np.median(var[measured])) if measured.any() else 0.0
    var = (count * var + PRIOR * typical) / (count + PRIOR)
    se2 = var / np.maximum(count, 1e-300)
    mean2 = np.square(mean)
    step = np.where(mean2 > 0, mean * mean2 / np.maximum(mean2 + SHRINK * se2, 1e-300), 0.0)
    step = np.clip(step, -CLAMP * voxel, CLAMP * voxel) * (total / (total + EVIDENCE))
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    return -step[:, None] * np.where(norm > 0, direction / np.maximum(norm, 1e-300), 0.0)


def refine_vertices(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, voxel: float,
                    neighbours: np.ndarray | None = None) -> trimesh.Trimesh:
    """``mesh`` with its vertices moved onto the tangent planes of the (N, 3) ``points`` with unit
    ``normals`` (``vertex_moves``, ``neighbours`` as there); the faces are unchanged. ``voxel``: the grid spacing."""
    if not len(mesh.vertices) or not len(points):
        return mesh
    v = np.asarray(mesh.vertices, dtype=np.float64)
    moved = v + vertex_moves(v, face_weighted_normals(v, mesh.faces), np.asarray(points, np.float64),
                             np.asarray(normals, np.float64), voxel, neighbours)
    return trimesh.Trimesh(moved, mesh.faces, process=False)


def face_weighted_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals: the sum of the adjacent faces' normals weighted by their areas
    (a vertex of no face gets 0)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])           # twice the area times the normal
    out = np.stack([np.bincount(faces.ravel(), np.repeat(cross[:, c], 3), len(vertices)) for c in range(3)], axis=1)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > 0, out / np.maximum(norm, 1e-300), 0.0)
