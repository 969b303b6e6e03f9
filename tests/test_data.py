import pytest
import numpy as np
import trimesh

from npsr.synthetic.generated import generated_mesh
from npsr.training.data import generated_record
from npsr.meshing.extract import extract_mesh, threshold
from npsr.field.grid import centers
from npsr.synthetic.occupancy import mesh_from_field, occupancy_from_mesh, winding_numbers
from npsr.synthetic.sampling import corrupt, poisson_disk_sample


def test_generated_record_is_consistent():
    rec = generated_record(3, resolutions=(32,), points=4000)
    mesh, sdf, desc = generated_mesh(3)
    p, n = rec["points"], rec["normals"]
    assert p.shape == (4000, 3) and n.shape == (4000, 3) and desc
    assert np.abs(p).max() <= 0.4 + 1e-4                       # the box frame: longest edge 0.8
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    d = np.abs(sdf(p.astype(np.float64)))
    assert np.median(d) < 0.003                                 # samples lie on the surface
    outward = sdf(p + 0.01 * n) > sdf(p - 0.01 * n)
    assert outward.mean() > 0.97                                # normals point outwards
    occ = rec["occ32"] / 255.0
    inside = sdf(centers(32)).reshape(32, 32, 32) < -1 / 32
    assert (occ[inside] == 1).all() and 0.01 < occ.mean() < 0.6


def test_generated_shapes_are_deterministic_and_varied():
    a, b, c = generated_record(5, (32,), 500), generated_record(5, (32,), 500), generated_record(6, (32,), 500)
    assert np.array_equal(a["points"], b["points"]) and np.array_equal(a["occ32"], b["occ32"])
    assert not np.array_equal(a["occ32"], c["occ32"])


def test_poisson_disk_samples_are_well_spaced(sphere_mesh):
    rng = np.random.default_rng(0)
    p, n = poisson_disk_sample(sphere_mesh, 2000, rng)
    from scipy.spatial import cKDTree
    d, _ = cKDTree(p).query(p, k=2)
    u = trimesh.sample.sample_surface(sphere_mesh, 2000, seed=0)[0]
    du, _ = cKDTree(u).query(u, k=2)
    assert len(p) == 2000
    assert d[:, 1].min() > 3 * du[:, 1].min()                 # far fewer close pairs than uniform samples
    assert np.allclose(np.abs((n * p / np.linalg.norm(p, axis=1, keepdims=True)).sum(1)), 1, atol=0.02)


def test_corrupt_counts_noise_and_outliers():
    rng = np.random.default_rng(0)
    p = np.zeros((1000, 3))
    n = np.tile([0.0, 0, 1], (1000, 1))
    q, m = corrupt(p, n, rng, count=500, noise=0.01, outliers=0.5)
    assert q.shape == (500, 3) and m.shape == (500, 3)
    assert (np.abs(q) > 0.1).any(axis=1).mean() > 0.4
    assert np.allclose(np.linalg.norm(m, axis=1), 1)


def test_winding_numbers_closed_and_open(sphere_mesh):
    q = np.array([[0, 0, 0], [0.1, 0.2, 0], [0.45, 0, 0], [0, 0, 0.6]])
    w = winding_numbers(sphere_mesh.vertices, sphere_mesh.faces, q)
    assert np.allclose(w, [1, 1, 0, 0], atol=1e-6)
    # remove a cap: the inside test still holds far from the hole
    keep = sphere_mesh.triangles_center[:, 2] < 0.35
    open_mesh = trimesh.Trimesh(sphere_mesh.vertices, sphere_mesh.faces[keep])
    assert not open_mesh.is_watertight
    w = winding_numbers(open_mesh.vertices, open_mesh.faces, q[:2])
    assert (w > 0.8).all()
    occ = occupancy_from_mesh(sphere_mesh, 16)
    assert abs(occ.mean() - (4 / 3 * np.pi * 0.4 ** 3)) < 0.03


def test_extract_mesh_is_watertight_and_otsu_splits_modes():
    c = centers(32).reshape(32, 32, 32, 3)
    occ = (np.linalg.norm(c, axis=-1) < 0.3).astype(np.float32) * 0.9 + 0.05
    assert 0.1 < threshold(occ) < 0.9
    m = extract_mesh(occ)
    assert m.is_watertight and abs(m.volume - 4 / 3 * np.pi * 0.3 ** 3) < 0.01
    # touching the border still closes
    full = np.ones((8, 8, 8), np.float32)
    full[0] = 0
    assert mesh_from_field(full, 0.5).is_watertight


