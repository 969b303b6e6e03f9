"""The classical spectral Poisson solver (DPSR), on the same rasteriser as the network.

Solves ``Laplace(u) = div V`` on the periodic box by division in the Fourier domain,
drops the constant term, and returns the indicator ``chi = -u`` shifted so that its
mean at the input points is 0: inside is positive, outside negative, the surface is
the 0 level. This is the physics-only baseline and an input channel of the network.
"""
from __future__ import annotations

import math

import torch

from npsr.field.rasterize import DEFAULT_SIGMA, as_batch, unit_rms, divergence_spectrum, frequencies, sample_grid, serial_mean


def solve_spectrum(div_hat: torch.Tensor, n: int) -> torch.Tensor:
    """Indicator spectrum from a divergence spectrum (B, n, n, n//2+1) -> real field (B, n, n, n), unshifted."""
    kx, ky, kz = frequencies(n, div_hat.device, div_hat.real.dtype)
    lap = -4.0 * math.pi ** 2 * (kx ** 2 + ky ** 2 + kz ** 2)
    lap[0, 0, 0] = 1.0
    chi_hat = -div_hat / lap
    chi_hat[:, 0, 0, 0] = 0
    return torch.fft.irfftn(chi_hat, s=(n, n, n), dim=(-3, -2, -1))


def shift_to_points(chi: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Subtract the mean of the field at the points, so the surface is the 0 level: (B, n, n, n)."""
    return chi - serial_mean(sample_grid(chi, points), 1).view(-1, 1, 1, 1)


def dpsr(points: torch.Tensor, normals: torch.Tensor, n: int, sigma: float = DEFAULT_SIGMA) -> torch.Tensor:
    """DPSR indicator on an n^3 grid.

    Args:
        points, normals: (B, N, 3) or (N, 3), box units.
    Returns:
        (B, n, n, n) field, positive inside, 0 at the surface, unit RMS.
    """
    points, normals = as_batch(points, normals)
    chi = solve_spectrum(divergence_spectrum(points, normals, n, sigma), n)
    return unit_rms(shift_to_points(chi, points))


def divergence_and_dpsr(points: torch.Tensor, normals: torch.Tensor, n: int, sigma: float = DEFAULT_SIGMA) -> tuple[torch.Tensor, torch.Tensor]:
    """Both fields from one splat and one forward FFT: ((B, n, n, n) divergence, (B, n, n, n) indicator), unit RMS."""
    points, normals = as_batch(points, normals)
    div_hat = divergence_spectrum(points, normals, n, sigma)
    div = torch.fft.irfftn(div_hat, s=(n, n, n), dim=(-3, -2, -1))
    chi = shift_to_points(solve_spectrum(div_hat, n), points)
    return unit_rms(div), unit_rms(chi)
