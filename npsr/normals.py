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
propagation on thin walls).

Units are those of the points; nothing is normalised here.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from .errors import NpsrError
from .knn import neighbour_chunks
from .knn import neighbours as knn_neighbours

DEFAULT_K = 16
ESTIMATE_CHUNK = 1 << 18  # points whose neighbourhoods are fitted at once
VIEWS = 96          # directions of the virtual views (a Fibonacci sphere)
HIDE_RADIUS = 1.5   # a point is hidden by a front point within this many spacings across the view ...
HIDE_OFFSET = 0.3   # ... that lies this many spacings in front of the point's tangent plane
MIN_COS = 0.1       # views more grazing than this (|n . d|) do not vote
SHEET_OFFSET = 0.5  # spacings off each other's tangent planes within which neighbours share a sheet
SPREAD = 0.5        # weight of the neighbours' evidence against a point's own votes
SPREAD_STEPS = 30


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
    """Whether a file's sensor position can orient its cloud: per-point positions always;
    one position only within 10 bounding-box diagonals of the cloud (a PCD's default
    VIEWPOINT is the origin, which for georeferenced tiles is thousands of km away)."""
    v = np.asarray(viewpoint, dtype=np.float64)
    if v.shape == points.shape:
        return True
    lo, hi = points.min(axis=0), points.max(axis=0)
    gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo - v, v - hi)))
    return bool(gap <= 10 * np.linalg.norm(hi - lo))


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

    Each view is an orthographic image with pixels one ``spacing`` wide that keeps the point
    nearest the viewer in each pixel. A point is hidden when one of those front points within
    ``HIDE_RADIUS`` spacings across the view lies more than ``HIDE_OFFSET`` spacings in front
    of the point's own tangent plane: the other side of a wall is hidden, while the point's own
    sheet, even at a slant, is not.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    votes = np.zeros(len(p))
    itself = np.arange(len(p))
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
        order = np.lexsort((depth, pixel))
        first = np.ones(len(order), dtype=bool)
        first[1:] = pixel[order][1:] != pixel[order][:-1]
        front = np.full((int(iu.max()) + 2) * width, -1, dtype=np.int64)
        front[pixel[order][first]] = order[first]
        c, nu, nv = n @ d, n @ a, n @ b
        toward = -np.sign(c)                                 # turns each normal towards the viewer
        hidden = np.zeros(len(p), dtype=bool)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                f = front[pixel + du * width + dv]
                f = np.where(f >= 0, f, itself)              # an empty pixel hides nothing
                gu, gv = u[f] - u, v[f] - v
                near = gu * gu + gv * gv <= reach
                ahead = toward * (gu * nu + gv * nv + (depth[f] - depth) * c) > HIDE_OFFSET * spacing
                hidden |= near & ahead
        seen = ~hidden & (np.abs(c) > MIN_COS)
        votes[seen] -= c[seen]
    return votes


def orient_by_views(points: np.ndarray, normals: np.ndarray, k: int = DEFAULT_K, views: int = VIEWS,
                    neighbours: np.ndarray | None = None) -> np.ndarray:
    """Signs of (N, 3) unit normals of a closed object, from virtual views (``view_votes``), with
    the evidence spread along smooth sheets: ``e = votes + SPREAD * A e`` iterated, where A averages
    the neighbours that lie within ``SHEET_OFFSET`` spacings of each other's tangent planes,
    signed by the agreement of their normals (the other side of a thin wall is not a neighbour).
    ``neighbours``: (N, k) kNN indices, each point first. Returns new (N, 3) normals."""
    from scipy.sparse import diags
    p = np.asarray(points, dtype=np.float64)
    n = np.array(normals, dtype=np.float64)
    if len(p) < 4:
        return n
    idx = knn_neighbours(p, k) if neighbours is None else neighbours
    spacing = float(np.median(np.linalg.norm(p[idx[:, 1]] - p, axis=1)))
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
    e = votes.copy()
    for _ in range(SPREAD_STEPS):
        e = votes + SPREAD * (a @ e)
    n[e < 0] *= -1
    return n
