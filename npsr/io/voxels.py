"""Solid voxel grids (training and evaluation ground truth) as (r, r, r) bool arrays with axes
(x, y, z): binvox, ModelNet .mat (key ``instance``), and .npz / .npy grids ((r, r, r) or a stack
(K, r, r, r)).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from npsr.errors import NpsrError
from npsr.common.checks import check_regular_file
from npsr.io.base import extension_of


VOXEL_FORMATS = (".binvox", ".mat", ".npz", ".npy")


def read_voxels(path: str | Path) -> list[np.ndarray]:
    """Solid voxel grids in a file, each (r, r, r) bool with axes (x, y, z).

    binvox: one grid; .mat: the array ``instance`` (3DShapeNets / ModelNet); .npz: the
    first array (``X_train`` in ModelNet10 dumps), a single grid or a stack of grids.
    """
    path = Path(path)
    check_regular_file(path, "voxel file")
    ext = extension_of(path)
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
