"""Vertices onto the points' tangent planes (npsr.meshing.refine): against a slow reference, and what it must do."""
import numpy as np
import pytest
import trimesh

from npsr import DPSR
from npsr.meshing import refine as R
from npsr.common.knn import neighbours
from npsr.meshing.refine import refine_vertices, vertex_moves

from conftest import sphere_cloud


def _slow_moves(v, vn, p, n, voxel, graph=None):
    """One vertex at a time, straight from the formulas of the module docstring; with ``graph``
    ((N, K) neighbour indices) the candidates are the nearest point's row of it."""
    stats = []
    for i in range(len(v)):
        d = np.linalg.norm(p - v[i], axis=1)
        near = np.argsort(d, kind="stable")[:R.NEIGHBOURS] if graph is None else graph[np.argmin(d)]
        near = near[(d[near] <= R.RADIUS * voxel) & (n[near] @ vn[i] > R.AGREE)]
        if not len(near):
            stats.append(None)
            continue
        w = np.exp(-(d[near] / (R.WIDTH * voxel)) ** 2)
        off = np.einsum("kc,kc->k", n[near], v[i] - p[near])
        mean = (w * off).sum() / w.sum()
        var = (w * (off - mean) ** 2).sum() / w.sum()
        count = w.sum() ** 2 / (w * w).sum()
        stats.append((w, near, mean, var, count))
    typical = np.median([st[3] for st in stats if st is not None and st[4] >= R.PRIOR_COUNT])
    out = np.zeros_like(v)
    for i, st in enumerate(stats):
        if st is None:
            continue
        w, near, mean, var, count = st
        se2 = (count * var + R.PRIOR * typical) / (count + R.PRIOR) / count
        step = mean * mean ** 2 / (mean ** 2 + R.SHRINK * se2) if mean else 0.0
        step = np.clip(step, -R.CLAMP * voxel, R.CLAMP * voxel) * w.sum() / (w.sum() + R.EVIDENCE)
        direction = (w[:, None] * n[near]).sum(axis=0)
        out[i] = -step * direction / np.linalg.norm(direction)
    return out


def test_moves_match_the_slow_reference():
    rng = np.random.default_rng(0)
    p, n = sphere_cloud(400, r=0.3, seed=1)
    n = n + 0.2 * rng.standard_normal(n.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    v = 0.3 * (1 + 0.02 * rng.standard_normal(300))[:, None] * sphere_cloud(300, seed=2)[0] / 0.3
    vn = v / np.linalg.norm(v, axis=1, keepdims=True)
    voxel = 1 / 64
    fast = vertex_moves(v, vn, p, n, voxel)
    assert np.abs(fast).max() > 0
    np.testing.assert_allclose(fast, _slow_moves(v, vn, p, n, voxel), atol=1e-12)


def test_moves_from_the_neighbour_graph_match_the_slow_reference():
    """With the points' own neighbour lists (as the pipeline passes them), a vertex's candidates are
    its nearest point's row; on a dense cloud that gives nearly the moves of the 16-nearest query."""
    rng = np.random.default_rng(3)
    p, n = sphere_cloud(3000, r=0.3, seed=4)
    v = 0.3 * (1 + 0.01 * rng.standard_normal(300))[:, None] * sphere_cloud(300, seed=5)[0] / 0.3
    v[:5] *= 2.0  # far from every point: not moved
    vn = v / np.linalg.norm(v, axis=1, keepdims=True)
    voxel = 1 / 64
    graph = neighbours(p, 17)
    fast = vertex_moves(v, vn, p, n, voxel, neighbours=graph)
    np.testing.assert_allclose(fast, _slow_moves(v, vn, p, n, voxel, graph), atol=1e-12)
    assert not fast[:5].any() and np.abs(fast).max() > 0
    query = vertex_moves(v, vn, p, n, voxel)
    assert np.linalg.norm(fast - query) < 0.1 * np.linalg.norm(query)
    with pytest.raises(ValueError, match="neighbours"):
        vertex_moves(v, vn, p, n, voxel, neighbours=graph[:10])


def test_a_terraced_plane_comes_flat_and_the_far_side_does_not_pull():
    """Vertices up to 0.4 voxel off the plane z = 0 of dense points go nearly onto it; points of a sheet
    half a voxel away whose normals point the other way (a thin wall's far side) do not count,
    and vertices with no point within reach stay."""
    voxel = 1 / 128
    g = np.linspace(-0.1, 0.1, 60)
    x, y = np.meshgrid(g, g)
    plane = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    far_side = plane + [0, 0, -0.5 * voxel]
    points = np.concatenate([plane, far_side])
    normals = np.concatenate([np.tile([0, 0, 1.0], (len(plane), 1)), np.tile([0, 0, -1.0], (len(plane), 1))])
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.uniform(-0.08, 0.08, (200, 3)) * [1, 1, 0] + [0, 0, 1] * rng.uniform(-0.4, 0.4, (200, 1)) * voxel,
                        [[0.5, 0.5, 0.0]]])
    vn = np.tile([0, 0, 1.0], (len(v), 1))
    moved = v + vertex_moves(v, vn, points, normals, voxel)
    assert np.abs(moved[:-1, 2]).max() < 0.25 * np.abs(v[:-1, 2]).max()  # the evidence factor keeps a little
    assert np.allclose(moved[-1], v[-1])
    assert np.allclose(moved[:, :2], v[:, :2])  # along the normal only


