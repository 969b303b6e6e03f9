"""Oriented clouds in: ``read_cloud`` / ``read_cloud_file`` pick a reader by extension and give
(N, 3) float64 points with (N, 3) normals or None (``CloudFile`` adds a sensor position and RGB
colours). Plain files (PLY, OBJ, NPY; text clouds in ``text``), NPZ, KITTI .bin and LAS / LAZ are read here,
PCD in ``pcd``; a mesh (faces) is sampled by area with its face normals (``mesh_cloud``). A header
whose point count would not fit the memory budget is refused before anything is allocated.
``cloud_of`` takes the API's in-memory clouds; ``transfer_colors`` colours a mesh from its cloud.
"""
from __future__ import annotations

import warnings
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from npsr.errors import NpsrError
from npsr.common.atomic import write_atomic
from npsr.common.defaults import MESH_SAMPLES
from npsr.io.base import CloudFile, bin_layout, extension_of
from npsr.io.headers import Claim, npy_header, off_header, off_normals, preflight
from npsr.io.meshes import check_faces, load_mesh_like
from npsr.io.pcd import read_pcd
from npsr.io.text import TEXT_FORMATS, read_text_cloud

if TYPE_CHECKING:
    import trimesh

CLOUD_FORMATS = (".ply", *TEXT_FORMATS, ".npy", ".npz", ".obj", ".off", ".stl", ".glb", ".gltf",
                 ".pcd", ".bin", ".las", ".laz")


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
    import trimesh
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
    import trimesh
    from npsr.common.knn import nearest
    idx = nearest(np.asarray(points, dtype=np.float64), np.asarray(mesh.vertices, dtype=np.float64))
    rgba = np.concatenate([colors[idx], np.full((len(idx), 1), 255, np.uint8)], axis=1)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba)
    return mesh


def _obj_normals(path: Path, count: int) -> np.ndarray | None:
    """The ``vn`` lines of an OBJ point cloud (no faces), when there is one per vertex."""
    vn = []
    with open(path, "rb") as f:
        for line in f:
            words = line.split()
            if words[:1] == [b"vn"]:
                vn.append(words[1:4])
    try:
        a = np.array(vn, dtype=np.float64)
    except ValueError:
        raise NpsrError(f"cannot read {path}: malformed vn line") from None
    if len(a) and a.shape != (count, 3):
        warnings.warn(f"{path} has {len(a)} vn lines for {count} vertices, so its normals are not read "
                      "(one vn line a vertex)", stacklevel=2)
        return None
    return a if len(a) else None


def _scene_geometry(scene, name: str):
    """The meshes and clouds of a ``trimesh.Scene`` (a GLB, a multi-object OBJ), placed by its
    transforms, as one Trimesh or PointCloud."""
    import trimesh
    parts = [g for g in scene.dump() if isinstance(g, (trimesh.Trimesh, trimesh.PointCloud))]
    if not parts:
        raise NpsrError(f"{name} holds no points")
    return trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]


