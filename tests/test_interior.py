"""Sensors inferred inside an enclosed scan without any (npsr.normals.interior) and what they orient."""
from __future__ import annotations

import numpy as np
import pytest

from npsr.normals.estimate import orient_normals, plane_fits, point_spacing
from npsr.normals.interior import interior_sensors, interior_viewpoints, orient_inside, seen_from
from npsr.normals.orientation import SHEET_SLOPE, oriented_normals
from npsr.common.knn import neighbours


def _face(lo: np.ndarray, hi: np.ndarray, axis: int, at: float, sign: float, spacing: float):
    """(M, 3) points on a grid of ``spacing`` over the box face ``lo``..``hi`` across the other two axes
    at ``axis`` = ``at``, and their (M, 3) normals, ``sign`` along ``axis``."""
    a, b = [i for i in range(3) if i != axis]
    g = np.stack(np.meshgrid(np.arange(lo[a], hi[a], spacing), np.arange(lo[b], hi[b], spacing), indexing="ij"),
                 -1).reshape(-1, 2)
    p = np.zeros((len(g), 3))
    p[:, a], p[:, b], p[:, axis] = g[:, 0], g[:, 1], at
    n = np.zeros_like(p)
    n[:, axis] = sign
    return p, n


def _room(seed: int = 0, spacing: float = 0.05, door: bool = True):
    """(N, 3) points on the inside of a 4 x 3 x 2.5 m box room with a door gap and a table-like block
    on the floor, and their (N, 3) true normals (into the room's air)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-2.0, -1.5, 0.0]), np.array([2.0, 1.5, 2.5])
    faces = []
    for axis in range(3):
        for side, sign in ((lo, 1.0), (hi, -1.0)):
            p, n = _face(lo, hi, axis, side[axis], sign, spacing)
            if door and axis == 0 and sign > 0:   # a door 1 m wide, 2 m high in the wall x = -2
                keep = ~((np.abs(p[:, 1]) < 0.5) & (p[:, 2] < 2.0))
                p, n = p[keep], n[keep]
            faces.append((p, n))
    block_lo, block_hi = np.array([0.5, -0.5, 0.0]), np.array([1.5, 0.3, 0.8])   # a cabinet: its top and sides
    for axis, side, sign in ((2, block_hi, 1.0), (0, block_lo, -1.0), (0, block_hi, 1.0), (1, block_lo, -1.0), (1, block_hi, 1.0)):
        faces.append(_face(block_lo, block_hi, axis, side[axis], sign, spacing))
    p, n = np.concatenate([f[0] for f in faces]), np.concatenate([f[1] for f in faces])
    return p + rng.normal(0.0, 0.002, p.shape), n


def _spacing(p):
    return point_spacing(p, neighbours(p, 16))


def test_viewpoints_stand_in_the_room_air():
    p, _ = _room()
    views, cell = interior_viewpoints(p, _spacing(p))
    assert 1 <= len(views) <= 8 and cell > 0
    inside = lambda grow: ((views > np.array([-2.0, -1.5, 0.0]) - grow).all(axis=1) & (views < np.array([2.0, 1.5, 2.5]) + grow).all(axis=1))
    assert inside(0.0)[0] and inside(0.0).sum() >= len(views) - 1   # the clearest in the room, one at most in its doorway
    assert inside(cell).all()
    in_block = (views > [0.5, -0.5, 0.0]).all(axis=1) & (views < [1.5, 0.3, 0.8]).all(axis=1)
    assert not in_block.any()


def test_room_normals_face_its_air_without_sensors():
    p, truth = _room()
    n, sensors = oriented_normals(p, 16, scene=True, return_sensors=True)
    assert sensors is not None and sensors.shape == p.shape
    assert (np.einsum("ni,ni->n", n, truth) > 0).mean() > 0.99
    # what a room got before: the indicator's sign, which takes the enclosed air for the solid
    from npsr.normals.orientation import orient_parts
    q, labels = orient_normals(p, plane_fits(p, 16)[0], None, 16, max_slope=SHEET_SLOPE, return_parts=True)
    assert (np.einsum("ni,ni->n", orient_parts(p, q, labels), truth) > 0).mean() < 0.5


@pytest.mark.parametrize("amplitude", [0.3, 1.0])
def test_a_terrain_faces_up_and_its_sensors_stand_above_it(amplitude):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-5, 5, (6000, 2))
    p = np.c_[xy, amplitude * np.sin(xy[:, 0]) + rng.normal(0, 0.005, len(xy))]   # an open, rolling sheet
    n, sensors = oriented_normals(p, 16, scene=True, return_sensors=True)
    assert (n[:, 2] > 0).all()
    assert sensors is not None   # the free space above it, which the sheet and its box enclose
    assert (sensors[:, 2] > amplitude * np.sin(sensors[:, 0])).all()   # the views found under it were dropped
    views = interior_viewpoints(p, _spacing(p))[0]
    assert (views[:, 2] < amplitude * np.sin(views[:, 0])).any()      # ... and there were some


def test_a_table_top_seen_from_above_infers_no_sensors():
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(-1, 1, (5000, 2)), rng.normal(0, 0.002, 5000)]   # one flat patch: nothing enclosed
    assert interior_sensors(p, plane_fits(p, 16)[0], _spacing(p)) is None


def test_a_point_behind_a_wall_is_not_seen():
    wall = np.stack(np.meshgrid(np.arange(-1, 1, 0.02), np.arange(-1, 1, 0.02), indexing="ij"), -1).reshape(-1, 2)
    front = np.c_[wall, np.full(len(wall), 1.0)]
    behind = np.array([[0.0, 0.0, 1.5], [0.3, -0.2, 1.2]])
    p = np.concatenate([front, behind])
    normals = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    seen, cos = seen_from(p, normals, np.zeros(3), 0.02)
    assert seen[:len(front)].all() and not seen[len(front):].any()
    assert cos[np.argmin(np.abs(front[:, :2]).sum(axis=1))] == pytest.approx(1.0, abs=0.01)   # seen head on
    assert cos[np.argmin(np.abs(front[:, :2] - 1).sum(axis=1))] == pytest.approx(1 / 3 ** 0.5, abs=0.02)   # a corner


def test_a_sheet_seen_at_grazing_angles_is_signed_as_one():
    rng = np.random.default_rng(2)
    p = np.c_[rng.uniform(0, 1, (400, 2)), np.zeros(400)]
    n = np.tile([0.0, 0.0, -1.0], (400, 1))          # the part's propagated sign: down, wrong
    n[:, :2] = rng.normal(0, 0.08, (400, 2))         # noise in the planes flips some points' own vote
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    view = np.array([[5.0, 0.5, 0.2]])               # far to the side, a little above: every point grazing
    own = np.einsum("ni,ni->n", n, view - p) > 0
    assert 0.05 < own.mean() < 0.95                  # the point by point votes disagree
    inferred = (view, np.ones((1, 400), dtype=bool), np.abs(np.einsum("ni,ni->n", n, view - p)) / np.linalg.norm(view - p, axis=1)[None])
    out, sensors = orient_inside(p, n, inferred, np.zeros(400, dtype=np.int64))
    assert (out[:, 2] > 0).all() and (sensors == view).all()   # one sign for the sheet: up, towards the view's side


def test_a_view_that_sees_the_backs_of_its_points_is_dropped():
    p = np.c_[np.random.default_rng(4).uniform(0, 1, (300, 2)), np.zeros(300)]
    n = np.tile([0.0, 0.0, 1.0], (300, 1))
    views = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, -1.0]])   # above, and under the sheet
    seen = np.array([np.ones(300, dtype=bool), np.arange(300) < 100])
    cos = np.ones((2, 300))
    labels = np.repeat(np.arange(3), 100)               # three parts; the first is seen from both sides
    out, sensors = orient_inside(p, n, (views, seen, cos), labels)
    assert (out[:, 2] > 0).all() and (sensors == views[0]).all()


def test_scan_of_a_room_is_cut_not_closed(tmp_path):
    import trimesh
    from npsr.pipeline import reconstruct_file
    p, _ = _room(spacing=0.04, door=False)
    trimesh.PointCloud(p).export(tmp_path / "room.ply")
    mesh = reconstruct_file(tmp_path / "room.ply", tmp_path / "mesh.ply", estimate_normals=True, voxel_size=0.1,
                            method="dpsr", window=32, overlap=8)
    from npsr.common.knn import knn
    far = knn(p, mesh.vertices)[0]
    assert far.max() < 0.35                          # no slab or cap beyond the cut (3 voxels, and a voxel of mesh)
    assert not mesh.is_watertight
    assert "confidence" in (tmp_path / "mesh.ply").read_bytes()[:2000].decode("latin-1")   # cut by free space
