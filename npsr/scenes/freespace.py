"""Free space as evidence: trimming a scan's mesh by the rays from its sensors to its points.

A range sensor's point says more than "surface here": the ray from the sensor to it crossed empty
space. So where the sensor of each point is known, the closed mesh of a scan is cut by the rays
(``free_space_trim``), on a grid of cells one voxel a side:

- **carved**: a face whose plane some rays cross in its cell (``MIN_FREE`` rays at least, and
  ``HIT_RATIO`` times the points in the cell) lies in seen empty space: the closure caps and bulges
  go. A ray counts here while it is farther than ``ACROSS`` voxels from its hit's tangent plane (at
  most ``LONGEST`` voxels before the hit) and ``ALONG`` voxels before the hit; crossing the plane,
  not visiting the cell, so that a ray grazing the ground near its own hit cuts nothing.
- **bounded**: a face farther than ``near`` voxels from every point stays only where free space
  lies just outside it (a cell ``PROBES`` voxels along its outward normal that a ray crossed, up
  to ``ALONG`` voxels before its hit), and never farther than ``reach`` voxels: the ground between
  two scan rings, which the rays of the farther rings graze and no ray crosses, stays; surface in
  space no ray saw (under the ground, behind walls, the sides of the meshed region) goes, and so
  does a surface that sags away from the free space above it.
- **behind**: a face within ``near`` voxels of the points but ``BACK`` voxels behind the planes of
  its ``BEHIND_K`` nearest points lies in the band behind the hits, which is solid: it goes.

These are the rules for sensors at one position (a LiDAR frame, one depth view), where a closed
mesh's surface away from the points is mostly the model's guess. With sensors at several positions
(a scan along a path, a room's views) the scan covers its own ring gaps and the surface 2-3 voxels
from its points is mostly right, so only carving applies there, within ``NEAR_SEVERAL`` voxels of the
points (``REACH_SEVERAL``): a 3-voxel trim that rays cut further.

A sensor position that did not see the points (``sensor_conflict``: more than ``MAX_CONFLICT`` of
a sample of rays pass through cells holding other points) would carve real surfaces; the mesh is
then trimmed at ``FALLBACK_TRIM`` voxels instead, and the summary says so.

Each kept vertex gets a confidence in [0, 1]: 1 within a voxel of a point, falling linearly to 0
at ``near + 1`` voxels, and at least half the share of its faces' probes that found free space
(surface that only the free space bounds is at most 0.5 sure).

Units: everything in voxels of the scene grid (``sliding.reconstruct_scene``'s vertex units); a
cell is the voxel whose centre is nearest (``round``). The rays are walked in steps of
``STEP`` voxels, ``CHUNK`` samples at a time, and counted only in the cells the mesh needs, so
memory is bounded by the mesh and a chunk, not by the scene's volume. Constants chosen on
held-back 32-beam street frames (docs/scenes.md); the reasons in docs/design.md, "Free space".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npsr.common.knn import knn, tree
from npsr.errors import NpsrError
from npsr.meshing.trim import compact

ALONG = 2.0        # voxels: a ray is free up to this far before its hit ...
ACROSS = 2.0       # ... and while it is farther than this from the hit's tangent plane ...
LONGEST = 40.0     # ... which frees it at most this far before the hit
STEP = 0.5         # voxels between the samples of a ray
MIN_FREE = 2       # rays that must cross a face's cell to carve it ...
HIT_RATIO = 2.0    # ... and at least this many times the points in the cell
COHERENT = 0.5     # a cell's faces share a plane when their normals' mean is at least this long
PROBES = (1.0, 2.0)  # voxels along a face's outward normal where free space bounds it
NEAR = 2.0         # voxels: faces this close to a point need no free space to stay ...
BACK = 1.5         # ... unless they lie this far behind the planes of the nearest points (BEHIND_K of them)
BEHIND_K = 4
REACH = 8.0        # voxels: no face farther than this from every point stays
# with sensors at several positions (a scan from a path, a room's views): faces within NEAR_SEVERAL voxels
# stay unless carved, none farther does, and nothing is dropped as behind the hits (docs/design.md)
NEAR_SEVERAL = 3.0
REACH_SEVERAL = 3.0
CHUNK = 1 << 21    # ray samples walked at once
CONFLICT_SAMPLE = 4096  # rays that test whether the sensors saw the points ...
MAX_CONFLICT = 0.2      # ... of which at most this share may pass through other points; else:
FALLBACK_TRIM = 3.0     # voxels: the distance trim of a mesh whose sensors do not fit


@dataclass(frozen=True)
class FreeSpace:
    """What ``free_space_trim`` did: faces carved by the rays, dropped as unbounded (or, where the
    sensors do not fit, as farther than ``FALLBACK_TRIM``), dropped as behind the hits, kept; the
    rays, and their ``sensor_conflict``."""

    carved: int
    unbounded: int
    behind: int
    kept: int
    rays: int
    conflict: float

    @property
    def fitted(self) -> bool:
        """Whether the sensors fit the points (``sensor_conflict`` at most ``MAX_CONFLICT``), so that
        free space cut the mesh; else it was trimmed at ``FALLBACK_TRIM`` voxels from the points."""
        return self.conflict <= MAX_CONFLICT


def check_sensors(sensors, points: np.ndarray) -> np.ndarray | None:
    """``sensors`` as float64: None, one (3,) position or one (N, 3) per each of the (N, 3) points,
    finite; anything else is an NpsrError naming ``sensors``."""
    if sensors is None:
        return None
    try:
        s = np.asarray(sensors, dtype=np.float64)
    except (TypeError, ValueError):
        raise NpsrError(f"`sensors` must be numbers: one (x, y, z) or one per point, got {type(sensors).__name__}") from None
    if s.shape not in ((3,), np.shape(points)):
        raise NpsrError(f"`sensors` must be one (x, y, z) or one per point ({len(points)}, 3), got shape {s.shape}")
    if not np.isfinite(s).all():
        raise NpsrError("`sensors` must be finite")
    return s


def _keys(cells: np.ndarray, lo: np.ndarray, span: np.ndarray) -> np.ndarray:
    """(M,) int64 keys of (M, 3) integer cells inside the box lo .. lo + span; -1 outside it."""
    c = cells - lo
    inside = ((c >= 0) & (c < span)).all(axis=1)
    key = (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]
    return np.where(inside, key, -1)


def _distinct(keys: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an int64 array (by a sort: numpy's hashing ``unique`` is slower here)."""
    k = np.sort(keys)
    return k[np.r_[True, k[1:] != k[:-1]]] if len(k) else k