def _from_geometry(geom, path: Path, samples: int, fix_orientation: bool,
                   max_memory: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and normals of what trimesh read: a cloud's vertices (with a PLY's, an OBJ's or a
    NOFF's vertex normals), or ``samples`` area-weighted samples of a mesh's faces with their face
    normals (inverted closed bodies repaired)."""
    import trimesh
    if isinstance(geom, trimesh.Scene):
        geom = _scene_geometry(geom, str(path))
    if isinstance(geom, trimesh.Trimesh):
        check_faces(geom, str(path))
        _check_mesh_vertices(geom, str(path))
    if extension_of(path) == ".off":  # trimesh reads a face a line, and a face over several lines as less or nothing
        faces, read = off_header(path)[2], len(getattr(geom, "faces", ()))
        if read < faces:  # each polygon gives a triangle or more
            raise NpsrError(f"cannot read {path}: its OFF header claims {faces} faces, but {read or 'no'} triangles could be "
                            "read (a face a line: its count of vertices, then their indices)")
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces) and geom.area > 0:
        if extension_of(path) == ".off":
            off_normals(path)  # a NOFF's vertex lines hold its normals: refused where they do not
        return mesh_cloud(geom, samples, fix_orientation, str(path), max_memory)
    if isinstance(geom, (trimesh.PointCloud, trimesh.Trimesh)):
        pts = np.asarray(geom.vertices, dtype=np.float64)
        nrm = _ply_normals(geom)
        if nrm is None and isinstance(geom, trimesh.Trimesh) and len(geom.faces):
            raise NpsrError(f"{path} is a mesh whose {len(geom.faces)} faces all have zero area: there is no surface to sample")
        if nrm is None and extension_of(path) == ".obj":
            nrm = _obj_normals(path, len(pts))
        if extension_of(path) == ".off":
            nrm = nrm if nrm is not None else off_normals(path)
        return pts, nrm
    raise NpsrError(f"{path} holds no points")


def _check_mesh_vertices(mesh: trimesh.Trimesh, name: str) -> None:
    """A mesh (faces) with a NaN or infinite vertex is an NpsrError that says how many and which."""
    v = np.asarray(mesh.vertices)
    if len(mesh.faces) and not np.isfinite(v).all():
        bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
        raise NpsrError(f"{name} is a mesh with {len(bad)} NaN or infinite vertices (vertex {bad[0]}: "
                        f"{' '.join(f'{x:g}' for x in v[bad[0]])}); fix or remove them")


def mesh_cloud(mesh: trimesh.Trimesh, samples: int = MESH_SAMPLES, fix_orientation: bool = True,
               name: str = "the mesh", max_memory: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A mesh as an oriented cloud: ((samples, 3) points, (samples, 3) face normals), float64.

    Bodies whose faces are wound inconsistently are made consistent, and closed bodies wound
    inside-out are inverted, first, each with a warning, unless ``fix_orientation`` is False. Face
    indices out of range, NaN vertices and samples whose points (``checks.POINT_BYTES`` each) would
    not fit in the memory budget (``max_memory`` GiB, ``checks.memory_budget``) are an NpsrError.
    """
    from npsr.common.checks import POINT_BYTES, check_count, check_memory
    from npsr.normals.orientation import fix_inverted_bodies
    from npsr.synthetic.sampling import sample_mesh_input
    if samples < 1:
        raise NpsrError(f"mesh samples must be at least 1, got {samples}")
    check_count("`samples`", samples, 1)
    check_faces(mesh, name)
    _check_mesh_vertices(mesh, name)
    check_memory(POINT_BYTES * samples, f"drawing {samples} samples from {name}", max_memory,
                 "draw fewer (`samples`), or set a larger `max_memory` if the memory is there")
    if fix_orientation:
        mesh, flipped, total, mixed = fix_inverted_bodies(mesh)
        if mixed:
            warnings.warn(f"the faces of {mixed} of {total} bodies of {name} were wound inconsistently and were "
                          "made consistent (`fix_orientation=False` keeps them)", stacklevel=2)
        if flipped:
            warnings.warn(f"{flipped} of {total} bodies of {name} were wound inside-out and were inverted "
                          "(`fix_orientation=False` keeps them)", stacklevel=2)
    try:
        return sample_mesh_input(mesh, samples)
    except ValueError as e:
        raise NpsrError(f"cannot sample {name}: {e}") from None


def cloud_of(obj, normals=None, samples: int = MESH_SAMPLES, fix_orientation: bool = True):
    """What the API accepts as a cloud, as ((N, 3) points, (N, 3) normals or None).

    ``obj`` is an (N, 3) array or tensor (with ``normals``), a ``trimesh.Trimesh`` or Open3D
    ``TriangleMesh`` (sampled by area, ``mesh_cloud``), a ``trimesh.Scene`` (what ``trimesh.load``
    gives for a GLB: its geometry as one), a ``trimesh.PointCloud`` (normals from its PLY
    properties or from ``normals``) or an Open3D ``PointCloud`` (its normals, if it has them).
    """
    import trimesh
    if isinstance(obj, trimesh.Scene):
        obj = _scene_geometry(obj, "the scene")
    if type(obj).__module__.startswith("open3d") and hasattr(obj, "triangles") and hasattr(obj, "vertices"):
        obj = trimesh.Trimesh(np.asarray(obj.vertices, dtype=np.float64), np.asarray(obj.triangles), process=False)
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

    The header is first held against the file's size (``check_input``, ``headers.preflight``); then
    the points it claims (NPY, NPZ, PLY, PCD, KITTI, LAS), the lines of a text cloud and the bytes the
    reader holds (trimesh's parse of a mesh) are checked against the memory budget (``max_memory``
    GiB, ``checks.memory_budget``) before they are allocated, and a mesh's ``samples`` before they are drawn.
    """
    path = Path(path)
    head = check_input(path)
    ext = extension_of(path)
    _check_claim(path, head.points, max_memory, head.held)
    claim = lambda count: _check_claim(path, count, max_memory)
    try:
        if ext == ".pcd":
            c = read_pcd(path)
        elif ext == ".bin":
            c = _read_kitti(path)
        elif ext in (".las", ".laz"):
            c = _read_las(path, head.points)
        elif ext == ".npz":
            c = _read_npz(path, claim)
        elif ext in TEXT_FORMATS:
            size = path.stat().st_size
            c = read_text_cloud(path, lambda lines: _check_claim(path, lines, max_memory, size,
                                                                 f"{path} has at least {lines} lines, so up to as many points, which"))
        else:
            c = _read_plain(path, ext, samples, fix_orientation, max_memory)
    except MemoryError:
        raise NpsrError(f"out of memory reading {path} ({path.stat().st_size / 2**20:.1f} MiB): use a smaller file, "
                        "or free some memory") from None
    p, n = c.points, c.normals
    if p.ndim != 2 or p.shape[1] != 3 or (n is not None and n.shape != p.shape):
        raise NpsrError(f"cannot read {path}: malformed file (points {p.shape}, normals {None if n is None else n.shape})")
    if c.viewpoint is not None:
        v = c.viewpoint
        if v.shape not in ((3,), c.points.shape) or not np.isfinite(v).all():
            raise NpsrError(f"cannot read {path}: its sensor positions (viewpoints) must be 3 finite numbers "
                            f"or one (x, y, z) per point, got shape {v.shape}")
    return c


def _check_claim(path: Path, count: int, budget: float | None, held: int = 0, what: str | None = None) -> None:
    """Refuse a file whose ``count`` points (``checks.POINT_BYTES`` each), with the ``held`` bytes its
    reader holds, would not fit in the memory budget; ``what`` names the cause."""
    from npsr.common.checks import POINT_BYTES, check_memory
    if what is None:
        what = f"{path} claims {count} points, which" if count else f"reading {path} ({path.stat().st_size / 2**20:.1f} MiB)"
    check_memory(POINT_BYTES * count + held, what, budget,
                 "use a smaller cloud, or a larger `max_memory` if the memory is there")


def check_input(path: str | Path) -> Claim:
    """Refuse (NpsrError) an input that is missing, not a regular file, of an unknown format, empty, or
    whose header claims what its size cannot hold (``headers.preflight``, which reads only headers);
    returns what the header claims."""
    from npsr.common.checks import check_regular_file
    path = Path(path)
    check_regular_file(path, "input file")
    ext = extension_of(path)
    if ext not in CLOUD_FORMATS:
        raise NpsrError(f"unknown input format {ext or '(none)'!r} for {path}; expected one of {', '.join(CLOUD_FORMATS)}")
    if path.stat().st_size == 0:
        raise NpsrError(f"input file is empty: {path}")
    return preflight(path)


def _read_plain(path: Path, ext: str, samples: int, fix_orientation: bool, max_memory: float | None = None) -> CloudFile:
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
    geom = load_mesh_like(path)
    p, n = _from_geometry(geom, path, samples, fix_orientation, max_memory)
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
                        shape, dtype = npy_header(f)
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


def _read_kitti(path: Path) -> CloudFile:
    """A LiDAR frame in the sensor's own frame, the sensor at the origin: a KITTI Velodyne scan, or a
    nuScenes ``*.pcd.bin`` (``base.bin_layout``; its size checked by ``headers.preflight``)."""
    a = np.fromfile(path, dtype="<f4").reshape(-1, bin_layout(path)[0])
    p = a[:, :3].astype(np.float64)
    return CloudFile(p[np.isfinite(p).all(axis=1)], None, np.zeros(3))


LAS_NORMALS = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"), ("NormalX", "NormalY", "NormalZ"))
LAS_SENSOR = ("sensor_x", "sensor_y", "sensor_z")  # extra dimensions: the position of the sensor of each point
LAS_CHUNK = 1 << 20  # points read at a time


def _read_las(path: Path, count: int) -> CloudFile:
    """A LAS / LAZ file of ``count`` points, the count its header claims (checked against its size and
    the memory budget by ``headers.preflight`` and ``read_cloud_file``). Extra dimensions named as in
    ``LAS_NORMALS`` are read as normals, and ``LAS_SENSOR`` as the sensor position of each point (what
    ``write_las`` writes)."""
    try:
        import laspy
    except ImportError:
        raise NpsrError(f"reading {path.suffix} needs laspy: pip install 'npsr[las]'") from None
    try:  # chunk by chunk into the final arrays: memory holds the (N, 3) arrays and one chunk
        with laspy.open(str(path)) as f:
            if int(f.header.point_count) != count:
                raise ValueError(f"laspy reads {f.header.point_count} points where the header says {count}")
            names = set(f.header.point_format.extra_dimension_names)
            found = [dims for dims in (next((d for d in LAS_NORMALS if set(d) <= names), None), LAS_SENSOR)
                     if dims is not None and set(dims) <= names]
            p = np.empty((count, 3))
            extra = {dims: np.empty((count, 3)) for dims in found}
            done = 0
            for chunk in f.chunk_iterator(LAS_CHUNK):
                rows = slice(done, done + len(chunk))
                if rows.stop > count:
                    raise ValueError(f"more points than the header's {count}")
                for i, axis in enumerate("xyz"):
                    p[rows, i] = chunk[axis]
                for dims, out in extra.items():
                    for i, d in enumerate(dims):
                        out[rows, i] = chunk[d]
                done = rows.stop
            if done != count:
                raise ValueError(f"{done} points where the header says {count}")
        normals = next((extra[d] for d in LAS_NORMALS if d in extra), None)
        sensor = extra.get(LAS_SENSOR)
    except Exception as e:  # laspy raises its own and lazrs errors
        raise NpsrError(f"cannot read {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'malformed'}") from None
    return CloudFile(p, normals, sensor)


def write_las(path: str | Path, points: np.ndarray, sensors: np.ndarray | None = None, scale: float = 0.001) -> None:
    """(N, 3) points (and the (N, 3) sensor position of each, as the ``LAS_SENSOR`` extra
    dimensions) as LAS 1.4 point format 6, coordinates stored to ``scale``; written atomically."""
    import io as _io
    try:
        import laspy
    except ImportError:
        raise NpsrError("writing .las needs laspy: pip install 'npsr[las]'") from None
    p = np.asarray(points, dtype=np.float64)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets = p.min(axis=0) if len(p) else np.zeros(3)
    header.scales = np.full(3, scale)
    if sensors is not None:
        header.add_extra_dims([laspy.ExtraBytesParams(name=d, type=np.float32) for d in LAS_SENSOR])
    las = laspy.LasData(header)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    if sensors is not None:
        for i, d in enumerate(LAS_SENSOR):
            las[d] = np.asarray(sensors[:, i], dtype=np.float32)
    buf = _io.BytesIO()
    las.write(buf)
    write_atomic(path, buf.getvalue())
