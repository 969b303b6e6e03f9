"""Occupancy grid -> watertight mesh: a threshold, then marching cubes on the soft field (paper 3.3).

Thresholds: "otsu" (the paper), "iso" (0.5), "mean", and "points": the median of the field at
the midpoints between the input points near the surface and their 8 nearest neighbours, so that
the surface passes through the points as DPSR's does.

Midpoints, not the points themselves: at sparse points on a fine grid the network answers each
point's own splat with a local dip or bump, which would move the level (docs/design.md, "The
level"); midpoints sit between splats, and under noise they average two draws. On a curved
surface a chord's midpoint lies off the surface by its sagitta, about (spacing)^2 / (8 radius).
With the normals given, each midpoint is moved to the cubic Hermite midpoint of its two points, by ``(p_j - p_i) . (n_j - n_i) / 8``
along their mean normal, which is the sagitta on a sphere and 0 on a plane.

"Near" is within ``BAND_VOXELS`` voxels of the transition band (the voxels between Otsu's two
class means): a window that is symmetric about the surface, so noisy points on both sides count
equally, while outliers far from the surface are left out. (Keeping only the points whose value
lies inside the band is not symmetric: where the field saturates faster on one side, noisy
points there drop out and the level moves.) Isolated points (mean distance to their 8 nearest
neighbours over 3 times the median) are left out too: many outliers make a wide band of their
own. At most ``LEVEL_POINTS`` points, evenly strided, are used. With fewer than 16 points left
it falls back to Otsu.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import trimesh
from skimage.filters import threshold_otsu

from npsr.field.grid import box_to_index, index_to_box
from npsr.common.knn import knn, within
from npsr.synthetic.occupancy import mesh_from_field
from npsr.field.rasterize import sample_grid

BAND_VOXELS = 4.0     # how far from the transition band an input point may lie to set the "points" level
LEVEL_POINTS = 20000  # at most this many input points set it
MIDPOINT_NEIGHBOURS = 8  # the field is read halfway from each of them to this many nearest neighbours


def _otsu(x: np.ndarray) -> tuple[float, float, float]:
    """(level, mean below, mean above) of Otsu's split of the values ``x``."""
    t = float(threshold_otsu(x))
    lo, hi = x[x <= t], x[x > t]
    if not (len(lo) and len(hi)):
        return t, t, t
    # Otsu's optimum satisfies t = (mean below + mean above) / 2; taking that midpoint keeps the
    # level centred when the histogram is (nearly) two spikes, where the between-class variance
    # is flat and skimage returns the lowest bin
    a, b = float(lo.mean()), float(hi.mean())
    return 0.5 * (a + b), a, b


def threshold(occ: np.ndarray, method: str = "otsu", points: np.ndarray | None = None,
              normals: np.ndarray | None = None) -> float:
    """The level at which to cut an occupancy grid: "otsu", "iso", "mean" or "points" (needs ``points``
    (N, 3) box units; ``normals`` (N, 3) outward unit normals, optional, correct for curvature)."""
    if method == "iso":
        return 0.5
    if method == "mean":
        return float(occ.mean())
    if method not in ("otsu", "points"):
        raise ValueError(f"unknown threshold method {method!r}")
    level, lo, hi = _otsu(occ.astype(np.float32).ravel())
    if method == "points":
        if points is None:
            raise ValueError('the "points" threshold needs the input points')
        p = np.asarray(points, dtype=np.float64)
        if normals is not None and np.shape(normals) != p.shape:
            raise ValueError(f"normals {np.shape(normals)} do not match points {p.shape}")
        idx = np.arange(0, len(p), max(1, math.ceil(len(p) / LEVEL_POINTS)))  # evenly strided
        near = _knn_table(p[idx])
        keep = _near_band(occ, lo, hi, p[idx]) & _dense(p[idx], near=near)
        if not keep.all():  # the neighbours among the points kept
            idx, near = idx[keep], None
        if len(idx) >= 16:
            nrm = None if normals is None else np.asarray(normals, dtype=np.float64)[idx]
            v = sample_grid(torch.as_tensor(occ, dtype=torch.float32)[None],
                            torch.as_tensor(_midpoints(p[idx], nrm, near=near), dtype=torch.float32)[None])[0].numpy()
            level = float(np.median(v))
    # rounded, so that the round-off of the field (thread counts, devices) does not move the mesh
    return round(level, 5)


