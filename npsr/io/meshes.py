"""Meshes in and out: ``read_mesh`` (any format trimesh reads, as one Trimesh with its face
indices checked), and ``write_mesh`` / ``mesh_bytes`` by extension (PLY binary float64, OBJ and OFF
with enough decimals, STL and GLB float32, refused where float32 would move vertices by more than
``FLOAT32_TOLERANCE`` of the median edge), written atomically; ``check_output`` validates an output
path first. Also ``write_cloud_ply`` (a float32 x y z nx ny nz PLY) and ``to_open3d``.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from npsr.errors import NpsrError
from npsr.common.atomic import check_writable, write_atomic
from npsr.common.checks import check_regular_file
from npsr.io.base import extension_of

if TYPE_CHECKING:
    import trimesh

MESH_FORMATS = (".ply", ".obj", ".stl", ".off", ".glb")


def load_mesh_like(path: Path):
    """What trimesh reads from ``path`` (a Trimesh, PointCloud or Scene). An OBJ whose keywords
    are followed by tabs (``v<TAB>x y z``), which trimesh reads as empty, is read again with the
    tabs as spaces."""
    import io
    import trimesh
    try:
        geom = trimesh.load(str(path), process=False, force=None)
        if path.suffix.lower() == ".obj" and isinstance(geom, trimesh.Scene) and geom.is_empty:
            data = path.read_bytes()
            if b"\t" in data:
                geom = trimesh.load(io.BytesIO(data.replace(b"\t", b" ")), file_type="obj", process=False, force=None)
        return geom
    except Exception as e:  # trimesh raises many types for malformed files
        raise NpsrError(f"cannot read {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'malformed file'}") from None


def check_faces(mesh: trimesh.Trimesh, name: str) -> None:
    """Face indices out of range are an NpsrError (trimesh would index past its vertices)."""
    faces = np.asarray(mesh.faces)
    if faces.size and (faces.min() < 0 or faces.max() >= len(mesh.vertices)):
        raise NpsrError(f"{name} has face indices out of range (vertices 0..{len(mesh.vertices) - 1}, "
                        f"faces use {faces.min()}..{faces.max()})")


def read_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a triangle mesh (any format trimesh reads), as one Trimesh."""
    import trimesh
    path = Path(path)
    check_regular_file(path, "mesh file")
    geom = load_mesh_like(path)
    if isinstance(geom, trimesh.Scene):
        parts = [g for g in geom.dump() if isinstance(g, trimesh.Trimesh)]
        geom = trimesh.util.concatenate(parts) if parts else None
    if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
        raise NpsrError(f"{path} holds no triangle mesh")
    check_faces(geom, str(path))
    return geom


def to_open3d(mesh: trimesh.Trimesh):
    """The mesh as an ``open3d.geometry.TriangleMesh`` (needs npsr[open3d]), colours included."""
    try:
        import open3d as o3d
    except ImportError as e:
        raise NpsrError(f"to_open3d needs Open3D: pip install 'npsr[open3d]' ({e})") from None
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
                                    o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)))
    if mesh.visual.kind == "vertex":
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0)
    out.compute_vertex_normals()
    return out


def check_output(path: str | Path, inputs: tuple[str | Path, ...] = ()) -> Path:
    """Validate an output path before any work: known extension, writable (``check_writable``), not an input."""
    path = Path(path)
    if path.is_dir():
        raise NpsrError(f"output {path} is a directory; name a mesh file in it, such as {path / 'mesh.ply'}")
    if extension_of(path) not in MESH_FORMATS:
        raise NpsrError(f"unknown output format {extension_of(path) or '(none)'!r} for {path}; expected one of {', '.join(MESH_FORMATS)}")
    for i in inputs:
        if Path(i).exists() and path.exists() and os.path.samefile(i, path):
            raise NpsrError(f"output {path} is the input file; refusing to overwrite an input")
    return check_writable(path)


FLOAT32_FORMATS = (".stl", ".glb")  # formats whose coordinates are float32 (GLB: relative to a float64 node offset)
FLOAT32_TOLERANCE = 0.01          # of the median edge: the most float32 may move a vertex


VERTEX_FLOATS = ("point_distance", "confidence")  # vertex attributes that PLY carries (float32), in this order


