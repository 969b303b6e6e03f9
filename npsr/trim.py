"""Open surfaces: how far the input is from each vertex, and trimming what no point supports.

A closed reconstruction caps the shape wherever the points end: behind the walls of a room scanned
from inside, under a scanned terrain, across the open top of a cup. ``point_distance`` is each
vertex's distance to the nearest input point, in voxels of the grid the mesh came from (like Open3D's
densities, a measure of support; written to PLY as the vertex property ``point_distance``).
``trim_faces`` drops the faces whose centroid lies farther than ``trim`` voxels from every point.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .checks import check_number
from .knn import knn, tree, within

CHUNK = 1 << 20  # faces whose centroids are tested at once


def point_distance(vertices: np.ndarray, points, voxel: float) -> np.ndarray:
    """(V,) distance from each of the (V, 3) vertices to the nearest of the (N, 3) points (or their
    ``knn.tree``), in voxels of edge ``voxel`` (the units of both)."""
    return knn(points, vertices)[0] / voxel


def trim_faces(vertices: np.ndarray, faces: np.ndarray, points, voxel: float, trim: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the faces whose centroid lies within ``trim`` voxels of some point (of the (N, 3) points
    or their ``knn.tree``); (vertices, faces, the indices of the kept vertices in the input), unused
    vertices dropped."""
    check_number("trim", trim, 0.0, low_open=True)
    points = tree(points)  # one tree for every chunk
    keep = np.concatenate([within(points, vertices[faces[s:s + CHUNK]].mean(axis=1), trim * voxel)
                           for s in range(0, len(faces), CHUNK)]) if len(faces) else np.zeros(0, dtype=bool)
    return compact(vertices, faces[keep])


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop the vertices no face uses: (vertices, faces renumbered in vertex order, the indices of the
    kept vertices). A mask and a running count, not a sort, so memory stays a few bytes a vertex."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    number = np.cumsum(used, dtype=np.int64) - 1
    kept = np.flatnonzero(used)
    return vertices[kept], number.astype(faces.dtype if len(vertices) < 2 ** 31 else np.int64)[faces], kept


def open_mesh(mesh: trimesh.Trimesh, points: np.ndarray, voxel: float, trim: float | None) -> trimesh.Trimesh:
    """``mesh`` trimmed to ``trim`` voxels of ``points`` (None: kept closed), with the vertex attribute
    ``point_distance`` (voxels). Mesh, points and voxel share their units."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    points = tree(points)
    if trim is not None:
        v, f, _ = trim_faces(v, f, points, voxel, trim)
    out = trimesh.Trimesh(vertices=v, faces=f, process=False)
    out.vertex_attributes["point_distance"] = point_distance(v, points, voxel).astype(np.float32)
    return out
