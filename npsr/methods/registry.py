"""The one registry of reconstruction methods: names for the CLI, objects for evaluate, bench and scenes.

Every method is a ``Method``: ``reconstruct(points, normals, resolution) -> trimesh.Trimesh``.
The grid methods (npsr, DPSR) are also ``FieldMethod``s: a differentiable ``occupancy`` and the
window ``field`` that scenes blend. The ``*_unoriented`` and ``o3d_recipe`` methods ignore the
given normals: they are what a user with x y z only gets. ``truth`` is each shape's own mesh, which
evaluate and bench score as the floor of the metrics. Importing this module is cheap (the
numerical stack loads on use). To add a method: a class with these members, a line in
``METHODS`` and one in ``make_method``.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    import torch
    import trimesh


@runtime_checkable
class Method(Protocol):
    """A reconstruction method: an oriented cloud in, a mesh in the input's coordinates out."""

    name: str

    def reconstruct(self, points, normals=None, resolution: int = 128, threshold: str = "points") -> "trimesh.Trimesh":
        """(N, 3) points and (N, 3) normals (input units) -> a mesh; ``resolution`` sets the grid or octree depth."""
        ...


@runtime_checkable
class FieldMethod(Method, Protocol):
    """A ``Method`` that solves on the n^3 grid of ``npsr.field.grid``: what scenes and gradients need."""

    device: "torch.device"
    extent: float
    denoise: int                 # passes of denoise.denoise before the field
    max_memory: float | None     # GiB
    fix_orientation: bool
    threads: int | str | None    # torch threads while reconstructing ("auto": threads.free_cores)

    def occupancy(self, points, normals, resolution: int = 64) -> "torch.Tensor":
        """(r, r, r) field over the cloud's padded box, differentiable in points and normals."""
        ...

    def field(self, p: "torch.Tensor", n: "torch.Tensor", resolution: int, sigma: float | None = None,
              neighbours: "np.ndarray | None" = None) -> "torch.Tensor":
        """(1, r, r, r) field of box-unit points as they are, smoothed by ``sigma`` box units
        (``neighbours``: the points' ``knn.neighbours``, for area weights)."""
        ...

    def cloud_sigma(self, p, resolution: int) -> float:
        """The smoothing, box units, that ``field`` uses for these box-unit points by default."""
        ...

    def level(self, field: "np.ndarray", threshold: str) -> float | None:
        """Where to cut ``field``, or None for ``extract.threshold``."""
        ...

    def check_grid(self, resolution: int, points: int = 0, name: str = "resolution") -> int:
        """Refuse a grid that is invalid or would not fit in memory, before any work."""
        ...

METHODS = {
    "npsr": "the shipped FNO (or --weights), 3 passes of denoising",
    "dpsr": "the classical spectral Poisson solver at Shape As Points' smoothing",
    "dpsr_denoise": "dpsr given npsr's denoising, area weights and tangent discs",
    "dpsr_twin": "dpsr given npsr's denoising and the smoothing rule of npsr's weights (--weights)",
    "spsr": "Open3D screened Poisson, depth log2(resolution) (npsr[open3d])",
    "spsr_trim0.05": "spsr with vertices below the 5 % density quantile dropped (open)",
    "bpa": "Open3D ball pivoting (open)",
    "npsr_unoriented": "npsr on normals estimated and oriented by npsr (virtual views), the given normals dropped",
    "npsr_unoriented_pca": "npsr_unoriented with the PCA directions in place of the learned estimator's",
    "dpsr_unoriented": "dpsr_denoise on the same estimated normals",
    "o3d_recipe": "Open3D's recipe for x y z only: estimate_normals, orient_normals_consistent_tangent_plane, spsr",
    "truth": "the true mesh itself: the metrics' floor (its two samplings are not at distance 0)",
}


