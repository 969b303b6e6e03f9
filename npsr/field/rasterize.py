"""Rasterisation of oriented points into the smoothed divergence field (paper 3.1).

The grid is ``npsr.field.grid``'s: n^3 voxels over the box ``[-0.5, 0.5]^3``, axes (x, y, z);
here its boundaries are periodic.

Steps, all differentiable with respect to positions and normals:

1. trilinear splat of the normals onto the grid (O(N), ``index_add_``), divided by
   the voxel volume so the result approximates the same continuous density at every n;
2. Gaussian smoothing, finite-difference (central) divergence, Gaussian smoothing
   again, done as one pass in the Fourier domain (the symbols multiply);
3. division by the field's root mean square, so that the field does not depend on
   the number of points or the size of the shape.

Smoothing is given in *box units* (``sigma``, default 2/64, i.e. 2 voxels at 64^3):
one cloud therefore gives the same continuous field at 32^3, 64^3, 128^3 and 256^3,
which is what lets one model run at any resolution.
"""
from __future__ import annotations

import math

import torch

from npsr.field.grid import box_to_index

DEFAULT_SIGMA = 2.0 / 64.0


def as_batch(points: torch.Tensor, normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if points.dim() == 2:
        points, normals = points[None], normals[None]
    if points.shape != normals.shape or points.shape[-1] != 3:
        raise ValueError(f"points and normals must both be (B, N, 3); got {tuple(points.shape)} and {tuple(normals.shape)}")
    return points, normals


def splat(points: torch.Tensor, values: torch.Tensor, n: int) -> torch.Tensor:
    """Trilinear, periodic splat of per-point vectors.

    Args:
        points: (B, N, 3) positions in box units, [-0.5, 0.5].
        values: (B, N, C) per-point values (normals: C = 3).
        n: grid size.
    Returns:
        (B, C, n, n, n) density: the sum of trilinear weights times values, divided by
        the voxel volume ``1 / n^3``.
    """
    b, npts, _ = points.shape
    c = values.shape[-1]
    u = box_to_index(points, n)
    i0 = torch.floor(u.detach())
    f = u - i0  # (B, N, 3) fractional parts, carry gradients
    i0 = i0.long()
    base = (torch.arange(b, device=points.device) * n ** 3).view(b, 1)
    idx, src = [], []
    for dx in (0, 1):
        wx = f[..., 0] if dx else 1 - f[..., 0]
        ix = (i0[..., 0] + dx) % n
        for dy in (0, 1):
            wy = f[..., 1] if dy else 1 - f[..., 1]
            iy = (i0[..., 1] + dy) % n
            for dz in (0, 1):
                wz = f[..., 2] if dz else 1 - f[..., 2]
                iz = (i0[..., 2] + dz) % n
                idx.append((base + (ix * n + iy) * n + iz).reshape(-1))
                src.append((values * (wx * wy * wz)[..., None]).reshape(-1, c))
    out = values.new_zeros(b * n * n * n, c).index_add_(0, torch.cat(idx), torch.cat(src))
    out = out.view(b, n, n, n, c).permute(0, 4, 1, 2, 3)
    return out * float(n ** 3)


def frequencies(n: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integer frequencies (cycles per box) of an rfftn over an n^3 grid, broadcastable to (n, n, n//2+1)."""
    k = torch.fft.fftfreq(n, d=1.0 / n, device=device, dtype=dtype)
    kz = torch.fft.rfftfreq(n, d=1.0 / n, device=device, dtype=dtype)
    return k.view(n, 1, 1), k.view(1, n, 1), kz.view(1, 1, -1)


def gaussian_symbol(n: int, sigma: float, device=None, dtype=torch.float32) -> torch.Tensor:
    """Fourier transform of a Gaussian of standard deviation ``sigma`` box units: (n, n, n//2+1)."""
    # separable: a product of three 1-D factors, each exp taken in Python, so that the result does not
    # depend on how a vectorised exp splits the grid between threads (meshes stay byte-identical)
    k = torch.fft.fftfreq(n, d=1.0 / n).tolist()
    g = [math.exp(-2.0 * math.pi ** 2 * sigma ** 2 * f * f) for f in k]
    gx = torch.tensor(g, device=device, dtype=dtype)
    gz = torch.tensor(g[: n // 2 + 1], device=device, dtype=dtype)  # rfft's frequencies; f^2 is even in f
    return gx.view(n, 1, 1) * gx.view(1, n, 1) * gz.view(1, 1, -1)


def divergence_spectrum(points: torch.Tensor, normals: torch.Tensor, n: int, sigma: float = DEFAULT_SIGMA) -> torch.Tensor:
    """Spectrum of the smoothed divergence (Gaussian, central differences, Gaussian).

    Args:
        points: (B, N, 3) or (N, 3), box units.  normals: same shape.
    Returns:
        complex (B, n, n, n//2+1): rfftn of the divergence field (units: per box length,
        times the splat density).
    """
    points, normals = as_batch(points, normals)
    v = splat(points, normals, n)  # (B, 3, n, n, n)
    vh = torch.fft.rfftn(v, dim=(-3, -2, -1))
    kx, ky, kz = frequencies(n, points.device, points.dtype)
    g2 = gaussian_symbol(n, sigma, points.device, points.dtype) ** 2
    # central difference (f(x+h) - f(x-h)) / 2h has symbol i sin(2 pi k h) / h, h = 1/n
    d = [torch.sin(2 * math.pi * k / n) * n for k in (kx, ky, kz)]
    div = 1j * (vh[:, 0] * d[0] + vh[:, 1] * d[1] + vh[:, 2] * d[2])
    return div * g2


def serial_mean(x: torch.Tensor, dim, keepdim: bool = False) -> torch.Tensor:
    """``x.mean(dim)`` summed by one CPU thread: a parallel float reduction splits the sum by the
    thread count, and its rounding with it (meshes are byte-identical for any --threads)."""
    if x.device.type != "cpu":
        return x.mean(dim=dim, keepdim=keepdim)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return x.mean(dim=dim, keepdim=keepdim)
    finally:
        torch.set_num_threads(threads)


def unit_rms(x: torch.Tensor) -> torch.Tensor:
    dims = tuple(range(1, x.dim()))
    return x / (serial_mean(x.pow(2), dims, keepdim=True).sqrt() + 1e-12)


def rasterize(points: torch.Tensor, normals: torch.Tensor, n: int, sigma: float = DEFAULT_SIGMA) -> torch.Tensor:
    """The network's input: the smoothed divergence field, scaled to unit RMS.

    Args:
        points: (B, N, 3) or (N, 3) positions in box units ([-0.5, 0.5]).
        normals: same shape as ``points``; unit normals (any length is accepted).
        n: grid size (any positive integer; the CLI asks for multiples of 8).
        sigma: smoothing in box units.
    Returns:
        (B, n, n, n) float field, unit RMS per sample.
    """
    div = torch.fft.irfftn(divergence_spectrum(points, normals, n, sigma), s=(n, n, n), dim=(-3, -2, -1))
    return unit_rms(div)


def normal_field(points: torch.Tensor, normals: torch.Tensor, n: int, sigma: float = DEFAULT_SIGMA) -> torch.Tensor:
    """The smoothed normal field itself (ablation input, paper Table 8): (B, 3, n, n, n), unit RMS."""
    points, normals = as_batch(points, normals)
    vh = torch.fft.rfftn(splat(points, normals, n), dim=(-3, -2, -1))
    vh = vh * gaussian_symbol(n, sigma, points.device, points.dtype)
    return unit_rms(torch.fft.irfftn(vh, s=(n, n, n), dim=(-3, -2, -1)))


def sample_grid(field: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of a (B, n, n, n) field at (B, N, 3) box-unit points -> (B, N)."""
    grid = (2.0 * points).flip(-1)[:, None, None]  # (B, 1, 1, N, 3) ordered (z, y, x) for grid_sample
    out = torch.nn.functional.grid_sample(field[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, 0, 0, 0]
