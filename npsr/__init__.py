"""npsr: Neural Poisson Surface Reconstruction.

Oriented point clouds to watertight meshes, with the classical Poisson formulation
solved in one forward pass by a 3D Fourier Neural Operator.

Pipeline, one module per stage:
    normalize -> rasterize (divergence field) -> poisson (DPSR) / model (FNO, layers)
    -> extract (Otsu + marching cubes); data, shapes, sampling, occupancy for training;
    metrics, evaluate and bench for evaluation; io for formats; normals for unoriented
    scans; scene for sliding windows; reconstruct for the API; cli for the commands.
"""
from .errors import NpsrError
from .model import FNO3d, FNOConfig
from .reconstruct import DPSR, Reconstructor

__version__ = "0.1.0"
__all__ = ["Reconstructor", "DPSR", "FNO3d", "FNOConfig", "NpsrError", "__version__"]
