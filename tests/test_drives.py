"""Drives: the layouts on disk (npsr.io.drives), their fusion with each point's sensor (npsr.scenes.drive),
and ``npsr reconstruct DRIVE_FOLDER``."""
from __future__ import annotations

import numpy as np
import pytest

from npsr.errors import NpsrError
from npsr.io.drives import find_drive, parse_frames, read_calib, read_poses, write_kitti_drive
from npsr.scenes.drive import fuse_drive
from npsr.synthetic.drive import KITTI_TR, generate_drive


def _rot(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(angle: float, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _rot(angle), t
    return m


def _kitti_line(m: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in m[:3].ravel())


@pytest.fixture(scope="module")
def tiny_drive():
    """A 4-frame 16-beam drive along a 30 m street, in its sensors' frames, with its poses."""
    return generate_drive(3, frames=4, size=30.0, beams=16, azimuths=300)


def test_kitti_layout_round_trip(tmp_path, tiny_drive):
    """A KITTI sequence folder with calib.txt: world = pose . Tr . p, the sensor at pose . Tr . 0."""
    _, frames, poses = tiny_drive
    write_kitti_drive(tmp_path / "seq", frames, poses, KITTI_TR)
    cam = read_poses(tmp_path / "seq" / "poses.txt")
    assert np.allclose(cam[0] @ read_calib(tmp_path / "seq" / "calib.txt"), poses[0], atol=1e-7)
    drive = find_drive(tmp_path / "seq")
    assert drive.layout == "KITTI odometry layout with calib.txt" and len(drive) == 4
    assert [p.name for p in drive.frames] == ["000000.bin", "000001.bin", "000002.bin", "000003.bin"]
    assert np.allclose(drive.sensor_to_world, poses, atol=1e-7)
    assert np.allclose(drive.sensors(), poses[:, :3, 3], atol=1e-7)


def test_kitti_benchmark_tree_finds_poses_and_frames(tmp_path, tiny_drive):
    """dataset/sequences/NN with its poses in dataset/poses/NN.txt, as the benchmark ships them; frames 1:4:2."""
    _, frames, poses = tiny_drive
    seq = tmp_path / "dataset" / "sequences" / "07"
    write_kitti_drive(seq, frames, poses)
    (tmp_path / "dataset" / "poses").mkdir()
    (seq / "poses.txt").rename(tmp_path / "dataset" / "poses" / "07.txt")
    drive = find_drive(seq, frames="1:4:2")
    assert drive.layout == "KITTI odometry layout" and drive.poses_path.name == "07.txt"
    assert [p.name for p in drive.frames] == ["000001.bin", "000003.bin"]
    assert np.allclose(drive.sensor_to_world, poses[[1, 3]], atol=1e-7)


def test_folder_of_ply_frames_natural_order_and_tum_poses(tmp_path):
    """PLY frames named frame_2 .. frame_10 sort as numbers; a TUM poses file (time x y z qx qy qz qw) given."""
    import trimesh
    names = ["frame_10.ply", "frame_2.ply", "frame_9.ply"]
    for i, name in enumerate(names):
        trimesh.PointCloud(np.random.default_rng(i).normal(size=(20, 3))).export(tmp_path / name)
    half = np.sqrt(0.5)  # 90 degrees about z
    (tmp_path / "traj.tum").write_text("# time x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n0.1 1 2 3 0 0 0 1\n\n"
                                       f"0.2 4 5 6 0 0 {half} {half}\n")
    drive = find_drive(tmp_path, poses=tmp_path / "traj.tum")
    assert [p.name for p in drive.frames] == ["frame_2.ply", "frame_9.ply", "frame_10.ply"]
    assert drive.layout == "folder of .ply frames"
    assert np.allclose(drive.sensor_to_world[2, :3, :3], _rot(np.pi / 2)) and np.allclose(drive.sensors()[2], (4, 5, 6))


def test_poses_of_16_numbers(tmp_path):
    m = _pose(0.3, (1, 2, 3))
    (tmp_path / "p.txt").write_text(" ".join(f"{v:.12g}" for v in m.ravel()) + "\n")
    assert np.allclose(read_poses(tmp_path / "p.txt")[0], m)


@pytest.mark.parametrize("text, message", [
    ("1 2 3 4 5 6 7 8 9 10 11\n", "line 1: 11 numbers; a pose is 12"),
    (_kitti_line(np.eye(4)) + "\n1 0 0 0 0 1 0 0 0 0 1 x\n", "line 2: 'x' is not a number"),
    (_kitti_line(np.eye(4)) + "\n" + _kitti_line(_pose(0, (0, 0, 0))).replace("1.000000000e+00", "2.0", 1) + "\n",
     "line 2: the rotation is not orthonormal"),
    ("-1 0 0 0 0 1 0 0 0 0 1 0\n", "line 1: the rotation is a reflection"),
    (_kitti_line(np.eye(4)) + "\n" + " ".join(["0"] * 7 + ["1"] + ["0"] * 4 + ["0", "0", "0", "1"]) + "\n",
     "line 2: 16 numbers where the lines before have 12"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 2\n", "the last row of a 4x4 pose must be 0 0 0 1"),
    ("0 1 2 3 0 0 0 0\n", "line 1: the quaternion qx qy qz qw is zero"),
    ("1 0 0 nan 0 1 0 0 0 0 1 0\n", "line 1: a value is not finite"),
    ("# nothing\n\n", "holds no pose"),
])
def test_bad_poses_are_one_line_errors(tmp_path, text, message):
    (tmp_path / "poses.txt").write_text(text)
    with pytest.raises(NpsrError, match=message) as e:
        read_poses(tmp_path / "poses.txt")
    assert "\n" not in str(e.value) and str(tmp_path / "poses.txt") in str(e.value)


def test_binary_poses_file_is_refused(tmp_path):
    (tmp_path / "poses.txt").write_bytes(b"\xff\xfe\x00\x01" * 10)
    with pytest.raises(NpsrError, match="not text"):
        read_poses(tmp_path / "poses.txt")


def _bin_frames(folder, count: int, points: int = 30):
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    for i in range(count):
        a = np.random.default_rng(i).normal(size=(points, 4)).astype("<f4")
        (folder / "velodyne" / f"{i:06d}.bin").write_bytes(a.tobytes())


def test_bad_layouts_are_one_line_errors(tmp_path):
    with pytest.raises(NpsrError, match="drive folder not found"):
        find_drive(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(NpsrError, match=r"no frames \(.bin, .ply, .pcd\) in .*empty, nor a velodyne/ folder"):
        find_drive(tmp_path / "empty")
    seq = tmp_path / "seq"
    _bin_frames(seq, 3)
    with pytest.raises(NpsrError, match=r"no poses for the 3 frames of .*seq \(looked for .*poses.txt.*\): give `poses`"):
        find_drive(seq)
    (seq / "poses.txt").write_text("\n".join([_kitti_line(np.eye(4))] * 2) + "\n")
    with pytest.raises(NpsrError, match=r"3 frames in .*velodyne but 2 poses in .*poses.txt: one pose a frame"):
        find_drive(seq)
    (seq / "poses.txt").write_text("\n".join([_kitti_line(np.eye(4))] * 3) + "\n")
    (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(NpsrError, match="calib.txt has no 'Tr:' line"):
        find_drive(seq)
    (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(NpsrError, match="calib.txt line 2: Tr has 11 numbers"):
        find_drive(seq)
    (seq / "calib.txt").unlink()
    with pytest.raises(NpsrError, match="`frames` '5:9' selects none of the 3 frames"):
        find_drive(seq, frames="5:9")
    (seq / "velodyne" / "000003.ply").write_text("ply\n")
    with pytest.raises(NpsrError, match="mixes frames of .bin and .ply"):
        find_drive(seq)


def test_frames_slices():
    assert parse_frames(None) == slice(None)
    assert parse_frames("0:100:5") == slice(0, 100, 5)
    assert parse_frames(":10") == slice(None, 10) and parse_frames("3") == slice(3, 4) and parse_frames("-1") == slice(-1, None)
    for bad in ("a:b", "1:2:3:4", "1.5", "", "0:10:0", "0:10:-1"):
        with pytest.raises(NpsrError, match="`frames`"):
            parse_frames(bad)


def test_bad_frame_is_named(tmp_path):
    seq = tmp_path / "seq"
    _bin_frames(seq, 2)
    (seq / "velodyne" / "000001.bin").write_bytes(b"\0" * 18)
    (seq / "poses.txt").write_text("\n".join([_kitti_line(np.eye(4))] * 2) + "\n")
    with pytest.raises(NpsrError, match=r"000001.bin: a KITTI .bin holds float32 x y z intensity \(16 bytes a point\)"):
        fuse_drive(find_drive(seq), 0.2)


def test_fused_points_keep_their_own_sensor(tmp_path):
    """Two frames see one wall point from the same side: merged, with the nearer frame's sensor. A third
    frame sees the wall from behind: its point stays apart, with its own sensor."""
    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    sensors = [(0.0, 0.0, 0.0), (5.0, 0.0, 0.0), (20.0, 0.0, 0.0)]
    wall = np.array([10.02, 0.01, 1.1])
    for i, s in enumerate(sensors):
        pose = _pose(0.5 * i, s)                                 # each frame turned otherwise
        local = (wall + (0.01 * i, 0, 0) - pose[:3, 3]) @ pose[:3, :3]
        a = np.c_[local[None], np.zeros((1, 1))].astype("<f4")
        (seq / "velodyne" / f"{i:06d}.bin").write_bytes(a.tobytes())
        with open(seq / "poses.txt", "a") as f:
            f.write(_kitti_line(pose) + "\n")
    cloud, summary = fuse_drive(find_drive(seq), 0.4)
    assert summary == {"frames": 3, "read": 3, "points": 2}
    order = np.argsort(cloud.viewpoint[:, 0])
    assert np.allclose(cloud.viewpoint[order], [sensors[1], sensors[2]])
    assert np.allclose(cloud.points[order[0]], wall + (0.005, 0, 0), atol=1e-5)   # the mean of frames 0 and 1
    assert np.allclose(cloud.points[order[1]], wall + (0.02, 0, 0), atol=1e-5)


def test_fused_drive_matches_the_frames_in_the_world(tmp_path, tiny_drive):
    """Each fused point lies within a merge cell of a frame point in the world, and its sensor is the
    sensor of a frame that saw a point within that cell."""
    from npsr.common.knn import knn
    _, frames, poses = tiny_drive
    write_kitti_drive(tmp_path, frames, poses, KITTI_TR)
    cloud, summary = fuse_drive(find_drive(tmp_path), 0.2)
    world = [f @ m[:3, :3].T + m[:3, 3] for f, m in zip(frames, poses)]
    assert summary["read"] == sum(map(len, frames)) and summary["points"] == len(cloud.points) < summary["read"]
    assert knn(np.concatenate(world), cloud.points)[0].max() < 0.1 * np.sqrt(3)
    frame_of = np.array([np.abs(poses[:, :3, 3] - s).sum(axis=1).argmin() for s in cloud.viewpoint])
    assert np.allclose(cloud.viewpoint, poses[frame_of, :3, 3])
    for f in range(len(frames)):  # the points that kept frame f's sensor: each within a cell of one of its points
        assert knn(world[f], cloud.points[frame_of == f])[0].max() < 0.1 * np.sqrt(3)


def test_fusion_refuses_a_drive_over_the_memory_budget(tmp_path, tiny_drive):
    _, frames, poses = tiny_drive
    write_kitti_drive(tmp_path, frames, poses)
    with pytest.raises(NpsrError, match=r"the first 4 of the drive's 4 frames merge to \d+ points at `voxel_size` 0.2, whose "
                                        r"reconstruction needs about .* GiB but the budget is 0.0 GiB \(`max_memory`\); use a larger"):
        fuse_drive(find_drive(tmp_path), 0.2, max_memory=0.01)   # each frame fits, the fused cloud not


def _npsr(*args, timeout: int = 300):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "npsr", *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_cli_reconstructs_a_drive(tmp_path, tiny_drive):
    """``npsr reconstruct DRIVE -o mesh.ply --voxel-size S``: frames fused in the world, normals estimated
    towards each point's sensor, one scene mesh on the street's surfaces."""
    import trimesh
    from npsr.common.knn import knn
    _, frames, poses = tiny_drive
    write_kitti_drive(tmp_path / "seq", frames, poses, KITTI_TR)
    r = _npsr("reconstruct", tmp_path / "seq", "-o", tmp_path / "drive.ply", "--voxel-size", 0.4, "--window", 32, "--overlap", 8,
              "--frames", "0:4:2", "--timings")
    assert r.returncode == 0, r.stderr
    assert "read" in r.stderr and "network" in r.stderr and "since the process started" in r.stderr
    mesh = trimesh.load(tmp_path / "drive.ply", process=False)
    world = np.concatenate([f @ m[:3, :3].T + m[:3, 3] for f, m in zip(frames[0:4:2], poses[0:4:2])])
    assert len(mesh.faces) > 1000
    assert np.percentile(knn(world, mesh.vertices)[0], 90) < 3 * 0.4   # on the scanned surfaces (16 beams: rings apart)
    assert knn(mesh.vertices, world)[0].mean() < 0.5 * 0.4            # and covering them, within half a voxel


@pytest.mark.parametrize("extra, message", [
    ((), "is a folder, read as a drive of frames: a drive is a scene, so add --voxel-size"),
    (("--voxel-size", "0.4", "--viewpoint", "0,0,0"), "--viewpoint does not apply to a drive"),
    (("--voxel-size", "0.4", "--frames", "x"), "--frames must be A:B:STEP"),
    (("--voxel-size", "0.4", "--poses", "missing.txt"), "poses file not found: missing.txt"),
])
def test_cli_drive_errors_are_one_line(tmp_path, tiny_drive, extra, message):
    _, frames, poses = tiny_drive
    write_kitti_drive(tmp_path / "seq", frames, poses)
    r = _npsr("reconstruct", tmp_path / "seq", "-o", tmp_path / "drive.ply", *extra, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.stderr
    assert not (tmp_path / "drive.ply").exists()


def test_cli_poses_without_a_drive_is_refused(tmp_path):
    np.savez(tmp_path / "c.npz", points=np.random.default_rng(0).normal(size=(100, 3)))
    r = _npsr("reconstruct", tmp_path / "c.npz", "-o", tmp_path / "m.ply", "--poses", "p.txt", timeout=120)
    assert r.returncode == 2 and "--poses is for a drive (a folder of frames)" in r.stderr, r.stderr


@pytest.mark.slow
def test_a_drive_and_its_fused_cloud_with_per_point_sensors_give_one_mesh(tmp_path, tiny_drive):
    """The fused drive written as an NPZ with ``viewpoints`` (one sensor a point) and read back with
    --estimate-normals is the same reconstruction, byte for byte: per-point sensors orient and trim alike."""
    _, frames, poses = tiny_drive
    write_kitti_drive(tmp_path / "seq", frames, poses)
    cloud, _ = fuse_drive(find_drive(tmp_path / "seq"), 0.4)
    np.savez(tmp_path / "fused.npz", points=cloud.points, viewpoints=cloud.viewpoint)
    common = ("--voxel-size", 0.4, "--window", 32, "--overlap", 8, "--threads", 1, "--max-memory", 4)  # nothing from the machine's load
    drive = _npsr("reconstruct", tmp_path / "seq", "-o", tmp_path / "drive.ply", *common)
    fused = _npsr("reconstruct", tmp_path / "fused.npz", "-o", tmp_path / "fused.ply", "--estimate-normals", *common)
    assert drive.returncode == 0 and fused.returncode == 0, drive.stderr + fused.stderr
    assert (tmp_path / "drive.ply").read_bytes() == (tmp_path / "fused.ply").read_bytes()


def test_a_test_drive_is_fused_as_the_command_fuses_it(monkeypatch):
    """`npsr bench --scenes drive`: the frames written as a KITTI drive and fused from the folder, each
    point with its own frame's sensor, fewer points than the frames hold."""
    from npsr.evaluation import scenes
    monkeypatch.setattr(scenes, "DRIVE_FRAMES", 3)
    world, points, sensors = scenes.drive_scan(1_000_000, 0.2)
    street, frames, poses = generate_drive(1_000_000, frames=3)
    assert points.shape == sensors.shape and len(points) < sum(map(len, frames))
    assert np.allclose(np.unique(sensors, axis=0), np.unique(poses[:, :3, 3], axis=0), atol=1e-6)
    assert np.allclose(world.bounds, street.bounds)
