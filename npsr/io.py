"""All file formats in one place: oriented clouds in, meshes out (atomically).

Clouds: PLY (vertex x y z with nx ny nz or normal_x normal_y normal_z), OBJ (v, with vn),
XYZ / PTS / TXT (6 columns, or 3 without normals), NPY ((N, 6) or (N, 3) array), NPZ
(arrays ``points``, ``normals`` and optionally ``viewpoints``), meshes (PLY, OBJ, OFF,
STL, GLB/GLTF with faces: sampled by area, with face normals), and scans: PCD (ascii, binary, binary_compressed; its VIEWPOINT is the
sensor position), KITTI Velodyne .bin (float32 x y z intensity; the sensor at the
origin) and LAS / LAZ (through laspy, the ``npsr[las]`` extra).
Meshes out: PLY, OBJ, STL, OFF, GLB, chosen by the output's extension.
Voxel grids (training and evaluation ground truth): binvox, ModelNet .mat (key
``instance``), .npz / .npy grids ((r, r, r) or a stack (K, r, r, r)).
"""
from __future__ import annotations

import errno
import math
import os
import stat
import tempfile
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .errors import NpsrError
from .orientation import fix_inverted_bodies
from .defaults import MESH_SAMPLES
from .sampling import sample_mesh_input

CLOUD_FORMATS = (".ply", ".xyz", ".pts", ".txt", ".npy", ".npz", ".obj", ".off", ".stl", ".glb", ".gltf",
                 ".pcd", ".bin", ".las", ".laz")
MESH_FORMATS = (".ply", ".obj", ".stl", ".off", ".glb")


def _ext(path: Path) -> str:
    return path.suffix.lower()


def _load_mesh_like(path: Path):
    try:
        return trimesh.load(str(path), process=False, force=None)
    except Exception as e:  # trimesh raises many types for malformed files
        raise NpsrError(f"cannot read {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'malformed file'}") from None


NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))  # PLY vertex properties


def _ply_vertex_data(geom):
    """(the raw PLY vertex data trimesh kept, its property names), or (None, ()) for other files."""
    raw = getattr(geom, "metadata", {}).get("_ply_raw", {})
    data = raw.get("vertex", {}).get("data") if isinstance(raw, dict) else None
    names = data.dtype.names if isinstance(data, np.ndarray) else (tuple(data) if isinstance(data, dict) else ())
    return data, names or ()


def _ply_normals(geom) -> np.ndarray | None:
    data, names = _ply_vertex_data(geom)
    for keys in NORMAL_NAMES:
        if names and all(k in names for k in keys):
            return np.stack([np.asarray(data[k], dtype=np.float64).ravel() for k in keys], axis=1)
    return None


def _ply_colors(geom, count: int) -> np.ndarray | None:
    """(count, 3) uint8 vertex colours of a PLY point cloud (red green blue), if it has them."""
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
        return None  # a mesh is sampled: its vertices are not the points
    data, names = _ply_vertex_data(geom)
    if not names or not all(k in names for k in ("red", "green", "blue")):
        return None
    rgb = np.stack([np.asarray(data[k]).ravel() for k in ("red", "green", "blue")], axis=1)
    if len(rgb) != count:
        return None
    if np.issubdtype(rgb.dtype, np.floating):  # colours in [0, 1]
        rgb = np.clip(rgb, 0, 1) * 255
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def transfer_colors(mesh: trimesh.Trimesh, points: np.ndarray, colors: np.ndarray) -> trimesh.Trimesh:
    """Give each vertex the colour of its nearest input point (as PoissonRecon's --colors does).

    Args: mesh (in the points' units), (N, 3) points, (N, 3) uint8 colours. Returns the mesh.
    """
    from .knn import nearest
    idx = nearest(np.asarray(points, dtype=np.float64), np.asarray(mesh.vertices, dtype=np.float64))
    rgba = np.concatenate([colors[idx], np.full((len(idx), 1), 255, np.uint8)], axis=1)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba)
    return mesh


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


