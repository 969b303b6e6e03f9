"""The pre-flight of a windowed scene: window geometry, counts, cost and refusals, before any work.

A scene is cut into blocks of ``stride = window - overlap`` voxels; block ``b``'s window spans the
global voxels ``[b stride - overlap / 2, + window)``, and global voxel ``g`` has its centre at
``origin + (g + 0.5) voxel_size`` (``grid.cell_centres``). ``plan_windows`` needs only the points
(numpy, no model), so a setting that cannot work is refused in well under a second with the numbers
and a voxel size that fits the cloud.
"""
from __future__ import annotations

import itertools
import math
import shutil
import tempfile
from dataclasses import dataclass

import numpy as np

from npsr.common.checks import check_count, check_number, check_points, check_resolution
from npsr.common.defaults import WINDOW
from npsr.errors import NpsrError

MIN_VOXELS = 8          # the cloud's longest edge spans at least this many voxels
# the smallest window that meshes right: at 16 a closed sphere 50 voxels across comes out hollow in windows
# (npsr and DPSR alike), at 8 a street is 1.07 m off (CD-L1) and the sphere in 34 bodies (docs/design.md)
MIN_WINDOW = 24
MAX_VOXELS = 2 ** 40    # ... and at most this many (voxel indices stay exact in float64 and int64)
WINDOW_POINTS = 10      # a window with fewer points is left empty
FINEST = 0.25           # voxels finer than this share of the points' spacing leave the surface in holes
SPACING_SAMPLE = 4000   # points whose nearest-neighbour distance gives the spacing


@dataclass(frozen=True)
class WindowPlan:
    """What a windowed run will do: ``windows`` fields of ``window``^3, ``temp_bytes`` of temporary
    files, about ``seconds``; ``spacing`` is the points' median nearest-neighbour distance (input units)."""

    windows: int
    window: int
    densest: int
    temp_bytes: int
    seconds: float
    spacing: float

    def describe(self) -> str:
        return (f"{self.windows} windows of {self.window}^3, about {self.seconds:.0f} s and "
                f"{self.temp_bytes / 2**30:.2f} GiB of temporary files")


HISTOGRAM_CELLS = 1 << 24  # the most cells counted by a histogram (unique_cells, densest_window)
DENSEST_CHUNK = 1 << 21  # points a pass of densest_window without one


