"""The network's input grid, built from a cloud with the one rasteriser."""
from __future__ import annotations

import torch

from .model import FNOConfig
from .poisson import divergence_and_dpsr
from .rasterize import _batch, grid_centers, normal_field, rasterize


def make_inputs(points: torch.Tensor, normals: torch.Tensor, n: int, cfg: FNOConfig, noise: float = 0.0,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Channels-last input grid for ``FNO3d``.

    Args:
        points, normals: (B, N, 3) or (N, 3), box units (already normalised).
        n: grid size.
        cfg: the model's config (input kind, DPSR channel, coordinates, sigma).
        noise: Gaussian noise, as a fraction of the mean absolute value of each field
            channel (paper: 0.05 while training, 0 at inference).
    Returns:
        (B, cfg.in_channels, n, n, n), channels-first.
    """
    points, normals = _batch(points, normals)
    chans: list[torch.Tensor] = []
    if cfg.input_kind == "normals":
        chans += list(normal_field(points, normals, n, cfg.sigma).unbind(1))
        if cfg.dpsr_channel:
            chans.append(divergence_and_dpsr(points, normals, n, cfg.sigma)[1])
    elif cfg.input_kind == "divergence":
        if cfg.dpsr_channel:
            chans += list(divergence_and_dpsr(points, normals, n, cfg.sigma))
        else:
            chans.append(rasterize(points, normals, n, cfg.sigma))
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