def _lookup(wanted: np.ndarray, key: np.ndarray) -> np.ndarray:
    """(M,) index of each key in the sorted ``wanted`` keys, -1 where it is not there."""
    i = np.searchsorted(wanted, key)
    i = np.minimum(i, len(wanted) - 1)
    return np.where((key >= 0) & (wanted[i] == key), i, -1)


def _walk(lo: np.ndarray, span: np.ndarray, sensors: np.ndarray, points: np.ndarray, normals: np.ndarray | None):
    """The free samples of the rays from the (N, 3) or (3,) ``sensors`` to the (N, 3) ``points``, up to
    ``ALONG`` voxels before the hit, inside the box of the cells ``lo`` .. ``lo + span``, ``STEP`` voxels
    apart, in chunks of about ``CHUNK``: (ray index (M,), sample (M, 3), cell key (M,), -1 outside the
    box, strict (M,): the sample is also farther than ``ACROSS`` from the hit's tangent plane, by the
    (N, 3) unit ``normals``; None: every sample), a ray's samples in order."""
    o = np.broadcast_to(np.asarray(sensors, dtype=np.float64), points.shape)
    ray = points - o
    length = np.linalg.norm(ray, axis=1)
    d = ray / np.maximum(length, 1e-12)[:, None]
    strict = length - ALONG
    if normals is not None:
        cos = np.abs((d * normals).sum(axis=1))
        strict = length - np.clip(ACROSS / np.maximum(cos, 1e-6), ALONG, LONGEST)
    # clip each ray to the box of the cells (cells are centred on integers: their box is +-0.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1, t2 = (lo - 0.5 - o) * inv, (lo + span - 0.5 - o) * inv
    t1, t2 = np.nan_to_num(t1, nan=-np.inf), np.nan_to_num(t2, nan=np.inf)
    enter = np.maximum(np.minimum(t1, t2).max(axis=1), 0.0)
    leave = np.minimum(np.maximum(t1, t2).min(axis=1), length - ALONG)
    steps = np.zeros(len(points), np.int64)
    inside = leave > enter
    steps[inside] = np.ceil((leave[inside] - enter[inside]) / STEP)
    rays = np.flatnonzero(steps)
    total = np.cumsum(steps[rays])
    first = 0
    while first < len(rays):
        # a chunk of whole rays holding about CHUNK samples (one ray may hold more)
        last = max(first + 1, int(np.searchsorted(total, (total[first - 1] if first else 0) + CHUNK, side="right")))
        r = rays[first:last]
        m = steps[r]
        owner = np.repeat(r, m)
        j = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m)
        t = np.minimum(enter[owner] + (j + 0.5) * STEP, leave[owner])
        x = o[owner] + t[:, None] * d[owner]
        yield owner, x, _keys(np.rint(x).astype(np.int64), lo, span), t <= strict[owner]
        first = last


