"""All file formats in one place: oriented clouds in, meshes out (atomically).

Clouds: PLY (vertex x y z nx ny nz; a PLY mesh gives its vertices and vertex normals),
XYZ / PTS / TXT (6 columns), NPY ((N, 6) array), NPZ (arrays ``points`` and
``normals``), and meshes (OBJ, OFF, STL, GLB/GLTF: vertices with their vertex normals,
area-weighted from the faces where the file has none).
Meshes out: PLY, OBJ, STL, OFF, GLB, chosen by the output's extension.
Voxel grids (training and evaluation ground truth): binvox, ModelNet .mat (key
``instance``), .npz / .npy grids ((r, r, r) or a stack (K, r, r, r)).
"""
from __future__ import annotations

import errno
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import trimesh

from .errors import NpsrError

CLOUD_FORMATS = (".ply", ".xyz", ".pts", ".txt", ".npy", ".npz", ".obj", ".off", ".stl", ".glb", ".gltf")
MESH_FORMATS = (".ply", ".obj", ".stl", ".off", ".glb")


def _ext(path: Path) -> str:
    return path.suffix.lower()


def _load_mesh_like(path: Path):
    try:
        return trimesh.load(str(path), process=False, force=None)
    except Exception as e:  # trimesh raises many types for malformed files
        raise NpsrError(f"cannot read {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'malformed file'}") from None


def _ply_normals(geom) -> np.ndarray | None:
    raw = getattr(geom, "metadata", {}).get("_ply_raw", {})
    data = raw.get("vertex", {}).get("data") if isinstance(raw, dict) else None
    names = data.dtype.names if isinstance(data, np.ndarray) else (tuple(data) if isinstance(data, dict) else ())
    if names and all(k in names for k in ("nx", "ny", "nz")):
        return np.stack([np.asarray(data[k], dtype=np.float64).ravel() for k in ("nx", "ny", "nz")], axis=1)
    return None


def _from_geometry(geom, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    if isinstance(geom, trimesh.Scene):
        meshes = [g for g in geom.dump() if isinstance(g, (trimesh.Trimesh, trimesh.PointCloud))]
        if not meshes:
            raise NpsrError(f"{path} holds no points")
        geom = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    if isinstance(geom, trimesh.PointCloud):
        return np.asarray(geom.vertices, dtype=np.float64), _ply_normals(geom)
    if isinstance(geom, trimesh.Trimesh):
        pts = np.asarray(geom.vertices, dtype=np.float64)
        nrm = _ply_normals(geom)
        if nrm is None and len(geom.faces):
            nrm = np.asarray(geom.vertex_normals, dtype=np.float64)
        return pts, nrm
    raise NpsrError(f"{path} holds no points")


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read an oriented cloud: ((N, 3) points, (N, 3) normals or None), float64.

    Raises NpsrError for a missing file, an unknown format or a malformed file.
    """
    path = Path(path)
    if not path.exists():
        raise NpsrError(f"input file not found: {path}")
    if not path.is_file():
        raise NpsrError(f"input is not a file: {path}")
    ext = _ext(path)
    if ext not in CLOUD_FORMATS:
        raise NpsrError(f"unknown input format {ext or '(none)'!r} for {path}; expected one of {', '.join(CLOUD_FORMATS)}")
    if path.stat().st_size == 0:
        raise NpsrError(f"input file is empty: {path}")
    if ext in (".xyz", ".pts", ".txt"):
        try:
            a = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=("#", "//"))
        except (ValueError, UnicodeDecodeError) as e:
            raise NpsrError(f"cannot read {path}: expected 6 numeric columns per line ({str(e).splitlines()[0]})") from None
        if a.shape[1] < 6:
            raise NpsrError(f"{path} has {a.shape[1]} columns: no normals (need x y z nx ny nz)")
        return a[:, :3], a[:, 3:6]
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
            return a.astype(np.float64), None
        return a[:, :3].astype(np.float64), a[:, 3:6].astype(np.float64)
    if ext == ".npz":
        try:
            z = np.load(path, allow_pickle=False)
            if isinstance(z, np.ndarray):
                raise NpsrError(f"{path} is an .npy array, not an npz archive with 'points' and 'normals'")
            with z:
                if "points" not in z.files:
                    raise NpsrError(f"{path} has no array 'points' (found {', '.join(z.files) or 'none'})")
                pts = np.asarray(z["points"], dtype=np.float64)
                nrm = np.asarray(z["normals"], dtype=np.float64) if "normals" in z.files else None
        except NpsrError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise NpsrError(f"cannot read {path}: {e}") from None
        return pts, nrm
    return _from_geometry(_load_mesh_like(path), path)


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
    return geom


def check_output(path: str | Path, inputs: tuple[str | Path, ...] = ()) -> Path:
    """Validate an output path before any work: known extension, writable folder, not an input."""
    path = Path(path)
    if _ext(path) not in MESH_FORMATS:
        raise NpsrError(f"unknown output format {_ext(path) or '(none)'!r} for {path}; expected one of {', '.join(MESH_FORMATS)}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise NpsrError(f"output folder does not exist: {parent}")
    for i in inputs:
        if Path(i).exists() and path.exists() and os.path.samefile(i, path):
            raise NpsrError(f"output {path} is the input file; refusing to overwrite an input")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write bytes to a temporary file beside ``path``, flush it to disk, and rename it into place.

    A reader never sees a half-written file, and an existing file is replaced only whole.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as e:
        raise NpsrError(f"cannot write {path}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # the permissions of a plainly created file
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


def write_mesh(mesh: trimesh.Trimesh, path: str | Path) -> None:
    """Export by extension (PLY binary, OBJ, STL binary, OFF, GLB), atomically."""
    path = check_output(path)
    ext = _ext(path)[1:]
    data = mesh.export(file_type=ext)
    write_atomic(path, data if isinstance(data, bytes) else data.encode())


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
