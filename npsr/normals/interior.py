"""Sensor positions inferred for a scan of an enclosed space that has none (an aggregated indoor scan).

A room scanned from inside has its sensors in its air, and every true normal faces that air. A scan
that lost its sensor positions (RGB-D frames fused into one cloud) still shows where they can have
stood: in the free space that the points enclose. ``interior_sensors`` finds such places and gives
each point the one that sees it the most squarely; ``orient_inside`` then signs each smooth sheet
of a propagation by the votes of its points towards their viewpoints, and the viewpoints can cut
the mesh by free space (``scenes.freespace``) as real sensors do.

The steps, on a grid of ``cell`` a side over the points' box (at most ``GRID`` cells along the
longest edge, at least ``MIN_CELL`` point spacings):

- occupied: the cells holding points, grown by one cell so that a sampled wall has no holes;
- candidates: free cells at least ``MIN_CLEAR`` cells and ``CLEAR_SHARE`` of the largest clearance
  from every occupied cell (the middle of a room, not the inside of a cabinet), ``CANDIDATES`` of
  them at most, drawn evenly;
- enclosed: a candidate from which at least ``ENCLOSED`` of ``RAYS`` directions hit an occupied
  cell before they leave the grid (walls, floor and ceiling all round; windows, a door and the
  parts that a few RGB-D views missed let some rays out; a street between its facades also
  passes, and its surfaces do face its free space; a table top seen from above does not);
- viewpoints: up to ``VIEWPOINTS`` enclosed candidates, the clearest first, each at least
  ``SPREAD_CELLS`` cells from those chosen before;
- seeing: a point is seen from a viewpoint where it lies within ``DEPTH_MARGIN`` point spacings
  (and the depth its own plane spans across its pixel) of the nearest point about its pixel of a
  spherical depth map about the viewpoint (``seen_from``);
- signs: ``orient_inside`` (each smooth sheet by the votes of its points, the viewpoints that see
  the backs of their points left out).

No enclosed candidate, or fewer than ``MIN_SEEN`` of the points seen: None (the scan is not of an
enclosed space, and is oriented as before). Deterministic; units of the points.
"""
from __future__ import annotations

import numpy as np

from npsr.common.knn import knn

GRID = 96            # cells along the longest edge of the points' box, at most
MIN_CELL = 3.0       # point spacings a cell is at least
MIN_CLEAR = 3.0      # cells between a candidate and every occupied cell, at least ...
CLEAR_SHARE = 0.4    # ... and this share of the largest such clearance
CANDIDATES = 1500    # candidates tested for enclosure, at most
RAYS = 64            # directions of the enclosure test (a Fibonacci sphere)
ENCLOSED = 0.5       # share of the rays that must hit occupied cells
VIEWPOINTS = 8       # viewpoints chosen, at most ...
SPREAD_CELLS = 8.0   # ... at least this many cells apart
PIXELS = 1024        # rows of a viewpoint's spherical depth map at most (twice as many columns) ...
PIXEL_SPACINGS = 2.0  # ... each this many point spacings wide at the median range
DEPTH_MARGIN = 2.0   # point spacings behind the nearest point of its pixel that a point is still seen
MIN_SEEN = 0.5       # share of the points the viewpoints must see
FRONT_SHARE = 0.5    # a viewpoint must see at least this share of its points from their front
GRAZING_SPAN = 4.0   # pixels: the most depth a point's own plane is allowed across its pixel


