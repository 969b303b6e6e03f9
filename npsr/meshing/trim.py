"""Open surfaces: how far the input is from each vertex, and trimming what no point supports.

A closed reconstruction caps the shape wherever the points end: behind the walls of a room scanned
from inside, under a scanned terrain, across the open top of a cup. ``point_distance`` is each
vertex's distance to the nearest input point, in voxels of the grid the mesh came from (like Open3D's
densities, a measure of support; written to PLY as the vertex property ``point_distance``).
``trim_faces`` drops the faces whose centroid lies farther than ``trim`` voxels from every point.
``unsupported_share`` is the share of a closed mesh's area that no point supports, which tells an
open cloud (a single scan, a terrain patch, a cut) from a closed object's (docs/design.md, "Open
clouds").
"""
from __future__ import annotations

import numpy as np
import trimesh

from npsr.common.checks import check_number
from npsr.common.knn import knn, tree, within
from npsr.normals.estimate import spacing_of

CHUNK = 1 << 20  # faces whose centroids are tested at once
FAR_VOXELS = 4.0     # a face is unsupported when its centroid is farther than this many voxels ...
FAR_SPACINGS = 4.0   # ... and this many point spacings from every point
OPEN_SHARE = 0.15    # the share of the area above which a closed mesh caps an open cloud
SAMPLE = 1024        # about this many faces and points measure the share; half as many points the spacing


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


def unsupported_share(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, voxel: float) -> float:
    """The share of the area of the mesh of (V, 3) ``vertices`` and (F, 3) ``faces`` whose faces lie
    farther than ``FAR_VOXELS`` voxels (of edge ``voxel``) and ``FAR_SPACINGS`` point spacings from
    every one of the (N, 3) ``points``; units of the points. Measured on about ``SAMPLE`` faces and
    ``SAMPLE`` points taken at even strides; the spacing (the median nearest-neighbour distance, near
    twins passed over: ``normals.spacing_of``) is that of the sampled points, read on every second one."""
    points = np.asarray(points)
    if not len(faces) or len(points) < 2:
        return 0.0
    t = tree(points[::max(1, len(points) // SAMPLE)])
    tri = vertices[faces[::max(1, len(faces) // SAMPLE)]]
    area = trimesh.triangles.area(tri)
    spacing = spacing_of(knn(t, t.data[::2], k=min(4, t.n), workers=1)[0][:, 1:])
    far = ~within(t, tri.mean(axis=1), max(FAR_VOXELS * voxel, FAR_SPACINGS * spacing), workers=1)
    total = float(area.sum())
    return float(area[far].sum()) / total if total > 0 else 0.0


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
