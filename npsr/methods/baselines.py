"""Classical baselines behind the same interface as ``Reconstructor``: ``reconstruct(points, normals, resolution)``.

``ScreenedPoisson`` and ``BallPivoting`` need the optional extra ``npsr[open3d]``
(and, on Debian, ``apt-get install libusb-1.0-0`` for ``import open3d``).
"""
from __future__ import annotations

import math

import numpy as np
import trimesh

from npsr.common.checks import check_cloud
from npsr.errors import NpsrError
from npsr.common.knn import knn


def _open3d():
    try:
        import open3d as o3d
    except ImportError as e:
        raise NpsrError(f"this baseline needs Open3D: pip install 'npsr[open3d]' ({e})") from None
    return o3d


def octree_depth(extent: float, voxel_size: float) -> int:
    """Screened Poisson's octree depth whose cells are at most ``voxel_size`` over a cloud ``extent``
    across (Open3D's octree spans ``ScreenedPoisson.scale`` = 1.1 times the cloud): the depth at which
    npsr's scenes are compared with it."""
    return int(math.ceil(math.log2(extent * 1.1 / voxel_size)))


def _cloud(points, normals):
    o3d = _open3d()
    p, n = check_cloud(points, normals)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.normals = o3d.utility.Vector3dVector(n)
    return o3d, pcd, p


def _to_trimesh(mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)


class ScreenedPoisson:
    """Open3D's screened Poisson (Kazhdan & Hoppe 2013), octree depth matched to the grid: depth = log2(resolution).

    ``trim`` drops the vertices whose density is below that quantile (0.0: no trimming,
    which keeps the mesh closed; trimming removes the "balloons" but opens the mesh).
    """

    def __init__(self, trim: float = 0.0, scale: float = 1.1, threads: int = -1):
        self.trim, self.scale, self.threads = trim, scale, threads
        self.name = "spsr" if trim <= 0 else f"spsr_trim{trim:g}"

    def reconstruct(self, points, normals, resolution: int = 128, threshold: str = "otsu") -> trimesh.Trimesh:
        o3d, pcd, _ = _cloud(points, normals)
        return self._poisson(o3d, pcd, resolution)

    def _poisson(self, o3d, pcd, resolution: int) -> trimesh.Trimesh:
        depth = int(round(math.log2(resolution)))
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, width=0, scale=self.scale, linear_fit=False, n_threads=self.threads)
        if self.trim > 0:
            d = np.asarray(dens)
            mesh.remove_vertices_by_mask(d < np.quantile(d, self.trim))
        out = _to_trimesh(mesh)
        if len(out.faces) == 0:
            raise NpsrError("screened Poisson returned an empty mesh")
        return out


class BallPivoting:
    """Open3D's ball pivoting with radii of 1, 2 and 4 times the mean nearest-neighbour spacing (open surfaces)."""

    name = "bpa"

    def reconstruct(self, points, normals, resolution: int = 128, threshold: str = "otsu") -> trimesh.Trimesh:
        o3d, pcd, p = _cloud(points, normals)
        d, _ = knn(p, k=2)
        r = float(np.mean(d[:, 1]))
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            pcd, o3d.utility.DoubleVector([r, 2 * r, 4 * r]))
        out = _to_trimesh(mesh)
        if len(out.faces) == 0:
            raise NpsrError("ball pivoting returned an empty mesh")
        return out


class Truth:
    """The true mesh itself, scored like a method: what a perfect reconstruction reads, the floor of
    the metrics (two independent samplings of one surface are not at distance 0). It reconstructs
    nothing: ``npsr.evaluation.evaluate`` puts each shape's own mesh in its place."""

    name = "truth"

    def reconstruct(self, points, normals=None, resolution: int = 128, threshold: str = "points") -> trimesh.Trimesh:
        raise NpsrError("the truth method has no input to read: only evaluate and bench score it, against itself")


class Unoriented:
    """A method given x y z only: the normals passed in are dropped and estimated by npsr
    (``orientation.oriented_normals``: orientation by virtual views, directions by ``estimator``)."""

    def __init__(self, method, name: str, k: int = 16, estimator: str = "learned"):
        self.method, self.name, self.k, self.estimator = method, name, k, estimator

    def reconstruct(self, points, normals=None, resolution: int = 128, threshold: str = "points") -> trimesh.Trimesh:
        from npsr.normals.orientation import oriented_normals
        p = np.asarray(points, dtype=np.float64)
        return self.method.reconstruct(p, oriented_normals(p, self.k, estimator=self.estimator), resolution)


class Open3DRecipe(ScreenedPoisson):
    """What an Open3D user does with x y z only: ``estimate_normals`` (k nearest), then
    ``orient_normals_consistent_tangent_plane(k)``, then screened Poisson."""

    def __init__(self, k: int = 16):
        super().__init__()
        self.k, self.name = k, "o3d_recipe"

    def reconstruct(self, points, normals=None, resolution: int = 128, threshold: str = "otsu") -> trimesh.Trimesh:
        o3d = _open3d()
        p = np.asarray(points, dtype=np.float64)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(self.k))
        pcd.orient_normals_consistent_tangent_plane(self.k)
        return self._poisson(o3d, pcd, resolution)
