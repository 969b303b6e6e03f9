"""The one registry of reconstruction methods: names for the CLI, objects for evaluate and bench.

Every method has ``reconstruct(points, normals, resolution) -> trimesh.Trimesh``. The
``*_unoriented`` and ``o3d_recipe`` methods ignore the given normals: they are what a user
with x y z only gets. Importing this module is cheap (the numerical stack loads on use).
"""
from __future__ import annotations

METHODS = {
    "npsr": "the shipped FNO (or --weights), 3 passes of denoising",
    "dpsr": "the classical spectral Poisson solver at Shape As Points' smoothing",
    "dpsr_denoise": "dpsr given npsr's denoising",
    "spsr": "Open3D screened Poisson, depth log2(resolution) (npsr[open3d])",
    "spsr_trim0.05": "spsr with vertices below the 5 % density quantile dropped (open)",
    "bpa": "Open3D ball pivoting (open)",
    "npsr_unoriented": "npsr on normals estimated and oriented by npsr (propagation), the given normals dropped",
    "dpsr_unoriented": "dpsr_denoise on the same estimated normals",
    "o3d_recipe": "Open3D's recipe for x y z only: estimate_normals, orient_normals_consistent_tangent_plane, spsr",
}


OPEN3D_METHODS = frozenset({"spsr", "spsr_trim0.05", "bpa", "o3d_recipe"})  # need the extra npsr[open3d]


def check_method(name: str) -> None:
    """Refuse, before any work, a method that is unknown or whose optional dependency is not installed."""
    from .errors import NpsrError
    if name not in METHODS:
        raise NpsrError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    if name in OPEN3D_METHODS:
        try:
            import open3d  # noqa: F401
        except ImportError as e:
            why = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise NpsrError(f"method {name} needs Open3D: pip install 'npsr[open3d]' ({why})") from None


def make_method(name: str, weights=None):
    """The method object called ``name`` (a key of ``METHODS``); ``weights`` for the npsr ones.

    Checked first by ``check_method``: an unknown name or a missing Open3D fails here, not on the first shape.
    """
    check_method(name)
    from .baselines import BallPivoting, Open3DRecipe, ScreenedPoisson, Unoriented
    from .denoise import DENOISE_ITERATIONS
    from .reconstruct import DPSR, Reconstructor
    factories = {
        "npsr": lambda: Reconstructor.load(weights),
        "dpsr": lambda: DPSR(),
        "dpsr_denoise": lambda: DPSR(denoise=DENOISE_ITERATIONS),
        "spsr": lambda: ScreenedPoisson(),
        "spsr_trim0.05": lambda: ScreenedPoisson(trim=0.05),
        "bpa": lambda: BallPivoting(),
        "npsr_unoriented": lambda: Unoriented(Reconstructor.load(weights), "npsr_unoriented"),
        "dpsr_unoriented": lambda: Unoriented(DPSR(denoise=DENOISE_ITERATIONS), "dpsr_unoriented"),
        "o3d_recipe": lambda: Open3DRecipe(),
    }
    return factories[name]()
