"""Robust bounds: the few stray points that would stretch one grid over empty space.

One grid spans the cloud's bounding box, so a single stray point 1e6 away from a sphere of 2 000
points makes the box 1e6 wide and the sphere a blob of one voxel. ``far_points`` finds such
strays: points beyond ``FAR`` core extents of the core box (the per-axis ``QUANTILE`` and
1 - ``QUANTILE`` quantiles of the points; the core extent is its longest edge) whose ``K``-th nearest
neighbour is ``ISOLATED`` times farther than a typical point's, where the box without them is at
most ``SHRINK`` times as wide. A far part sampled as densely as the rest (a second body, a washer
beside a part) is not isolated and stays; so do far points that are more than ``FEW`` of the cloud,
which are a part of it, and the sparse far returns of a scan that leave the box as wide as it is
without them. Shapes: (N, 3) points, any units.
"""
from __future__ import annotations

import numpy as np

QUANTILE = 0.01   # the core box: these quantiles of each coordinate
FAR = 1.0         # a stray lies more than this many core extents outside the core box ...
K = 8             # ... and its K-th nearest neighbour is ...
ISOLATED = 10.0   # ... this many times farther than the median point's K-th neighbour
FEW = 0.01        # strays are at most this share of the points; more are kept
SHRINK = 0.5      # ... and they are dropped only where the box without them is at most this share as wide
SAMPLE = 2000     # points (an even stride) whose K-th neighbour gives the typical distance


def far_points(points: np.ndarray) -> np.ndarray:
    """(N,) bool mask of the stray points of the (N, 3) finite ``points`` (see the module docstring);
    all False for a cloud without strays, which costs two quantiles per axis and no neighbour search."""
    from npsr.common.knn import knn, tree
    p = np.asarray(points, dtype=np.float64)
    none = np.zeros(len(p), dtype=bool)
    if len(p) <= 2 * K:
        return none
    lo, hi = np.quantile(p, [QUANTILE, 1.0 - QUANTILE], axis=0)
    extent = float((hi - lo).max())
    if not extent > 0:
        return none
    gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi)), axis=1)
    candidate = np.flatnonzero(gap > FAR * extent)
    if not len(candidate) or len(candidate) > FEW * len(p):
        return none
    t = tree(p)
    typical = float(np.median(knn(t, p[:: max(1, len(p) // SAMPLE)], k=K + 1, workers=1)[0][:, -1]))
    reach = knn(t, p[candidate], k=K + 1, workers=1)[0][:, -1]
    stray = candidate[reach > ISOLATED * max(typical, 1e-300)]
    if not len(stray):
        return none
    none[stray] = True
    rest = p[~none]
    if float((rest.max(axis=0) - rest.min(axis=0)).max()) > SHRINK * float((p.max(axis=0) - p.min(axis=0)).max()):
        none[:] = False  # the box hardly shrinks without them: they cost the grid little, and stay
    return none


def stray_note(count: int, total: int) -> str:
    """The one-line warning for ``count`` strays dropped of ``total`` points."""
    return (f"{count} of {total} points lie far from the rest of the cloud (more than {FAR:g} times its extent "
            "beyond it, with no neighbours near them) and were dropped: a grid over them would leave the cloud "
            "a few voxels wide")


def drop_strays(points: np.ndarray, normals: np.ndarray | None = None, stacklevel: int = 3):
    """(points, normals) without their ``far_points``, with one warning that counts them (the arrays
    unchanged when there are none); ``normals`` may be None."""
    far = far_points(points)
    if not far.any():
        return points, normals
    import warnings
    warnings.warn(stray_note(int(far.sum()), len(points)), stacklevel=stacklevel)
    return points[~far], None if normals is None else normals[~far]
