"""Surface samples with normals, and the training corruptions.

``poisson_disk_sample`` draws area-weighted candidates on a mesh and keeps a
maximal subset with no two samples closer than a radius (a parallel, random-priority
variant of dart throwing / sample elimination, Yuksel 2015), then trims it to the
exact count. Normals are interpolated from the vertex normals with the barycentric
coordinates of each sample (paper 3.4, step 3), or taken from the faces.
"""
from __future__ import annotations

import numpy as np
import trimesh

from npsr.common.defaults import MESH_SAMPLES
from npsr.common.knn import pairs_within


def uniform_sample(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator,
                   smooth_normals: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted random surface samples: ((count, 3) points, (count, 3) unit normals)."""
    tri = mesh.triangles
    area = mesh.area_faces
    if area.sum() <= 0:
        raise ValueError("mesh has no surface area")
    face = rng.choice(len(area), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    bary = np.stack([1 - u - v, u, v], axis=1)
    pts = np.einsum("ni,nij->nj", bary, tri[face])
    if smooth_normals:
        vn = mesh.vertex_normals[mesh.faces[face]]  # (count, 3, 3)
        nrm = np.einsum("ni,nij->nj", bary, vn)
    else:
        nrm = mesh.face_normals[face]
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return pts, nrm


def sample_mesh_input(mesh: trimesh.Trimesh, count: int = MESH_SAMPLES, seed: int = 0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """A mesh given as input, as a cloud: ``count`` area-weighted samples with their face normals,
    deterministic in ``seed``: ((count, 3) points, (count, 3) unit normals), the mesh's units."""
    if count < 1:
        raise ValueError(f"the sample count must be at least 1, got {count}")
    return uniform_sample(mesh, count, np.random.default_rng(seed))


def _maximal_independent_set(n: int, pairs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    prio = rng.permutation(n).astype(np.int64)
    alive = np.ones(n, dtype=bool)
    keep = np.zeros(n, dtype=bool)
    a, b = pairs[:, 0], pairs[:, 1]
    while alive.any():
        live = alive[a] & alive[b]
        a, b = a[live], b[live]
        best = prio.copy()
        np.minimum.at(best, a, prio[b])
        np.minimum.at(best, b, prio[a])
        chosen = alive & (best == prio)
        keep |= chosen
        alive &= ~chosen
        nb = np.zeros(n, dtype=bool)
        nb[b[chosen[a]]] = True
        nb[a[chosen[b]]] = True
        alive &= ~nb
    return np.flatnonzero(keep)


def poisson_disk_sample(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator,
                        smooth_normals: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Blue-noise surface samples: ((count, 3) points, (count, 3) unit normals)."""
    cand_p, cand_n = uniform_sample(mesh, 4 * count, rng, smooth_normals)
    radius = 0.75 * np.sqrt(mesh.area / count)
    for _ in range(6):
        idx = _maximal_independent_set(len(cand_p), pairs_within(cand_p, radius), rng)
        if len(idx) >= count:
            break
        radius *= 0.85
    if len(idx) >= count:
        idx = rng.choice(idx, size=count, replace=False)
    else:  # tiny or degenerate meshes: top up with the remaining candidates
        rest = np.setdiff1d(np.arange(len(cand_p)), idx)
        idx = np.concatenate([idx, rng.choice(rest, size=count - len(idx), replace=False)])
    return cand_p[idx], cand_n[idx]


def corrupt(points: np.ndarray, normals: np.ndarray, rng: np.random.Generator, count: int | None = None,
            noise: float = 0.0, normal_noise: float = 0.0, outliers: float = 0.0,
            outlier_box: float = 0.55) -> tuple[np.ndarray, np.ndarray]:
    """Subsample and corrupt a clean cloud (all in the same units as ``points``).

    Args:
        count: keep this many points (random subset), or all.
        noise: std of Gaussian position noise.
        normal_noise: std of Gaussian noise added to the unit normals (renormalised).
        outliers: fraction of points replaced by uniform samples in [-outlier_box, outlier_box]^3
            with random normals.
    """
    if count is not None and count < len(points):
        idx = rng.choice(len(points), size=count, replace=False)
        points, normals = points[idx], normals[idx]
    points = points + noise * rng.standard_normal(points.shape) if noise > 0 else points.copy()
    normals = normals.copy()
    if normal_noise > 0:
        normals = normals + normal_noise * rng.standard_normal(normals.shape)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    if outliers > 0:
        k = int(round(outliers * len(points)))
        idx = rng.choice(len(points), size=k, replace=False)
        points[idx] = rng.uniform(-outlier_box, outlier_box, (k, 3))
        r = rng.standard_normal((k, 3))
        normals[idx] = r / np.linalg.norm(r, axis=1, keepdims=True)
    return points, normals


def visible_from(points: np.ndarray, viewpoint: np.ndarray, flip_radius: float = 100.0) -> np.ndarray:
    """(N,) bool: the points of a surface cloud that a sensor at ``viewpoint`` (3,) sees, by hidden
    point removal (Katz, Tal and Basri 2007): relative to the viewpoint, every point is mirrored
    through a sphere ``flip_radius`` times the farthest point's distance, and the points on the
    convex hull of the mirrored cloud and the viewpoint are the visible ones. Same units as ``points``."""
    from scipy.spatial import ConvexHull, QhullError
    q = np.asarray(points, dtype=np.float64) - np.asarray(viewpoint, dtype=np.float64)
    d = np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    big = flip_radius * float(d.max())
    flipped = q + 2.0 * (big - d) * q / d
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:  # flat or tiny clouds: nothing to hide
        return np.ones(len(q), dtype=bool)
    seen = np.zeros(len(q) + 1, dtype=bool)
    seen[hull.vertices] = True
    return seen[:-1]


def occlude(points: np.ndarray, viewpoints: np.ndarray) -> np.ndarray:
    """(N,) bool: the points seen from at least one of the (V, 3) ``viewpoints`` (``visible_from``),
    the holes of a scan from a few sensor positions."""
    seen = np.zeros(len(points), dtype=bool)
    for v in np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3):
        seen |= visible_from(points, v)
    return seen


VIEW_DISTANCE = 2.0  # sensors of a scan with holes stand this many times the shape's extent from its centre


def random_viewpoints(count: int, centre: np.ndarray, distance: float, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) sensor positions at ``distance`` from ``centre`` in directions uniform on the sphere."""
    d = rng.standard_normal((count, 3))
    return np.asarray(centre, dtype=np.float64) + distance * d / np.linalg.norm(d, axis=1, keepdims=True)


def uneven_keep(points: np.ndarray, ratio: float, rng: np.random.Generator) -> np.ndarray:
    """(N,) bool: a thinning whose density falls by ``ratio`` (>= 1) across the cloud along a random
    direction, geometrically, as the density of a scan falls with the distance from its sensor; the
    densest end keeps every point."""
    d = rng.standard_normal(3)
    t = np.asarray(points, dtype=np.float64) @ (d / np.linalg.norm(d))
    t = (t - t.min()) / max(float(np.ptp(t)), 1e-12)
    return rng.random(len(t)) < ratio ** -t
