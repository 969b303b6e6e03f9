"""Hostile inputs (issue 52): headers that lie, ambiguous files, memory before work, misleading messages.

Each file is refused through the command line with exit 2 and one line naming the problem, fast
(within ``FAST`` seconds, before anything big is read: sparse files of 12 GiB cost nothing on disk),
or read as it was meant.
"""
import os
import signal
import struct
import time

import numpy as np
import pytest
import trimesh

from npsr import NpsrError
from npsr.cli import main
from npsr.common.checks import check_resolution
from npsr.io import read_cloud_file

from conftest import sphere_cloud

FAST = 2.0          # seconds a refusal may take
SPARSE = 12 << 30   # bytes of a sparse file


class _TooSlow(Exception):
    pass


def _refused(capsys, argv, words, seconds=FAST):
    """``npsr`` ``argv`` exits 2 with one ``npsr: error:`` line holding ``words``, within ``seconds``
    (an alarm stops a run that would hang, so that the test fails instead)."""
    def _alarm(signum, frame):
        raise _TooSlow()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, 10 * seconds + 10)
    start = time.perf_counter()
    try:
        code = main([str(a) for a in argv])
    except _TooSlow:
        pytest.fail(f"{argv} still ran after {10 * seconds + 10} s")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    took = time.perf_counter() - start
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("npsr: error: "), (code, err)
    assert all(w in err[0] for w in ([words] if isinstance(words, str) else words)), err[0]
    assert took < seconds, (took, err[0])
    return err[0]


def _cli(path, tmp_path, *extra):
    return ["reconstruct", path, "-o", tmp_path / "m.ply", "--method", "dpsr", "--resolution", "32", *extra]


def _sparse(path, head: bytes):
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(SPARSE)
    return path


PCD = "VERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\nWIDTH {w}\nHEIGHT 1\nPOINTS {n}\nDATA {mode}\n"


def _pcd_head(fields="x y z normal_x normal_y normal_z", w=100, n=100, mode="binary"):
    k = len(fields.split())
    return PCD.format(fields=fields, sizes=" ".join(["4"] * k), types=" ".join(["F"] * k), counts=" ".join(["1"] * k),
                      w=w, n=n, mode=mode).encode()


def _oriented(n=100):
    p, nrm = sphere_cloud(n)
    return np.hstack([p, nrm]).astype("<f4")


# ---- headers that lie -------------------------------------------------------------------------------

def test_pcd_width_that_is_not_points_is_refused(tmp_path, capsys):
    a = _oriented(200)
    (tmp_path / "w.pcd").write_bytes(_pcd_head(w=200, n=100) + a.tobytes())  # 200 points, POINTS 100: half dropped before
    _refused(capsys, _cli(tmp_path / "w.pcd", tmp_path), ["WIDTH 200", "POINTS 100"])


def test_pcd_data_of_more_points_than_its_header_is_refused(tmp_path, capsys):
    a = _oriented(200)
    (tmp_path / "more.pcd").write_bytes(_pcd_head(w=100, n=100) + a.tobytes())
    _refused(capsys, _cli(tmp_path / "more.pcd", tmp_path), ["claims 100 points", "room for 200"])


def test_pcd_field_named_twice_is_refused_but_pcl_padding_is_read(tmp_path, capsys):
    a = _oriented()
    (tmp_path / "dup.pcd").write_bytes(_pcd_head("x y z x normal_y normal_z") + a.tobytes())
    _refused(capsys, _cli(tmp_path / "dup.pcd", tmp_path), "'x' twice")
    pad = np.hstack([a[:, :3], np.zeros((100, 1), "<f4"), a[:, 3:], np.zeros((100, 1), "<f4")])
    (tmp_path / "pad.pcd").write_bytes(_pcd_head("x y z _ normal_x normal_y normal_z _") + pad.tobytes())
    c = read_cloud_file(tmp_path / "pad.pcd")
    assert np.allclose(c.points, a[:, :3]) and np.allclose(c.normals, a[:, 3:])


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian"])
def test_ply_property_named_twice_is_refused(tmp_path, capsys, encoding):
    a = _oriented()
    rows = np.hstack([a[:, :3], a[:, :1], a[:, 3:]])
    head = ("ply\nformat {}\nelement vertex 100\n".format(encoding)
            + "".join(f"property float {k}\n" for k in ("x", "y", "z", "x", "nx", "ny", "nz")) + "end_header\n").encode()
    body = ("\n".join(" ".join(f"{v:.7g}" for v in r) for r in rows) + "\n").encode() if encoding == "ascii" else rows.tobytes()
    (tmp_path / "dup.ply").write_bytes(head + body)  # ascii: read with shifted columns before
    _refused(capsys, _cli(tmp_path / "dup.ply", tmp_path), ["'x' twice"])