def unique_cells(cells: np.ndarray, return_counts: bool = False):
    """The distinct rows of (N, 3) integer cell indices in lexicographic order, as ``np.unique(cells,
    axis=0)`` (and, with ``return_counts``, how many rows each has). By one sorted int64 key a row
    where the cells' span allows: numpy's row-wise and plain 1D ``unique`` are many times slower."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    if not len(cells):
        return (cells, np.zeros(0, np.int64)) if return_counts else cells
    lo = cells.min(axis=0)
    span = cells.max(axis=0) - lo + 1
    size = float(np.prod(span.astype(np.float64)))
    if size >= 2.0 ** 62:   # sparse and far apart: rank each axis's values (order kept), then key the ranks
        axes = [np.unique(cells[:, a], return_inverse=True) for a in range(3)]
        if float(np.prod([len(v) for v, _ in axes], dtype=np.float64)) >= 2.0 ** 62:
            return np.unique(cells, axis=0, return_counts=return_counts)   # no room for a key: numpy's own way
        rows, counts = unique_cells(np.stack([r.ravel() for _, r in axes], axis=1), return_counts=True)
        rows = np.stack([axes[a][0][rows[:, a]] for a in range(3)], axis=1)
        return (rows, counts) if return_counts else rows
    key = ((cells[:, 0] - lo[0]) * span[1] + (cells[:, 1] - lo[1])) * span[2] + (cells[:, 2] - lo[2])
    if size <= HISTOGRAM_CELLS:  # a few cells (e.g. windows): count them all
        counts = np.bincount(key, minlength=int(size))
        key = np.flatnonzero(counts)
        counts = counts[key]
    else:
        key, counts = np.unique(key, return_counts=True)  # the sorting path (plain unique hashes, slowly)
    rows = np.stack([key // (span[1] * span[2]), key // span[2] % span[1], key % span[2]], axis=1) + lo
    return (rows, counts) if return_counts else rows


def densest_window(g: np.ndarray, stride: int, half: int, window: int) -> int:
    """The most points that one window holds, for (N, 3) points in global voxel units (window b spans
    [b stride - half, + window) along each axis; every window that holds a point counts).

    Window edges fall on multiples of c = gcd(stride, half), so a histogram of cells of c voxels
    and its running sums give every window's count exactly; where that histogram would be too large,
    a point is counted in each window it lies in, a chunk of points at a time.
    """
    if not len(g):
        return 0
    c = math.gcd(stride, half)
    cells = np.floor(g / c).astype(np.int64)
    shape = cells.max(axis=0) + 1
    if float(np.prod(shape.astype(np.float64))) <= HISTOGRAM_CELLS:
        hist = np.bincount(np.ravel_multi_index(cells.T, shape), minlength=int(np.prod(shape))).reshape(shape)
        del cells
        s = np.zeros(shape + 1, np.int64)
        s[1:, 1:, 1:] = hist.cumsum(0).cumsum(1).cumsum(2)
        # window b covers cells [(b stride - half) / c, + window / c), clipped to the histogram
        ranges = []
        for a in range(3):
            b = np.arange(-1, int(shape[a] * c // stride) + 2)
            ranges.append((np.clip((b * stride - half) // c, 0, shape[a]), np.clip((b * stride - half + window) // c, 0, shape[a])))
        (x0, x1), (y0, y1), (z0, z1) = [(r0[ix], r1[ix]) for (r0, r1), ix in zip(ranges, np.ix_(*[np.arange(len(r[0])) for r in ranges]))]
        box = s[x1, y1, z1] - s[x0, y1, z1] - s[x1, y0, z1] - s[x1, y1, z0] + s[x0, y0, z1] + s[x0, y1, z0] + s[x1, y0, z0] - s[x0, y0, z0]
        return int(box.max())
    del cells
    parts, tallies = [], []
    for start in range(0, len(g), DENSEST_CHUNK):
        part = g[start:start + DENSEST_CHUNK]
        base = np.floor((part + half) / stride).astype(np.int64)
        found = []
        for d in itertools.product((0, -1), repeat=3):
            b = base + np.array(d)
            u = part - (b * stride - half)
            found.append(b[((u >= 0) & (u < window)).all(axis=1)])
        rows, count = unique_cells(np.concatenate(found), return_counts=True)
        parts.append(rows)
        tallies.append(count)
    if len(parts) == 1:
        return int(tallies[0].max(initial=0))
    rows, count = np.concatenate(parts), np.concatenate(tallies)   # a window's rows from several chunks: summed
    order = np.lexsort(rows.T[::-1])
    rows, count = rows[order], count[order]
    starts = np.flatnonzero(np.r_[True, (rows[1:] != rows[:-1]).any(axis=1)])
    return int(np.add.reduceat(count, starts).max()) if len(rows) else 0


def spacing(points: np.ndarray, sample: int = SPACING_SAMPLE) -> float:
    """Median distance from a point to its nearest other position, on an evenly strided subset (input
    units); exact duplicates (scans often repeat points) are looked past, up to 7 of them."""
    from npsr.common.knn import knn
    sub = points[:: max(1, len(points) // sample)]
    d = knn(points, sub, k=min(8, len(points)))[0].reshape(len(sub), -1)[:, 1:]
    d = np.where(d > 0, d, np.inf).min(axis=1, initial=np.inf)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else 0.0


def check_window(window) -> int:
    """Refuse a `window` under ``MIN_WINDOW`` voxels (an NpsrError that says why); the count otherwise."""
    check_count("`window`", window, 8)
    if window < MIN_WINDOW:
        raise NpsrError(f"`window` {window} is too small: windows under {MIN_WINDOW} voxels give too little room round "
                        f"the points, and the mesh comes out hollow or in pieces; use `window` {MIN_WINDOW} or more (default {WINDOW})")
    return int(window)


def _round(x: float) -> str:
    return f"{float(f'{x:.2g}'):g}"


def plan_windows(points: np.ndarray, voxel_size: float, window: int, overlap: int,
                 budget: float | None = None) -> WindowPlan:
    """Check a windowed run of the (N, 3) ``points`` (input units) and say what it will cost; every
    refusal is an NpsrError that names the flag, the numbers and a setting that works."""
    check_points(points)   # NaN, inf or too few points: one line here, not a failure in the plan
    check_number("`voxel_size`", voxel_size, 0.0, low_open=True)
    check_resolution(window, 0, 0, 1, budget=budget, name="`window`", suggest_windows=False)
    check_window(window)
    check_count("`overlap`", overlap, 2, window // 2)
    if overlap % 2:
        raise NpsrError(f"`overlap` must be even and between 2 and window / 2 = {window // 2}, got {overlap}")
    half, stride = overlap // 2, window - overlap
    edge = float((points.max(axis=0) - points.min(axis=0)).max())
    if edge / voxel_size < MIN_VOXELS:
        raise NpsrError(f"`voxel_size` {voxel_size:g} is too large: the cloud ({edge:.3g} across) would span "
                        f"{edge / voxel_size:.3g} voxels (at least {MIN_VOXELS}); use `voxel_size` {edge / MIN_VOXELS:.3g} or smaller")
    if edge / voxel_size > MAX_VOXELS:
        raise NpsrError(f"`voxel_size` {voxel_size:g} is too small: the cloud ({edge:.3g} across) would span "
                        f"{edge / voxel_size:.3g} voxels (at most {MAX_VOXELS:g}); "
                        f"use `voxel_size` {_round(max(spacing(points), edge / 4096))} (about the points' spacing)")
    gap = spacing(points)
    g = (points - points.min(axis=0)) / voxel_size + 2
    windows = len(unique_cells(np.floor(g / stride)))
    densest = densest_window(g, stride, half, window)
    from npsr.common.progress import expected_seconds
    plan = WindowPlan(windows, window, densest, windows * (window ** 3 * 4 + 128),
                      windows * expected_seconds(min(len(points), densest), window), gap)
    suggest = f"use `voxel_size` {_round(gap)} (about the points' spacing, {gap:.3g})"
    if densest < WINDOW_POINTS:
        raise NpsrError(f"`voxel_size` {voxel_size:g} is too small: no window of {window}^3 voxels holds "
                        f"{WINDOW_POINTS} points (the densest holds {densest}; {plan.describe()}); {suggest}")
    if gap > 0 and voxel_size < FINEST * gap:
        raise NpsrError(f"`voxel_size` {voxel_size:g} is too small for points {gap:.3g} apart: the surface would "
                        f"come out in holes ({plan.describe()}); {suggest}")
    folder = tempfile.gettempdir()
    free = shutil.disk_usage(folder).free
    if plan.temp_bytes > free:
        raise NpsrError(f"`voxel_size` {voxel_size:g} gives {windows} windows of {window}^3, which need "
                        f"{plan.temp_bytes / 2**30:.1f} GiB in the temporary folder {folder} ({free / 2**30:.1f} GiB free); "
                        "use a larger `voxel_size`, or set TMPDIR to a folder with more space")
    return plan