def free_counts(wanted: np.ndarray, lo: np.ndarray, span: np.ndarray, sensors: np.ndarray, points: np.ndarray,
                normals: np.ndarray | None, planes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How many rays cross each of the ``wanted`` cells (sorted keys of ``_keys`` in the box ``lo`` ..
    ``lo + span``) while free (module docstring), from the (N, 3) or (3,) ``sensors`` to the (N, 3)
    ``points`` with (N, 3) unit ``normals`` (None: only the ``ALONG`` margin); voxel units.

    ``planes``: (K, 4) the plane of each cell's faces (unit outward normal, offset: n . x + offset is
    the height above it), NaN where a cell has none. Returns (K,) rays that cross each cell up to
    ``ALONG`` before their hit (free space next to a surface), and (K,) rays that cross the cell's
    plane there in their strict part (``_walk``: the surface is crossed, not grazed; every visit
    where the cell has no plane)."""
    count = np.zeros(len(wanted), np.int64)
    behind = np.zeros(len(wanted), np.int64)
    if not len(wanted) or not len(points):
        return count, behind
    for owner, x, key, strict in _walk(lo, span, sensors, points, normals):
        idx = _lookup(wanted, key)
        # a ray counts once a cell: a run of its samples in one cell is one crossing
        start = np.ones(len(idx), bool)
        start[1:] = (idx[1:] != idx[:-1]) | (owner[1:] != owner[:-1])
        runs = np.flatnonzero(start)
        cell = idx[runs]
        count += np.bincount(cell[cell >= 0], minlength=len(wanted))
        if planes is not None:
            behind += _crossings(planes, idx, owner, x, strict, len(wanted))
    return count, behind


def _crossings(planes: np.ndarray, idx: np.ndarray, owner: np.ndarray, x: np.ndarray, strict: np.ndarray,
               cells: int) -> np.ndarray:
    """(cells,) how many rays cross each cell's plane between two consecutive strict samples of theirs,
    one of them in the cell (``idx`` (M,) the samples' cells, -1 for none; ``owner`` (M,) their rays;
    ``x`` (M, 3) the samples; ``strict`` (M,) from ``_walk``); a cell without a plane counts every ray
    with a strict sample in it."""
    pair = np.flatnonzero((owner[1:] == owner[:-1]) & strict[1:] & strict[:-1])   # samples k, k + 1 of a ray
    found = []
    for cell in (idx[pair], idx[pair + 1]):
        ok = cell >= 0
        k, c = pair[ok], cell[ok]
        pl = planes[c]
        h0 = np.einsum("ij,ij->i", x[k], pl[:, :3]) + pl[:, 3]
        h1 = np.einsum("ij,ij->i", x[k + 1], pl[:, :3]) + pl[:, 3]
        cross = (h0 > 0) != (h1 > 0)
        cross |= np.isnan(h0)                                            # no plane: any visit
        found.append(owner[k[cross]].astype(np.int64) * cells + c[cross])
    lone = np.ones(len(idx), bool)                                       # a ray's only sample in a plane-less cell
    lone[pair] = False
    lone[pair + 1] = False
    lone &= (idx >= 0) & strict
    lone[lone] = np.isnan(planes[idx[lone], 0])
    found.append(owner[lone].astype(np.int64) * cells + idx[lone])
    key = _distinct(np.concatenate(found))
    return np.bincount(key % cells, minlength=cells)


def sensor_conflict(points: np.ndarray, sensors: np.ndarray, normals: np.ndarray | None, sample: int = CONFLICT_SAMPLE) -> float:
    """The share of the rays from the sensors to the (N, 3) ``points`` whose free part passes through a
    cell that holds points (about ``sample`` rays at an even stride; voxel units): near 0 for the
    sensors that saw the points (mixed pixels, thin parts and noise make a few), large for a
    position that did not (its rays run through the surfaces in front of them)."""
    pts = np.asarray(points, dtype=np.float64)
    if not len(pts):
        return 0.0
    cells = np.rint(pts).astype(np.int64)
    lo = cells.min(axis=0)
    span = cells.max(axis=0) - lo + 1
    occupied = _distinct(_keys(cells, lo, span))
    take = np.arange(0, len(pts), max(1, len(pts) // sample))
    s = np.asarray(sensors, dtype=np.float64)
    s = s[take] if s.shape == pts.shape else s
    crossed = np.zeros(len(take), bool)
    for owner, _, key, strict in _walk(lo, span, s, pts[take], None if normals is None else np.asarray(normals)[take]):
        hit = (_lookup(occupied, key) >= 0) & strict
        crossed[owner[hit]] = True
    return float(crossed.mean())


def cell_planes(cell: np.ndarray, cells: int, centres: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(cells, 4) the plane of the faces in each cell (the mean of their (F, 3) unit normals and of
    their (F, 3) centroids, ``cell`` (F,) the index of each face's cell), NaN where a cell holds no
    faces or faces that disagree (the normals' mean shorter than ``COHERENT``: a corner, a thin part)."""
    n = np.stack([np.bincount(cell, normals[:, a], minlength=cells) for a in range(3)], axis=1)
    c = np.stack([np.bincount(cell, centres[:, a], minlength=cells) for a in range(3)], axis=1)
    k = np.bincount(cell, minlength=cells)
    length = np.linalg.norm(n, axis=1)
    ok = (k > 0) & (length > COHERENT * np.maximum(k, 1))
    out = np.full((cells, 4), np.nan)
    unit = n[ok] / length[ok, None]
    out[ok, :3] = unit
    out[ok, 3] = -np.einsum("ij,ij->i", unit, c[ok] / k[ok, None])
    return out