def _obj_normals(path: Path, count: int) -> np.ndarray | None:
    """The ``vn`` lines of an OBJ point cloud (no faces), when there is one per vertex."""
    vn = []
    with open(path, "rb") as f:
        for line in f:
            if line.startswith(b"vn "):
                vn.append(line.split()[1:4])
    try:
        a = np.array(vn, dtype=np.float64)
    except ValueError:
        raise NpsrError(f"cannot read {path}: malformed vn line") from None
    return a if a.shape == (count, 3) else None


def _from_geometry(geom, path: Path, samples: int, fix_orientation: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and normals of what trimesh read: a cloud's vertices, or ``samples`` area-weighted
    samples of a mesh's faces with their face normals (inverted closed bodies repaired)."""
    if isinstance(geom, trimesh.Scene):
        meshes = [g for g in geom.dump() if isinstance(g, (trimesh.Trimesh, trimesh.PointCloud))]
        if not meshes:
            raise NpsrError(f"{path} holds no points")
        geom = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    if isinstance(geom, trimesh.Trimesh):
        _check_faces(geom, str(path))
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces) and geom.area > 0:
        return mesh_cloud(geom, samples, fix_orientation, str(path))
    if isinstance(geom, (trimesh.PointCloud, trimesh.Trimesh)):
        pts = np.asarray(geom.vertices, dtype=np.float64)
        nrm = _ply_normals(geom)
        if nrm is None and _ext(path) == ".obj":
            nrm = _obj_normals(path, len(pts))
        return pts, nrm
    raise NpsrError(f"{path} holds no points")


def _check_faces(mesh: trimesh.Trimesh, name: str) -> None:
    """Face indices out of range are an NpsrError (trimesh would index past its vertices)."""
    faces = np.asarray(mesh.faces)
    if faces.size and (faces.min() < 0 or faces.max() >= len(mesh.vertices)):
        raise NpsrError(f"{name} has face indices out of range (vertices 0..{len(mesh.vertices) - 1}, "
                        f"faces use {faces.min()}..{faces.max()})")


def mesh_cloud(mesh: trimesh.Trimesh, samples: int = MESH_SAMPLES, fix_orientation: bool = True,
               name: str = "the mesh") -> tuple[np.ndarray, np.ndarray]:
    """A mesh as an oriented cloud: ((samples, 3) points, (samples, 3) face normals), float64.

    Closed bodies wound inside-out are inverted first, with a warning, unless
    ``fix_orientation`` is False. Face indices out of range are an NpsrError.
    """
    if samples < 1:
        raise NpsrError(f"mesh samples must be at least 1, got {samples}")
    _check_faces(mesh, name)
    if not np.isfinite(np.asarray(mesh.vertices)).all():
        raise NpsrError(f"{name} has vertices with NaN or inf")
    if fix_orientation:
        mesh, flipped, total = fix_inverted_bodies(mesh)
        if flipped:
            warnings.warn(f"{flipped} of {total} bodies of {name} were wound inside-out and were inverted "
                          "(fix_orientation=False, --keep-orientation, keeps them)", stacklevel=2)
    try:
        return sample_mesh_input(mesh, samples)
    except ValueError as e:
        raise NpsrError(f"cannot sample {name}: {e}") from None


def cloud_of(obj, normals=None, samples: int = MESH_SAMPLES, fix_orientation: bool = True):
    """What the API accepts as a cloud, as ((N, 3) points, (N, 3) normals or None).

    ``obj`` is an (N, 3) array or tensor (with ``normals``), a ``trimesh.Trimesh`` (sampled by
    area, ``mesh_cloud``), a ``trimesh.PointCloud`` (normals from its PLY properties or from
    ``normals``) or an Open3D ``PointCloud`` (its normals, if it has them).
    """
    if isinstance(obj, trimesh.Trimesh) and len(obj.faces):
        if normals is not None:
            raise NpsrError("a mesh brings its own normals: pass normals=None")
        return mesh_cloud(obj, samples, fix_orientation)
    if isinstance(obj, (trimesh.PointCloud, trimesh.Trimesh)):
        return np.asarray(obj.vertices, dtype=np.float64), normals if normals is not None else _ply_normals(obj)
    if type(obj).__module__.startswith("open3d") and hasattr(obj, "points"):
        n = np.asarray(obj.normals, dtype=np.float64) if obj.has_normals() else None
        return np.asarray(obj.points, dtype=np.float64), normals if normals is not None else n
    return obj, normals


