"""Normals for unoriented clouds: kNN PCA estimation, then orientation.

``estimate_normals(points, k)`` fits a plane to each point's k nearest neighbours (scipy
KD-tree) and returns the eigenvector of the smallest eigenvalue of their covariance:
(N, 3) unit vectors with an arbitrary sign. ``orient_normals`` then fixes the signs:

- towards a viewpoint, one (3,) sensor position for the file or an (N, 3) position per
  point (LiDAR): a normal is flipped where it points away from its sensor;
- else by consistent propagation (Hoppe et al. 1992): a minimum spanning tree of the kNN
  graph with edge cost ``1 - |n_i . n_j|`` is walked breadth first from a seed, each
  child taking the sign that agrees with its parent. Each connected part is seeded at
  its highest point (largest z), whose normal is made to point up (+z).

``orient_by_views`` orients a closed object without a sensor: virtual orthographic views
from ``VIEWS`` directions around it each see the points nearest to them, and a point seen
from a direction must face it. The views vote, and the votes are then spread along each
smooth sheet of the cloud to the points no view saw (docs/design.md says why this beats
propagation on thin walls). Faces no view reaches at all (the inner walls of a closed cavity)
are signed by the winding number they imply (``unseen_wall_votes``).

Units are those of the points; nothing is normalised here.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from npsr.common.defaults import NORMAL_K
from npsr.errors import NpsrError
from npsr.common.knn import neighbour_chunks
from npsr.common.knn import neighbours as knn_neighbours

DEFAULT_K = NORMAL_K
ESTIMATE_CHUNK = 1 << 18  # points whose neighbourhoods are fitted at once
VIEWS = 96          # directions of the virtual views (a Fibonacci sphere)
HIDE_RADIUS = 1.5   # a point is hidden by a front point within this many spacings across the view ...
HIDE_OFFSET = 0.3   # ... that lies this many spacings in front of the point's tangent plane
MIN_COS = 0.1       # views more grazing than this (|n . d|) do not vote
SHEET_OFFSET = 0.5  # spacings off each other's tangent planes within which neighbours share a sheet
SPREAD = 0.5        # weight of the neighbours' evidence against a point's own votes
SPREAD_STEPS = 30
FACE_OFFSET = 0.2   # the face patches of the unseen-wall check: neighbours this many spacings ...
FACE_COS = 0.98     # ... off each other's tangent planes, with normals at most 11 degrees apart
UNSEEN = 0.25       # a patch is unseen when its view votes per point are under this share of the median
UNSEEN_MIN = 10     # ... and it has at least this many points
WIND_MARGIN = 0.05  # an unseen group keeps its spread sign unless one sign strays this much less
WIND_RESOLUTION = 64


def _centred(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(M, k, 3) neighbourhoods ``points[idx]`` ((M, k) indices), each minus its mean."""
    q = points[idx]
    return q - q.mean(axis=1, keepdims=True)


def _covariances(q: np.ndarray) -> np.ndarray:
    """(M, 3, 3) covariances of (M, k, 3) centred neighbourhoods."""
    return np.einsum("mki,mkj->mij", q, q) / q.shape[1]


def _plane_fits(p: np.ndarray, k: int, neighbours: np.ndarray | None):
    """The PCA plane of each point's k nearest neighbours: ((N, 3) unit normals, (N, 3) centroids,
    (N,) RMS distances of the neighbours from the plane). ``neighbours``: (N, >= k) indices, if found."""
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise NpsrError(f"normal estimation needs an (N, 3) cloud with N >= 3, got {p.shape}")
    if k < 3:
        raise NpsrError(f"normal estimation needs k >= 3 neighbours, got {k}")
    chunks = neighbour_chunks(p, k) if neighbours is None else (
        (slice(s, s + ESTIMATE_CHUNK), neighbours[s:s + ESTIMATE_CHUNK]) for s in range(0, len(p), ESTIMATE_CHUNK))
    n, centre, rms = np.empty_like(p), np.empty_like(p), np.empty(len(p))
    for rows, idx in chunks:  # a chunk of rows at a time: a large cloud's (M, k, 3) neighbourhoods stay small
        q = p[idx]
        centre[rows] = q.mean(axis=1)
        val, vec = np.linalg.eigh(_covariances(q - centre[rows][:, None]))    # ascending eigenvalues
        n[rows], rms[rows] = vec[:, :, 0], np.sqrt(np.maximum(val[:, 0], 0.0))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0), centre, rms