@pytest.mark.parametrize("rows", [60, 140])
def test_ascii_ply_rows_must_be_its_vertex_count(tmp_path, capsys, rows):
    a = _oriented(rows)
    head = ("ply\nformat ascii 1.0\nelement vertex 100\n"
            + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n")
    (tmp_path / "rows.ply").write_text(head + "\n".join(" ".join(f"{v:.7g}" for v in r) for r in a) + "\n\n")
    _refused(capsys, _cli(tmp_path / "rows.ply", tmp_path), ["claims 100 points", f"but {6 * rows} numbers"])  # read before


def test_other_header_lies_are_refused(tmp_path, capsys):
    m = trimesh.creation.icosphere(subdivisions=1)
    off = "OFF\n# made by hand\n100 0 0\n" + "".join(" ".join(f"{x:.20f}" for x in v) + "\n" for v in m.vertices[:30])
    (tmp_path / "nv.off").write_text(off)  # long numbers: room for 100 vertices, but 30 of them
    _refused(capsys, _cli(tmp_path / "nv.off", tmp_path), ["claims 100 vertices", "but 90 numbers"])
    glued = "OFF%d %d 0\n" % (len(m.vertices), len(m.faces)) + "".join(" ".join(map(str, v)) + "\n" for v in m.vertices) \
        + "".join("3 %d %d %d\n" % tuple(f) for f in m.faces)  # the count glued on (as trimesh reads it): read
    (tmp_path / "glued.off").write_text(glued)
    assert len(read_cloud_file(tmp_path / "glued.off", samples=500).points) == 500
    split = glued.replace("3 %d %d %d\n" % tuple(m.faces[0]), "3 %d\n%d\n%d\n" % tuple(m.faces[0]))
    (tmp_path / "split.off").write_text(split)  # a face over three lines: trimesh reads no faces (a cloud before)
    with pytest.raises(NpsrError, match=f"claims {len(m.faces)} faces, but {len(m.faces) - 3} triangles could be read"):
        read_cloud_file(tmp_path / "split.off")
    (tmp_path / "twice.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nelement vertex 1\n"
                                        "property float y\nend_header\n0\n1\n")
    _refused(capsys, _cli(tmp_path / "twice.ply", tmp_path), "element 'vertex' twice")
    m.export(tmp_path / "m.glb")
    raw = bytearray((tmp_path / "m.glb").read_bytes())
    struct.pack_into("<I", raw, 12, 10 ** 8)  # the JSON chunk's length
    (tmp_path / "chunk.glb").write_bytes(raw)
    _refused(capsys, _cli(tmp_path / "chunk.glb", tmp_path), "GLB chunk at byte 12 claims 100000000 bytes")
    p, n = sphere_cloud(100)
    (tmp_path / "u16.xyz").write_bytes(("x y z nx ny nz\n" + "".join(f"{r}\n" for r in np.hstack([p, n]).tolist())).encode("utf-16"))
    _refused(capsys, _cli(tmp_path / "u16.xyz", tmp_path), "UTF-16")


def test_xyzrgb_of_pure_primaries_is_colours_and_xyzn_of_rough_positive_normals_is_normals(tmp_path, capsys):
    p, _ = sphere_cloud(300)
    rgb = np.eye(3)[np.arange(300) % 3]  # unit vectors, so read as normals before
    np.savetxt(tmp_path / "c.xyzrgb", np.hstack([p, rgb]))
    c = read_cloud_file(tmp_path / "c.xyzrgb")
    assert c.normals is None and np.array_equal(c.colors, (rgb * 255).astype(np.uint8))
    octant = np.abs(sphere_cloud(300, seed=1)[1]) * np.linspace(0.95, 1.05, 300)[:, None]  # positive, roughly unit
    np.savetxt(tmp_path / "n.xyzn", np.hstack([p, octant]))
    c = read_cloud_file(tmp_path / "n.xyzn")
    assert c.colors is None and np.allclose(c.normals, octant)  # read as colours before
    np.savetxt(tmp_path / "seven.xyzrgb", np.hstack([p, rgb, rgb[:, :1]]))
    _refused(capsys, _cli(tmp_path / "seven.xyzrgb", tmp_path), ["6 numbers a line", "this one 7"])
    np.savetxt(tmp_path / "neg.xyzrgb", np.hstack([p, -rgb]))
    _refused(capsys, _cli(tmp_path / "neg.xyzrgb", tmp_path), ["colours in [0, 1] or [0, 255]", ".xyzn"])


def test_text_column_named_twice_is_refused(tmp_path, capsys):
    p, n = sphere_cloud(100)
    np.savetxt(tmp_path / "dup.txt", np.hstack([p, n]), header="x y z x ny nz", comments="")
    _refused(capsys, _cli(tmp_path / "dup.txt", tmp_path), "'x' twice")


def _las(tmp_path, name="c.las", n=1000, version="1.4", fmt=6):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.scales = [1e-4] * 3
    las = laspy.LasData(header)
    p, _ = sphere_cloud(n)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    las.write(str(tmp_path / name))
    return bytearray((tmp_path / name).read_bytes())


@pytest.mark.parametrize("where, fmt, value, words", [
    (247, "<Q", 698_000_000, "claims 698000000 points"),        # the point count of LAS 1.4
    (247, "<Q", 500, ["claims 500 points", "room for 1000"]),   # fewer than it holds: half dropped before
    (100, "<I", 698_000_000, "variable length records"),        # the VLR count: laspy read them for minutes before
    (243, "<I", 698_000_000, "extended records")])
def test_las_counts_that_the_file_cannot_hold_are_refused(tmp_path, capsys, where, fmt, value, words):
    raw = _las(tmp_path)
    struct.pack_into(fmt, raw, where, value)
    (tmp_path / "lie.las").write_bytes(raw)
    _refused(capsys, _cli(tmp_path / "lie.las", tmp_path, "--estimate-normals"), words)


def test_laz_vlr_count_lie_is_refused(tmp_path, capsys):
    raw = _las(tmp_path, "c.laz", version="1.2", fmt=3)
    struct.pack_into("<I", raw, 100, 698_000_000)
    (tmp_path / "lie.laz").write_bytes(raw)
    _refused(capsys, _cli(tmp_path / "lie.laz", tmp_path, "--estimate-normals"), "variable length records")


def test_mesh_and_array_counts_are_checked_against_the_size(tmp_path, capsys):
    m = trimesh.creation.icosphere(subdivisions=2)
    m.export(tmp_path / "m.stl")
    raw = bytearray((tmp_path / "m.stl").read_bytes())
    struct.pack_into("<I", raw, 80, 10)
    (tmp_path / "lie.stl").write_bytes(raw)  # "holds no points" before
    _refused(capsys, _cli(tmp_path / "lie.stl", tmp_path), "claims 10 triangles")
    (tmp_path / "lie.off").write_text("OFF\n100000000 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    _refused(capsys, _cli(tmp_path / "lie.off", tmp_path), "claims 100000000 vertices")
    with open(tmp_path / "short.npy", "wb") as f:  # a header of 50 rows before 100: half dropped before
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (50, 6)})
        f.write(_oriented().tobytes())
    _refused(capsys, _cli(tmp_path / "short.npy", tmp_path), "claims 50 points")
    m.export(tmp_path / "m.glb")
    raw = bytearray((tmp_path / "m.glb").read_bytes())
    struct.pack_into("<I", raw, 8, len(raw) * 1000)
    (tmp_path / "lie.glb").write_bytes(raw)
    _refused(capsys, _cli(tmp_path / "lie.glb", tmp_path), "GLB header says")


