import numpy as np
import pytest
import trimesh

from npsr import NpsrError
from npsr.io import check_output, read_cloud, read_mesh, write_cloud_ply, write_mesh

from conftest import sphere_cloud


@pytest.fixture
def cloud():
    p, n = sphere_cloud(200)
    return p.astype(np.float32).astype(np.float64), n.astype(np.float32).astype(np.float64)


def test_ply_xyz_npy_npz_round_trip(tmp_path, cloud):
    p, n = cloud
    write_cloud_ply(p, n, tmp_path / "c.ply")
    np.savetxt(tmp_path / "c.xyz", np.hstack([p, n]))
    np.savetxt(tmp_path / "c.pts", np.hstack([p, n]))
    np.save(tmp_path / "c.npy", np.hstack([p, n]))
    np.savez(tmp_path / "c.npz", points=p, normals=n)
    for name in ("c.ply", "c.xyz", "c.pts", "c.npy", "c.npz"):
        q, m = read_cloud(tmp_path / name)
        assert np.allclose(q, p, atol=1e-6) and np.allclose(m, n, atol=1e-6), name


def test_ascii_ply_with_normals(tmp_path, cloud):
    p, n = cloud
    hdr = "ply\nformat ascii 1.0\nelement vertex 200\n" + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n"
    (tmp_path / "a.ply").write_text(hdr + "\n".join(" ".join(f"{v:.7f}" for v in r) for r in np.hstack([p, n])) + "\n")
    q, m = read_cloud(tmp_path / "a.ply")
    assert np.allclose(q, p, atol=1e-6) and np.allclose(m, n, atol=1e-6)


@pytest.mark.parametrize("ext", [".obj", ".off", ".stl", ".ply", ".glb"])
def test_meshes_give_area_samples_with_face_normals(tmp_path, ext, sphere_mesh):
    path = tmp_path / f"m{ext}"
    write_mesh(sphere_mesh, path)
    q, m = read_cloud(path, samples=3000)
    assert m is not None and q.shape == m.shape == (3000, 3)
    assert np.abs(np.linalg.norm(q, axis=1) - 0.4).max() < 0.01  # on the surface
    outward = (m * q).sum(axis=1) > 0
    assert outward.mean() > 0.99
    assert abs(read_mesh(path).volume - sphere_mesh.volume) < 1e-3


def test_cloud_without_normals_reads_as_none(tmp_path, cloud):
    np.savetxt(tmp_path / "c3.npy.txt", cloud[0])
    np.save(tmp_path / "c3.npy", cloud[0])
    assert read_cloud(tmp_path / "c3.npy")[1] is None
    trimesh.PointCloud(cloud[0]).export(tmp_path / "nn.ply")
    assert read_cloud(tmp_path / "nn.ply")[1] is None


def test_write_is_atomic_and_leaves_no_temporary(tmp_path, sphere_mesh):
    out = tmp_path / "out.ply"
    out.write_bytes(b"old")
    write_mesh(sphere_mesh, out)
    assert out.read_bytes() != b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]


def test_output_checks(tmp_path, cloud):
    with pytest.raises(NpsrError, match="unknown output format"):
        check_output(tmp_path / "x.xyz")
    with pytest.raises(NpsrError, match="does not exist"):
        check_output(tmp_path / "no" / "x.ply")
    write_cloud_ply(*cloud, tmp_path / "in.ply")
    with pytest.raises(NpsrError, match="input"):
        check_output(tmp_path / "in.ply", inputs=(tmp_path / "in.ply",))


def test_vertex_colours_carry_over_to_the_ply_mesh(tmp_path, tiny_weights):
    from npsr.cli import main
    p, n = sphere_cloud(3000, r=0.4)
    red = p[:, 2] > 0  # top half red, bottom half blue
    v = np.empty(len(p), dtype=[(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")] + [(k, "u1") for k in ("red", "green", "blue")])
    for i, k in enumerate("xyz"):
        v[k], v["n" + k] = p[:, i], n[:, i]
    v["red"], v["green"], v["blue"] = np.where(red, 255, 0), 0, np.where(red, 0, 255)
    hdr = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(p)}\n" + "".join(
        f"property {'float' if k in 'xyznxnynz' else 'uchar'} {k}\n" for k in v.dtype.names) + "end_header\n"
    (tmp_path / "c.ply").write_bytes(hdr.encode() + v.tobytes())
    assert main(["reconstruct", str(tmp_path / "c.ply"), "-o", str(tmp_path / "m.ply"), "--resolution", "32", "--method", "dpsr"]) == 0
    m = trimesh.load(tmp_path / "m.ply")
    col = np.asarray(m.visual.vertex_colors)[:, :3]
    top, bottom = m.vertices[:, 2] > 0.05, m.vertices[:, 2] < -0.05
    assert (col[top] == [255, 0, 0]).all() and (col[bottom] == [0, 0, 255]).all()


def test_to_open3d():
    o3d = pytest.importorskip("open3d")
    from npsr.io import to_open3d
    m = trimesh.creation.icosphere(2)
    out = to_open3d(m)
    assert isinstance(out, o3d.geometry.TriangleMesh) and len(out.triangles) == len(m.faces)