def estimate_normals(points: np.ndarray, k: int = DEFAULT_K, neighbours: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) points -> (N, 3) unit normals of the local PCA planes (unoriented)."""
    return _plane_fits(np.asarray(points, dtype=np.float64), k, neighbours)[0]


SHARP_GATE = 2.0  # a neighbour's plane replaces a point's own when it fits at least this many times better


def plane_fits(points: np.ndarray, k: int = DEFAULT_K, neighbours: np.ndarray | None = None):
    """((N, 3) unit PCA normals (unoriented), (N, 3) neighbourhood centroids, (N,) RMS plane residuals)
    of (N, 3) points: what ``estimate_normals`` and ``sharpen_normals`` share, found once."""
    return _plane_fits(np.asarray(points, dtype=np.float64), k, neighbours)


def sharpen_normals(points: np.ndarray, normals: np.ndarray, k: int = DEFAULT_K,
                    neighbours: np.ndarray | None = None, fits=None) -> np.ndarray:
    """Normals that keep sharp edges: each point takes the PCA plane of the neighbour (among its k
    nearest, itself included) whose plane fits it best, scored by that plane's own RMS residual plus
    the point's distance from it, where that score is under 1 / ``SHARP_GATE`` of the point's own
    residual. A point next to an edge, whose own neighbourhood straddles two faces, so takes the
    plane of a neighbour inside one face; on smooth or noisy sheets every residual is alike and the
    point keeps its own. The sign follows the (N, 3) oriented ``normals``. ``fits``: ``plane_fits`` of
    the same points and ``neighbours``, if already found. Returns (N, 3) unit normals.
    """
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(normals, dtype=np.float64)
    if len(p) < 3:
        return o.copy()
    idx = knn_neighbours(p, min(k, len(p))) if neighbours is None else neighbours[:, :k]
    n, centre, rms = _plane_fits(p, idx.shape[1], idx) if fits is None else fits
    off = np.abs(np.einsum("nki,nki->nk", p[:, None] - centre[idx], n[idx]))
    score = rms[idx] + off                                        # (N, k): each candidate plane's fit to the point
    best = np.argmin(score, axis=1)
    rows = np.arange(len(p))
    pick = np.where(SHARP_GATE * score[rows, best] < rms, idx[rows, best], rows)
    out = n[pick]
    return out * np.where(np.einsum("ni,ni->n", out, o) < 0, -1.0, 1.0)[:, None]


def orient_normals(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray | None = None,
                   k: int = DEFAULT_K, neighbours: np.ndarray | None = None, max_slope: float | None = None,
                   return_parts: bool = False):
    """Signs fixed towards ``viewpoint`` ((3,) or (N, 3)) if given, else by propagation. Returns a new array.

    ``max_slope``: drop the graph's edges whose chord leaves either point's tangent plane by more
    than this sine (edges across a thin wall or over a sharp edge), so that propagation stays on one
    smooth sheet; the parts it leaves are oriented independently. ``return_parts`` also returns
    the (N,) part label of each point (all 0 with a viewpoint).
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.array(normals, dtype=np.float64)
    if viewpoint is not None:
        v = np.asarray(viewpoint, dtype=np.float64)
        if v.shape not in ((3,), p.shape) or not np.isfinite(v).all():
            raise NpsrError(f"a viewpoint must be 3 finite numbers or one per point, got shape {v.shape}")
        away = np.einsum("ni,ni->n", n, v - p) < 0
        n[away] *= -1
        return (n, np.zeros(len(p), dtype=np.int64)) if return_parts else n
    idx = knn_neighbours(p, k) if neighbours is None else neighbours
    rows = np.repeat(np.arange(len(p)), idx.shape[1])
    cols = idx.ravel()
    keep = rows != cols
    if max_slope is not None:
        d = p[cols] - p[rows]
        length = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
        slope = np.maximum(np.abs(np.einsum("ni,ni->n", n[rows], d)), np.abs(np.einsum("ni,ni->n", n[cols], d))) / length
        keep &= slope <= max_slope
    rows, cols = rows[keep], cols[keep]
    cost = 1.0 - np.abs(np.einsum("ni,ni->n", n[rows], n[cols])) + 1e-6  # > 0: an explicit edge
    graph = coo_matrix((cost, (rows, cols)), shape=(len(p), len(p))).tocsr()
    graph = graph.maximum(graph.T)                                  # undirected
    tree = minimum_spanning_tree(graph)
    tree = tree + tree.T
    parts, label = connected_components(tree, directed=False)
    for c in range(parts):
        members = np.flatnonzero(label == c)
        seed = members[np.argmax(p[members, 2])]
        if n[seed, 2] < 0:
            n[seed] *= -1
        order, pred = breadth_first_order(tree, seed, directed=False, return_predecessors=True)
        for i in order[1:]:  # parents come before their children in breadth-first order
            if n[i] @ n[pred[i]] < 0:
                n[i] *= -1
    return (n, label) if return_parts else n


