"""Checks on the sign of given normals: clouds and bodies whose normals point inwards.

A closed surface with outward normals has a positive flux of the position field,
``integral of (x - c) . n dA = 3 V > 0`` for any centre ``c``; inward normals make it
negative. Over samples of one connected part of a cloud, the normalised sum

    s = sum_i (p_i - c) . n_i / sum_i |p_i - c|      (c: the part's centroid)

is near +1 for an outward sphere, near -1 for an inward one and near 0 for a flat patch.
A part with ``s < -FLIP_SCORE`` is taken as inverted and its normals are negated. Then, for the
parts too thin or too open to decide that way, the whole cloud is negated if its Poisson indicator
reads inside at the border of the padded box (``border_reads_inside``). Tiny parts
(the kNN graph of random samples has a few islands of a handful of points) are too flat to
judge and are kept as they are.
Parts are the connected components of the cloud's k-nearest-neighbour graph, so a
two-body model with one body wound inside-out gets only that body repaired.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from npsr.common.bounds import far_points
from npsr.common.defaults import NORMAL_ESTIMATORS, ORIENT_METHODS
from npsr.common.knn import knn
from npsr.common.knn import neighbours as knn_neighbours

FLIP_SCORE = 0.2   # |s| below this is undecided (open patches): the normals are kept
PART_K = 8         # neighbours that join points into one part
MIN_PART = 0.01    # parts with fewer than this share of the points (and fewer than 200) are kept


def parts(points: np.ndarray, k: int = PART_K, neighbours: np.ndarray | None = None) -> np.ndarray:
    """(N,) int labels of the connected components of the symmetric kNN graph of (N, 3) points
    (``neighbours``: (N, >= k + 1) indices of the same points' nearest neighbours, if already found)."""
    n = len(points)
    if n <= 1:
        return np.zeros(n, dtype=np.int64)
    idx = knn_neighbours(points, min(k, n - 1) + 1) if neighbours is None else neighbours[:, :k + 1]
    rows = np.repeat(np.arange(n), idx.shape[1])
    g = coo_matrix((np.ones(rows.size), (rows, idx.ravel())), shape=(n, n))
    return connected_components(g, directed=False)[1]


def outward_scores(points: np.ndarray, normals: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(P,) score ``s`` of each part label 0..P-1 (see the module docstring); 0 for an empty part."""
    count = labels.max() + 1 if len(labels) else 0
    w = np.bincount(labels, minlength=count).astype(np.float64)
    centre = np.stack([np.bincount(labels, points[:, i], count) for i in range(3)], axis=1) / np.maximum(w, 1)[:, None]
    r = points - centre[labels]
    flux = np.bincount(labels, np.einsum("ni,ni->n", r, normals), count)
    size = np.bincount(labels, np.linalg.norm(r, axis=1), count)
    return np.where(size > 0, flux / np.maximum(size, 1e-300), 0.0)


def fix_inverted(points: np.ndarray, normals: np.ndarray, k: int = PART_K,
                 neighbours: np.ndarray | None = None) -> tuple[np.ndarray, int, int]:
    """Negate the normals of every part that points inwards.

    Args:
        points, normals: (N, 3) arrays, the normals of unit length.
        neighbours: (N, >= k + 1) nearest-neighbour indices of the points, if already found.
    Returns:
        ((N, 3) normals, a new array; the number of parts flipped; the number of parts).
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.array(normals, dtype=np.float64)
    labels = parts(p, k, neighbours)
    s = outward_scores(p, n, labels)
    big = np.bincount(labels, minlength=len(s)) >= min(200, MIN_PART * len(p))
    bad = (s < -FLIP_SCORE) & big
    if bad.any():
        n[bad[labels]] *= -1
    if border_reads_inside(p, n):  # thin or open-looking parts the flux could not decide
        n *= -1
        bad = ~bad & big
    return n, int(bad.sum()), int(big.sum())


BORDER_RESOLUTION = 32
BORDER_SHARE = 0.9  # an open sheet (terrain) splits the border in two halves: undecided, kept


def border_reads_inside(points: np.ndarray, normals: np.ndarray, extent: float = 0.8) -> bool:
    """Whether the Poisson indicator of the whole cloud reads inside at the border of the padded box.

    DPSR's indicator, shifted to 0 at the points, is about -1/2 far outside a surface whose normals
    point out and +1/2 where they point in, however thin the solid. It reads inside where more than
    ``BORDER_SHARE`` of the grid's outer layer (at ``BORDER_RESOLUTION``) does; an open sheet such
    as terrain leaves about half the border on each side and is undecided. (N, 3) points and
    normals, any units.
    """
    import torch
    from npsr.field.grid import UnitBox, border_layer
    from npsr.field.poisson import dpsr
    r = BORDER_RESOLUTION
    p = torch.as_tensor(UnitBox.fit(points, extent).forward(points), dtype=torch.float32)
    with torch.inference_mode():
        chi = dpsr(p, torch.as_tensor(normals, dtype=torch.float32), r, 1.0 / r)[0]
    border = border_layer(chi)
    return bool((border > 0).double().mean() > BORDER_SHARE)


def inside_hull(points: np.ndarray, viewpoint: np.ndarray) -> bool:
    """Whether one (3,) viewpoint lies inside the convex hull of the (N, 3) points."""
    from scipy.spatial import ConvexHull, QhullError
    v = np.asarray(viewpoint, dtype=np.float64)
    if v.shape != (3,) or len(points) < 4:
        return False
    try:
        hull = ConvexHull(points)
    except QhullError:  # flat or degenerate clouds have no interior
        return False
    return bool((hull.equations[:, :3] @ v + hull.equations[:, 3] <= 0).all())


def fix_inverted_bodies(mesh):
    """Wind every body of a ``trimesh.Trimesh`` consistently and outwards.

    A body whose faces are wound inconsistently (some turned over, as in a soup exported by a
    careless tool) is made consistent first (``trimesh.repair.fix_winding``); then every closed
    body whose signed volume is negative is inverted. Open bodies have no signed volume: they
    are only made consistent.

    Returns (the mesh, a new one where a body changed; the number of bodies inverted; the
    number of bodies; the number of bodies whose winding was made consistent).
    """
    import trimesh
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    merged.merge_vertices()  # STL and other soups repeat each vertex per face
    bodies = merged.split(only_watertight=False) if len(merged.faces) else []
    mixed = [not b.is_winding_consistent for b in bodies]
    for b, m in zip(bodies, mixed):
        if m:
            trimesh.repair.fix_winding(b)
    bad = [b.is_watertight and b.volume < 0 for b in bodies]
    if not any(bad) and not any(mixed):
        return mesh, 0, len(bodies), 0
    for b, inverted in zip(bodies, bad):
        if inverted:
            b.invert()
    out = trimesh.util.concatenate(bodies)
    return trimesh.Trimesh(out.vertices, out.faces, process=False), sum(bad), len(bodies), sum(mixed)  # no stale normals



def oriented_normals(points: np.ndarray, k: int = 16, viewpoint: np.ndarray | None = None,
                     scene: bool = False, orient: str = "views", estimator: str = "learned",
                     neighbours: np.ndarray | None = None, return_sensors: bool = False):
    """Normals for a cloud without them. Their directions come first: with ``estimator``
    "learned" (the default) an object's are the learned estimator's (``normal_model``, the shipped
    weights), with "pca" (and always for a scene) the kNN PCA planes'. Their signs come next:
    towards ``viewpoint`` ((3,) or one (N, 3) sensor position per point) if given, else by
    ``orient``: ``"views"``, virtual views around a closed object (``normals.orient_by_views``), or
    ``"propagation"`` of the PCA planes along the kNN graph (``normals.orient_normals``), whose
    parts are then signed by the indicator they imply. A scene (``scene``) is an open surface that views
    from all round cannot orient, so it is always propagated; without a viewpoint, where its points
    enclose free space (a room scanned from inside, a street between its facades), each propagated part
    is signed towards viewpoints inferred in that space (``interior.interior_sensors``,
    ``interior.orient_inside``), else by the indicator. Without a viewpoint an object's normals are then
    sharpened: a point beside an edge takes the PCA plane of a neighbour inside one face where that
    fits it clearly better (``normals.sharpen_normals``), and keeps its direction elsewhere.

    For an object, a single viewpoint inside the cloud's convex hull cannot orient it: a warning
    says so and ``orient`` is used. A room scanned from inside is a scene, where an inside
    viewpoint is the usual case. A few stray points far from the rest (``bounds.far_points``) are
    left out of the estimation and get normals pointing away from the rest's centroid.

    The points are checked as a cloud to reconstruct (``checks.check_cloud``), ``k`` is an integer
    from 3 to 1000, and a ``viewpoint`` must be a plausible sensor (``estimate.viewpoint_problem``:
    finite, near the cloud, not on the points); each refusal is an NpsrError naming its argument.
    Returns (N, 3) unit normals; with ``return_sensors``, ((N, 3) normals, the (N, 3) sensor positions
    inferred for a scene without a viewpoint, or None where there are none).
    """
    n, sensors = _oriented(points, k, viewpoint, scene, orient, estimator, neighbours)
    return (n, sensors) if return_sensors else n


def _oriented(points, k, viewpoint, scene, orient, estimator, neighbours) -> tuple[np.ndarray, np.ndarray | None]:
    """``oriented_normals``: ((N, 3) normals, (N, 3) inferred sensors or None)."""
    import warnings
    from npsr.common.checks import check_cloud, check_count
    from npsr.errors import NpsrError
    from npsr.normals.estimate import orient_by_views, orient_normals, plane_fits, point_spacing, sharpen_normals, viewpoint_problem
    from npsr.normals.interior import interior_sensors, orient_inside
    if orient not in ORIENT_METHODS:
        raise NpsrError(f"`orient` must be one of {', '.join(ORIENT_METHODS)}, got {orient!r}")
    if estimator not in NORMAL_ESTIMATORS:
        raise NpsrError(f"`estimator` must be one of {', '.join(NORMAL_ESTIMATORS)}, got {estimator!r}")
    if not isinstance(scene, bool):
        raise NpsrError(f"`scene` must be True or False, got {scene!r}")
    k = check_count("`k`", k, 3, 1000)
    if getattr(getattr(points, "device", None), "type", None) == "meta":
        raise NpsrError("`points` is a meta tensor, which holds no values: make it on the cpu or cuda")
    try:
        rows = len(points)
    except TypeError:
        rows = 0
    p = check_cloud(points, np.ones((rows, 3)))[0]  # the checks of a cloud to reconstruct: shape, count, finite, spread
    if viewpoint is not None and (why := viewpoint_problem(p, viewpoint)) is not None:
        raise NpsrError(why)
    far = far_points(p)
    if far.any():  # strays far from the rest (``bounds.far_points``), which reconstruct drops: the rest without them
        out = p - p[~far].mean(axis=0)
        out /= np.linalg.norm(out, axis=1, keepdims=True)  # a stray's normal: away from the rest
        view = viewpoint if viewpoint is None or np.shape(viewpoint) == (3,) else np.asarray(viewpoint)[~far]
        out[~far], sensors = _oriented(p[~far], k, view, scene, orient, estimator, None)   # ``neighbours`` are of all the points
        if sensors is not None:  # a stray takes the inferred sensor of the nearest of the rest
            full = np.empty_like(p)
            full[~far] = sensors
            full[far] = sensors[knn(p[~far], p[far], k=1)[1]]
            sensors = full
        return out, sensors
    if viewpoint is not None and not scene and np.shape(viewpoint) == (3,) and inside_hull(p, viewpoint):
        warnings.warn("the viewpoint lies inside the cloud's convex hull, so it cannot orient an object's "
                      f"normals: orienting them by {orient} instead (a scene scanned from inside needs "
                      "`voxel_size`)", stacklevel=2)
        viewpoint = None
    learned = estimator == "learned" and not scene
    need = max(k, _patch_size()) if learned else k
    # each point first, nearest first; ``neighbours``: the (N, need) ``knn.neighbours`` of these points, if found already
    wide = neighbours if neighbours is not None and np.shape(neighbours) == (len(p), need) else knn_neighbours(p, need)
    idx = wide[:, :k]
    fits = plane_fits(p, k, neighbours=idx)                      # PCA normals, and what sharpening reads
    d = _directions(p, fits[0], wide) if learned else fits[0]    # unsigned
    if viewpoint is not None:
        return orient_normals(p, d, viewpoint, k), None
    if orient == "views" and not scene:
        n = orient_by_views(p, d, k, neighbours=idx)
    else:  # propagation keeps to one sheet by the PCA planes, which bend sharply at edges
        n, labels = orient_normals(p, fits[0], None, k, neighbours=idx, max_slope=SHEET_SLOPE, return_parts=True)
        if scene:
            inferred = interior_sensors(p, fits[0], point_spacing(p, idx))
            inside = None if inferred is None else orient_inside(p, n, inferred, labels)
            return (orient_parts(p, n, labels), None) if inside is None else inside
        n = orient_parts(p, n, labels)
        n = d * np.where(np.einsum("ni,ni->n", d, n) < 0, -1.0, 1.0)[:, None]
    s = sharpen_normals(p, n, k, neighbours=idx, fits=fits)
    took = np.abs(np.einsum("ni,ni->n", fits[0], s)) < 1 - 1e-9  # a neighbour's plane fitted clearly better
    n[took] = s[took]
    return n, None


def _patch_size() -> int:
    from npsr.normals.learned import load_normal_model
    return load_normal_model().cfg.k


def _directions(points: np.ndarray, pca: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(N, 3) unsigned normals of the learned estimator (the shipped ``normal_model``), or the
    (N, 3) ``pca`` normals for a cloud smaller than its patch. ``neighbours``: (N, >= patch) kNN indices."""
    from npsr.normals.learned import learned_normals, load_normal_model
    model = load_normal_model()
    return pca if len(points) < model.cfg.k else learned_normals(model, points, neighbours)


SHEET_SLOPE = 0.5   # propagation keeps to edges within 30 degrees of both tangent planes
VOTE_RESOLUTION = 128


def orient_parts(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, passes: int = 8,
                 extent: float = 0.8) -> np.ndarray:
    """Choose the sign of each part (``labels``, from propagation) by the indicator they all imply.

    Each pass solves DPSR at ``VOTE_RESOLUTION`` for the current normals; every point votes
    whether its normal points down the indicator, out of the solid, reading chi one voxel either
    side; a part whose votes say inward by a margin is flipped. Parts move together, so one wrong
    point cannot flip its sheet, and a sheet that propagation could not reach from the rest is
    oriented by the solid the others describe. Returns new (N, 3) normals.
    """
    import torch
    from npsr.field.grid import UnitBox
    from npsr.field.poisson import dpsr
    from npsr.field.rasterize import sample_grid
    count = labels.max() + 1
    if count <= 1:
        return np.array(normals, dtype=np.float64)
    p = torch.as_tensor(UnitBox.fit(points, extent).forward(points), dtype=torch.float32)
    n = torch.as_tensor(np.asarray(normals), dtype=torch.float32).clone()
    lab = torch.as_tensor(labels)
    size = torch.bincount(lab, minlength=count).float()
    res = VOTE_RESOLUTION
    with torch.inference_mode():
        for _ in range(passes):
            chi = dpsr(p, n, res, 1.0 / res)
            h = n / res
            out = sample_grid(chi, (p - h)[None])[0] - sample_grid(chi, (p + h)[None])[0]  # > 0: outward
            vote = torch.zeros(count).index_add_(0, lab, torch.sign(out))
            flip = vote < -0.2 * size
            if not flip.any():
                break
            n[flip[lab]] *= -1
    return n.double().numpy()