def free_space_trim(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, sensors: np.ndarray,
                    normals: np.ndarray | None = None, near: float | None = None, reach: float | None = None,
                    behind_hits: bool | None = None, support=None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, FreeSpace]:
    """Cut a closed scan mesh by free space (module docstring); voxel units throughout.

    Args:
        vertices, faces: (V, 3) float and (F, 3) int, faces wound with outward normals.
        points: (N, 3) the scan's points; sensors: (N, 3) the sensor of each, or one (3,).
        normals: (N, 3) unit normals of the points (for the ``ACROSS`` margin), or None.
        near: faces whose centroid lies within this many voxels of a point need no free space
            (default ``NEAR`` for sensors at one position, a frame or a view; ``NEAR_SEVERAL`` else).
        reach: faces whose centroid lies farther than this from every point go, bounded or not
            (default ``REACH``, or ``REACH_SEVERAL`` for several positions).
        behind_hits: drop the faces behind the hits (default: for sensors at one position).
        support: a ``knn.tree`` of the points, if already built.
    Returns:
        (vertices, faces, the indices of the kept vertices in the input, (V',) float32 confidence in
        [0, 1], a ``FreeSpace`` summary).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    pts = np.asarray(points, dtype=np.float64)
    support = tree(pts) if support is None else support
    s = np.asarray(sensors, dtype=np.float64)
    one = s.ndim == 1 or not len(s) or float(np.ptp(s, axis=0).max()) == 0.0   # one frame, one view
    near = (NEAR if one else NEAR_SEVERAL) if near is None else near
    reach = (REACH if one else REACH_SEVERAL) if reach is None else reach
    behind_hits = one if behind_hits is None else behind_hits
    conflict = sensor_conflict(pts, sensors, normals)
    if conflict > MAX_CONFLICT:   # not the sensors that saw these points: trimmed by distance alone
        dist = knn(support, v[f].mean(axis=1))[0]
        keep = dist <= FALLBACK_TRIM
        v2, f2, kept = compact(v, f[keep])
        conf = np.clip(1.0 - (knn(support, v2)[0] - 1.0) / FALLBACK_TRIM, 0.0, 1.0).astype(np.float32)
        return v2, f2, kept, conf, FreeSpace(0, int((~keep).sum()), 0, int(keep.sum()), int(len(pts)), conflict)
    tri = v[f]
    centre = tri.mean(axis=1)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    dist, nearest = knn(support, centre, k=min(BEHIND_K, support.n))
    dist, nearest = dist.reshape(len(f), -1), nearest.reshape(len(f), -1)
    behind = np.zeros(len(f), bool)
    if normals is not None and behind_hits:   # in the band behind the hits: behind every one of the nearest points' planes
        nb = np.minimum(nearest, len(pts) - 1)
        height = np.einsum("fkj,fkj->fk", centre[:, None, :] - pts[nb], np.asarray(normals)[nb])
        behind = (height < -BACK).all(axis=1) & (dist[:, 0] <= near)
    dist = dist[:, 0]
    far = dist > near
    own = np.rint(centre).astype(np.int64)
    probe = np.rint(centre[far, None, :] + np.asarray(PROBES)[None, :, None] * fn[far, None, :]).astype(np.int64)
    every = np.concatenate([own, probe.reshape(-1, 3)])
    # the box of the cells, 2 cells wider each way: a ray is sampled on both sides of a face at its edge
    lo = (every.min(axis=0) if len(every) else np.zeros(3, np.int64)) - 2
    span = (every.max(axis=0) - lo + 3) if len(every) else np.full(3, 5, np.int64)
    wanted = _distinct(_keys(every, lo, span))
    own_i = _lookup(wanted, _keys(own, lo, span))
    planes = cell_planes(own_i, len(wanted), centre, fn)
    free, crossed = free_counts(wanted, lo, span, sensors, pts, normals, planes)
    hit_idx = _lookup(wanted, _keys(np.rint(pts).astype(np.int64), lo, span))
    hits = np.bincount(hit_idx[hit_idx >= 0], minlength=len(wanted))
    carved = (crossed[own_i] >= MIN_FREE) & (crossed[own_i] >= HIT_RATIO * hits[own_i])
    bounded_share = np.zeros(len(f))
    if far.any():
        probe_free = free[_lookup(wanted, _keys(probe.reshape(-1, 3), lo, span))].reshape(probe.shape[:2]) > 0
        bounded_share[far] = probe_free.mean(axis=1)
    unbounded = far & ((bounded_share == 0) | (dist > reach))
    keep = ~carved & ~unbounded & ~behind
    bounded = np.zeros(len(v))
    np.maximum.at(bounded, f[keep].ravel(), np.repeat(bounded_share[keep], 3))
    v2, f2, kept = compact(v, f[keep])
    vert_conf = np.maximum(np.clip(1.0 - (knn(support, v2)[0] - 1.0) / near, 0.0, 1.0), 0.5 * bounded[kept])
    summary = FreeSpace(int(carved.sum()), int((unbounded & ~carved).sum()), int((behind & ~carved).sum()), int(keep.sum()),
                        int(len(pts)), conflict)
    return v2, f2, kept, vert_conf.astype(np.float32), summary
