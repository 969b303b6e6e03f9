"""npsr: Neural Poisson Surface Reconstruction.

Oriented point clouds to watertight meshes, with the classical Poisson formulation
solved in one forward pass by a 3D Fourier Neural Operator.

Pipeline, one module per stage:
    io (formats) -> orientation / normals (signs, estimation) -> grid -> denoise
    -> rasterize (divergence field) -> poisson (DPSR) / model (FNO, layers)
    -> extract (level + marching cubes) -> refine (vertices onto the points' tangent planes);
    reconstruct is the API, methods the registry,
    scene the sliding windows; data, shapes, sampling, occupancy and train for training,
    worlds, scanner and scene_data for the scene model's scans;
    metrics, evaluate and bench for evaluation; cli for the commands.

The public names load torch on first use, so ``import npsr`` and ``npsr --help`` are quick.
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

from npsr.errors import NpsrError, OpenCloudWarning

# Large torch tensors on transparent huge pages: each fresh grid buffer otherwise costs one page
# fault per 4 KiB (docs/design.md, "Huge pages"). Torch reads this once, at its first allocation,
# so it takes effect when npsr is imported before torch; THP_MEM_ALLOC_ENABLE=0 keeps it off.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

if TYPE_CHECKING:
    from npsr.models.fno import FNO3d, FNOConfig
    from npsr.normals.orientation import oriented_normals
    from npsr.pipeline import reconstruct_file
    from npsr.reconstruct import DPSR, Reconstructor

__version__ = "0.1.0"
__all__ = ["reconstruct_file", "Reconstructor", "DPSR", "FNO3d", "FNOConfig", "NpsrError", "OpenCloudWarning", "oriented_normals", "__version__"]

_LAZY = {"reconstruct_file": "pipeline", "Reconstructor": "reconstruct", "DPSR": "reconstruct", "FNO3d": "models.fno", "FNOConfig": "models.fno",
         "oriented_normals": "normals.orientation"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'npsr' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
