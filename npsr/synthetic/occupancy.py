"""Ground-truth occupancy: from signed distance functions, meshes and voxel grids.

All grids follow the rasteriser's convention (n^3 voxel centres over [-0.5, 0.5]^3,
axes x, y, z) and hold soft occupancy in [0, 1]: 1 inside, 0 outside.
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from skimage import measure

from npsr.field.grid import cell_centres, centers
from npsr.synthetic.shapes import SDF


def ramp(d: np.ndarray, n: int, width: float = 0.0) -> np.ndarray:
    """Soft occupancy clip(0.5 - d / w, 0, 1) of signed distances ``d`` (box units, negative inside):
    a linear ramp of width ``w`` box units whose 0.5 level is the surface; ``width`` 0 means one
    voxel of the n^3 grid (w = 1/n). float32, the shape of ``d``."""
    w = width if width > 0 else 1.0 / n
    return np.clip(0.5 - d / w, 0.0, 1.0).astype(np.float32)


def occupancy_from_sdf(sdf: SDF, n: int, width: float = 0.0) -> np.ndarray:
    """The ``ramp`` of an SDF on the n^3 grid: (n, n, n) float32."""
    return ramp(sdf(centers(n)).reshape(n, n, n), n, width)


def mesh_sdf_grid(mesh: trimesh.Trimesh, n: int, band: float = 2.0) -> np.ndarray:
    """Signed distance (box units, negative inside) of a closed mesh in box units at the n^3 voxel
    centres: (n, n, n) float32.

    Within ``band`` voxels of the surface the distance is exact (``triangle_distances``) and the sign
    is the generalised winding number's. Farther out the distance is that to dense surface samples
    (a ramp of a voxel or two never reads it), and each connected region of such voxels, which
    cannot cross the surface, takes the sign of one of its voxels.
    """
    from scipy import ndimage
    from npsr.common.knn import knn
    q = centers(n)
    samples = trimesh.sample.sample_surface_even(mesh, 100_000, seed=0)[0]
    dist, _ = knn(samples, q)
    near = dist < band / n
    regions, count = ndimage.label(~near.reshape(n, n, n))  # far regions 1..count; 0 is the band
    regions = regions.ravel()
    first = np.unique(regions, return_index=True)[1][-count:] if count else np.zeros(0, dtype=int)
    band_idx = np.flatnonzero(near)
    w = winding_numbers(mesh.vertices, mesh.faces, q[np.concatenate([band_idx, first])],
                        chunk=max(16, (1 << 18) // len(mesh.faces)))
    inside = np.r_[False, np.abs(w[len(band_idx):]) > 0.5][regions]  # each far region's one reading
    inside[band_idx] = np.abs(w[:len(band_idx)]) > 0.5
    if near.any():
        dist[near] = triangle_distances(mesh.vertices, mesh.faces, q[near])
    return np.where(inside, -dist, dist).astype(np.float32).reshape(n, n, n)


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Generalised winding numbers (Jacobson et al. 2013) of a triangle soup at query points.

    About 1 inside, 0 outside, and a robust inside test for open meshes and polygon soup.
    Args: vertices (V, 3), faces (F, 3) int, queries (Q, 3). Returns (Q,) float64.
    """
    tri = torch.as_tensor(vertices[faces], dtype=torch.float64)  # (F, 3, 3)
    q = torch.as_tensor(queries, dtype=torch.float64)
    out = torch.empty(len(q), dtype=torch.float64)
    for s in range(0, len(q), chunk):
        r = tri[None] - q[s:s + chunk, None, None]  # (C, F, 3, 3)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[s:s + chunk] = torch.atan2(det, den).sum(-1) / (2 * torch.pi)
    return out.numpy()


def _segment_distances(q: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distances (C, F) from (C, 1, 3) points to the (1, F, 3) -> (1, F, 3) segments."""
    ab = b - a
    t = (((q - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-30)).clamp(0.0, 1.0)
    return (q - (a + t[..., None] * ab)).norm(dim=-1)


def triangle_distances(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Unsigned distance from each query to the nearest triangle: the plane's where the foot of the
    perpendicular falls inside the triangle, else the nearest edge's. Args: vertices (V, 3), faces
    (F, 3) int, queries (Q, 3). Returns (Q,) float64, in the units of the vertices."""
    tri = torch.as_tensor(vertices[faces], dtype=torch.float64)  # (F, 3, 3)
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    nrm = torch.cross(b - a, c - a, dim=-1)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    q_all = torch.as_tensor(queries, dtype=torch.float64)
    out = torch.empty(len(q_all), dtype=torch.float64)
    step = max(1, chunk // len(faces))
    for s in range(0, len(q_all), step):
        q = q_all[s:s + step, None]  # (C, 1, 3)
        h = ((q - a) * nrm).sum(-1)  # signed height over each plane
        foot = q - h[..., None] * nrm
        side = lambda u, v: (torch.cross(v - u, foot - u, dim=-1) * nrm).sum(-1) >= 0
        inside = side(a, b) & side(b, c) & side(c, a)
        edge = torch.minimum(torch.minimum(_segment_distances(q, a, b), _segment_distances(q, b, c)),
                             _segment_distances(q, c, a))
        out[s:s + step] = torch.where(inside, h.abs(), edge).min(dim=1).values
    return out.numpy()


def occupancy_from_mesh(mesh: trimesh.Trimesh, n: int) -> np.ndarray:
    """Occupancy of a mesh (in box units) on the n^3 grid by generalised winding numbers: (n, n, n) float32 in {0, 1}."""
    w = winding_numbers(mesh.vertices, mesh.faces, centers(n))
    return (np.abs(w) > 0.5).astype(np.float32).reshape(n, n, n)


def resample_voxels(vox: np.ndarray, n: int) -> np.ndarray:
    """Resample a solid voxel grid covering the box to n^3 (trilinear, then thresholded at 0.5): (n, n, n) float32."""
    v = torch.as_tensor(vox.astype(np.float32))[None, None]
    r = torch.nn.functional.interpolate(v, size=(n, n, n), mode="trilinear", align_corners=False)[0, 0]
    return (r > 0.5).float().numpy()


def mesh_from_field(field: np.ndarray, level: float, lo: float = -0.5, hi: float = 0.5) -> trimesh.Trimesh:
    """Marching cubes of ``field`` (n, n, n), sampled at voxel centres of [lo, hi]^3, inside where field > level.

    The field is padded with one layer below the level, so the surface is always closed.
    Returns a mesh in the same coordinates, faces oriented outward.
    """
    n = field.shape[0]
    pad = np.pad(field.astype(np.float32), 1, mode="constant", constant_values=min(float(field.min()), level) - 1.0)
    verts, faces, _, _ = measure.marching_cubes(pad, level=level, method="lewiner")
    h = (hi - lo) / n
    verts = cell_centres(verts - 1, lo, h)
    # no vertex merging: marching cubes already shares vertices, and merging two that lie
    # within round-off of each other (a crossing next to a grid point) breaks the manifold
    faces = faces[:, ::-1]
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    tri = verts[faces]  # the signed volume's sign, without trimesh's full mass properties
    if np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) < 0:
        mesh.invert()
    return mesh