# ---- memory before work ---------------------------------------------------------------------------

SPARSE_HEADS = {"pcd": _pcd_head("x y z", 10, 10), "ascii.pcd": _pcd_head("x y z", 10, 10, "ascii"),
                "ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
                       b"property float z\nend_header\n",
                "ascii.ply": b"ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
                             b"property float z\nend_header\n",
                "xyz": b"0 0 0 0 0 1\n", "csv": b"x,y,z\n", "off": b"OFF\n3 1 0\n", "obj": b"v 0 0 0\n",
                "stl": b"solid x\n", "npy": b"", "las": b"", "glb": b""}


@pytest.mark.parametrize("name", sorted(SPARSE_HEADS))
def test_a_sparse_12_gib_file_is_refused_at_once(tmp_path, capsys, name):
    path = _sparse(tmp_path / f"s.{name}", SPARSE_HEADS[name])
    _refused(capsys, _cli(path, tmp_path), "cannot read")


def test_a_sparse_12_gib_kitti_scan_is_refused_by_the_budget(tmp_path, capsys):
    path = _sparse(tmp_path / "s.bin", b"")
    _refused(capsys, _cli(path, tmp_path, "--estimate-normals", "--max-memory", "8"), ["claims 805306368 points", "8.0 GiB"])


def test_a_text_line_over_64_kib_is_refused(tmp_path, capsys):
    (tmp_path / "long.xyz").write_bytes(b"0 0 0\n" + b"1" * (1 << 20) + b"\n0 0 1\n")
    _refused(capsys, _cli(tmp_path / "long.xyz", tmp_path), "over 65536 bytes long")


