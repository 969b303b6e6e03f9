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
On grids finer than 128³ the object pipeline scales these constants by a 128³ voxel
(``REACH_FLOOR``), not by its own: the points' tangent planes are as far apart as on the grid
the constants were chosen at (docs/design.md, "Grids finer than 128³").

Shapes: vertices (V, 3) and points (N, 3) in box units, normals (N, 3) unit; float64 arrays in
and out (torch inside, for its threaded gathers).
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh

from npsr.common.knn import gather_rows, knn, tree

RADIUS = 3.0      # voxels: the points that count lie within this of the vertex
WIDTH = 1.5       # voxels: the Gaussian width of their weights
CLAMP = 1.0       # voxels: the largest move
REACH_FLOOR = 1 / 128  # box units: the least voxel that the object pipeline scales the constants by (on finer grids)
EVIDENCE = 1.0    # the weight at which a vertex takes half its move
SHRINK = 16.0     # the Wiener factor's weight on the squared standard error of the mean offset
PRIOR = 2.0       # pseudo-points of the mesh's typical scatter in each vertex's own
PRIOR_COUNT = 3.0  # vertices with at least this effective number of points set that typical scatter
NEIGHBOURS = 16   # at most this many points per vertex
AGREE = 0.5       # cos of the largest angle between a point's normal and the vertex normal
CHUNK = 1 << 16   # vertices per query (memory: CHUNK x NEIGHBOURS x 3 floats a few times over)