def _ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary little-endian PLY with float64 (``double``) vertices, their RGB colours where the mesh
    has vertex colours, the ``VERTEX_FLOATS`` attributes it has, and int32 triangles."""
    colours = mesh.visual.kind == "vertex"
    extra = [k for k in VERTEX_FLOATS if mesh.vertex_attributes.get(k) is not None]
    fields = [(k, "<f8") for k in "xyz"] + ([(k, "u1") for k in ("red", "green", "blue")] if colours else []) \
        + [(k, "<f4") for k in extra]
    v = np.empty(len(mesh.vertices), dtype=fields)
    for i, k in enumerate("xyz"):
        v[k] = np.asarray(mesh.vertices, dtype=np.float64)[:, i]
    if colours:
        rgb = np.asarray(mesh.visual.vertex_colors)[:, :3]
        v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    for k in extra:
        v[k] = mesh.vertex_attributes[k]
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, mesh.faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment npsr\n" f"element vertex {len(v)}\n"
              + "".join(f"property double {k}\n" for k in "xyz")
              + ("".join(f"property uchar {k}\n" for k in ("red", "green", "blue")) if colours else "")
              + "".join(f"property float {k}\n" for k in extra)
              + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    return header.encode() + v.tobytes() + f.tobytes()


def _float32_refusal(path: Path, far: float, moved: float, scale: float) -> None:
    """Refuse a float32 format where rounding moves vertices by more than ``FLOAT32_TOLERANCE`` x ``scale``
    (the mesh's median edge); ``far``: the largest coordinate."""
    if not moved <= FLOAT32_TOLERANCE * scale:
        share = f"{moved / scale:.0%}" if scale > 0 else "all"
        raise NpsrError(f"{extension_of(path)[1:].upper()} stores float32 coordinates, which would move vertices of this mesh "
                        f"({far:.3g} from the origin) by up to {moved:.3g}, {share} of its median edge: write .ply, "
                        ".obj or .off (float64)" + (", or .glb (float32 about the mesh's centre)" if extension_of(path) == ".stl"
                                                    else "") + ", or move the cloud nearer the origin")


def check_float32_room(path: str | Path, points: np.ndarray, edge: float) -> None:
    """Before the work: refuse an STL output for a cloud so far from the origin that float32 would
    distort a mesh of edges about ``edge`` long (input units); the written mesh is checked exactly."""
    path = Path(path)
    if extension_of(path) == ".stl" and len(points):
        far = float(np.abs(points).max())
        _float32_refusal(path, far, far * 2.0 ** -24, edge)


def _check_float32(mesh: trimesh.Trimesh, path: Path, offset: np.ndarray) -> None:
    """Refuse a mesh that float32 coordinates (after subtracting ``offset``) would distort: any vertex
    moved by more than ``FLOAT32_TOLERANCE`` of the median edge length."""
    v = np.asarray(mesh.vertices, dtype=np.float64) - offset
    with np.errstate(over="ignore"):
        moved = float(np.abs(v.astype(np.float32).astype(np.float64) - v).max()) if len(v) else 0.0
    edges = mesh.edges_unique_length if len(mesh.faces) else np.zeros(0)
    scale = float(np.median(edges)) if len(edges) else 0.0
    far = float(np.abs(np.asarray(mesh.vertices)).max()) if len(v) else 0.0
    _float32_refusal(path, far, moved, scale)


def mesh_bytes(mesh: trimesh.Trimesh, ext: str, path: Path | None = None) -> bytes:
    """A mesh in format ``ext`` (".ply", ".obj", ".stl", ".off", ".glb") without losing its coordinates:
    PLY float64, OBJ and OFF with enough decimals for the mesh's size, GLB as float32 relative to a
    node translation (float64 in its JSON) at the mesh's centre, STL float32; a mesh that float32
    would distort is refused (``_check_float32``)."""
    import trimesh
    path = path or Path(f"mesh{ext}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if ext == ".ply":
        return _ply_bytes(mesh)
    if ext in (".obj", ".off"):
        span = float(np.ptp(v, axis=0).max()) if len(v) else 1.0
        digits = int(min(120, max(8, 8 - math.floor(math.log10(span))))) if span > 0 else 8
        data = mesh.export(file_type=ext[1:], digits=digits)
        return data if isinstance(data, bytes) else data.encode()
    if ext == ".glb":
        offset = (v.min(axis=0) + v.max(axis=0)) / 2 if len(v) else np.zeros(3)
        _check_float32(mesh, path, offset)
        local = trimesh.Trimesh(v - offset, mesh.faces, process=False)
        scene = trimesh.Scene()
        scene.add_geometry(local, node_name="mesh", geom_name="mesh",
                           transform=trimesh.transformations.translation_matrix(offset))
        return scene.export(file_type="glb")
    _check_float32(mesh, path, np.zeros(3))
    return mesh.export(file_type=ext[1:])


def write_mesh(mesh: trimesh.Trimesh, path: str | Path) -> None:
    """Export by extension (``mesh_bytes``: PLY binary float64, OBJ, STL binary, OFF, GLB), atomically."""
    path = check_output(path)
    write_atomic(path, mesh_bytes(mesh, extension_of(path), path))


def write_cloud_ply(points: np.ndarray, normals: np.ndarray, path: str | Path) -> None:
    """Binary PLY with x y z nx ny nz (float32), atomically."""
    v = np.empty(len(points), dtype=[(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")])
    for i, k in enumerate("xyz"):
        v[k] = points[:, i]
        v["n" + k] = normals[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n" f"element vertex {len(v)}\n"
              + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n")
    write_atomic(path, header.encode() + v.tobytes())