def _near_band(occ: np.ndarray, lo: float, hi: float, points: np.ndarray, voxels: float = BAND_VOXELS) -> np.ndarray:
    """(N,) mask of the (N, 3) box-unit ``points`` within ``voxels`` voxels of a voxel of ``occ``
    (n, n, n) whose value lies strictly between ``lo`` and ``hi``.

    That is ``within`` over all the band's voxel centres, without a tree of them: a point whose
    nearest voxel has a band voxel among its 27 is near (almost every point on the surface); a
    point with no band voxel in the blocks around it is not; the few left look up every voxel
    within reach.
    """
    n = occ.shape[0]
    band = (occ > lo) & (occ < hi)
    p = np.asarray(points, dtype=np.float64)
    found = np.zeros(len(p), dtype=bool)
    if not band.any() or not len(p):
        return found
    u = box_to_index(p, n)
    centre = np.clip(np.rint(u), 0, n - 1).astype(np.int64)                   # (N, 3) nearest voxel
    if voxels >= 1.5 * math.sqrt(3.0):  # a band voxel among the 27 around the nearest centre is near enough
        ring = _dilate(band, 1)
        found = ((u >= -0.5) & (u <= n - 0.5)).all(axis=1) & ring[centre[:, 0], centre[:, 1], centre[:, 2]]
    left = np.flatnonzero(~found)
    if len(left):  # drop the points with no band voxel in the blocks around them, then look around the rest
        r = int(math.ceil(voxels)) + 1
        grid = np.arange(-r, r + 1)
        ball = np.stack(np.meshgrid(grid, grid, grid, indexing="ij"), axis=-1).reshape(-1, 3)
        # a band voxel within ``voxels`` of a point lies within voxels + sqrt(3) / 2 of its nearest centre
        ball = ball[(ball ** 2).sum(axis=1) <= (voxels + 0.5 * math.sqrt(3.0)) ** 2]
        b = _BAND_BLOCK
        m = -(-n // b) * b  # the grid padded to whole blocks
        blocks = np.pad(band, [(0, m - n)] * 3).reshape(m // b, b, m // b, b, m // b, b).any(axis=(1, 3, 5))
        coarse = _dilate(blocks, r // b + 1)
        cb = centre[left] // b
        left = left[coarse[cb[:, 0], cb[:, 1], cb[:, 2]]]
        if len(left) * len(ball) > _TREE_FACTOR * band.sum():  # many points far out: a tree of the band is cheaper
            found[left] = within(index_to_box(np.argwhere(band), n), p[left], voxels / n)
        else:
            _look(found, left, p, centre, ball, band, voxels)
    return found


def _dilate(mask: np.ndarray, reach: int) -> np.ndarray:
    """(n, n, n) boolean ``mask`` dilated by a cube of ``reach`` voxels each way (one axis at a time)."""
    out = mask.copy()
    for axis in range(3):
        grown = out.copy()
        for step in range(1, reach + 1):
            if step >= out.shape[axis]:
                break
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, -step), slice(step, None)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def _look(found: np.ndarray, rows: np.ndarray, p: np.ndarray, centre: np.ndarray, offsets: np.ndarray,
          band: np.ndarray, voxels: float) -> None:
    """Set ``found[rows]`` where a ``band`` voxel at one of the (K, 3) ``offsets`` from the point's
    ``centre`` voxel lies within ``voxels`` voxels of the point (box units compared, as ``within`` does)."""
    n = band.shape[0]
    chunk = max(1, _BAND_CHUNK // len(offsets))
    for start in range(0, len(rows), chunk):
        sub = rows[start:start + chunk]
        cand = centre[sub, None, :] + offsets[None]                          # (M, K, 3) voxel indices
        inside = ((cand >= 0) & (cand < n)).all(axis=-1)
        cand = np.clip(cand, 0, n - 1)
        hit = inside & band[cand[..., 0], cand[..., 1], cand[..., 2]]
        d2 = ((index_to_box(cand, n) - p[sub, None, :]) ** 2).sum(axis=-1)
        found[sub] |= (hit & (d2 <= (voxels / n) ** 2)).any(axis=1)


_BAND_BLOCK = 4  # voxels per block edge of the coarse test
_TREE_FACTOR = 12  # lookups per band voxel above which a KD-tree of the band is used (cost ratio)
_BAND_CHUNK = 1 << 18  # voxel lookups at once


def _knn_table(points: np.ndarray, k: int = MIDPOINT_NEIGHBOURS) -> tuple[np.ndarray, np.ndarray] | None:
    """(distances, indices), each (N, k + 1), of the (N, 3) points' ``k`` nearest neighbours and
    themselves: the one query that ``_dense`` and ``_midpoints`` share; None for N <= k."""
    return knn(points, k=k + 1) if len(points) > k else None


def _dense(points: np.ndarray, k: int = 8, factor: float = 3.0, near=None) -> np.ndarray:
    """(N,) mask of the points whose mean distance to their ``k`` nearest neighbours is at most
    ``factor`` times the median of that distance (statistical outlier removal). ``near``: their
    ``_knn_table`` with this ``k``, if already found."""
    if len(points) <= k:
        return np.ones(len(points), dtype=bool)
    d, _ = knn(points, k=k + 1) if near is None else near
    m = d[:, 1:].mean(axis=1)
    return m <= factor * np.median(m)


def _midpoints(points: np.ndarray, normals: np.ndarray | None = None, k: int = MIDPOINT_NEIGHBOURS,
               near=None) -> np.ndarray:
    """(N * k, 3) midpoints between each of the (N, 3) ``points`` and its ``k`` nearest neighbours;
    with (N, 3) unit ``normals``, the Hermite midpoints (corrected for the chord's sagitta).
    ``near``: their ``_knn_table`` with this ``k``, if already found."""
    k = min(k, len(points) - 1)
    _, idx = knn(points, k=k + 1) if near is None else near
    pj = points[idx[:, 1:]]                                   # (N, k, 3)
    mid = 0.5 * (points[:, None] + pj)
    if normals is not None:
        nj = normals[idx[:, 1:]]
        nbar = normals[:, None] + nj
        nbar /= np.maximum(np.linalg.norm(nbar, axis=-1, keepdims=True), 1e-12)
        sag = ((pj - points[:, None]) * (nj - normals[:, None])).sum(-1, keepdims=True) / 8
        mid += sag * nbar
    return mid.reshape(-1, 3)


def extract_mesh(occ: np.ndarray, level: float | None = None, method: str = "otsu",
                 points: np.ndarray | None = None, normals: np.ndarray | None = None) -> trimesh.Trimesh:
    """Watertight mesh of ``occ`` (n, n, n) in box units ([-0.5, 0.5]^3), inside where occ > level
    (default: ``threshold(occ, method, points, normals)``; ``points`` (N, 3) box units, ``normals``
    (N, 3) their outward unit normals).

    Raises ValueError when the field is constant (no surface at any level).
    """
    occ = np.asarray(occ, dtype=np.float32)
    if not np.isfinite(occ).all():
        raise ValueError("occupancy grid has non-finite values")
    if occ.max() - occ.min() < 1e-8:
        raise ValueError("occupancy grid is constant: no surface")
    if level is None:
        level = threshold(occ, method, points, normals)
    return mesh_from_field(occ, level)