def test_moves_are_clamped_and_noise_is_shrunk():
    voxel = 1 / 128
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.uniform(-0.05, 0.05, (3000, 2)), np.zeros((3000, 1))], axis=1)
    nrm = np.tile([0, 0, 1.0], (3000, 1))
    v = np.array([[0.0, 0.0, 2.5 * voxel]])
    step = vertex_moves(v, nrm[:1], pts, nrm, voxel)
    assert abs(step[0, 2]) <= R.CLAMP * voxel + 1e-15 and step[0, 2] < 0
    noisy = pts + [0, 0, 1] * rng.normal(0, 3 * voxel, (3000, 1))
    v = np.concatenate([rng.uniform(-0.04, 0.04, (300, 2)), np.zeros((300, 1))], axis=1)
    moves = vertex_moves(v, np.tile([0, 0, 1.0], (300, 1)), noisy, nrm, voxel)[:, 2]
    assert np.median(np.abs(moves)) < 0.25 * voxel  # a flat mesh is not roughened by noisy points


def test_reconstruct_refines_unless_told_not_to():
    """A dense box at 128³: the refined faces lie flatter on its sides; the faces are unchanged."""
    box = trimesh.creation.box((0.6, 0.5, 0.4))
    p, fi = trimesh.sample.sample_surface_even(box, 25000, seed=0)
    n = box.face_normals[fi]
    plain = DPSR(refine=False).reconstruct(p, n, 128)
    mesh = DPSR().reconstruct(p, n, 128)
    assert np.array_equal(mesh.faces, plain.faces) and mesh.is_watertight
    def err(m):  # distance of the vertices on the sides (away from the edges) from their plane
        side = (np.abs(m.vertices) < [0.25, 0.2, 0.15]).sum(axis=1) == 2
        return np.abs(np.abs(m.vertices[side]) - [0.3, 0.25, 0.2]).min(axis=1).mean()
    assert err(mesh) < 0.7 * err(plain)


@pytest.mark.parametrize("points", [np.zeros((0, 3))])
def test_nothing_to_refine_leaves_the_mesh(points, sphere_mesh):
    assert refine_vertices(sphere_mesh, points, points, 0.01) is sphere_mesh
    p, n = sphere_cloud(50, seed=6)
    assert vertex_moves(np.zeros((0, 3)), np.zeros((0, 3)), p, n, 0.01).shape == (0, 3)  # a window with no vertex


def test_cli_refines_unless_no_refine(tmp_path):
    """The command line's --no-refine gives the same faces with the vertices where marching cubes put them."""
    from npsr.cli import main
    p, n = sphere_cloud(3000, r=0.3)
    np.savetxt(tmp_path / "c.xyz", np.hstack([p, n]))
    for name, extra in (("on.ply", []), ("off.ply", ["--no-refine"])):
        assert main(["reconstruct", str(tmp_path / "c.xyz"), "-o", str(tmp_path / name), "--resolution", "32", *extra]) == 0
    on, off = trimesh.load(tmp_path / "on.ply"), trimesh.load(tmp_path / "off.ply")
    assert np.array_equal(on.faces, off.faces) and not np.allclose(on.vertices, off.vertices)
    assert np.abs(on.vertices - off.vertices).max() <= 1.0 / 32 * 0.6 / 0.8 + 1e-9  # at most a voxel, input units
