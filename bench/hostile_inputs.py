"""Hostile inputs, as a user who tries to break npsr would make them, each run through the command line.

    python bench/hostile_inputs.py runs/hostile.md [--only CLASS ...] [--timeout 60] [--keep DIR]

``CASES`` is a list of (class, name, builder): a builder writes its files into a folder and returns
the arguments of ``python -m npsr``. Each case runs in its own process under a wall-clock timeout and
an address-space limit (``MEMORY_LIMIT``, so that a case that reads too much fails there and not on the
machine), and is counted as ``clean`` (exit 2 and one ``npsr: error:`` line), ``traceback`` (a
Python traceback, or an exit other than 0 and 2), ``hang`` (the timeout) or ``exit 0`` (a mesh from
an input that should have been refused). The report (Markdown) gives the counts per class and one
row per case: its outcome, seconds and the last line of stderr. Add cases by appending to ``CASES``.

Classes here (issue 52): ``header lies`` (counts a file cannot hold), ``ambiguous`` (files whose
meaning the extension or names must settle), ``memory`` (work or files the budget must refuse before
reading), ``messages`` (refusals that must name the real cause).
"""
from __future__ import annotations

import argparse
import os
import resource
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

MEMORY_LIMIT = 8 << 30      # bytes of address space a case may map
SPARSE = 12 << 30           # bytes of a sparse file
DPSR = ["--method", "dpsr", "--resolution", "32"]  # a quick method where the model is not what is tried


def _sphere(n=500, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * 0.5, v.copy()


def _rows(a, fmt="{:.6g}") -> str:
    return "".join(" ".join(fmt.format(x) for x in r) + "\n" for r in a)


def _run(path: Path, *extra: str) -> list[str]:
    return ["reconstruct", str(path), "-o", str(path.parent / "out.ply"), *DPSR, *extra]


def _sparse(path: Path, head: bytes, size: int = SPARSE) -> Path:
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(size)
    return path


# ---- PCD ------------------------------------------------------------------------------------------

def _pcd(fields="x y z normal_x normal_y normal_z", w=500, h=1, n=500, mode="binary", extra="", sizes=None, types=None,
         counts=None) -> bytes:
    k = len(fields.split())
    return (f"VERSION 0.7\nFIELDS {fields}\nSIZE {sizes or ' '.join(['4'] * k)}\nTYPE {types or ' '.join(['F'] * k)}\n"
            f"COUNT {counts or ' '.join(['1'] * k)}\nWIDTH {w}\nHEIGHT {h}\n{extra}POINTS {n}\nDATA {mode}\n").encode()


def _oriented(n=500) -> np.ndarray:
    p, nrm = _sphere(n)
    return np.hstack([p, nrm]).astype("<f4")


def _pcd_case(name, head_kwargs=None, body=None, points=500):
    def build(d: Path):
        a = _oriented(points)
        data = body(a) if body else a.tobytes()
        (d / f"{name}.pcd").write_bytes(_pcd(**(head_kwargs or {})) + data)
        return _run(d / f"{name}.pcd")
    return build


def _lzf_literal(raw: bytes) -> bytes:
    out = bytearray()
    for i in range(0, len(raw), 32):
        out += bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32]
    return bytes(out)


def _compressed(a: np.ndarray, usize=None, trailing=b"") -> bytes:
    raw = np.ascontiguousarray(a.T).tobytes()
    comp = _lzf_literal(raw)
    return struct.pack("<II", len(comp), len(raw) if usize is None else usize) + comp + trailing


def _pcd_no_data_line(d: Path):
    (d / "nodata.pcd").write_bytes(b"# " + b"c" * 100_000 + b"\n" + _pcd() + _oriented().tobytes())
    return _run(d / "nodata.pcd")


# ---- PLY ------------------------------------------------------------------------------------------