@dataclass
class CloudFile:
    """What a cloud file holds: (N, 3) float64 points, (N, 3) normals or None, and the
    sensor position ((3,) for the file or (N, 3) per point) where the format records one."""

    points: np.ndarray
    normals: np.ndarray | None = None
    viewpoint: np.ndarray | None = None
    colors: np.ndarray | None = None  # (N, 3) uint8 RGB, from a PLY's red green blue


def read_cloud(path: str | Path, samples: int = MESH_SAMPLES, fix_orientation: bool = True,
               max_memory: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a cloud: ((N, 3) points, (N, 3) normals or None), float64.

    A mesh file (faces) gives ``samples`` points drawn by area with their face normals.
    Raises NpsrError for a missing file, an unknown format or a malformed file.
    """
    c = read_cloud_file(path, samples, fix_orientation, max_memory)
    return c.points, c.normals


def read_cloud_file(path: str | Path, samples: int = MESH_SAMPLES, fix_orientation: bool = True,
                    max_memory: float | None = None) -> CloudFile:
    """Read a cloud with its sensor position, if the format has one (see ``CloudFile``);
    a mesh gives ``samples`` area-weighted surface samples (``mesh_cloud``).

    Where the header says how many points the file holds (NPY, NPZ, PLY, PCD, KITTI), a count
    whose points would not fit in the memory budget (``max_memory`` GiB, ``checks.memory_budget``)
    is refused before anything is allocated.
    """
    path = Path(path)
    _check_input(path)
    ext = _ext(path)
    claim = lambda count: _check_claim(path, count, max_memory)
    if ext == ".pcd":
        c = _read_pcd(path, claim)
    elif ext == ".bin":
        claim(path.stat().st_size // 16)
        c = _read_kitti(path)
    elif ext in (".las", ".laz"):
        c = _read_las(path, claim)
    elif ext == ".npz":
        c = _read_npz(path, claim)
    else:
        if ext == ".npy":
            claim(_npy_rows(path))
        elif ext == ".ply":
            claim(_ply_vertex_count(path))
        c = _read_plain(path, ext, samples, fix_orientation)
    p, n = c.points, c.normals
    if p.ndim != 2 or p.shape[1] != 3 or (n is not None and n.shape != p.shape):
        raise NpsrError(f"cannot read {path}: malformed file (points {p.shape}, normals {None if n is None else n.shape})")
    if c.viewpoint is not None:
        v = c.viewpoint
        if v.shape not in ((3,), c.points.shape) or not np.isfinite(v).all():
            raise NpsrError(f"cannot read {path}: its sensor positions (viewpoints) must be 3 finite numbers "
                            f"or one (x, y, z) per point, got shape {v.shape}")
    return c


def _check_claim(path: Path, count: int, budget: float | None) -> None:
    """Refuse a file whose header claims more points than the memory budget holds."""
    from .checks import POINT_BYTES, check_memory
    check_memory(POINT_BYTES * count, f"{path} claims {count} points, which", budget,
                 "use a smaller cloud, or a larger --max-memory if the memory is there")


def _npy_header(f) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) from the header of an open .npy stream, reading nothing else; ValueError if malformed."""
    fmt = np.lib.format
    version = fmt.read_magic(f)
    read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(version)
    if read is None:
        raise ValueError(f"unsupported .npy version {version}")
    shape, _, dtype = read(f)
    return shape, dtype


def _npy_rows(path: Path) -> int:
    """Rows an .npy file's header claims (0 where the header cannot be read: ``np.load`` reports it)."""
    try:
        with open(path, "rb") as f:
            shape, _ = _npy_header(f)
    except (ValueError, OSError, EOFError):
        return 0
    return int(shape[0]) if shape else 0


def _ply_vertex_count(path: Path) -> int:
    """Vertices a PLY header claims (0 where the header cannot be read: the reader reports it)."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    for line in head.split(b"end_header")[0].splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"vertex" and parts[2].isdigit():
            return int(parts[2])
    return 0


def _check_input(path: Path) -> None:
    if not path.exists():
        raise NpsrError(f"input file not found: {path}")
    if not path.is_file():
        raise NpsrError(f"input is not a file: {path}")
    ext = _ext(path)
    if ext not in CLOUD_FORMATS:
        raise NpsrError(f"unknown input format {ext or '(none)'!r} for {path}; expected one of {', '.join(CLOUD_FORMATS)}")
    if path.stat().st_size == 0:
        raise NpsrError(f"input file is empty: {path}")


def _read_plain(path: Path, ext: str, samples: int, fix_orientation: bool) -> CloudFile:
    if ext in (".xyz", ".pts", ".txt"):
        try:
            with warnings.catch_warnings():  # an empty file is reported below
                warnings.simplefilter("ignore", UserWarning)
                a = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=("#", "//"))
        except (ValueError, UnicodeDecodeError) as e:
            raise NpsrError(f"cannot read {path}: expected 6 numeric columns per line ({str(e).splitlines()[0]})") from None
        if a.shape[1] < 3:
            raise NpsrError(f"{path} has {a.shape[1]} columns: need x y z (and nx ny nz for normals)")
        return CloudFile(a[:, :3], (a[:, 3:6] if a.shape[1] >= 6 else None))
    if ext == ".npy":
        try:
            a = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise NpsrError(f"cannot read {path}: {e}") from None
        if not isinstance(a, np.ndarray):
            a.close()
            raise NpsrError(f"{path} is an npz archive, not an .npy array; rename it to .npz")
        if a.ndim != 2 or a.shape[1] not in (3, 6) or not np.issubdtype(a.dtype, np.number):
            raise NpsrError(f"{path} must hold a numeric (N, 6) array of x y z nx ny nz, got {a.dtype} {a.shape}")
        if a.shape[1] == 3:
            return CloudFile(a.astype(np.float64))
        return CloudFile(a[:, :3].astype(np.float64), a[:, 3:6].astype(np.float64))
    geom = _load_mesh_like(path)
    p, n = _from_geometry(geom, path, samples, fix_orientation)
    return CloudFile(p, n, colors=_ply_colors(geom, len(p)) if ext == ".ply" else None)


NPZ_ARRAYS = ("points", "normals", "viewpoints")


def _read_npz(path: Path, claim=lambda count: None) -> CloudFile:
    """``points``, ``normals`` and ``viewpoints`` of an npz. The members' sizes come from the zip
    directory and their .npy headers, and are checked (``claim``) before anything is decompressed."""
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            npy = f.read(6) == b"\x93NUMPY"
        raise NpsrError(f"{path} is an .npy array, not an npz archive with 'points' and 'normals'" if npy
                        else f"cannot read {path}: not an npz (zip) archive")
    try:
        with zipfile.ZipFile(path) as zf:
            names = {n[:-4]: zf.getinfo(n) for n in zf.namelist() if n.endswith(".npy")}
            if "points" not in names:
                raise NpsrError(f"{path} has no array 'points' (found {', '.join(names) or 'none'})")
            for key in NPZ_ARRAYS:
                if key in names:
                    with zf.open(names[key]) as f:
                        shape, dtype = _npy_header(f)
                        head = f.tell()
                    claimed = head + int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                    if claimed > names[key].file_size:
                        raise NpsrError(f"cannot read {path}: array {key!r} claims {claimed} bytes, "
                                        f"its zip entry holds {names[key].file_size}")
                    claim(int(shape[0]) if shape else 0)
        with np.load(path, allow_pickle=False) as z:
            get = lambda k: np.asarray(z[k], dtype=np.float64) if k in z.files else None
            return CloudFile(get("points"), get("normals"), get("viewpoints"))
    except NpsrError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, KeyError) as e:
        raise NpsrError(f"cannot read {path}: {e}") from None


def _lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf's format, used by PCD binary_compressed) -> exactly ``size`` bytes."""
    out = bytearray(size)
    i = o = 0
    n = len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:                      # a literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n or o + length > size:
                raise ValueError("literal run past the end")
            out[o:o + length] = src[i:i + length]
            i += length
        else:                              # a back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("truncated back reference")
                length += src[i]
                i += 1
            length += 2
            if i >= n:
                raise ValueError("truncated back reference")
            ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
            i += 1
            if ref < 0 or o + length > size:
                raise ValueError("back reference out of range")
            if ref + length <= o:
                out[o:o + length] = out[ref:ref + length]
            else:                          # overlapping: repeat the period
                period = bytes(out[ref:o])
                out[o:o + length] = (period * (length // len(period) + 1))[:length]
        o += length
    if o != size:
        raise ValueError(f"decompressed {o} bytes, header says {size}")
    return bytes(out)


_PCD_KINDS = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def _pcd_header(data: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = data.find(b"\n", pos)
        if end < 0 or len(header) > 16:
            raise NpsrError(f"cannot read {path}: a PCD header ending in a DATA line was not found")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            header[key.upper()] = vals
    return header, pos


LZF_MAX_RATIO = 88  # an LZF back reference of 3 bytes makes at most 264 bytes


def _read_pcd(path: Path, claim=lambda count: None) -> CloudFile:
    """A PCD file; the point count of its header is checked (``claim``) before the data is decoded."""
    import struct
    data = path.read_bytes()
    h, pos = _pcd_header(data, path)
    try:
        names = h["FIELDS"]
        sizes = [int(v) for v in h["SIZE"]]
        types = [v.upper() for v in h["TYPE"]]
        counts = [int(v) for v in h.get("COUNT", ["1"] * len(names))]
        count = int(h["POINTS"][0]) if "POINTS" in h else int(h["WIDTH"][0]) * int(h.get("HEIGHT", ["1"])[0])
        mode = h["DATA"][0].lower()
        view = np.array([float(v) for v in h.get("VIEWPOINT", ["0"] * 7)])
    except (KeyError, ValueError, IndexError) as e:
        raise NpsrError(f"cannot read {path}: bad PCD header ({type(e).__name__}: {e})") from None
    if view.shape != (7,) or not np.isfinite(view).all():
        raise NpsrError(f"cannot read {path}: a PCD VIEWPOINT is 7 finite numbers (tx ty tz qw qx qy qz), "
                        f"got {' '.join(h['VIEWPOINT'])!r}")
    view = view[:3]
    if not (len(names) == len(sizes) == len(types) == len(counts)) or count < 0 or min(counts, default=0) < 1:
        raise NpsrError(f"cannot read {path}: PCD FIELDS, SIZE, TYPE and COUNT disagree")
    if any((t, z) not in _PCD_KINDS for t, z in zip(types, sizes)):
        raise NpsrError(f"cannot read {path}: unsupported PCD TYPE/SIZE {list(zip(types, sizes))}")
    if not all(k in names for k in "xyz"):
        raise NpsrError(f"{path} has no x y z fields (found {' '.join(names)})")
    dts = [np.dtype(_PCD_KINDS[t, z]) for t, z in zip(types, sizes)]
    row = sum(z * c for z, c in zip(sizes, counts))
    claim(count)
    body = data[pos:]
    cols: dict[str, np.ndarray] = {}
    if mode == "ascii":
        try:
            with warnings.catch_warnings():  # an empty body is reported below, as a count mismatch
                warnings.simplefilter("ignore", UserWarning)
                a = np.loadtxt(body.decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        except (ValueError, UnicodeDecodeError) as e:
            raise NpsrError(f"cannot read {path}: bad ascii PCD data ({str(e).splitlines()[0]})") from None
        if a.shape != (count, sum(counts)) and not (count == 0 and a.size == 0):
            raise NpsrError(f"{path}: the header says {count} points of {sum(counts)} numbers, the data has {a.shape}")
        off = np.cumsum([0] + counts)
        cols = {k: a[:, off[i]] for i, k in enumerate(names)}
    elif mode in ("binary", "binary_compressed"):
        if mode == "binary":
            raw = body
        else:
            if len(body) < 8:
                raise NpsrError(f"cannot read {path}: truncated PCD data")
            csize, usize = struct.unpack("<II", body[:8])
            if csize > len(body) - 8:
                raise NpsrError(f"cannot read {path}: truncated (compressed size {csize}, {len(body) - 8} bytes left)")
            if usize != count * row:
                raise NpsrError(f"cannot read {path}: {usize} uncompressed bytes, but {count} points x {row} bytes")
            if usize > LZF_MAX_RATIO * csize + 32:
                raise NpsrError(f"cannot read {path}: {csize} bytes of LZF data cannot hold {usize} bytes "
                                "(corrupt compressed PCD data)")
            try:
                raw = _lzf_decompress(body[8:8 + csize], usize)
            except ValueError as e:
                raise NpsrError(f"cannot read {path}: corrupt compressed PCD data ({e})") from None
        if len(raw) < count * row:
            raise NpsrError(f"cannot read {path}: truncated ({len(raw)} bytes for {count} points x {row} bytes)")
        if mode == "binary":   # point by point
            rec = np.dtype([(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(dts, counts))])
            a = np.frombuffer(raw, dtype=rec, count=count)
            cols = {k: a[f"f{i}"][:, 0].astype(np.float64) for i, k in enumerate(names)}
        else:                  # field by field
            off = 0
            for k, dt, c in zip(names, dts, counts):
                cols[k] = np.frombuffer(raw, dtype=dt, count=count * c, offset=off).reshape(count, c)[:, 0].astype(np.float64)
                off += count * c * dt.itemsize
    else:
        raise NpsrError(f"cannot read {path}: unknown PCD DATA mode {mode!r}")
    p = np.stack([cols[k] for k in "xyz"], axis=1)
    n = np.stack([cols[f"normal_{k}"] for k in "xyz"], axis=1) if all(f"normal_{k}" in cols for k in "xyz") else None
    ok = np.isfinite(p).all(axis=1)     # organised clouds mark missing pixels with NaN
    return CloudFile(p[ok], None if n is None else n[ok], view)


def _read_kitti(path: Path) -> CloudFile:
    size = path.stat().st_size
    if size % 16:
        raise NpsrError(f"cannot read {path}: a KITTI .bin holds float32 x y z intensity (16 bytes a point), "
                        f"but the file has {size} bytes")
    a = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    p = a[:, :3].astype(np.float64)
    return CloudFile(p[np.isfinite(p).all(axis=1)], None, np.zeros(3))


def _read_las(path: Path, claim=lambda count: None) -> CloudFile:
    """A LAS / LAZ file; the point count of its header is checked (``claim``) before the points are read."""
    try:
        import laspy
    except ImportError:
        raise NpsrError(f"reading {path.suffix} needs laspy: pip install 'npsr[las]'") from None
    try:
        with laspy.open(str(path)) as f:
            count = int(f.header.point_count)
    except Exception as e:  # laspy raises its own and lazrs errors
        raise NpsrError(f"cannot read {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'malformed'}") from None
    claim(count)
    try:
        las = laspy.read(str(path))
        p = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1).astype(np.float64)
    except Exception as e:  # laspy raises its own and lazrs errors
        raise NpsrError(f"cannot read {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'malformed'}") from None
    return CloudFile(p)


def read_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a triangle mesh (any format trimesh reads), as one Trimesh."""
    path = Path(path)
    if not path.is_file():
        raise NpsrError(f"mesh file not found: {path}")
    geom = _load_mesh_like(path)
    if isinstance(geom, trimesh.Scene):
        parts = [g for g in geom.dump() if isinstance(g, trimesh.Trimesh)]
        geom = trimesh.util.concatenate(parts) if parts else None
    if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
        raise NpsrError(f"{path} holds no triangle mesh")
    _check_faces(geom, str(path))
    return geom


TMP_TAG = ".npsr-"  # temporary files of ``write_atomic`` are named ``.NAME.npsr-XXXXXXXX.tmp``


def temp_name_glob(name: str) -> str:
    """The glob that matches the temporary files ``write_atomic`` makes for a file called ``name``
    (and no other file)."""
    from glob import escape
    return f".{escape(name)}{TMP_TAG}*.tmp"


def _temp_file(path: Path) -> tuple[int, str]:
    """A new temporary file beside ``path``: (fd, name)."""
    folder = path.parent if str(path.parent) else Path(".")
    return tempfile.mkstemp(prefix=f".{path.name}{TMP_TAG}", suffix=".tmp", dir=folder)


def check_writable(path: str | Path, what: str = "output") -> Path:
    """Refuse, before any work, a path that ``write_atomic`` could not write: a folder that is
    missing or read-only, a directory in the way, a name too long for the file system."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise NpsrError(f"{what} folder does not exist: {parent}")
    if path.is_dir():
        raise NpsrError(f"{what} {path} is a directory")
    try:  # the one sure test: make (and remove) the temporary file the write will make
        fd, tmp = _temp_file(path)
    except OSError as e:
        raise NpsrError(f"cannot write {what} {path}: {e.strerror}") from None
    os.close(fd)
    _unlink(tmp)
    return path


def check_output(path: str | Path, inputs: tuple[str | Path, ...] = ()) -> Path:
    """Validate an output path before any work: known extension, writable (``check_writable``), not an input."""
    path = Path(path)
    if _ext(path) not in MESH_FORMATS:
        raise NpsrError(f"unknown output format {_ext(path) or '(none)'!r} for {path}; expected one of {', '.join(MESH_FORMATS)}")
    for i in inputs:
        if Path(i).exists() and path.exists() and os.path.samefile(i, path):
            raise NpsrError(f"output {path} is the input file; refusing to overwrite an input")
    return check_writable(path)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write bytes to a temporary file beside ``path``, flush it to disk, and rename it into place.

    A reader never sees a half-written file, and an existing file is replaced only whole,
    keeping its permissions. The temporary file is ``.NAME.npsr-XXXXXXXX.tmp``
    (``temp_name_glob``), so that a later run can tell its own leftovers from other files.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        mode = 0o666 & ~_umask()  # the permissions of a plainly created file
    try:
        fd, tmp = _temp_file(path)
    except OSError as e:
        raise NpsrError(f"cannot write {path}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except OSError as e:
        _unlink(tmp)
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            raise NpsrError(f"no space left on the disk of {folder} writing {path.name} ({len(data) / 2**20:.1f} MiB); "
                            f"nothing was replaced: free some space and run again") from None
        raise NpsrError(f"cannot write {path}: {e.strerror}") from None
    except BaseException:
        _unlink(tmp)
        raise


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


FLOAT32_FORMATS = (".stl", ".glb")  # formats whose coordinates are float32 (GLB: relative to a float64 node offset)
FLOAT32_TOLERANCE = 0.01          # of the median edge: the most float32 may move a vertex


def _ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary little-endian PLY with float64 (``double``) vertices, their RGB colours where the mesh
    has vertex colours, and int32 triangles."""
    colours = mesh.visual.kind == "vertex"
    fields = [(k, "<f8") for k in "xyz"] + ([(k, "u1") for k in ("red", "green", "blue")] if colours else [])
    v = np.empty(len(mesh.vertices), dtype=fields)
    for i, k in enumerate("xyz"):
        v[k] = np.asarray(mesh.vertices, dtype=np.float64)[:, i]
    if colours:
        rgb = np.asarray(mesh.visual.vertex_colors)[:, :3]
        v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, mesh.faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment npsr\n" f"element vertex {len(v)}\n"
              + "".join(f"property double {k}\n" for k in "xyz")
              + ("".join(f"property uchar {k}\n" for k in ("red", "green", "blue")) if colours else "")
              + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    return header.encode() + v.tobytes() + f.tobytes()


def _float32_refusal(path: Path, far: float, moved: float, scale: float) -> None:
    """Refuse a float32 format where rounding moves vertices by more than ``FLOAT32_TOLERANCE`` x ``scale``
    (the mesh's median edge); ``far``: the largest coordinate."""
    if not moved <= FLOAT32_TOLERANCE * scale:
        share = f"{moved / scale:.0%}" if scale > 0 else "all"
        raise NpsrError(f"{_ext(path)[1:].upper()} stores float32 coordinates, which would move vertices of this mesh "
                        f"({far:.3g} from the origin) by up to {moved:.3g}, {share} of its median edge: write .ply, "
                        ".obj or .off (float64), or move the cloud nearer the origin")


def check_float32_room(path: str | Path, points: np.ndarray, edge: float) -> None:
    """Before the work: refuse an STL output for a cloud so far from the origin that float32 would
    distort a mesh of edges about ``edge`` long (input units); the written mesh is checked exactly."""
    path = Path(path)
    if _ext(path) == ".stl" and len(points):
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
    write_atomic(path, mesh_bytes(mesh, _ext(path), path))


def write_cloud_ply(points: np.ndarray, normals: np.ndarray, path: str | Path) -> None:
    """Binary PLY with x y z nx ny nz (float32), atomically."""
    v = np.empty(len(points), dtype=[(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")])
    for i, k in enumerate("xyz"):
        v[k] = points[:, i]
        v["n" + k] = normals[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n" f"element vertex {len(v)}\n"
              + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n")
    write_atomic(path, header.encode() + v.tobytes())


VOXEL_FORMATS = (".binvox", ".mat", ".npz", ".npy")


def read_voxels(path: str | Path) -> list[np.ndarray]:
    """Solid voxel grids in a file, each (r, r, r) bool with axes (x, y, z).

    binvox: one grid; .mat: the array ``instance`` (3DShapeNets / ModelNet); .npz: the
    first array (``X_train`` in ModelNet10 dumps), a single grid or a stack of grids.
    """
    path = Path(path)
    if not path.is_file():
        raise NpsrError(f"voxel file not found: {path}")
    ext = _ext(path)
    try:
        if ext == ".binvox":
            from trimesh.exchange.binvox import load_binvox
            with open(path, "rb") as f:
                vg = load_binvox(f)
            a = np.asarray(vg.encoding.dense)
        elif ext == ".mat":
            from scipy.io import loadmat
            m = loadmat(path)
            if "instance" not in m:
                raise NpsrError(f"{path} has no array 'instance'")
            a = np.asarray(m["instance"])
        elif ext in (".npz", ".npy"):
            z = np.load(path, allow_pickle=False)
            a = z[z.files[0]] if not isinstance(z, np.ndarray) else z
        else:
            raise NpsrError(f"unknown voxel format {ext!r} for {path}; expected one of {', '.join(VOXEL_FORMATS)}")
    except NpsrError:
        raise
    except Exception as e:  # malformed files raise many types in these readers
        raise NpsrError(f"cannot read voxels from {path}: {type(e).__name__}: {e}") from None
    a = np.asarray(a)
    grids = [a] if a.ndim == 3 else list(a) if a.ndim == 4 else None
    if grids is None:
        raise NpsrError(f"{path}: expected (r, r, r) or (K, r, r, r) voxels, got shape {a.shape}")
    return [g > 0.5 for g in grids]
