"""Scans: PCD / KITTI / LAS readers, normal estimation and orientation, sliding-window scenes."""
import struct

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from npsr import NpsrError
from npsr.cli import main
from npsr.io import read_cloud_file
from npsr.io.pcd import _lzf_decompress
from npsr.normals.estimate import estimate_normals, orient_normals

from conftest import sphere_cloud

HEAD = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z normal_x normal_y normal_z\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\n"
        "COUNT 1 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS {n}\nDATA {mode}\n")


def _literal_lzf(raw: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (32 bytes at most each)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_modes_read_the_same_cloud(tmp_path, mode):
    p, n = sphere_cloud(50)
    a = np.hstack([p, n]).astype("<f4")
    head = HEAD.format(n=len(a), mode=mode).encode()
    if mode == "ascii":
        body = "\n".join(" ".join(f"{v:.7g}" for v in row) for row in a).encode()
    elif mode == "binary":
        body = a.tobytes()
    else:
        raw = np.ascontiguousarray(a.T).tobytes()  # field by field
        comp = _literal_lzf(raw)
        body = struct.pack("<II", len(comp), len(raw)) + comp
    (tmp_path / "c.pcd").write_bytes(head + body)
    c = read_cloud_file(tmp_path / "c.pcd")
    assert np.allclose(c.points, a[:, :3], atol=1e-6) and np.allclose(c.normals, a[:, 3:], atol=1e-6)
    assert np.array_equal(c.viewpoint, [1, 2, 3])


def test_lzf_back_references_including_overlapping_runs():
    # literal "abc", then a reference of length 7 at distance 3 (overlapping: repeats "abc")
    stream = bytes([2]) + b"abc" + bytes([(5 << 5) | 0, 2])
    assert _lzf_decompress(stream, 10) == b"abcabcabca"
    with pytest.raises(ValueError):
        _lzf_decompress(bytes([(1 << 5), 9]), 3)  # refers before the start


def test_kitti_bin_and_las(tmp_path):
    p, _ = sphere_cloud(64)
    np.hstack([p, np.ones((64, 1))]).astype("<f4").tofile(tmp_path / "scan.bin")
    c = read_cloud_file(tmp_path / "scan.bin")
    assert np.allclose(c.points, p, atol=1e-6) and np.array_equal(c.viewpoint, [0, 0, 0])
    (tmp_path / "bad.bin").write_bytes(b"\0" * 17)
    with pytest.raises(NpsrError, match="16 bytes"):
        read_cloud_file(tmp_path / "bad.bin")
    laspy = pytest.importorskip("laspy")
    for ext in ("las", "laz"):
        las = laspy.create(point_format=0, file_version="1.2")
        las.header.scales = [1e-4] * 3
        las.header.offsets = [0, 0, 0]
        las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
        las.write(str(tmp_path / f"c.{ext}"))
        assert np.allclose(read_cloud_file(tmp_path / f"c.{ext}").points, p, atol=1e-4)


def test_a_nuscenes_pcd_bin_is_read_with_its_five_values_a_point(tmp_path):
    """Before: nuScenes' x y z intensity ring, read as KITTI's four values, gave 5/4 as many points, all
    wrong, and a mesh of garbage (485 000 faces and 63 s for a real 35 000-point frame). 80 points of 5
    values are also 100 of 4: the name decides, as the nuScenes devkit's does."""
    p, _ = sphere_cloud(80)
    a = np.hstack([p, np.ones((80, 1)), np.arange(80)[:, None] % 32]).astype("<f4")
    a.tofile(tmp_path / "frame.pcd.bin")
    c = read_cloud_file(tmp_path / "frame.pcd.bin")
    assert np.allclose(c.points, p, atol=1e-6) and np.array_equal(c.viewpoint, [0, 0, 0])
    a.tofile(tmp_path / "frame.bin")   # the same bytes under a KITTI name: 100 points of 4 values
    assert len(read_cloud_file(tmp_path / "frame.bin").points) == 100
    (tmp_path / "bad.pcd.bin").write_bytes(b"\0" * 32)
    with pytest.raises(NpsrError, match="nuScenes .pcd.bin holds float32 x y z intensity ring .20 bytes"):
        read_cloud_file(tmp_path / "bad.pcd.bin")


def test_estimated_normals_of_a_sphere_are_radial_and_oriented():
    p, n_true = sphere_cloud(3000)
    n = estimate_normals(p, k=16)
    assert np.abs((n * n_true).sum(1)).min() > 0.95              # the right lines
    inward = orient_normals(p, n, viewpoint=np.zeros(3))          # a sensor at the centre
    assert ((inward * n_true).sum(1) < 0).all()
    out = orient_normals(p, n)                                    # propagation, seeded upwards at the top
    assert ((out * n_true).sum(1) > 0).mean() > 0.99


def test_propagation_orients_a_plane_with_a_bump_upwards():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (4000, 2))
    z = 0.3 * np.exp(-8 * (xy ** 2).sum(1))
    p = np.column_stack([xy, z])
    n = orient_normals(p, estimate_normals(p))
    assert (n[:, 2] > 0).mean() > 0.99


