"""Open surfaces (npsr.meshing.trim): a room scanned from inside comes out without slabs behind its walls."""
import numpy as np
import pytest
import trimesh

from npsr.errors import OpenCloudWarning

from npsr.methods import make_method
from npsr.meshing.trim import point_distance


def _room(count=20000, seed=0):
    """Points on the floor and four walls of a 4 x 3 x 2.5 room (no ceiling), normals into the room."""
    rng = np.random.default_rng(seed)
    size = np.array([4.0, 3.0, 2.5])
    faces = [(2, 0.0, 1.0), (0, 0.0, 1.0), (0, 1.0, -1.0), (1, 0.0, 1.0), (1, 1.0, -1.0)]  # axis, side, normal sign
    p = rng.uniform(0, 1, (count, 3)) * size
    which = rng.integers(len(faces), size=count)
    n = np.zeros((count, 3))
    for i, (axis, side, sign) in enumerate(faces):
        m = which == i
        p[m, axis] = side * size[axis]
        n[m, axis] = sign
    return p, n


def test_a_room_from_inside_has_no_slabs_when_trimmed(tmp_path):
    p, n = _room()
    dpsr = make_method("dpsr")
    dpsr.fix_orientation = False                               # the scanner's normals, into the room
    with pytest.warns(OpenCloudWarning, match="looks open"):   # the closed mesh caps the room
        closed = dpsr.reconstruct(p, n, 64)
    voxel = float(np.ptp(p, axis=0).max()) / (dpsr.extent * 64)
    far = lambda mesh: (point_distance(mesh.triangles_center, p, voxel) > 3).mean()
    assert closed.is_watertight and far(closed) > 0.1          # the slabs behind the walls
    room = dpsr.reconstruct(p, n, 64, trim=3)
    assert not room.is_watertight and far(room) <= 0.01
    d = point_distance(p[::20], trimesh.sample.sample_surface(room, 50000, seed=0)[0], voxel)
    assert np.percentile(d, 99) < 1.5                          # and every wall is still there
    assert room.vertex_attributes["point_distance"].shape == (len(room.vertices),)


def test_trim_from_the_command_line_writes_point_distance(tmp_path):
    import subprocess
    import sys

    from npsr.io import write_cloud_ply
    p, n = _room(8000)
    src, out = tmp_path / "room.ply", tmp_path / "mesh.ply"
    write_cloud_ply(p, n, src)
    r = subprocess.run([sys.executable, "-m", "npsr", "reconstruct", str(src), "-o", str(out), "--method", "dpsr",
                        "--resolution", "48", "--trim", "3", "--keep-orientation"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    mesh = trimesh.load(out, process=False)
    assert b"property float point_distance" in out.read_bytes()[:400]
    assert len(mesh.faces) > 1000 and not mesh.is_watertight


def test_trimmed_windows_leave_no_cap_under_a_scanned_floor():
    """Where the meshed blocks end, a closed mesh is capped; trimmed, the cap lies beyond the trim
    and goes with it: nothing is left under the floor of a room scanned from inside."""
    from npsr.normals.orientation import oriented_normals
    from npsr.reconstruct import DPSR
    from npsr.scenes.sliding import reconstruct_scene
    from npsr.synthetic.scans import scan_room
    _, p, s = scan_room(0)
    p, s = p[::4], s[::4]
    n = oriented_normals(p, 16, viewpoint=s, scene=True)
    voxel = 0.1
    mesh = reconstruct_scene(DPSR(), p, n, voxel, window=32, overlap=8, trim=3.0, progress=False)
    z = mesh.triangles_center[:, 2]
    assert (np.abs(z) < voxel).mean() > 0.1                         # the floor is there
    assert (z < -1.5 * voxel).mean() < 0.05                         # and no sheet below it (a cap: 0.13)


def _sphere(count, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(count, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p, p.copy()


def test_an_open_cloud_is_warned_of_and_a_closed_one_is_not():
    """A half sphere (one side of an object, as one scan sees it) comes back capped: a warning says
    so and names the trim. A whole sphere, sparse or saved twice over, and a trimmed mesh get none."""
    import warnings

    from npsr.meshing.trim import unsupported_share
    dpsr = make_method("dpsr")
    p, n = _sphere(4000)
    half = p[:, 2] > 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        capped = dpsr.reconstruct(p[half], n[half], 48)
    open_warnings = [w for w in caught if issubclass(w.category, OpenCloudWarning)]
    assert len(open_warnings) == 1 and "`trim=3`" in str(open_warnings[0].message)
    assert unsupported_share(capped.vertices, capped.faces, p[half], 1 / 48) > 0.2
    for q, m, trim in ((p, n, None), (p[:300], n[:300], None), (np.vstack([p, p]), np.vstack([n, n]), None),
                       (p[half], n[half], 3)):
        with warnings.catch_warnings():
            warnings.simplefilter("error", OpenCloudWarning)
            mesh = dpsr.reconstruct(q, m, 48, trim=trim)
        assert len(mesh.faces)


def test_the_open_cloud_warning_names_the_flag_on_the_command_line(tmp_path):
    import subprocess
    import sys
    p, n = _sphere(3000)
    src = tmp_path / "half.xyz"
    np.savetxt(src, np.hstack([p, n])[p[:, 2] > 0])
    r = subprocess.run([sys.executable, "-m", "npsr", "reconstruct", str(src), "-o", str(tmp_path / "m.ply"),
                        "--method", "dpsr", "--resolution", "48"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    line = [s for s in r.stderr.splitlines() if "looks open" in s]
    # an open cloud on one grid is trimmed by default: the warning says so and names the flag that keeps it closed
    assert len(line) == 1 and line[0].startswith("npsr: warning: ") and "kept only the surface within 3 voxels" in line[0]
    assert "--closed keeps the closed mesh" in line[0]
