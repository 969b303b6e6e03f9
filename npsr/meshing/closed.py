"""Closed objects: the clouds the scene model is not made for.

The scene model learned windows of scans: open surfaces seen from one side, walls a wall's
thickness deep with air behind them. A closed object sampled all round (a CAD part, a full scan of
a thing) is none of that, and the scene model bulges it, hollows it or breaks it into bodies (a
sphere of 2 000 points 50 voxels across bulges to 1.46 times its radius and grows an inner body;
a closed box part gives 96 bodies). ``closed_object`` tells such a cloud by the classical indicator
of its oriented points on a coarse grid: the border of the padded box reads outside, so the
normals point out of a solid, and the surface the indicator implies is supported by points
nearly everywhere, so nothing was capped where the points end. A scan of a scene fails one test or
the other: the ground of a street or a terrain tile leaves the border split or inside, a room
scanned from inside reads inside at the border (its normals point into the room), and a single
view of an object leaves a cap that no point supports (docs/design.md, "Inputs a model was not
made for").
"""
from __future__ import annotations

import numpy as np
import torch

from npsr.common.bounds import far_points
from npsr.field.grid import UnitBox, border_layer
from npsr.field.poisson import dpsr
from npsr.meshing.extract import extract_mesh
from npsr.meshing.trim import OPEN_SHARE, unsupported_share

CHECK_RESOLUTION = 64   # the coarse grid of the test
CHECK_POINTS = 20_000   # at most about this many points (an even stride) take part
BORDER_INSIDE = 0.01    # a closed object's border reads inside on at most this share of its voxels
CAPPED_SHARE = OPEN_SHARE  # at most this share of the coarse mesh far from every point: one grid's open-cloud rule


def closed_object(points: np.ndarray, normals: np.ndarray) -> str | None:
    """Why the oriented cloud of (N, 3) ``points`` and (N, 3) unit ``normals`` (any units) is a closed
    object, as a phrase for a message; None when it is not one (an open scan, a room seen from inside).
    Costs a DPSR solve at ``CHECK_RESOLUTION``^3 on at most about ``CHECK_POINTS`` points, and a
    coarse mesh when the border reads outside; asked again of the same points and normals (to the
    bit), the answer of the last call is returned without them."""
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    keep = ~far_points(p)  # a stray far away would make the rest one voxel of the coarse grid
    p, n = p[keep], n[keep]
    stride = max(1, len(p) // CHECK_POINTS)
    p, n = p[::stride], n[::stride]
    key = _digest(p, n)
    if _LAST.get("key") != key:   # the pipeline's routing and the scene's refusal ask of one cloud: one solve
        _LAST.update(key=key, why=_closed_object(p, n))
    return _LAST["why"]


_LAST: dict = {}   # the last cloud's digest and answer


def _digest(p: np.ndarray, n: np.ndarray) -> bytes:
    """A digest of the (M, 3) points and normals that the test reads (at most about ``CHECK_POINTS``)."""
    import hashlib
    h = hashlib.blake2b(digest_size=16)
    for a in (p, n):
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).data)
    return h.digest()


def _closed_object(p: np.ndarray, n: np.ndarray) -> str | None:
    """``closed_object`` of the strided, stray-free (M, 3) float64 points and normals."""
    r = CHECK_RESOLUTION
    pb = UnitBox.fit(p).forward(p)
    with torch.inference_mode():
        chi = dpsr(torch.as_tensor(pb, dtype=torch.float32), torch.as_tensor(n, dtype=torch.float32), r, 1.0 / r)[0]
    inside = float((border_layer(chi) > 0).double().mean())
    if inside > BORDER_INSIDE:
        return None
    try:
        mesh = extract_mesh(chi.numpy(), level=0.0)
    except ValueError:  # a constant field: no solid at all
        return None
    if unsupported_share(mesh.vertices, mesh.faces, pb, 1.0 / r) > CAPPED_SHARE:
        return None
    return "its normals point out of a closed surface that its points support all round"


def refuse_closed_object(points: np.ndarray, normals: np.ndarray) -> None:
    """An NpsrError when the oriented cloud is a ``closed_object``, which the shipped scene model is
    not made for (the message names `model` and says why); nothing otherwise."""
    from npsr.errors import NpsrError
    why = closed_object(points, normals)
    if why is not None:
        raise NpsrError(f"`model` scene is for scans of scenes, and this cloud is a closed object ({why}): the scene "
                        "model bulges closed objects and breaks them into bodies; use the object model (`model` object)")


SMALLEST_GRID = 32  # the object model's grid for a closed object given a voxel size is at least this


def object_grid(method, points: np.ndarray, voxel_size: float) -> int | None:
    """The one grid of ``method`` (a ``Reconstructor``: its ``extent`` and ``check_grid``) whose voxels
    over the (N, 3) ``points``' box are at most ``voxel_size`` (input units): a multiple of 8, at
    least ``SMALLEST_GRID``; None where ``check_grid`` refuses it (the memory budget, the largest grid)."""
    import math
    from npsr.errors import NpsrError
    edge = float((points.max(axis=0) - points.min(axis=0)).max())
    r = max(SMALLEST_GRID, 8 * math.ceil(edge / (method.extent * voxel_size) / 8))
    try:
        method.check_grid(r, points=len(points))
    except NpsrError:
        return None
    return r