def _ply_head(count, encoding="binary_little_endian", props=("x", "y", "z", "nx", "ny", "nz"), faces=None, ptype="float"):
    head = f"ply\nformat {encoding} 1.0\nelement vertex {count}\n" + "".join(f"property {ptype} {k}\n" for k in props)
    if faces is not None:
        head += f"element face {faces}\nproperty list uchar int vertex_indices\n"
    return (head + "end_header\n").encode()


def _ply_case(name, count, rows=500, encoding="binary_little_endian", **kw):
    def build(d: Path):
        a = _oriented(rows)
        body = a.tobytes() if encoding != "ascii" else _rows(a).encode()
        (d / f"{name}.ply").write_bytes(_ply_head(count, encoding, **kw) + body)
        return _run(d / f"{name}.ply")
    return build


def _ply_raw(name, text: bytes):
    def build(d: Path):
        (d / f"{name}.ply").write_bytes(text)
        return _run(d / f"{name}.ply")
    return build


def _ply_faces_lie(d: Path):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=2)
    v = m.vertices.astype("<f4")
    f = np.empty(len(m.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, m.faces
    (d / "faces.ply").write_bytes(_ply_head(len(v), props=("x", "y", "z"), faces=10 ** 9) + v.tobytes() + f.tobytes())
    return _run(d / "faces.ply")


# ---- OFF, STL, GLB, OBJ ----------------------------------------------------------------------------

def _text_case(name, text: str, *extra: str):
    def build(d: Path):
        (d / name).write_text(text)
        return _run(d / name, *extra)
    return build


def _icosphere():
    import trimesh
    return trimesh.creation.icosphere(subdivisions=2)


def _off(nv=None, nf=None, keyword="OFF", vertex_cols=None) -> str:
    m = _icosphere()
    v = m.vertices if vertex_cols is None else vertex_cols(m)
    return (f"{keyword}\n{len(m.vertices) if nv is None else nv} {len(m.faces) if nf is None else nf} 0\n" + _rows(v)
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in m.faces))


def _stl_case(name, edit):
    def build(d: Path):
        _icosphere().export(d / "m.stl")
        raw = bytearray((d / "m.stl").read_bytes())
        (d / f"{name}.stl").write_bytes(edit(raw))
        return _run(d / f"{name}.stl")
    return build


def _glb_case(name, edit):
    def build(d: Path):
        _icosphere().export(d / "m.glb")
        raw = bytearray((d / "m.glb").read_bytes())
        (d / f"{name}.glb").write_bytes(edit(raw))
        return _run(d / f"{name}.glb")
    return build


def _pack(fmt, at, value):
    def edit(raw):
        struct.pack_into(fmt, raw, at, value)
        return bytes(raw)
    return edit


# ---- LAS ------------------------------------------------------------------------------------------

def _las_bytes(version="1.2", fmt=3, ext="las", n=500) -> bytearray:
    import io

    import laspy
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.scales = [1e-4] * 3
    las = laspy.LasData(header)
    p, _ = _sphere(n)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    buf = io.BytesIO()
    las.write(buf, do_compress=ext == "laz")
    return bytearray(buf.getvalue())


def _las_case(name, edit, version="1.2", fmt=3, ext="las"):
    def build(d: Path):
        raw = _las_bytes(version, fmt, ext)
        (d / f"{name}.{ext}").write_bytes(edit(raw))
        return _run(d / f"{name}.{ext}", "--estimate-normals")
    return build


def _las_trailing_points(raw):
    return bytes(raw) + bytes(raw[-20 * 34:])  # 20 more records of point format 3 (34 bytes)


# ---- NPY, NPZ -------------------------------------------------------------------------------------

def _npy_case(name, shape, descr="<f8", data=None):
    def build(d: Path):
        with open(d / f"{name}.npy", "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False, "shape": shape})
            f.write(data if data is not None else _oriented().astype("<f8").tobytes())
        return _run(d / f"{name}.npy")
    return build


def _npz_lengths(d: Path):
    p, n = _sphere()
    np.savez(d / "lengths.npz", points=p, normals=n[:250])
    return _run(d / "lengths.npz")


# ---- text clouds ----------------------------------------------------------------------------------

def _cloud_text(name, columns, header="", *extra):
    def build(d: Path):
        p, n = _sphere()
        (d / name).write_text(header + _rows(columns(p, n)))
        return _run(d / name, *extra)
    return build


def _utf16(d: Path):
    p, n = _sphere()
    (d / "utf16.xyz").write_bytes(("x y z nx ny nz\n" + _rows(np.hstack([p, n]))).encode("utf-16"))
    return _run(d / "utf16.xyz")


def _long_line(d: Path):
    (d / "long.txt").write_bytes(b"0 0 0 0 0 1\n" + b"1 " * 100_000 + b"\n")
    return _run(d / "long.txt")


def _text_hole(d: Path):
    p, n = _sphere()
    head = _rows(np.hstack([p, n])).encode()
    _sparse(d / "hole.xyz", head, len(head) + (1 << 30))
    with open(d / "hole.xyz", "ab") as f:
        f.write(head)  # text, a 1 GiB hole, text
    return _run(d / "hole.xyz")


# ---- memory -----------------------------------------------------------------------------------------

def _sparse_case(name, head: bytes, *extra):
    def build(d: Path):
        return _run(_sparse(d / name, head), *extra)
    return build


def _sparse_after_ply(d: Path):
    a = _oriented()
    _sparse(d / "tail.ply", _ply_head(500) + a.tobytes())
    return _run(d / "tail.ply")


def _many_lines(d: Path):
    (d / "many.xyz").write_bytes(b"0 0 0 0 0 1\n" * 4_000_000)  # 48 MB, 4 M points: 6 GiB of points
    return _run(d / "many.xyz", "--max-memory", "1")


def _big_obj(d: Path):
    (d / "big.obj").write_bytes(b"v 0.123456 0.654321 0.111111\n" * 1_000_000)  # 29 MB of text
    return _run(d / "big.obj", "--max-memory", "0.3")


def _samples(d: Path):
    _icosphere().export(d / "m.obj")
    return _run(d / "m.obj", "--samples", "50000000", "--max-memory", "2")


def _samples_zero(d: Path):
    _icosphere().export(d / "m.off")
    return _run(d / "m.off", "--samples", "0")


def _points_for_grid(d: Path):
    p, n = _sphere(200_000)
    np.savez(d / "c.npz", points=p, normals=n)
    return ["reconstruct", str(d / "c.npz"), "-o", str(d / "out.ply"), "--method", "dpsr", "--resolution", "64",
            "--max-memory", "0.3"]


# ---- messages ---------------------------------------------------------------------------------------

def _weights_link(target):
    def build(d: Path):
        p, n = _sphere()
        np.savez(d / "c.npz", points=p, normals=n)
        w = d / "w.safetensors"
        if target == "folder":
            w.mkdir()
        else:
            os.symlink(target, w)
        return ["reconstruct", str(d / "c.npz"), "-o", str(d / "out.ply"), "--weights", str(w)]
    return build


def _input_fifo(d: Path):
    os.mkfifo(d / "fifo.ply")
    return _run(d / "fifo.ply")


def _input_loop(d: Path):
    os.symlink(d / "b.ply", d / "a.ply")
    os.symlink(d / "a.ply", d / "b.ply")
    return _run(d / "a.ply")


def _mesh_bad_vertex(ext, value):
    def build(d: Path):
        import trimesh
        m = _icosphere()
        v = m.vertices.copy()
        v[7, 1] = value
        trimesh.Trimesh(v, m.faces, process=False).export(d / f"bad.{ext}")
        return _run(d / f"bad.{ext}")
    return build


def _compressed_claim(d: Path):
    n = 10 ** 8  # 1.2 GB of points in 14 MB of LZF-looking bytes
    body = struct.pack("<II", 12 * n // 80, 12 * n) + np.random.default_rng(0).bytes(12 * n // 80)
    (d / "lzf.pcd").write_bytes(_pcd("x y z", n, 1, n, "binary_compressed") + body)
    return _run(d / "lzf.pcd", "--estimate-normals")


def _folder_named(d: Path):
    (d / "cloud.ply").mkdir()
    return _run(d / "cloud.ply")


def _degenerate_faces(d: Path):
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\n" + "f 1 2 3\n" * 50)
    return _run(d / "flat.obj")


def _weights_a_cloud(d: Path):
    p, n = _sphere()
    np.savez(d / "c.npz", points=p, normals=n)
    (d / "w.safetensors").write_bytes(_ply_head(500) + _oriented().tobytes())
    return ["reconstruct", str(d / "c.npz"), "-o", str(d / "out.ply"), "--weights", str(d / "w.safetensors")]


def _sphere_cli(*extra: str, normals: bool = True):
    """A closed sphere of 2 000 points (with normals, or x y z only) and the flags to try on it."""
    p, n = _sphere(2000)
    def build(d: Path):
        np.savetxt(d / ("s.xyzn" if normals else "s.xyz"), np.hstack([p, n]) if normals else p)
        return ["reconstruct", str(d / ("s.xyzn" if normals else "s.xyz")), "-o", str(d / "out.ply"), *extra]
    return build


H = "header lies"
A = "ambiguous"
M = "memory"
G = "messages"
W = "wrong meshes"  # refused now; bench/wrong_meshes.py checks the meshes of those now right

CASES = [
    # PCD headers
    (H, "pcd-height-0", _pcd_case("h0", {"h": 0})),
    (H, "pcd-points-negative", _pcd_case("neg", {"w": -5, "n": -5})),
    (H, "pcd-points-float", _pcd_case("flt", {"n": "5e2"})),
    (H, "pcd-size-short", _pcd_case("short", {"sizes": "4 4 4"})),
    (H, "pcd-binary-half", _pcd_case("half", body=lambda a: a[:250].tobytes())),
    (H, "pcd-binary-one-more", _pcd_case("more", body=lambda a: a.tobytes() + a[:1].tobytes())),
    (H, "pcd-compressed-trailing-mib", _pcd_case("trail", {"mode": "binary_compressed"},
                                                 body=lambda a: _compressed(a, trailing=b"\1" * (1 << 20)))),
    (H, "pcd-compressed-usize-lie", _pcd_case("usize", {"mode": "binary_compressed"}, body=lambda a: _compressed(a, 12))),
    (H, "pcd-ascii-fewer-rows", _pcd_case("fewer", {"mode": "ascii"}, body=lambda a: _rows(a[:400]).encode())),
    (H, "pcd-ascii-more-rows", _pcd_case("morerows", {"mode": "ascii"}, body=lambda a: _rows(np.vstack([a, a])).encode())),
    (H, "pcd-two-points-lines", _pcd_case("two", {"extra": "POINTS 250\n"})),
    (H, "pcd-normal-x-twice", _pcd_case("nx2", {"fields": "x y z normal_x normal_x normal_z"})),
    (H, "pcd-count-0", _pcd_case("c0", {"counts": "1 1 1 0 1 1"})),
    (H, "pcd-float16", _pcd_case("f16", {"sizes": "2 2 2 2 2 2"}, body=lambda a: a.astype("<f2").tobytes())),
    (H, "pcd-trillion-points", _pcd_case("tera", {"w": 10 ** 6, "h": 10 ** 6, "n": 10 ** 12})),
    (H, "pcd-no-data-line-in-64k", _pcd_no_data_line),
    # PLY headers
    (H, "ply-binary-trailing-points", _ply_case("trail", 250)),
    (H, "ply-binary-truncated", _ply_case("trunc", 1000)),
    (H, "ply-ascii-fewer-rows", _ply_case("fewer", 500, rows=300, encoding="ascii")),
    (H, "ply-ascii-more-rows", _ply_case("more", 250, encoding="ascii")),
    (H, "ply-face-count-1e9", _ply_faces_lie),
    (H, "ply-unknown-type", _ply_case("f128", 500, ptype="float128")),
    (H, "ply-no-end-header", _ply_raw("noend", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n0\n1\n2\n")),
    (H, "ply-vertex-element-twice", _ply_raw("twice", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                                                      b"property float y\nproperty float z\nelement vertex 3\n"
                                                      b"property float x\nend_header\n0 0 0\n1 0 0\n0 1 0\n1\n2\n3\n")),
    (H, "ply-property-before-element", _ply_raw("before", b"ply\nformat ascii 1.0\nproperty float x\nelement vertex 1\n"
                                                          b"end_header\n0\n")),
    (H, "ply-vertex-x-a-list", _ply_raw("xlist", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty list uchar float x\n"
                                                  b"property float y\nproperty float z\nend_header\n1 0 0 0\n1 1 0 0\n1 0 1 0\n")),
    (H, "ply-cr-line-ends", _ply_raw("cr", _ply_head(3, "ascii").replace(b"\n", b"\r") + b"0 0 0 0 0 1\r1 0 0 0 0 1\r0 1 0 0 0 1\r")),
    (H, "pcd-compressed-1e8-points", _compressed_claim),
    # OFF, STL, GLB
    (H, "off-face-count-1e9", _text_case("faces.off", _off(nf=10 ** 9))),
    (H, "off-negative-count", _text_case("neg.off", "OFF\n-3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")),
    (H, "off-fewer-vertices-than-lines", _text_case("fewer.off", _off(nv=20))),
    (H, "off-binary", _text_case("bin.off", "OFF BINARY\n3 1 0\n")),
    (H, "stl-truncated-triangle", _stl_case("cut", lambda raw: bytes(raw[:-25]))),
    (H, "stl-count-0-with-data", _stl_case("zero", _pack("<I", 80, 0))),
    (H, "glb-length-short", _glb_case("short", _pack("<I", 8, 100))),
    (H, "glb-json-chunk-lie", _glb_case("json", _pack("<I", 12, 10 ** 8))),
    # LAS
    (H, "las12-count-double", _las_case("double", _pack("<I", 107, 1000))),
    (H, "las12-trailing-points", _las_case("trail", _las_trailing_points)),
    (H, "las-offset-past-end", _las_case("offset", _pack("<I", 96, 10 ** 7))),
    (H, "las-header-size-100", _las_case("hs", _pack("<H", 94, 100))),
    (H, "las-record-length-0", _las_case("rec0", _pack("<H", 105, 0))),
    (H, "laz-count-1e9", _las_case("lazbig", _pack("<I", 107, 10 ** 9), ext="laz")),
    (H, "las14-extended-count-0", _las_case("ext0", _pack("<Q", 247, 0), version="1.4", fmt=6)),
    (H, "las-compressed-bit-on-plain", _las_case("bit", _pack("<B", 104, 3 | 0x80))),
    # NPY, NPZ
    (H, "npy-f8-header-f4-data", _npy_case("f4", (500, 6), "<f8", _oriented().tobytes())),
    (H, "npy-shape-2e62", _npy_case("huge", (2 ** 62, 6))),
    (H, "npy-trailing-rows", _npy_case("trail", (250, 6))),
    (H, "npz-normals-other-length", _npz_lengths),
    # text clouds: the extension and names decide
    (A, "xyzn-3-columns", _cloud_text("three.xyzn", lambda p, n: p)),
    (A, "xyzrgb-colours-to-1000", _cloud_text("big.xyzrgb", lambda p, n: np.hstack([p, np.abs(n) * 1000]))),
    (A, "xyzrgb-normals-inside", _cloud_text("nrm.xyzrgb", lambda p, n: np.hstack([p, n]))),
    (A, "xyz-5-names-6-columns", _cloud_text("five.xyz", lambda p, n: np.hstack([p, n]), "x y z nx ny\n")),
    (A, "csv-nx-twice", _cloud_text("dup.csv", lambda p, n: np.hstack([p, n, n[:, :1]]), "x,y,z,nx,ny,nz,nx\n")),
    (A, "txt-x-and-X", _cloud_text("case.txt", lambda p, n: np.hstack([p, n[:, :1]]), "x y z X\n")),
    (A, "pts-count-lies", _cloud_text("lie.pts", lambda p, n: np.hstack([p, n]), "1000\n")),
    (A, "xyz-utf16", _utf16),
    (A, "xyzn-zero-normals", _cloud_text("zero.xyzn", lambda p, n: np.hstack([p, 0 * n]))),
    (A, "csv-decimal-commas", _text_case("dec.csv", "".join(";".join(f"{v:.3f}".replace(".", ",") for v in r) + "\n"
                                                            for r in np.hstack(_sphere())))),
    (A, "txt-a-nan-row", _cloud_text("nanrow.txt", lambda p, n: np.vstack([np.hstack([p, n])[:5], np.full((1, 6), np.nan),
                                                                               np.hstack([p, n])[5:]]))),
    # memory before work
    (M, "sparse-npz", _sparse_case("s.npz", b"PK\x03\x04")),
    (M, "sparse-laz", _sparse_case("s.laz", b"LASF")),
    (M, "sparse-pcd-compressed", _sparse_case("s.pcd", _pcd("x y z", 10, 1, 10, "binary_compressed")
                                               + struct.pack("<II", 100, 120))),
    (M, "sparse-gltf", _sparse_case("s.gltf", b'{"asset": {"version": "2.0"}')),
    (M, "sparse-after-a-ply", _sparse_after_ply),
    (M, "text-1-gib-hole", _text_hole),
    (M, "text-line-200-kb", _long_line),
    (M, "text-4m-lines-budget-1", _many_lines),
    (M, "obj-29mb-budget-0.3", _big_obj),
    (M, "samples-5e7-budget-2", _samples),
    (M, "samples-0", _samples_zero),
    (M, "points-cost-the-grid", _points_for_grid),
    # messages that must name the real cause
    (G, "weights-a-folder", _weights_link("folder")),
    (G, "weights-broken-link", _weights_link("/nonexistent/w.safetensors")),
    (G, "weights-link-to-dev-null", _weights_link("/dev/null")),
    (G, "input-fifo", _input_fifo),
    (G, "input-link-loop", _input_loop),
    (G, "off-mesh-inf-vertex", _mesh_bad_vertex("off", np.inf)),
    (G, "obj-mesh-nan-vertex", _mesh_bad_vertex("obj", np.nan)),
    (G, "stl-mesh-nan-vertex", _mesh_bad_vertex("stl", np.nan)),
    (G, "noff-3-numbers-a-vertex", _text_case("n3.off", _off(keyword="NOFF"))),
    (G, "input-a-folder-named-ply", _folder_named),
    (G, "obj-faces-of-zero-area", _degenerate_faces),
    (G, "weights-a-ply-cloud", _weights_a_cloud),
    # wrong meshes with exit 0 before (issue 52), refused now
    (W, "window-8", _sphere_cli("--voxel-size", "0.02", "--window", "8", "--overlap", "4")),
    (W, "window-16-dpsr", _sphere_cli("--voxel-size", "0.02", "--window", "16", "--overlap", "8", "--method", "dpsr")),
    (W, "model-scene-closed-sphere", _sphere_cli("--model", "scene", "--resolution", "64")),
    (W, "model-scene-closed-sphere-windows", _sphere_cli("--model", "scene", "--voxel-size", "0.02")),
    (W, "viewpoint-1e308-scene", _sphere_cli("--estimate-normals", "--voxel-size", "0.05", "--viewpoint", "1e308,1e308,1e308",
                                             normals=False)),
    (W, "viewpoint-1e5-object", _sphere_cli("--estimate-normals", "--viewpoint", "0,0,1e5", normals=False)),
]


sys.path.insert(0, str(Path(__file__).parent))
from hostile_env import CASES as ENV_CASES  # noqa: E402  (environment, options, torchrun, signals, leftovers)

CASES += ENV_CASES


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_case(cls: str, name: str, build, folder: Path, timeout: float) -> dict:
    """Build the case's files in ``folder``, run ``python -m npsr`` on them, and say how it went."""
    try:
        argv = build(folder)
    except Exception as e:  # a case that cannot be built here (no laspy, say) is reported, not counted
        return dict(cls=cls, name=name, outcome="not built", rc=None, seconds=0.0, line=f"{type(e).__name__}: {e}")
    if not isinstance(argv, list):  # a case of bench/hostile_env.py (environment, signals, torchrun): run as it says
        from hostile_env import run_case as run_env_case
        return run_env_case(cls, name, argv, folder, timeout)
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    env.pop("NPSR_MEMORY_BUDGET", None)
    start = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "npsr", *argv], capture_output=True, text=True, timeout=timeout,
                           env=env, preexec_fn=_limit_memory, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return dict(cls=cls, name=name, outcome="hang", rc=None, seconds=timeout, line=f"still running after {timeout:g} s")
    seconds = time.perf_counter() - start
    lines = r.stderr.strip().splitlines()
    if "Traceback" in r.stderr or r.returncode not in (0, 2):
        outcome = "traceback"
    elif r.returncode == 0:
        outcome = "exit 0"
    else:
        outcome = "clean" if len(lines) == 1 and lines[0].startswith("npsr: error: ") else "not one line"
    return dict(cls=cls, name=name, outcome=outcome, rc=r.returncode, seconds=seconds,
                line=(lines[-1] if lines else r.stdout.strip()[-200:])[:240])


OUTCOMES = ("clean", "traceback", "hang", "exit 0", "not one line", "wrong", "not built")  # wrong: hostile_env's


def report(rows: list[dict]) -> str:
    counts = Counter((r["cls"], r["outcome"]) for r in rows)
    classes = list(dict.fromkeys(r["cls"] for r in rows))
    out = ["# Hostile inputs", "", f"{len(rows)} cases, each `python -m npsr ...` in its own process.", "",
           "| class | cases | " + " | ".join(OUTCOMES) + " |", "|---|---|" + "---|" * len(OUTCOMES)]
    for c in classes + ["all"]:
        sel = [r for r in rows if c in ("all", r["cls"])]
        out.append(f"| {c} | {len(sel)} | " + " | ".join(str(sum(counts[(k, o)] for k in classes if c in ("all", k)))
                                                      for o in OUTCOMES) + " |")
    out += ["", "| class | case | outcome | exit | s | last line of stderr |", "|---|---|---|---|---|---|"]
    for r in rows:
        line = r["line"].replace("|", "\\|")
        out.append(f"| {r['cls']} | {r['name']} | {r['outcome']} | {r['rc']} | {r['seconds']:.1f} | {line} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", help="Markdown report to write")
    ap.add_argument("--only", nargs="+", help="these classes only")
    ap.add_argument("--cases", nargs="+", help="these cases only (by name)")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds a case may run (default 60)")
    ap.add_argument("--keep", help="build the cases' files in this folder (default: a temporary one, removed)")
    a = ap.parse_args(argv)
    cases = [c for c in CASES if (not a.only or c[0] in a.only) and (not a.cases or c[1] in a.cases)]
    rows = []
    with tempfile.TemporaryDirectory(prefix="npsr_hostile_") as tmp:
        root = Path(a.keep or tmp)
        for cls, name, build in cases:
            folder = root / name
            folder.mkdir(parents=True, exist_ok=True)
            rows.append(run_case(cls, name, build, folder, a.timeout))
            r = rows[-1]
            print(f"{r['outcome']:>12}  {r['seconds']:5.1f} s  {cls} / {name}: {r['line'][:150]}", flush=True)
            if not a.keep:
                for p in sorted(folder.rglob("*"), reverse=True):
                    p.rmdir() if p.is_dir() and not p.is_symlink() else p.unlink()
    Path(a.report).parent.mkdir(parents=True, exist_ok=True)
    Path(a.report).write_text(report(rows))
    print(f"wrote {a.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