def _candidates(t, v: np.ndarray, voxel: float, neighbours: torch.Tensor | None, reach: float = 0.0
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(distances, indices, vertex minus point), (V, K) and (V, K, 3), of the points that may count
    for each of the (V, 3) vertices: its ``NEIGHBOURS`` nearest within ``RADIUS`` voxels plus
    ``reach`` (a query of the tree ``t``), or the ``neighbours`` row of its nearest point (a
    nearest-point query). A point farther than that reads distance inf (index and difference: any point's)."""
    n = t.n
    if neighbours is None:
        d, j = knn(t, v, k=min(NEIGHBOURS, n), max_distance=RADIUS * voxel + reach)
        d, j = torch.as_tensor(d.reshape(len(v), -1)), torch.as_tensor(j.reshape(len(v), -1)).clamp_max(n - 1)
        return d, j, torch.as_tensor(v)[:, None] - gather_rows(torch.as_tensor(t.data), j)
    _, near = knn(t, v, k=1, max_distance=RADIUS * voxel + reach)
    near = torch.as_tensor(near)
    j = gather_rows(neighbours, near.clamp_max(n - 1))                           # (V, K)
    diff = torch.as_tensor(v)[:, None] - gather_rows(torch.as_tensor(t.data), j)
    d = torch.einsum("vkc,vkc->vk", diff, diff).sqrt()
    d[(d > RADIUS * voxel + reach) | (near == n)[:, None]] = float("inf")
    return d, j, diff


def vertex_moves(vertices: np.ndarray, vertex_normals: np.ndarray, points: np.ndarray, normals: np.ndarray,
                 voxel: float, neighbours: np.ndarray | None = None, radius: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) displacements of the (V, 3) vertices (with unit ``vertex_normals``) onto the tangent
    planes of the (N, 3) points with unit ``normals``; ``voxel`` is the grid spacing, same units.
    ``neighbours``: (N, K) indices of each point's K nearest (``knn.neighbours``, of these points or
    of the same points before a small move); then the points that count for a vertex are its nearest
    point's neighbours within ``RADIUS`` voxels, in place of a ``NEIGHBOURS``-nearest query.
    ``radius``: (N,) the points' tangent discs (``npsr.field.discs``; 0: a dot); a vertex's distance to
    a point is then its distance to the point's disc, so a vertex between sparse points reaches
    their planes, and each point still counts once.
    float64 throughout, on the CPU."""
    if neighbours is not None and (np.ndim(neighbours) != 2 or len(neighbours) != len(points)):
        raise ValueError(f"neighbours must be ({len(points)}, K) indices, got {np.shape(neighbours)}")
    if not len(vertices):
        return np.zeros((0, 3))
    t = tree(np.asarray(points, np.float64))
    nrm = torch.as_tensor(np.asarray(normals, np.float64))
    discs = None if radius is None or not np.any(radius) else torch.as_tensor(np.asarray(radius, np.float64))
    reach = 0.0 if discs is None else float(discs.max())  # a disc's rim may be nearer than its centre by this
    graph = None if neighbours is None else torch.as_tensor(np.asarray(neighbours), dtype=torch.int64)
    vertices = np.asarray(vertices, np.float64)
    VN = torch.as_tensor(np.asarray(vertex_normals, np.float64))
    parts = []
    for s in range(0, len(vertices), CHUNK):
        vn = VN[s:s + CHUNK]
        d, j, diff = _candidates(t, vertices[s:s + CHUNK], voxel, graph, reach)
        nj = gather_rows(nrm, j)                                            # (v, k, 3)
        if discs is not None:  # the distance to each point's disc: the part across its plane, past its rim
            across = torch.einsum("vkc,vkc->vk", nj, diff)
            along = (torch.einsum("vkc,vkc->vk", diff, diff) - across * across).clamp_min(0.0).sqrt()
            rim = (along - discs[j]).clamp_min(0.0)
            d = torch.where(torch.isinf(d), d, (rim * rim + across * across).sqrt())
            d[d > RADIUS * voxel] = float("inf")
        w = torch.exp(-torch.square(d * (1.0 / (WIDTH * voxel))))          # a missing point weighs 0
        w *= torch.einsum("vkc,vc->vk", nj, vn) > AGREE
        W = w.sum(dim=1)
        safe = W.clamp_min(1e-300)
        off = torch.einsum("vkc,vkc->vk", nj, diff)                         # signed, to each plane
        wo = w * off
        m = wo.sum(dim=1) / safe
        var = ((wo * off).sum(dim=1) / safe - m * m).clamp_min(0.0)
        count = W * W / (w * w).sum(dim=1).clamp_min(1e-300)               # the effective number of points
        parts.append((m, W, var, count, torch.einsum("vk,vkc->vc", w, nj)))
    mean, total, var, count, direction = (torch.cat(x) for x in zip(*parts))
    # a vertex with few points cannot measure their scatter: it borrows the mesh's typical one
    measured = count >= PRIOR_COUNT
    typical = float(np.median(var[measured].numpy())) if bool(measured.any()) else 0.0
    var = (count * var + PRIOR * typical) / (count + PRIOR)
    se2 = var / count.clamp_min(1e-300)
    mean2 = mean * mean
    step = torch.where(mean2 > 0, mean * mean2 / (mean2 + SHRINK * se2).clamp_min(1e-300), torch.zeros_like(mean))
    step = step.clamp(-CLAMP * voxel, CLAMP * voxel) * (total / (total + EVIDENCE))
    norm = direction.norm(dim=1, keepdim=True)
    unit = torch.where(norm > 0, direction / norm.clamp_min(1e-300), torch.zeros_like(direction))
    return (-step[:, None] * unit).numpy()


def refine_vertices(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, voxel: float,
                    neighbours: np.ndarray | None = None, radius: np.ndarray | None = None) -> trimesh.Trimesh:
    """``mesh`` with its vertices moved onto the tangent planes of the (N, 3) ``points`` with unit
    ``normals`` (``vertex_moves``, ``neighbours`` and the discs' ``radius`` as there); the faces are
    unchanged. ``voxel``: the grid spacing."""
    if not len(mesh.vertices) or not len(points):
        return mesh
    v = np.asarray(mesh.vertices, dtype=np.float64)
    moved = v + vertex_moves(v, face_weighted_normals(v, mesh.faces), np.asarray(points, np.float64),
                             np.asarray(normals, np.float64), voxel, neighbours, radius)
    return trimesh.Trimesh(moved, mesh.faces, process=False)


def face_weighted_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals: the sum of the adjacent faces' normals weighted by their areas
    (a vertex of no face gets 0)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])           # twice the area times the normal
    out = np.stack([np.bincount(faces.ravel(), np.repeat(cross[:, c], 3), len(vertices)) for c in range(3)], axis=1)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > 0, out / np.maximum(norm, 1e-300), 0.0)