GRID_METHODS = ("npsr", "dpsr")  # FieldMethods: what ``npsr reconstruct`` (single grids and scenes) offers
SCENE_METHODS = (*GRID_METHODS, "dpsr_denoise", "spsr", "spsr_trim0.05")  # what ``npsr bench --scenes`` runs
OPEN3D_METHODS = frozenset({"spsr", "spsr_trim0.05", "bpa", "o3d_recipe"})  # need the extra npsr[open3d]
WEIGHTED_METHODS = frozenset({"npsr", "dpsr_denoise", "dpsr_twin", "npsr_unoriented", "npsr_unoriented_pca"})  # read --weights


def check_weights_read(methods, weights) -> None:
    """Refuse, before any work, ``weights`` that none of ``methods`` reads (they would be ignored)."""
    from npsr.errors import NpsrError
    if weights is not None and not WEIGHTED_METHODS & set(methods):
        raise NpsrError(f"none of the methods {', '.join(methods)} reads `weights` (only "
                        f"{', '.join(m for m in METHODS if m in WEIGHTED_METHODS)} do): drop `weights`")


def check_method(name: str) -> None:
    """Refuse, before any work, a method that is unknown or whose optional dependency is not installed."""
    from npsr.errors import NpsrError
    if name not in METHODS:
        raise NpsrError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    if name in OPEN3D_METHODS:
        try:
            import open3d  # noqa: F401
        except ImportError as e:
            why = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise NpsrError(f"method {name} needs Open3D: pip install 'npsr[open3d]' ({why})") from None


def _splats(weights, model: str) -> dict:
    """What dpsr_denoise and dpsr_unoriented take from the npsr weights' config (``weights``, default
    the shipped ``model``): the area weights' stray rule and the tangent discs."""
    from npsr.models.weights import read_config, shipped_weights_path
    cfg = read_config(weights or shipped_weights_path(model))
    return {"area_far": cfg.area_far, "disc": cfg.disc}


def make_method(name: str, weights=None, device=None, denoise: int | None = None, model: str = "object") -> Method:
    """The method object called ``name`` (a key of ``METHODS``); ``weights`` (default: the shipped
    ``model``, "object" or "scene") and ``device`` for the npsr ones; ``denoise`` passes for npsr and
    dpsr (default: each method's own).

    Checked first by ``check_method``: an unknown name or a missing Open3D fails here, not on the first shape.
    """
    check_method(name)
    from npsr.methods.baselines import BallPivoting, Open3DRecipe, ScreenedPoisson, Truth, Unoriented
    from npsr.field.denoise import DENOISE_ITERATIONS
    from npsr.models.features import AREA_K
    from npsr.reconstruct import DPSR, Reconstructor
    from npsr.models.weights import read_config
    passes = DENOISE_ITERATIONS if denoise is None else denoise
    factories = {
        "npsr": lambda: Reconstructor.load(weights, device, passes, model),
        "dpsr": lambda: DPSR(device=device or "cpu", denoise=denoise or 0, refine=False),  # Shape As Points as published
        # the stray rule of the model's area weights and its tangent discs too (the scene model keeps far
        # points: a scan's density falls with range)
        "dpsr_denoise": lambda: DPSR(denoise=DENOISE_ITERATIONS, area_k=AREA_K, **_splats(weights, model)),
        # DPSR on exactly the field npsr's weights read: their smoothing rule and extent, npsr's denoising
        "dpsr_twin": lambda: DPSR.like(read_config(weights), device or "cpu", DENOISE_ITERATIONS),
        "spsr": lambda: ScreenedPoisson(),
        "spsr_trim0.05": lambda: ScreenedPoisson(trim=0.05),
        "bpa": lambda: BallPivoting(),
        "npsr_unoriented": lambda: Unoriented(Reconstructor.load(weights), "npsr_unoriented"),
        "npsr_unoriented_pca": lambda: Unoriented(Reconstructor.load(weights), "npsr_unoriented_pca", estimator="pca"),
        "dpsr_unoriented": lambda: Unoriented(DPSR(denoise=DENOISE_ITERATIONS, area_k=AREA_K, **_splats(weights, model)),
                                              "dpsr_unoriented"),
        "o3d_recipe": lambda: Open3DRecipe(),
        "truth": lambda: Truth(),
    }
    method = factories[name]()
    method.name = name  # e.g. dpsr_denoise is a DPSR named for its row
    return method