def test_text_lines_are_costed_before_they_are_parsed(tmp_path, capsys, monkeypatch):
    import npsr.io.text as text
    monkeypatch.setattr(text, "SCAN_CHUNK", 1 << 12)  # the count is checked chunk by chunk, as it grows
    p, n = sphere_cloud(100000)  # 100 000 points of POINT_BYTES: 0.15 GiB, and the grid 0.1 GiB
    np.savetxt(tmp_path / "c.xyz", np.hstack([p, n]), fmt="%.5f")
    _refused(capsys, _cli(tmp_path / "c.xyz", tmp_path, "--max-memory", "0.12"), ["lines, so up to", "--max-memory"])


def test_mesh_samples_are_costed_before_they_are_drawn(tmp_path, capsys):
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "sphere.ply")
    _refused(capsys, _cli(tmp_path / "sphere.ply", tmp_path, "--samples", "100000000"),
             ["drawing 100000000 samples", "--samples"])


def test_a_grid_refusal_names_the_points_when_they_are_the_cost():
    with pytest.raises(NpsrError, match=r"GiB of it for the points\) .*; use fewer points$"):
        check_resolution(64, 0, 0, 1, budget=1.0, points=10 ** 6)
    with pytest.raises(NpsrError, match=r"use `resolution` \d+ or lower, or `voxel_size`"):
        check_resolution(1024, 0, 0, 1, budget=1.0, points=10 ** 3)


# ---- messages that mislead ------------------------------------------------------------------------

@pytest.mark.parametrize("ext", ["ply", "obj", "off"])
def test_a_mesh_with_a_nan_vertex_says_so(tmp_path, capsys, ext):
    m = trimesh.creation.icosphere(subdivisions=2)
    v = m.vertices.copy()
    v[5] = np.nan
    trimesh.Trimesh(v, m.faces, process=False).export(tmp_path / f"nan.{ext}")  # "no normals" before
    _refused(capsys, _cli(tmp_path / f"nan.{ext}", tmp_path), ["1 NaN or infinite vertices", "vertex 5"])


def test_a_mesh_of_zero_area_faces_says_so(tmp_path, capsys):
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\n" + "f 1 2 3\n" * 20)  # "no normals" before
    _refused(capsys, _cli(tmp_path / "flat.obj", tmp_path), "20 faces all have zero area")


def test_a_nan_row_of_a_text_cloud_is_named_not_taken_for_colours(tmp_path, capsys):
    p, n = sphere_cloud(100)
    a = np.hstack([p, n])
    a[7, 4] = np.nan
    np.savetxt(tmp_path / "c.xyz", a)  # "no normals" before: the NaN made the normals look like colours
    _refused(capsys, _cli(tmp_path / "c.xyz", tmp_path), "normals contain NaN or inf (1 points)")


def test_a_text_cloud_after_100_comment_lines_is_read(tmp_path):
    p, n = sphere_cloud(100)
    np.savetxt(tmp_path / "c.txt", np.hstack([p, n]), header="\n".join(["made by hand"] * 100))  # "holds no points" before
    c = read_cloud_file(tmp_path / "c.txt")
    assert np.allclose(c.points, p) and np.allclose(c.normals, n)


def test_a_weights_or_input_link_to_dev_zero_is_not_a_regular_file(tmp_path, capsys):
    os.symlink("/dev/zero", tmp_path / "w.safetensors")
    os.symlink("/dev/zero", tmp_path / "zero.ply")
    p, n = sphere_cloud(100)
    np.savez(tmp_path / "c.npz", points=p, normals=n)
    _refused(capsys, ["reconstruct", tmp_path / "c.npz", "-o", tmp_path / "m.ply", "--weights", tmp_path / "w.safetensors"],
             ["weights file", "not a regular file", "symbolic link"])  # "not found" before
    _refused(capsys, _cli(tmp_path / "zero.ply", tmp_path), ["not a regular file", "device"])


def test_noff_vertex_normals_are_the_normals_of_its_cloud(tmp_path, capsys):
    p, n = sphere_cloud(300)
    n = -n  # pointing in: the file's normals are read, not guessed
    (tmp_path / "c.off").write_text("NOFF\n# a comment\n300 0 0\n" + "\n".join(" ".join(f"{v:.9g}" for v in r)
                                                                          for r in np.hstack([p, n])) + "\n")
    c = read_cloud_file(tmp_path / "c.off")
    assert np.allclose(c.points, p) and np.allclose(c.normals, n)  # no normals before
    m = trimesh.creation.icosphere(subdivisions=1)
    for name, faces in (("bad.off", []), ("badmesh.off", m.faces)):  # 3 numbers a vertex under NOFF: a mesh was read before
        (tmp_path / name).write_text(f"NOFF\n{len(m.vertices)} {len(faces)} 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in m.vertices)
                                     + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces))
        with pytest.raises(NpsrError, match="NOFF vertex line holds x y z nx ny nz"):
            read_cloud_file(tmp_path / name)
