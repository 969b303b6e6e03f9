"""The network's input grid, built from a cloud with the one rasteriser.

The smoothing of the rasteriser is chosen per cloud (``smoothing``):

    sigma = max(cfg.sigma, cfg.sigma_voxels / n, cfg.sigma_noise * noise(points))   [box units]

so a model can ask for a fixed width in box units (``sigma`` alone, the paper), a width
that follows the grid (``sigma_voxels``: finer grids keep finer detail), and more
smoothing where the cloud is noisy (``sigma_noise`` times ``normals.estimate_noise``).
The choice is made on detached points: it is a setting, not part of the graph.
"""
from __future__ import annotations

import numpy as np
import torch

from .model import FNOConfig
from .normals import estimate_noise
from .poisson import divergence_and_dpsr, dpsr
from .grid import grid_centers
from .rasterize import _batch, normal_field, rasterize


def smoothing(points: torch.Tensor | np.ndarray, n: int, sigma: float, sigma_voxels: float = 0.0,
              sigma_noise: float = 0.0) -> float:
    """Rasteriser smoothing in box units for one (N, 3) box-unit cloud (tensor or array) at grid size ``n``."""
    s = max(sigma, sigma_voxels / n)
    if sigma_noise > 0:
        p = points.detach().to("cpu", torch.float64).numpy() if isinstance(points, torch.Tensor) else np.asarray(points, np.float64)
        s = max(s, sigma_noise * estimate_noise(p[np.isfinite(p).all(axis=1)]))
    if not s > 0:
        raise ValueError("the rasteriser needs a positive smoothing (sigma, sigma_voxels or sigma_noise)")
    return s


def cloud_sigma(points: torch.Tensor | np.ndarray, n: int, cfg: FNOConfig) -> float:
    """``smoothing`` with the model's settings."""
    return smoothing(points, n, cfg.sigma, cfg.sigma_voxels, cfg.sigma_noise)


def make_inputs(points: torch.Tensor, normals: torch.Tensor, n: int, cfg: FNOConfig, noise: float = 0.0,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Channels-last input grid for ``FNO3d``.

    Args:
        points, normals: (B, N, 3) or (N, 3), box units (already normalised).
        n: grid size.
        cfg: the model's config (input kind, DPSR channel, coordinates, smoothing).
        noise: Gaussian noise, as a fraction of the mean absolute value of each field
            channel (paper: 0.05 while training, 0 at inference).
    Returns:
        (B, cfg.in_channels, n, n, n), channels-first.
    """
    points, normals = _batch(points, normals)
    sig = [cloud_sigma(p, n, cfg) for p in points]
    if len(set(sig)) > 1:  # one grid per cloud when their smoothings differ
        return torch.cat([_inputs(points[i:i + 1], normals[i:i + 1], n, cfg, s, noise, generator)
                          for i, s in enumerate(sig)])
    return _inputs(points, normals, n, cfg, sig[0], noise, generator)


def _inputs(points, normals, n: int, cfg: FNOConfig, sigma: float, noise: float, generator) -> torch.Tensor:
    chans: list[torch.Tensor] = []
    if cfg.input_kind == "normals":
        chans += list(normal_field(points, normals, n, sigma).unbind(1))
        if cfg.dpsr_channel:
            chans.append(divergence_and_dpsr(points, normals, n, sigma)[1])
    elif cfg.input_kind == "divergence":
        if cfg.dpsr_channel:
            chans += list(divergence_and_dpsr(points, normals, n, sigma))
        else:
            chans.append(rasterize(points, normals, n, sigma))
    elif cfg.input_kind == "indicator":  # the classical solution alone: smooth even where the points are noisy
        chans.append(dpsr(points, normals, n, sigma))
    else:
        raise ValueError(f"unknown input_kind {cfg.input_kind!r}")
    if noise > 0:
        chans = [c + noise * c.abs().mean(dim=(1, 2, 3), keepdim=True)
                 * torch.randn(c.shape, generator=generator, dtype=c.dtype, device=c.device) for c in chans]
    x = torch.stack(chans, dim=1)
    if cfg.coords:
        g = grid_centers(n, x.device, x.dtype).permute(3, 0, 1, 2).expand(x.shape[0], 3, n, n, n)
        x = torch.cat([x, g], dim=1)
    return x
