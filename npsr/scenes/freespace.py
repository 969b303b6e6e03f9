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
then trimmed at ``FALLBACK_TRIM`` voxels instead, and the summary says so. The test looks at the
rays only past ``PLATFORM`` voxels from their sensor: a car's LiDAR returns points of the car round
it (a quarter of a nuScenes frame lies within 1 m of its sensor), and every ray passes their cells.

Each kept vertex gets a confidence in [0, 1]: 1 within a voxel of a point, falling linearly to 0
at ``near + 1`` voxels, and at least half the share of its faces' probes that found free space
(surface that only the free space bounds is at most 0.5 sure).

Units: everything in voxels of the scene grid (``sliding.reconstruct_scene``'s vertex units); a
cell is the voxel whose centre is nearest (``round``). Faces farther than ``reach`` from every
point go before any ray is walked (``distance_within``: blocks of ``BLOCK`` voxels pass most of
them over without a tree query); the rays are walked only in the box of the cells the others need
(``CellIndex``: their cells and probes), in steps of ``STEP`` voxels from where they enter it,
``CHUNK`` samples at a time, and each sample's cell is found in a table of that box (a search of
the cells' keys where the box exceeds ``DENSE_CELLS`` cells and ``DENSE_PER_CELL`` a cell); only
the samples in those cells and their neighbours along the ray are read further. So memory is
bounded by the mesh and a chunk, not by the scene's volume. One sensor position and one per point
(several positions) take the same path. Constants chosen on held-back 32-beam street frames
(docs/scenes.md); the reasons in docs/design.md, "Free space".
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter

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
CHUNK = 1 << 20    # ray samples walked at once
BLOCK = 4          # voxels: the blocks by which faces far from every point are passed over
DENSE_CELLS = 1 << 23  # a box of at most this many cells ...
DENSE_PER_CELL = 16    # ... or this many a wanted cell finds its cells in a table (int32), else by a search
CONFLICT_SAMPLE = 4096  # rays that test whether the sensors saw the points ...
PLATFORM = 10.0         # ... past this many voxels from their sensor (its vehicle or tripod) ...
MAX_CONFLICT = 0.35     # ... of which at most this share may pass through other points; else:
FALLBACK_TRIM = 3.0     # voxels: the distance trim of a mesh whose sensors do not fit


@dataclass(frozen=True)
class FreeSpace:
    """What ``free_space_trim`` did: faces carved by the rays (of those within ``reach`` of the
    points), dropped as unbounded (farther than ``reach`` too; or, where the sensors do not fit, as
    farther than ``FALLBACK_TRIM``), dropped as behind the hits, kept; the rays, and their
    ``sensor_conflict``."""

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
    key = np.zeros(len(cells), np.int64)
    inside = np.ones(len(cells), bool)
    for a in range(3):                               # by columns: a reduction over rows of 3 is slow
        c = cells[:, a] - lo[a]
        inside &= (c >= 0) & (c < span[a])
        key *= span[a]
        key += c
    key[~inside] = -1
    return key


def _distinct(keys: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an int64 array (by a sort: numpy's hashing ``unique`` is slower here)."""
    k = np.sort(keys)
    return k[np.r_[True, k[1:] != k[:-1]]] if len(k) else k


def _lookup(wanted: np.ndarray, key: np.ndarray) -> np.ndarray:
    """(M,) index of each key in the sorted ``wanted`` keys, -1 where it is not there."""
    if not len(wanted):
        return np.full(key.shape, -1, np.int64)
    i = np.searchsorted(wanted, key)
    i = np.minimum(i, len(wanted) - 1)
    return np.where((key >= 0) & (wanted[i] == key), i, -1)


class CellIndex:
    """A set of cells of the voxel grid, each found by its index: built from (M, 3) integer cells
    (repeats allowed), ``len`` the distinct ones, numbered in (x, y, z) order.

    Its box (``lo``, ``span``) holds the cells and 2 more each way, so that a ray's samples next to a
    wanted cell (half a voxel apart along it) lie in the box; the rays are walked only there. Cells
    are found in a table of the box grown by one cell (a ray's samples, clipped to the box, round
    into it) when it has at most ``DENSE_CELLS`` cells or ``DENSE_PER_CELL`` a wanted cell, else by
    a binary search of the sorted keys, so that memory stays bounded by the mesh."""

    def __init__(self, cells: np.ndarray):
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
        if len(cells):
            self.lo = cells.min(axis=0) - 2
            self.span = cells.max(axis=0) - self.lo + 3
        else:
            self.lo, self.span = np.zeros(3, np.int64), np.full(3, 5, np.int64)
        keys = _keys(cells, self.lo - 1, self.span + 2)                    # in the grown box
        size = int(np.prod(self.span + 2))
        if size <= DENSE_CELLS:                      # marked in the table: distinct and sorted without a sort
            mark = np.zeros(size, bool)
            mark[keys] = True
            self.keys = np.flatnonzero(mark)
        else:
            self.keys = _distinct(keys)
        self.table = None
        if size <= max(DENSE_CELLS, DENSE_PER_CELL * len(self.keys)):
            self.table = np.full(size, -1, np.int32 if len(self.keys) < 2 ** 31 else np.int64)
            self.table[self.keys] = np.arange(len(self.keys))

    def __len__(self) -> int:
        return len(self.keys)

    def _find(self, key: np.ndarray) -> np.ndarray:
        if self.table is None:
            return _lookup(self.keys, key)
        return np.where(key >= 0, self.table[np.maximum(key, 0)], -1)

    def of(self, cells: np.ndarray) -> np.ndarray:
        """(M,) the index of each of the (M, 3) integer cells, -1 for a cell not in the set."""
        return self._find(_keys(np.asarray(cells, dtype=np.int64), self.lo - 1, self.span + 2))

    def of_samples(self, rays: "_Rays", r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(G, m) the index of the cell of each sample of the rays ``r`` (G,) at the (G, m) distances
        ``t`` along them (inside the box), -1 for a cell not in the set."""
        grown = self.span + 2
        key, buf = np.empty_like(t), np.empty_like(t)     # whole numbers in float64: exact below 2 ** 53
        for a in range(3):
            x = key if a == 0 else buf
            np.multiply(t, rays.d[r, a][:, None], out=x)
            x += rays.o[a] if rays.o is not None else rays.origin[r, a][:, None]
            np.rint(x, out=x)
            x -= self.lo[a] - 1
            if a:
                key *= grown[a]
                key += x
        key = key.astype(np.int64)
        return self.table[key] if self.table is not None else _lookup(self.keys, key)


class _Rays:
    """The rays from the (N, 3) or (3,) ``sensors`` to the (N, 3) ``points``, voxel units, sampled
    ``STEP`` voxels apart (``walk``) up to ``ALONG`` voxels before the hit (the last sample there);
    ``strict``: (N,) how far along each ray a sample is also farther than ``ACROSS`` from the hit's
    tangent plane, by the (N, 3) unit ``normals`` (None: every sample)."""

    def __init__(self, sensors: np.ndarray, points: np.ndarray, normals: np.ndarray | None):
        s = np.asarray(sensors, dtype=np.float64)
        self.o = s if s.ndim == 1 else None           # one position: no (N, 3) copy of it
        self.origin = np.broadcast_to(s, points.shape)
        ray = points - s
        self.length = np.linalg.norm(ray, axis=1)
        self.d = ray / np.maximum(self.length, 1e-12)[:, None]
        self.strict = self.length - ALONG
        if normals is not None:
            cos = np.abs((self.d * normals).sum(axis=1))
            self.strict = self.length - np.clip(ACROSS / np.maximum(cos, 1e-6), ALONG, LONGEST)

    def walk(self, lo: np.ndarray, span: np.ndarray, start: float = 0.0):
        """The samples inside the box of the cells ``lo`` .. ``lo + span`` (cells are centred on
        integers: the box is +-0.5 wider), sample j at (j + 1/2) ``STEP`` past where the ray enters
        the box (or ``start`` voxels past its sensor, inside it), rays of similar lengths together, about ``CHUNK`` samples
        at a time: (rays (G,), (G,) their samples in the box, (G, m) the samples' distances along
        them, in order, padded past a ray's last sample by its last one)."""
        o, d = self.origin, self.d
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1, t2 = (lo - 0.5 - o) * inv, (lo + span - 0.5 - o) * inv
        t1, t2 = np.nan_to_num(t1, nan=-np.inf), np.nan_to_num(t2, nan=np.inf)
        enter = np.maximum(np.minimum(t1, t2).max(axis=1), start)
        leave = np.minimum(np.maximum(t1, t2).min(axis=1), self.length - ALONG)
        inside = leave > enter
        steps = np.zeros(len(d), np.int64)
        steps[inside] = np.ceil((leave[inside] - enter[inside]) / STEP)
        order = np.flatnonzero(steps)
        order = order[np.argsort(steps[order], kind="stable")]
        sorted_steps = steps[order]
        start = 0
        while start < len(order):
            # rays of up to 1.25 times the fewest samples share one (G, m) grid
            end = int(np.searchsorted(sorted_steps, sorted_steps[start] * 1.25 + 1, side="right"))
            end = min(end, start + max(1, CHUNK // int(sorted_steps[end - 1])))
            r = order[start:end]
            m = int(sorted_steps[end - 1])
            t = enter[r][:, None] + (np.arange(m) + 0.5) * STEP
            yield r, steps[r], np.minimum(t, leave[r][:, None], out=t)
            start = end


def free_counts(cells: CellIndex, sensors: np.ndarray, points: np.ndarray, normals: np.ndarray | None,
                planes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which of the ``cells`` rays cross while free (module docstring), and how many cross their
    planes, from the (N, 3) or (3,) ``sensors`` to the (N, 3) ``points`` with (N, 3) unit ``normals``
    (None: only the ``ALONG`` margin); voxel units.

    ``planes``: (K, 4) the plane of each cell's faces (unit outward normal, offset: n . x + offset is
    the height above it), NaN where a cell has none. Returns (K,) bool: some ray's sample lies in the
    cell up to ``ALONG`` before its hit (free space next to a surface), and (K,) the rays that cross
    the cell's plane between two consecutive samples in their strict part (``_Rays``), one of them in
    the cell (the surface is crossed, not grazed); a cell without a plane counts every ray with a
    strict sample in it. Past the lookup of every sample's cell, only the samples in the cells and
    their neighbours along the ray are looked at."""
    k = len(cells)
    free = np.zeros(k, bool)
    crossed = np.zeros(k, np.int64)
    if not k or not len(points):
        return free, crossed
    rays = _Rays(sensors, points, normals)
    found = []
    for r, steps, t in rays.walk(cells.lo, cells.span):
        m = t.shape[1]
        idx = cells.of_samples(rays, r, t)
        idx[np.arange(m) >= steps[:, None]] = -1     # the padding
        h = np.flatnonzero(idx.ravel() >= 0)         # the samples in the cells
        c = idx.ravel()[h].astype(np.int64)
        free[c] = True
        if planes is None or not len(h):
            continue
        row, col = np.divmod(h, m)
        ray = r[row]
        limit = rays.strict[ray]
        tf = t.ravel()
        here_t, back_t, ahead_t = tf[h], tf[np.maximum(h - 1, 0)], tf[np.minimum(h + 1, len(tf) - 1)]
        strict = here_t <= limit
        # a sample pairs with its neighbour on the ray when both are strict
        with_back = strict & (col > 0) & (back_t <= limit)
        with_ahead = strict & (col + 1 < steps[row]) & (ahead_t <= limit)
        pl, d = planes[c], rays.d[ray]
        o = rays.o if rays.o is not None else rays.origin[ray]
        height = [np.einsum("ij,ij->i", o + x[:, None] * d, pl[:, :3]) + pl[:, 3] for x in (back_t, here_t, ahead_t)]
        level = np.isnan(height[1])                 # no plane: any strict visit
        cross = with_back & (((height[0] > 0) != (height[1] > 0)) | level)
        cross |= with_ahead & (((height[1] > 0) != (height[2] > 0)) | level)
        cross |= strict & ~with_back & ~with_ahead & level
        found.append(ray[cross].astype(np.int64) * k + c[cross])
    if found:
        key = _distinct(np.concatenate(found))       # a ray counts once a cell
        crossed = np.bincount(key % k, minlength=k)
    return free, crossed


def sensor_conflict(points: np.ndarray, sensors: np.ndarray, normals: np.ndarray | None, sample: int = CONFLICT_SAMPLE) -> float:
    """The share of the rays from the sensors to the (N, 3) ``points`` whose free part passes through a
    cell that holds points past ``PLATFORM`` voxels from its sensor (about ``sample`` rays at an even
    stride; voxel units): near 0 for the sensors that saw the points (mixed pixels, thin parts and
    noise make a few; 0.04 on a generated 32-beam frame, 0.22 on a real 64-beam street frame with
    parked cars and trees), large for a position that did not (its rays run through the surfaces in
    front of them)."""
    pts = np.asarray(points, dtype=np.float64)
    if not len(pts):
        return 0.0
    occupied = CellIndex(np.rint(pts).astype(np.int64))
    take = np.arange(0, len(pts), max(1, len(pts) // sample))
    s = np.asarray(sensors, dtype=np.float64)
    s = s[take] if s.shape == pts.shape else s
    rays = _Rays(s, pts[take], None if normals is None else np.asarray(normals)[take])
    crossed = np.zeros(len(take), bool)
    for r, steps, t in rays.walk(occupied.lo, occupied.span, PLATFORM):
        hit = (occupied.of_samples(rays, r, t) >= 0) & (t <= rays.strict[r][:, None])
        crossed[r[hit.any(axis=1)]] = True
    return float(crossed.mean())


def _unit_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) the unit normals of the (F, 3) faces of the (V, 3) vertices, by their winding."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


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


def distance_within(support, queries: np.ndarray, radius: float) -> np.ndarray:
    """(Q,) the distance from each of the (Q, 3) queries to the nearest point of the ``support`` tree
    where it is at most ``radius``, larger (inf, or a hair over ``radius``) elsewhere. Only the queries in
    the blocks of ``BLOCK`` voxels within ceil(radius / ``BLOCK``) blocks of a point's block are
    measured: no other lies that near (a grid of the blocks; all are measured where it would exceed
    ``DENSE_CELLS``)."""
    out = np.full(len(queries), np.inf)
    pts = support.data
    if not len(queries) or not len(pts) or radius < 0:
        return out
    if not np.isfinite(radius):
        return knn(support, queries)[0]
    bound = radius * (1.0 + 1e-9) + 1e-9            # a hair over: the tree's bound is strict
    grow = int(np.ceil(radius / BLOCK))
    pb, qb = np.floor(pts / BLOCK).astype(np.int64), np.floor(queries / BLOCK).astype(np.int64)
    lo = np.minimum(pb.min(axis=0), qb.min(axis=0)) - grow
    size = np.maximum(pb.max(axis=0), qb.max(axis=0)) + grow - lo + 1
    if int(np.prod(size)) > DENSE_CELLS:
        return knn(support, queries, max_distance=bound)[0]
    grid = np.zeros(size, bool)
    grid[tuple((pb - lo).T)] = True
    grid = maximum_filter(grid, size=2 * grow + 1, mode="constant")
    near = np.flatnonzero(grid[tuple((qb - lo).T)])
    out[near] = knn(support, queries[near], max_distance=bound)[0]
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
        keep = distance_within(support, (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0, FALLBACK_TRIM) <= FALLBACK_TRIM
        v2, f2, kept = compact(v, f[keep])
        conf = np.clip(1.0 - (knn(support, v2)[0] - 1.0) / FALLBACK_TRIM, 0.0, 1.0).astype(np.float32)
        return v2, f2, kept, conf, FreeSpace(0, int((~keep).sum()), 0, int(keep.sum()), int(len(pts)), conflict)
    every_centre = (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0
    every_own = np.rint(every_centre).astype(np.int64)
    # faces farther than reach from every point go whatever the rays say: only the others are tested
    dist = distance_within(support, every_centre, reach)
    sel = np.flatnonzero(dist <= reach)
    centre, dist, own = every_centre[sel], dist[sel], every_own[sel]
    fn = _unit_normals(v, f[sel])
    behind = np.zeros(len(sel), bool)
    close = np.flatnonzero(dist <= near)
    if normals is not None and behind_hits and len(close):   # in the band behind the hits: behind every one of the nearest points' planes
        nearest = knn(support, centre[close], k=min(BEHIND_K, support.n))[1].reshape(len(close), -1)
        nb = np.minimum(nearest, len(pts) - 1)
        height = np.einsum("fkj,fkj->fk", centre[close, None, :] - pts[nb], np.asarray(normals)[nb])
        behind[close] = (height < -BACK).all(axis=1)
    far = dist > near
    probe = np.rint(centre[far, None, :] + np.asarray(PROBES)[None, :, None] * fn[far, None, :]).astype(np.int64)
    cells = CellIndex(np.concatenate([own, probe.reshape(-1, 3)]))
    # a cell's plane is that of all its faces, those past the reach too
    every_i = cells.of(every_own)
    in_cell = np.flatnonzero(every_i >= 0)                         # holds sel
    in_fn = np.empty((len(in_cell), 3))
    mine = np.zeros(len(in_cell), bool)
    mine[np.searchsorted(in_cell, sel)] = True
    in_fn[mine] = fn
    in_fn[~mine] = _unit_normals(v, f[in_cell[~mine]])
    planes = cell_planes(every_i[in_cell], len(cells), every_centre[in_cell], in_fn)
    own_i = every_i[sel]
    free, crossed = free_counts(cells, sensors, pts, normals, planes)
    hit_idx = cells.of(np.rint(pts).astype(np.int64))
    hits = np.bincount(hit_idx[hit_idx >= 0], minlength=len(cells))
    carved = (crossed[own_i] >= MIN_FREE) & (crossed[own_i] >= HIT_RATIO * hits[own_i])
    bounded_share = np.zeros(len(sel))
    if far.any():
        probe_free = free[cells.of(probe.reshape(-1, 3))].reshape(probe.shape[:2])
        bounded_share[far] = probe_free.mean(axis=1)
    unbounded = far & (bounded_share == 0)
    keep = ~carved & ~unbounded & ~behind
    kept_faces = f[sel[keep]]
    bounded = np.zeros(len(v))
    np.maximum.at(bounded, kept_faces.ravel(), np.repeat(bounded_share[keep], 3))
    v2, f2, kept = compact(v, kept_faces)
    vert_conf = np.maximum(np.clip(1.0 - (knn(support, v2, max_distance=near + 1.0)[0] - 1.0) / near, 0.0, 1.0), 0.5 * bounded[kept])
    summary = FreeSpace(int(carved.sum()), len(f) - len(sel) + int((unbounded & ~carved).sum()), int((behind & ~carved).sum()),
                        int(keep.sum()), int(len(pts)), conflict)
    return v2, f2, kept, vert_conf.astype(np.float32), summary