def _three_shapes(count):
    from npsr.synthetic.generated import generated_mesh
    from npsr.synthetic.sampling import poisson_disk_sample
    parts = []
    for i, off in enumerate([(0, 0, 0), (1.1, 0, 0), (0.4, 1.0, 0.2)]):
        m, _, _ = generated_mesh(i + 1)
        m.vertices = m.vertices / np.ptp(m.vertices, axis=0).max() + off
        parts.append(m)
    return poisson_disk_sample(trimesh.util.concatenate(parts), count, np.random.default_rng(0))


@pytest.mark.slow
def test_windows_match_one_grid_and_leave_no_seams():
    """Objects spread over 3 x 3 x 2 windows: the windowed mesh is closed (no cracks at window
    borders) and lies within a voxel of the single-grid mesh of the same scene (same voxel size and
    smoothing)."""
    from npsr import Reconstructor
    from npsr.scenes.sliding import reconstruct_scene
    p, n = _three_shapes(12000)
    rec = Reconstructor.load()
    s = 0.04                                                       # the scene is about 50 voxels across
    win = reconstruct_scene(rec, p, n, s, window=32, overlap=8, sigma_voxels=0.5, level=0.5, progress=False)
    one = reconstruct_scene(rec, p, n, s, window=72, overlap=8, sigma_voxels=0.5, level=0.5, progress=False)
    # and the default (the model's rule on the whole cloud) gives one smoothing to every window: closed too
    assert reconstruct_scene(rec, p, n, s, window=32, overlap=8, progress=False).is_watertight
    assert win.is_watertight and one.is_watertight
    a, _ = trimesh.sample.sample_surface(win, 20000, seed=0)
    b, _ = trimesh.sample.sample_surface(one, 20000, seed=1)
    d = np.concatenate([cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]]) / s
    assert d.mean() < 0.6 and np.percentile(d, 95) < 1.2 and d.max() < 2.0, (d.mean(), np.percentile(d, 95), d.max())
    assert len(win.split(only_watertight=False)) == len(one.split(only_watertight=False))


@pytest.mark.slow
def test_cli_scan_with_estimated_normals_and_windows(tmp_path):
    p, _ = _three_shapes(6000)
    np.hstack([p, np.zeros((len(p), 1))]).astype("<f4").tofile(tmp_path / "scan.bin")
    out = tmp_path / "mesh.ply"
    code = main(["reconstruct", str(tmp_path / "scan.bin"), "-o", str(out), "--estimate-normals",
                 "--voxel-size", "0.05", "--window", "32", "--overlap", "8", "--closed"])   # a .bin's sensor: free space by default
    closed = trimesh.load(out)
    assert code == 0 and closed.faces.shape[0] > 1000 and closed.is_watertight
    code = main(["reconstruct", str(tmp_path / "scan.bin"), "-o", str(tmp_path / "trim.ply"), "--estimate-normals",
                 "--voxel-size", "0.05", "--window", "32", "--overlap", "8", "--trim", "2"])
    trimmed = trimesh.load(tmp_path / "trim.ply")
    assert code == 0 and 0 < len(trimmed.faces) <= len(closed.faces)
    near = cKDTree(p).query(trimmed.triangles_center)[0]
    assert near.max() <= 2 * 0.05 + 1e-9  # every kept face is within 2 voxels of a point
    assert main(["reconstruct", str(tmp_path / "scan.bin"), "-o", str(tmp_path / "m2.ply")]) == 2  # no normals
    assert main(["reconstruct", str(tmp_path / "scan.bin"), "-o", str(tmp_path / "m3.ply"), "--estimate-normals",
                 "--viewpoint", "1,2"]) == 2
    assert main(["reconstruct", str(tmp_path / "scan.bin"), "-o", str(tmp_path / "m4.ply"), "--estimate-normals",
                 "--voxel-size", "-1"]) == 2