def _fibonacci(count: int) -> np.ndarray:
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _grid(points: np.ndarray, spacing: float):
    """(occupied (X, Y, Z) bool grid, its origin (3,), cell size) over the points' box, one cell of margin."""
    from scipy.ndimage import binary_dilation
    lo, hi = points.min(axis=0), points.max(axis=0)
    cell = max(float((hi - lo).max()) / GRID, MIN_CELL * spacing)
    origin = lo - cell
    shape = np.ceil((hi - origin) / cell).astype(np.int64) + 2
    occupied = np.zeros(shape, dtype=bool)
    ijk = np.floor((points - origin) / cell).astype(np.int64)
    occupied[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return binary_dilation(occupied, iterations=1), origin, cell


def _enclosure(occupied: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """(C,) share of ``RAYS`` directions from each of the (C, 3) cell centres (cell units) that hit an
    occupied cell before leaving the grid."""
    dirs = _fibonacci(RAYS)
    shape = np.array(occupied.shape)
    steps = np.arange(1, int(np.linalg.norm(shape)) + 2, 0.5)
    hit = np.zeros((len(cells), RAYS), dtype=bool)
    for j, d in enumerate(dirs):
        q = np.floor(cells[:, None, :] + steps[None, :, None] * d).astype(np.int64)   # (C, S, 3)
        inside = ((q >= 0) & (q < shape)).all(axis=2)
        qc = np.clip(q, 0, shape - 1)
        hit[:, j] = (occupied[qc[..., 0], qc[..., 1], qc[..., 2]] & inside).any(axis=1)
    return hit.mean(axis=1)


def interior_viewpoints(points: np.ndarray, spacing: float) -> tuple[np.ndarray, float]:
    """((V, 3) viewpoints in the free space the (N, 3) points enclose, clearest first, V from 0 to
    ``VIEWPOINTS``; the cell size of the grid they were found on), units of the points."""
    from scipy.ndimage import distance_transform_edt
    occupied, origin, cell = _grid(points, spacing)
    clear = distance_transform_edt(~occupied)
    top = float(clear.max(initial=0.0))
    free = np.argwhere(clear >= max(MIN_CLEAR, CLEAR_SHARE * top))
    if not len(free):
        return np.zeros((0, 3)), cell
    free = free[np.linspace(0, len(free) - 1, min(CANDIDATES, len(free))).astype(np.int64)]
    centres = free + 0.5
    enclosed = _enclosure(occupied, centres) >= ENCLOSED
    centres, value = centres[enclosed], clear[tuple(free[enclosed].T)]
    chosen: list[np.ndarray] = []
    for i in np.lexsort((np.arange(len(value)), -value)):  # the clearest first, ties by position
        if len(chosen) == VIEWPOINTS:
            break
        if all(np.linalg.norm(centres[i] - c) >= SPREAD_CELLS for c in chosen):
            chosen.append(centres[i])
    return origin + cell * np.array(chosen).reshape(-1, 3), cell


def seen_from(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """((N,) bool, (N,) |cos| of the incidence): the (N, 3) points with (N, 3) unsigned unit ``normals``
    seen from the (3,) viewpoint. A spherical depth map about it holds the nearest point of each pixel,
    its pixels ``PIXEL_SPACINGS`` point ``spacing``s wide at the points' median range (``PIXELS``
    rows at most), each then the nearest of its 3 x 3 pixels (a sampled wall has no holes); a point
    is seen where it lies within ``DEPTH_MARGIN`` spacings of its pixel's depth, plus the depth its
    own plane spans across two pixels at its incidence (a wall seen at a grazing angle), at most
    ``GRAZING_SPAN`` pixels."""
    from scipy.ndimage import minimum_filter
    d = points - viewpoint
    r = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    cos = np.abs(np.einsum("ni,ni->n", d, normals)) / r
    rows = int(np.clip(np.pi * float(np.median(r)) / (PIXEL_SPACINGS * spacing), 16, PIXELS))
    u = np.clip(np.arccos(np.clip(d[:, 2] / r, -1.0, 1.0)) / np.pi * rows, 0, rows - 1).astype(np.int64)
    v = ((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * 2 * rows).astype(np.int64) % (2 * rows)
    pixel = u * 2 * rows + v
    nearest = np.full(2 * rows * rows, np.inf)
    np.minimum.at(nearest, pixel, r)
    nearest = minimum_filter(nearest.reshape(rows, 2 * rows), size=3, mode="wrap").ravel()
    tan = np.sqrt(1.0 - np.minimum(cos, 1.0) ** 2) / np.maximum(cos, 1e-6)
    span = r * (np.pi / rows) * np.minimum(2.0 * tan, GRAZING_SPAN)
    return r <= nearest[pixel] + DEPTH_MARGIN * spacing + span, cos


def _owners(points: np.ndarray, views: np.ndarray, seen: np.ndarray, cos: np.ndarray,
            need: float = MIN_SEEN) -> tuple[np.ndarray, np.ndarray] | None:
    """((N, 3) sensors, (N,) cos) from the (V, N) ``seen`` masks and ``cos`` of the (V, 3) views: the view
    that sees each point the most squarely; a point no view sees takes its nearest seen point's, at
    cos 0. None where fewer than ``need`` of the points are seen, or none."""
    c = np.where(seen, cos, -1.0)
    owner, best = c.argmax(axis=0), c.max(axis=0)
    hit = best >= 0
    if not len(views) or not hit.any() or hit.mean() < need:
        return None
    if not hit.all():
        owner[~hit] = owner[hit][knn(points[hit], points[~hit], k=1)[1].ravel()]
    return views[owner], np.maximum(best, 0.0)


def interior_sensors(points: np.ndarray, normals: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Viewpoints that can have seen the (N, 3) points of an enclosed space (the module docstring):
    ((V, 3) viewpoints, (V, N) bool which points each sees, (V, N) |cos| of the incidence), or None
    where the points enclose no free space or the viewpoints see fewer than ``MIN_SEEN`` of them.
    ``normals``: (N, 3) unsigned unit normals (PCA planes); ``spacing``: the points' spacing
    (``estimate.point_spacing``), units of the points."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 100 or not spacing > 0:
        return None
    views, cell = interior_viewpoints(p, spacing)
    if not len(views):
        return None
    seen, cos = zip(*(seen_from(p, normals, o, spacing) for o in views))
    seen, cos = np.array(seen), np.array(cos)
    return None if _owners(p, views, seen, cos) is None else (views, seen, cos)


def _signs(points, normals, sensors, cos, labels) -> np.ndarray:
    towards = np.where(np.einsum("ni,ni->n", normals, sensors - points) < 0, -1.0, 1.0)
    count = int(labels.max()) + 1 if len(labels) else 0
    vote = np.bincount(labels, towards * cos, minlength=count)[labels]
    return np.where(vote == 0, towards, np.where(vote < 0, -1.0, 1.0))


def orient_inside(points: np.ndarray, normals: np.ndarray, inferred: tuple, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Signs of (N, 3) unit normals from the viewpoints ``interior_sensors`` inferred (``inferred``) and
    the (N,) part ``labels`` of a propagation whose signs are consistent within each part
    (``estimate.orient_normals`` with ``max_slope``): ((N, 3) new normals, (N, 3) the sensor of each
    point), or None where the viewpoints see too few points.

    Each point takes the viewpoint that sees it the most squarely; each part takes the sign of the
    sum of its points' votes towards their viewpoints, weighted by the |cos| of their incidence, so
    that a sheet seen only at grazing angles, where a few degrees of noise in the plane flip the sign
    of single points, is decided by all of it together; a part without votes (no point of it seen)
    faces its sensors point by point. The viewpoints join the clearest first: one that sees less
    than ``FRONT_SHARE`` of the points it sees (weighted by |cos|) from the front that those before
    it give them stood inside a solid or under a sheet, and is left out."""
    p = np.asarray(points, dtype=np.float64)
    views, seen, cos = inferred
    keep = np.zeros(len(views), dtype=bool)
    n = None
    for i in range(len(views)):
        if n is not None:
            w = cos[i] * seen[i]
            front = (w * (np.einsum("ni,ni->n", n, views[i] - p) > 0)).sum() / max(w.sum(), 1e-300)
            if front < FRONT_SHARE:
                continue
        keep[i] = True
        owned = _owners(p, views[keep], seen[keep], cos[keep], need=0.0)
        n = normals * _signs(p, normals, *owned, labels)[:, None]
    owned = _owners(p, views[keep], seen[keep], cos[keep])
    return None if owned is None else (n, owned[0])