def test_voxel_files_to_records(tmp_path):
    """A solid sphere in each voxel format: read, marching cubes, samples on the surface, occupancy."""
    import scipy.io
    from trimesh.exchange.binvox import export_binvox
    from trimesh.voxel import VoxelGrid

    from npsr.training.data import voxel_record
    from npsr.io import read_voxels
    r = 24
    c = np.arange(r) - (r - 1) / 2
    vox = (np.sqrt(c[:, None, None] ** 2 + c[None, :, None] ** 2 + c[None, None, :] ** 2) < 9).astype(np.uint8)
    np.savez(tmp_path / "v.npz", X_train=np.stack([vox, vox]))
    scipy.io.savemat(tmp_path / "v.mat", {"instance": vox})
    (tmp_path / "v.binvox").write_bytes(export_binvox(VoxelGrid(vox.astype(bool))))
    for name, k in (("v.npz", 2), ("v.mat", 1), ("v.binvox", 1)):
        grids = read_voxels(tmp_path / name)
        assert len(grids) == k and np.array_equal(grids[0], vox.astype(bool)), name
    rec = voxel_record(vox.astype(bool), seed=0, resolutions=(32,), points=3000)
    rad = np.linalg.norm(rec["points"], axis=1)
    assert np.abs(rad - 0.4).max() < 0.03                      # the sphere fills the box frame (extent 0.8)
    occ = rec["occ32"] / 255.0
    g = np.linalg.norm(centers(32), axis=1).reshape(32, 32, 32)
    assert (occ[g < 0.33] > 0.5).all() and (occ[g > 0.45] < 0.5).all()


def test_mesh_file_record(sphere_mesh):
    from npsr.training.data import mesh_record
    rec = mesh_record(sphere_mesh, seed=0, resolutions=(16,), points=2000)
    assert rec["points"].shape == (2000, 3) and np.abs(np.linalg.norm(rec["points"], axis=1) - 0.4).max() < 0.01
    occ = rec["occ16"] / 255.0
    assert abs(occ.mean() - 4 / 3 * np.pi * 0.4 ** 3) < 0.04


def _box_sdf(q, half):
    e = np.abs(q) - half
    return np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(axis=1), 0)


def test_triangle_distances_match_a_box_sdf():
    from npsr.synthetic.occupancy import triangle_distances
    half = np.array([0.25, 0.2, 0.15])
    box = trimesh.creation.box(2 * half)
    q = np.random.default_rng(0).uniform(-0.5, 0.5, (3000, 3))
    assert np.allclose(triangle_distances(box.vertices, box.faces, q, chunk=256), np.abs(_box_sdf(q, half)), atol=1e-12)


def test_a_closed_mesh_record_has_the_ramp_of_its_sdf():
    """A mesh file's target is the same one-voxel ramp as a generated shape's, from its exact signed
    distance, and its samples carry face normals."""
    from npsr.training.data import mesh_record
    from npsr.synthetic.occupancy import ramp
    box = trimesh.creation.box((1.0, 0.8, 0.5))  # into the box frame: longest edge 0.8
    rec = mesh_record(box, seed=0, resolutions=(16, 32), points=2000)
    half = np.array([0.4, 0.32, 0.2])
    for n in (16, 32):
        want = ramp(_box_sdf(centers(n), half).reshape(n, n, n), n)
        assert np.abs(rec[f"occ{n}"] / 255.0 - want).max() <= 0.5 / 255 + 1e-6
    on_face = np.isclose(np.abs(rec["normals"]).max(axis=1), 1.0)
    assert on_face.all()  # face normals of a box are axis-aligned


@pytest.mark.slow
def test_mesh_sdf_signs_a_cavity_as_outside():
    """Far from the surface each region takes one winding number: a closed cavity reads outside."""
    from npsr.synthetic.occupancy import mesh_sdf_grid
    outer, inner = trimesh.creation.icosphere(3, radius=0.4), trimesh.creation.icosphere(3, radius=0.2)
    inner.invert()
    d = mesh_sdf_grid(trimesh.util.concatenate([outer, inner]), 32)
    r = np.linalg.norm(centers(32), axis=1).reshape(32, 32, 32)
    assert (d[r < 0.15] > 0).all() and (d[(r > 0.25) & (r < 0.35)] < 0).all() and (d[r > 0.45] > 0).all()


def test_occupancy_ramp_width_is_in_box_units():
    from npsr.field.grid import centers
    from npsr.synthetic.occupancy import occupancy_from_sdf
    from npsr.synthetic.shapes import sphere
    for n in (32, 64):
        occ = occupancy_from_sdf(sphere(0.3), n, width=0.05).ravel()
        d = np.linalg.norm(centers(n), axis=1) - 0.3
        ramp = np.abs(d) < 0.025
        assert np.allclose(occ[ramp], 0.5 - d[ramp] / 0.05, atol=1e-6)  # the same ramp at every grid
        assert (occ[d <= -0.025] == 1).all() and (occ[d >= 0.025] == 0).all()
    one_voxel = occupancy_from_sdf(sphere(0.3), 32)
    assert np.allclose(one_voxel, occupancy_from_sdf(sphere(0.3), 32, width=1 / 32))