@pytest.mark.slow
def test_scenes_take_any_field_method_from_the_registry():
    """The classical solver runs in windows through the same registry: a closed mesh near the shapes."""
    from npsr.methods import FieldMethod, make_method
    from npsr.scenes.sliding import reconstruct_scene
    p, n = _three_shapes(6000)
    dpsr = make_method("dpsr")
    assert isinstance(dpsr, FieldMethod)
    mesh = reconstruct_scene(dpsr, p, n, 0.04, window=32, overlap=8, progress=False)
    assert mesh.is_watertight
    d = cKDTree(p).query(trimesh.sample.sample_surface(mesh, 5000, seed=0)[0])[0] / 0.04
    assert np.median(d) < 0.5, np.median(d)


@pytest.mark.slow
def test_a_millimetre_cloud_with_a_metre_voxel_is_refused_before_the_model_loads(tmp_path):
    """The pre-flight needs only the points: the refusal comes before the weights are read (here they
    do not exist), and it gives the window count, the cost and a voxel size near the points' spacing."""
    import subprocess
    import sys

    from npsr.io import write_cloud_ply
    from npsr.scenes.windows import spacing
    p, n = _three_shapes(20000)
    p = p * 300.0                                                  # millimetres
    src = tmp_path / "mm.ply"
    write_cloud_ply(p, n, src)
    r = subprocess.run([sys.executable, "-m", "npsr", "reconstruct", str(src), "-o", str(tmp_path / "o.ply"),
                        "--voxel-size", "0.01", "--weights", str(tmp_path / "missing.safetensors")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "windows of 96^3" in r.stderr and "GiB" in r.stderr and "missing" not in r.stderr, r.stderr
    suggested = float(r.stderr.split("use --voxel-size ")[1].split()[0])
    assert 0.5 < suggested / spacing(p) < 2.0
    assert not (tmp_path / "o.ply").exists()


def test_las_sensor_positions_orient_estimated_normals(tmp_path):
    """write_las stores the sensor of each point, and --estimate-normals orients towards it: a
    sheet scanned from below gets normals that point down (views from all round could not tell)."""
    pytest.importorskip("laspy")
    from npsr.pipeline import file_normals
    from npsr.io import write_las
    rng = np.random.default_rng(3)
    g = rng.uniform(-1, 1, (4000, 2))
    p = np.c_[g, 0.05 * np.sin(3 * g[:, 0])]
    sensors = np.c_[rng.uniform(-1, 1, (4000, 2)), np.full(4000, -2.0)]
    path = tmp_path / "scan.las"
    write_las(path, p, sensors)
    c = read_cloud_file(path)
    assert np.abs(c.points - p).max() < 1e-3 and np.abs(c.viewpoint - sensors).max() < 1e-5
    _, normals = file_normals(c, None, 16, scene=False)
    assert (normals[:, 2] < 0).all()


@pytest.mark.slow
def test_scenes_use_the_scene_model_unless_told_otherwise(tmp_path, capsys):
    p, _ = _three_shapes(6000)
    np.hstack([p, np.zeros((len(p), 1))]).astype("<f4").tofile(tmp_path / "scan.bin")
    args = ["reconstruct", str(tmp_path / "scan.bin"), "--estimate-normals", "--voxel-size", "0.05", "--window", "32",
            "--overlap", "8"]
    assert main([*args, "-o", str(tmp_path / "scene.ply")]) == 0
    assert "the scene model" in capsys.readouterr().out
    assert main([*args, "-o", str(tmp_path / "object.ply"), "--model", "object"]) == 0
    assert "the object model" in capsys.readouterr().out
    assert (tmp_path / "scene.ply").read_bytes() != (tmp_path / "object.ply").read_bytes()
    assert main([*args, "-o", str(tmp_path / "x.ply"), "--model", "scene", "--weights", "w.safetensors"]) == 2
    assert main([*args, "-o", str(tmp_path / "y.ply"), "--model", "object", "--method", "dpsr"]) == 2
    assert not (tmp_path / "x.ply").exists() and not (tmp_path / "y.ply").exists()


@pytest.mark.slow
def test_area_weights_and_the_scene_model_on_a_scanned_street():
    """A small street that no model trained on (a test seed), scanned by the virtual LiDAR, whose
    density falls with the range: the object model's surface is nearer the truth, both ways, with
    its normals weighted by area (as shipped) than without, and the scene model's nearer still."""
    from dataclasses import replace

    import torch
    from npsr.common.knn import knn
    from npsr.models.fno import FNO3d
    from npsr.normals.orientation import oriented_normals
    from npsr.reconstruct import Reconstructor
    from npsr.synthetic.scanner import spin_lidar, street_path
    from npsr.scenes.sliding import reconstruct_scene
    from npsr.synthetic.scans import TEST_SCENE_SEED0
    from npsr.synthetic.worlds import city_block
    torch.set_num_threads(2)
    world = city_block(TEST_SCENE_SEED0 + 50, 16.0)
    rng = np.random.default_rng(0)
    points, sensors = spin_lidar(world, street_path(world, 3), rng, azimuths=600)
    normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
    truth = world.surface(40000, rng)[0]
    truth = truth[knn(points, truth, max_distance=0.5)[0] < np.inf]      # the part a scan can see
    shipped = Reconstructor.load(model="object")
    assert shipped.cfg.area_k > 0
    plain = FNO3d(replace(shipped.cfg, area_k=0))
    plain.load_state_dict(shipped.model.state_dict())
    cd = {}
    for name, rec in (("object", shipped), ("unweighted", Reconstructor(plain)), ("scene", Reconstructor.load(model="scene"))):
        mesh = reconstruct_scene(rec, points, normals, 0.2, trim=3.0, progress=False)
        pred = trimesh.sample.sample_surface(mesh, 40000, seed=0)[0]
        cd[name] = 0.5 * (knn(truth, pred)[0].mean() + knn(pred, truth)[0].mean())
    assert cd["object"] < 0.85 * cd["unweighted"], cd
    assert cd["scene"] < 0.95 * cd["object"], cd


@pytest.mark.slow
def test_the_scene_model_beats_the_object_model_in_a_scanned_room():
    """A room that no model trained on, scanned from inside: the scene model's trimmed mesh is
    nearer the truth, both ways, than the object model's, and refining its vertices brings it nearer.
    Both fields read the points as dots, as both models were trained (the object model's tangent
    discs, npsr.field.discs, are a classical step the scene model does not take)."""
    from dataclasses import replace
    import torch
    from npsr.normals.orientation import oriented_normals
    from npsr.reconstruct import Reconstructor
    from npsr.scenes.sliding import reconstruct_scene
    from npsr.evaluation.scenes import SCENE_KINDS, make_test_scene, observed_surface, scene_scores
    torch.set_num_threads(2)
    _, points, sensors, (truth, _) = make_test_scene("room", 1_000_050)
    points, sensors = points[::2], sensors[::2]
    normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
    kind = SCENE_KINDS["room"]
    seen = observed_surface(truth, points, kind)

    def cd(model, refine):
        method = Reconstructor.load(model=model)
        method.cfg = replace(method.cfg, disc=0.0)
        method.refine = refine
        # the two models on the same windows (the scene model's default, 64 and 16, is its training window)
        mesh = reconstruct_scene(method, points, normals, 0.08, 96, 32, trim=3.0, progress=False)
        return scene_scores(mesh, truth, seen, kind)["cd_l1"]
    plain = {model: cd(model, False) for model in ("object", "scene")}  # the models' own fields
    assert plain["scene"] < 0.9 * plain["object"], plain
    assert cd("scene", True) < 0.8 * plain["scene"]  # the vertices onto the scan's tangent planes (npsr.meshing.refine)