def plausible_viewpoint(points: np.ndarray, viewpoint: np.ndarray) -> bool:
    """Whether a file's sensor position can orient its cloud: per-point positions where
    ``viewpoint_problem`` finds none; one position only within 10 bounding-box diagonals of the
    cloud (a georeferenced tile's origin is thousands of km away)."""
    v = np.asarray(viewpoint, dtype=np.float64)
    if viewpoint_problem(points, v) is not None:
        return False
    if v.shape == points.shape:
        return True
    lo, hi = points.min(axis=0), points.max(axis=0)
    gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo - v, v - hi)))
    return bool(gap <= 10 * np.linalg.norm(hi - lo))


FAR_SENSOR = 1000.0   # a sensor farther than this many of the cloud's diagonals from it is not one,
ON_POINT = 0.01       # ... nor are per-point sensors of which over this share lie within a point spacing of
                      # their points (a scanner stands metres from what it measures, points mm to cm apart)


def viewpoint_problem(points: np.ndarray, viewpoint, name: str = "`viewpoint`") -> str | None:
    """Why ``viewpoint`` cannot be the sensor of the (N, 3) finite ``points``, as a phrase that
    names it ``name``; None when it can. It must be 3 finite numbers or an (N, 3) array, one position per
    point, within ``FAR_SENSOR`` diagonals of the cloud's bounding box (a sensor farther than that
    sees the cloud as one direction, and the arithmetic of 1e308 overflows), and a per-point position
    must not lie within a point spacing of its point, for more than ``ON_POINT`` of them (the side it
    saw is then undefined: sensor columns that repeat the points, quantised)."""
    try:
        v = np.asarray(viewpoint, dtype=np.float64)
    except (TypeError, ValueError):
        return f"{name} must be 3 numbers or one position per point, got {viewpoint!r}"
    p = np.asarray(points, dtype=np.float64)
    if v.shape not in ((3,), p.shape):
        return f"{name} must be 3 numbers or one position per point {p.shape}, got shape {v.shape}"
    rows = v.reshape(-1, 3)
    if not np.isfinite(rows).all():
        return f"{name} holds NaN or inf ({int((~np.isfinite(rows)).any(axis=1).sum())} positions)"
    lo, hi = p.min(axis=0), p.max(axis=0)
    size = float(np.linalg.norm(hi - lo))
    gap = np.maximum(0.0, np.maximum(lo - rows, rows - hi)).max(axis=1)  # along the farthest axis: no overflow
    if (far := gap > FAR_SENSOR * size).any():
        return (f"{name} lies {gap.max():.3g} beyond the cloud's box, over {FAR_SENSOR:g} times its size ({size:.3g}) "
                f"({int(far.sum())} of {len(rows)} positions): a sensor is near what it scans; give its position in the "
                "cloud's coordinates")
    if v.shape == p.shape:
        from npsr.common.knn import knn
        sub = p[:: max(1, len(p) // 2000)]
        gap = spacing_of(knn(p, sub, k=min(5, len(p)), workers=1)[0][:, 1:]) if len(p) > 1 else 0.0
        on = np.linalg.norm(rows - p, axis=1) <= max(gap, 1e-12 * size)
        if on.mean() > ON_POINT:
            return (f"{name}: {int(on.sum())} of {len(p)} sensor positions lie on their points (within the "
                    f"point spacing, {gap:.3g}), so they cannot say which side was seen (are the sensor columns "
                    "the points' own?)")
    return None


def estimate_noise(points: np.ndarray, k: int = DEFAULT_K, sample: int = 3000, seed: int = 0,
                   quantile: float = 25.0) -> float:
    """The cloud's thickness: a low quantile (``quantile`` percent) over points of the RMS residual
    of a quadric height field fitted to each point's k nearest neighbours in their PCA frame,
    measured on a random subset of ``sample`` points. Units of the points.

    The quadric takes out the surface's curvature, which a plane fit would count as noise
    wherever the neighbourhoods are wide (sparse clouds); the low quantile skips the
    neighbourhoods that straddle an edge or a corner, where no smooth height field fits.
    The subset fixes the neighbourhood's scale, so the estimate does not shrink as the cloud
    gets denser. Gaussian position noise of std s gives a little under s (the frames follow
    the noisy neighbours). Deterministic in ``seed``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise NpsrError(f"noise estimation needs an (N, 3) cloud with N >= 4, got {p.shape}")
    if len(p) > sample:
        p = p[np.random.default_rng(seed).choice(len(p), sample, replace=False)]
    q = _centred(p, knn_neighbours(p, k))                                # (M, k, 3)
    k = q.shape[1]
    evals, frames = np.linalg.eigh(_covariances(q))                   # columns: normal, then tangents
    if k <= 6:  # too few neighbours for a quadric: the plane's residual
        return float(np.percentile(np.sqrt(np.maximum(evals[:, 0], 0.0)), quantile))
    w, v, u = np.einsum("mki,mij->mkj", q, frames).transpose(2, 0, 1)  # (M, k) each: height, tangents
    a = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=-1)  # (M, k, 6)
    ata = np.einsum("mki,mkj->mij", a, a) + 1e-12 * np.eye(6)
    coef = np.linalg.solve(ata, np.einsum("mki,mk->mi", a, w)[..., None])[..., 0]
    res = w - np.einsum("mki,mi->mk", a, coef)
    rms = np.sqrt((res ** 2).sum(axis=1) / (k - 6))
    return float(np.percentile(rms, quantile))


def view_directions(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * i / count)
    azimuth = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def view_votes(points: np.ndarray, normals: np.ndarray, spacing: float, views: int = VIEWS) -> np.ndarray:
    """(N,) signed evidence that each unit normal points outwards: the sum over the views that
    see the point of ``-n . d`` (d the view direction, away from the viewer).

    Each view is an orthographic image with pixels one ``spacing`` wide (at most ``VIEW_PIXELS``
    across the cloud's longest side) that keeps the point
    nearest the viewer in each pixel. A point is hidden when one of those front points within
    ``HIDE_RADIUS`` spacings across the view lies more than ``HIDE_OFFSET`` spacings in front
    of the point's own tangent plane: the other side of a wall is hidden, while the point's own
    sheet, even at a slant, is not.
    """
    p = np.asarray(points, dtype=np.float64)
    spacing = max(spacing, float(np.ptp(p, axis=0).max()) / VIEW_PIXELS)  # a dense cluster beside far points
    order = _spatial_order(p, VIEW_CELL * spacing)   # near points next to each other: the image reads stay in cache
    p, n = p[order], np.asarray(normals, dtype=np.float64)[order]
    votes = np.zeros(len(p))
    reach = (HIDE_RADIUS * spacing) ** 2
    for d in view_directions(views):
        a = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        u, v, depth = p @ a, p @ b, p @ d
        iu = np.floor(u / spacing).astype(np.int64)
        iv = np.floor(v / spacing).astype(np.int64)
        iu -= iu.min() - 1                                   # a free pixel ring around the image
        iv -= iv.min() - 1
        width = int(iv.max()) + 2
        pixel = iu * width + iv
        size = (int(iu.max()) + 2) * width
        nearest = np.full(size, np.inf)
        np.minimum.at(nearest, pixel, depth)
        tie = np.flatnonzero(depth == nearest[pixel])
        front = np.full(size, len(p))
        np.minimum.at(front, pixel[tie], tie)                # the first (in cell order) among equal depths
        filled = front < len(p)
        fuv = np.full(size, np.nan, dtype=complex)             # across the view as u + iv: one read for both
        fd = np.full(size, np.nan)                            # NaN: an empty pixel hides nothing
        fuv[filled] = u[front[filled]] + 1j * v[front[filled]]
        fd[filled] = depth[front[filled]]
        uv = u + 1j * v
        c, nu, nv = n @ d, n @ a, n @ b
        toward = -np.sign(c)                                 # turns each normal towards the viewer
        hidden = np.zeros(len(p), dtype=bool)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                q = pixel + du * width + dv
                g = fuv[q] - uv
                gu, gv = g.real, g.imag
                near = gu * gu + gv * gv <= reach
                ahead = toward * (gu * nu + gv * nv + (fd[q] - depth) * c) > HIDE_OFFSET * spacing
                hidden |= near & ahead
        seen = ~hidden & (np.abs(c) > MIN_COS)
        votes[seen] -= c[seen]
    out = np.empty_like(votes)
    out[order] = votes
    return out


VIEW_CELL = 16  # spacings: the cells by which view_votes orders the points
VIEW_PIXELS = 4096  # the most pixels across a view: coarser pixels beyond


def _spatial_order(points: np.ndarray, cell: float) -> np.ndarray:
    """(N,) permutation of (N, 3) points that sorts them by the cubic cell of side ``cell`` holding
    them (x-major; stable, so the order within a cell is the input's)."""
    if not cell > 0:
        return np.arange(len(points))
    c = np.floor((points - points.min(axis=0)) / cell).astype(np.int64)
    m = c.max(axis=0) + 1
    return np.argsort((c[:, 0] * m[1] + c[:, 1]) * m[2] + c[:, 2], kind="stable")


NEAR_TWIN = 1e-3  # of the median distance to the k-th neighbour: nearer neighbours are the same point


def point_spacing(points: np.ndarray, neighbours: np.ndarray) -> float:
    """The cloud's point spacing: the median distance from each of the (N, 3) points to its
    nearest neighbour (``neighbours``: (N, k) kNN indices, each point first, nearest first).

    Where points come in near twins (a cloud saved twice over, or jittered copies), the nearest
    neighbour is the twin, so a neighbour nearer than ``NEAR_TWIN`` x the median distance to the
    k-th one is passed over. Units of the points.
    """
    return spacing_of(np.linalg.norm(points[neighbours[:, 1:]] - points[:, None], axis=2))


def spacing_of(d: np.ndarray) -> float:
    """``point_spacing`` from (M, k - 1) ascending distances of M points to their nearest other
    points (any M of the cloud's points)."""
    spacing = float(np.median(d[:, 0]))
    near = NEAR_TWIN * float(np.median(d[:, -1]))
    if spacing > near:
        return spacing
    first = np.argmax(d > near, axis=1)                                     # 0 where none is farther
    return float(np.median(np.where((d > near).any(axis=1), d[np.arange(len(d)), first], d[:, -1])))


def orient_by_views(points: np.ndarray, normals: np.ndarray, k: int = DEFAULT_K, views: int = VIEWS,
                    neighbours: np.ndarray | None = None) -> np.ndarray:
    """Signs of (N, 3) unit normals of a closed object, from virtual views (``view_votes``), with
    the evidence spread along smooth sheets: ``e = votes + SPREAD * A e`` iterated, where A averages
    the neighbours that lie within ``SHEET_OFFSET`` spacings of each other's tangent planes,
    signed by the agreement of their normals (the other side of a thin wall is not a neighbour).
    Faces that no view saw are then signed by the winding number they imply
    (``unseen_wall_votes``) and spread again. ``neighbours``: (N, k) kNN indices, each point
    first. Returns new (N, 3) normals."""
    from scipy.sparse import diags
    p = np.asarray(points, dtype=np.float64)
    n = np.array(normals, dtype=np.float64)
    if len(p) < 4:
        return n
    idx = knn_neighbours(p, k) if neighbours is None else neighbours
    if (p[idx[:, 1]] == p).all(axis=1).any():  # a point repeated is one point: orient each position once
        unique, first, back = np.unique(p, axis=0, return_index=True, return_inverse=True)
        return orient_by_views(unique, n[first], k, views)[back.ravel()]
    spacing = point_spacing(p, idx)
    if spacing <= 0:
        return n
    votes = view_votes(p, n, spacing, views)
    rows = np.repeat(np.arange(len(p)), idx.shape[1] - 1)
    cols = idx[:, 1:].ravel()
    d = p[cols] - p[rows]
    off = np.maximum(np.abs(np.einsum("ni,ni->n", d, n[rows])), np.abs(np.einsum("ni,ni->n", d, n[cols])))
    weight = np.einsum("ni,ni->n", n[rows], n[cols]) * (off <= SHEET_OFFSET * spacing)
    a = coo_matrix((weight, (rows, cols)), shape=(len(p), len(p))).tocsr()
    a = (a + a.T) * 0.5
    a = diags(1.0 / np.maximum(np.asarray(abs(a).sum(axis=1)).ravel(), 1e-12)) @ a
    e = _spread(a, votes)
    decided = unseen_wall_votes(p, n * np.sign(e + (e == 0))[:, None], n, idx, spacing, votes)
    if decided is not None:
        e = _spread(a, decided)
    n[e < 0] *= -1
    return n


def _spread(a, votes: np.ndarray) -> np.ndarray:
    """(N,) evidence ``e = votes + SPREAD * a e``, iterated ``SPREAD_STEPS`` times (a: (N, N) sparse)."""
    e = votes.copy()
    for _ in range(SPREAD_STEPS):
        e = votes + SPREAD * (a @ e)
    return e


def _tree_signs(graph) -> tuple[np.ndarray, np.ndarray]:
    """Consistent signs over a symmetric (M, M) sparse graph of +-1 entries (+1: the same sign).

    Returns ((M,) component labels, (M,) signs +-1): each node's sign is the product of the
    entries along a breadth-first tree from its component's first node, by pointer doubling.
    """
    m = graph.shape[0]
    count, label = connected_components(graph, directed=False)
    first = np.unique(label, return_index=True)[1]
    g = graph.tocoo()
    rows = np.concatenate([g.row, np.full(count, m), first])
    cols = np.concatenate([g.col, first, np.full(count, m)])
    vals = np.concatenate([g.data, np.ones(2 * count)])
    tree = coo_matrix((vals, (rows, cols)), shape=(m + 1, m + 1)).tocsr()
    _, pred = breadth_first_order(tree, m, directed=False, return_predecessors=True)
    pred[m] = m
    sign = np.ones(m + 1)
    sign[:m] = np.sign(np.asarray(tree[np.arange(m), pred[:m]]).ravel())
    up = pred.copy()
    while (up != m).any():
        sign *= np.where(up != m, sign[up], 1.0)
        up = up[up]
    return label, sign[:m]


def unseen_wall_votes(points: np.ndarray, oriented: np.ndarray, normals: np.ndarray, neighbours: np.ndarray,
                      spacing: float, votes: np.ndarray) -> np.ndarray | None:
    """Votes for the faces that no view saw, signed by the winding number they imply.

    Inside a closed cavity (a hollow box of thin plates) no view reaches the inner walls, and
    views that glimpse them through the gaps of a sparse front sheet vote both ways. Such faces
    are found as patches (neighbours within ``FACE_OFFSET`` spacings of each other's planes,
    normals within ``FACE_COS``) whose view votes are a small share of the cloud's. Patches that
    meet at an edge are linked, since both normals must point to the same side of the edge,
    so a cavity's walls are signed together. Each linked group takes the sign whose winding
    field (area-weighted normals through DPSR, negated: 0 outside, -1 inside a closed outward
    surface) strays less from [0, 1]: walls that face into the cavity leave it at 0, walls that
    face out of it take it to -2, which strays further than the walls' -1. A group whose two
    signs differ by less than ``WIND_MARGIN`` keeps its spread sign.

    Args:
        points: (N, 3); oriented: (N, 3) normals signed by the spread views; normals: (N, 3) PCA
        normals; neighbours: (N, k) kNN indices, each point first; votes: (N,) ``view_votes``.
    Returns:
        (N,) votes, the decided groups' points replaced by +-median |vote| along ``normals``,
        or None when nothing was decided.
    """
    n = len(points)
    k = neighbours.shape[1]
    rows, cols = np.repeat(np.arange(n), k - 1), neighbours[:, 1:].ravel()
    d = points[cols] - points[rows]
    dot = np.einsum("ni,ni->n", normals[rows], normals[cols])
    off = np.maximum(np.abs(np.einsum("ni,ni->n", d, normals[rows])), np.abs(np.einsum("ni,ni->n", d, normals[cols])))
    face = (off <= FACE_OFFSET * spacing) & (np.abs(dot) >= FACE_COS)
    g = coo_matrix((np.sign(dot[face]), (rows[face], cols[face])), shape=(n, n)).tocsr()
    label, t = _tree_signs(((g + g.T) / 2).sign())       # t: one consistent sign per patch
    size = np.bincount(label)
    ref = float(np.median(np.abs(votes)))
    unseen = np.flatnonzero((size >= UNSEEN_MIN) & (np.bincount(label, np.abs(votes)) < UNSEEN * ref * size))
    if len(unseen) == 0 or ref <= 0:
        return None
    slot = np.full(len(size), -1)
    slot[unseen] = np.arange(len(unseen))
    # patches meeting at an edge: each normal points to the same side of the other's point
    m = (slot[label[rows]] >= 0) & (slot[label[cols]] >= 0) & (label[rows] != label[cols])
    ni, nj = t[rows[m], None] * normals[rows[m]], t[cols[m], None] * normals[cols[m]]
    length = np.linalg.norm(d[m], axis=1)
    a, b = np.einsum("ni,ni->n", d[m], ni), -np.einsum("ni,ni->n", d[m], nj)
    edge = (np.abs(a) > 0.2 * length) & (np.abs(b) > 0.2 * length)
    pa, pb = slot[label[rows[m][edge]]], slot[label[cols[m][edge]]]
    u = len(unseen)
    agree = coo_matrix((np.sign(a * b)[edge], (pa, pb)), shape=(u, u)).tocsr()
    pairs = coo_matrix((np.ones(edge.sum()), (pa, pb)), shape=(u, u)).tocsr()
    agree, pairs = (agree + agree.T).tocoo(), pairs + pairs.T
    both = np.asarray(pairs[agree.row, agree.col]).ravel()
    strong = (np.abs(agree.data) >= 3) & (np.abs(agree.data) >= 0.5 * both)
    link = coo_matrix((np.sign(agree.data[strong]), (agree.row[strong], agree.col[strong])), shape=(u, u)).tocsr()
    group, rel = _tree_signs(link)
    along = np.zeros(n)                                   # each unseen point's sign within its group
    inside = slot[label] >= 0
    along[inside] = t[inside] * rel[slot[label[inside]]]
    group_of = np.where(inside, group[np.maximum(slot[label], 0)], -1)   # (N,) -1 off the unseen patches
    field = _winding_fields(points, normals, neighbours, spacing)
    rest = field(np.flatnonzero(~inside), oriented[~inside])
    out = votes.copy()
    decided = False
    for gi in range(group.max() + 1):
        members = group_of == gi
        own = field(np.flatnonzero(members), along[members, None] * normals[members])
        stray = [_stray(rest + s * own) for s in (1.0, -1.0)]
        if abs(stray[0] - stray[1]) < WIND_MARGIN * max(stray):
            continue
        out[members] = (1.0 if stray[0] < stray[1] else -1.0) * along[members] * ref
        decided = True
    return out if decided else None


def _winding_fields(points: np.ndarray, normals: np.ndarray, neighbours: np.ndarray, spacing: float):
    """A function of (M,) point indices and their (M, 3) signed normals -> the (r, r, r) winding
    field those points imply at ``WIND_RESOLUTION``.

    Each normal is weighted by its point's share of the surface (the area of the disc to its k-th
    neighbour over the neighbours on its own sheet), so a closed outward surface reads -1 inside
    (the negated indicator: experiments/2026-12-22.md says why the sign is kept). The field is
    linear in the normals, up to a constant (``_stray`` takes the border as 0).
    """
    import torch
    from npsr.field.grid import UnitBox
    from npsr.field.poisson import solve_spectrum
    from npsr.field.rasterize import divergence_spectrum
    box = UnitBox.fit(points)
    rel = points[neighbours[:, 1:]] - points[:, None]
    sheet = (np.abs(np.einsum("nkj,nj->nk", rel, normals)) <= SHEET_OFFSET * spacing).sum(axis=1)
    area = np.pi * (rel ** 2).sum(axis=2).max(axis=1) / (1 + sheet) * box.scale ** 2
    p = torch.as_tensor(box.forward(points), dtype=torch.float32)
    r = WIND_RESOLUTION

    def field(which: np.ndarray, signed: np.ndarray):
        v = torch.as_tensor(signed * area[which, None], dtype=torch.float32)
        with torch.inference_mode():
            return -solve_spectrum(divergence_spectrum(p[which], v, r, 1.0 / r), r)[0]
    return field


def _stray(w) -> float:
    """How far an (r, r, r) winding field strays from [0, 1] once its border level is taken as 0:
    the mean of its excess either side."""
    import torch
    from npsr.field.grid import border_layer
    w = w - border_layer(w).median()
    return float((torch.relu(w - 1) + torch.relu(-w)).mean())
