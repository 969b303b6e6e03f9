"""The network's input grid, built from a cloud with the one rasteriser.

The smoothing of the rasteriser is chosen per cloud (``smoothing``):

    sigma = max(cfg.sigma, cfg.sigma_voxels / n, cfg.sigma_noise * noise(points))   [box units]

so a model can ask for a fixed width in box units (``sigma`` alone, the paper), a width
that follows the grid (``sigma_voxels``: finer grids keep finer detail), and more
smoothing where the cloud is noisy (``sigma_noise`` times ``normals.estimate_noise``).
The choice is made on detached points: it is a setting, not part of the graph.

With ``area_k`` each normal is scaled by the surface area its point stands for
(``point_areas``), so that the splatted field approximates the surface integral of the
normals whatever the sampling density: without it, a sparse side of a cloud gives a
weaker divergence, and one level cannot cut both sides. The weights too are a setting.
"""
from __future__ import annotations

import numpy as np
import torch

from npsr.models.fno import FNOConfig
from npsr.normals.estimate import estimate_noise
from npsr.field.poisson import divergence_and_dpsr
from npsr.field.grid import grid_centers
from npsr.field.denoise import DENOISE_K
from npsr.field.discs import SPACING_K, disc_radius, tangent_discs
from npsr.common.knn import gather_rows, knn, neighbours as knn_neighbours
from npsr.field.rasterize import as_batch, normal_field, rasterize

AREA_K = 8        # the neighbours of the area estimate that the object pipeline weights normals with
AREA_CLIP = 4.0   # an area under the median / this is raised to it (clumps)
AREA_STRAY = FNOConfig.area_far  # over the median x this (3 times the typical spacing), a point is a stray and weighs as a typical one
AREA_OFF = 0.5    # farther than this x its neighbours' typical k-th distance off their tangent planes, a point is a stray


def _float64(a: torch.Tensor | np.ndarray) -> np.ndarray:
    """A detached float64 numpy copy of a tensor (any device) or array: what the settings are computed on."""
    return a.detach().to("cpu", torch.float64).numpy() if isinstance(a, torch.Tensor) else np.asarray(a, np.float64)


def _row_median(x: torch.Tensor) -> torch.Tensor:
    """The median of each row of a (N, K) tensor, the mean of the two middle values for even K (as
    ``np.median(x, axis=1)``)."""
    s = torch.sort(x, dim=1).values
    k = x.shape[1]
    return s[:, k // 2] if k % 2 else 0.5 * (s[:, k // 2 - 1] + s[:, k // 2])


def _median(x: torch.Tensor) -> float:
    """``np.median`` of a 1-D tensor."""
    return float(np.median(x.numpy()))


def point_areas(points: torch.Tensor | np.ndarray, normals: torch.Tensor | np.ndarray, k: int = AREA_K,
                neighbours: np.ndarray | None = None, far: float = AREA_STRAY) -> torch.Tensor:
    """(N,) float32 weights, mean 1, proportional to the surface area each of the (N, 3) points
    stands for on its own sheet: the squared distance to its k-th nearest neighbour among those
    whose (N, 3) normals agree with its own (positive dot product; the other side of a thin wall
    does not count), within its 2k nearest; set to the median for a stray point (over ``far`` times it,
    or off its neighbours' tangent planes by ``AREA_OFF`` of their k-th distance: an outlier weighs
    as a typical point); averaged over those k neighbours and raised to the median / ``AREA_CLIP``.
    Any units; detached; computed in float64 on the CPU. ``neighbours``: (N, >= 2k + 1) indices from
    ``knn.neighbours`` of these points or of the same points before a small move (denoising), in
    place of a query of their own; they are ranked again by distance here.
    ``far`` 0: no distance test, only the plane test."""
    p, nrm = torch.as_tensor(_float64(points)), torch.as_tensor(_float64(normals))
    n, K = len(p), 2 * k + 1
    if n <= K:
        return torch.ones(n)
    if neighbours is None:
        idx = torch.as_tensor(knn(p.numpy(), k=K)[1], dtype=torch.int64)  # ranked; each point its own first
    else:
        idx = torch.as_tensor(np.asarray(neighbours), dtype=torch.int64)
        if idx.dim() != 2 or len(idx) != n or idx.shape[1] < K:
            raise ValueError(f"neighbours must be ({n}, >= {K}) indices, got {tuple(idx.shape)}")
    unit = nrm / nrm.norm(dim=1, keepdim=True).clamp_min(1e-300)
    diff, ui = gather_rows(p, idx) - p[:, None], gather_rows(unit, idx)     # (N, K', 3) each
    d2 = torch.einsum("nkc,nkc->nk", diff, diff)
    agree = torch.einsum("nkc,nc->nk", ui, unit) > 0
    lift = torch.einsum("nkc,nkc->nk", diff, ui)  # each neighbour's height over the point's tangent plane
    if neighbours is not None:  # ranked by the distances now
        d2, order = torch.sort(d2, dim=1, stable=True)
        d2, order = d2[:, :K], order[:, :K]
        idx, agree, lift = idx.gather(1, order), agree.gather(1, order), lift.gather(1, order)
    agree[:, 0] = True
    count = torch.cumsum(agree, dim=1)
    col = torch.where(count[:, -1] >= k + 1, torch.argmax((count >= k + 1).to(torch.uint8), dim=1),
                      torch.full_like(count[:, 0], 2 * k))
    a = d2.gather(1, col[:, None])[:, 0]
    med = _median(a)
    if not med > 0:
        return torch.ones(n)
    # A stray point weighs as a typical point, not as the face its distance suggests, before the
    # average too, so that it does not inflate the points that have it for a neighbour. A stray is far
    # from the rest, or off the sheet its k nearest lie on: the median distance from their tangent
    # planes, against their own k-th distance, so that the sparse part of a sheet is not one.
    near = idx[:, 1:k + 1]
    stray = _row_median(lift[:, 1:k + 1].abs()) > AREA_OFF * torch.sqrt(_row_median(a[near]))
    if far > 0:
        stray |= a > med * far
    a = torch.where(stray, torch.full_like(a, med), a)
    mine = agree & (count <= k + 1)  # the point and its first k agreeing neighbours
    a = (a[idx] * mine).sum(dim=1) / mine.sum(dim=1)
    a = a.clamp_min(_median(a) / AREA_CLIP)
    return (a / a.mean()).to(torch.float32)


def area_weighted(points: torch.Tensor, normals: torch.Tensor, k: int, neighbours: np.ndarray | None = None,
                  far: float = AREA_STRAY) -> torch.Tensor:
    """(B, N, 3) or (N, 3) normals scaled by their points' ``point_areas`` (unchanged for k = 0);
    ``neighbours`` (for a single cloud) and ``far`` as there."""
    if not k:
        return normals
    flat = lambda a: a.reshape(-1, *a.shape[-2:])
    if neighbours is not None and flat(points).shape[0] != 1:
        raise ValueError("neighbours are for a single cloud")
    w = torch.stack([point_areas(p, n, k, neighbours, far) for p, n in zip(flat(points), flat(normals))])
    return normals * w.reshape(points.shape[:-1]).unsqueeze(-1).to(normals)


def splatted(points: torch.Tensor, normals: torch.Tensor, area_k: int, area_far: float = AREA_STRAY,
             disc: float = 0.0, neighbours: np.ndarray | None = None, sigma: float | list[float] = 0.0
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """What the rasteriser splats for (B, N, 3) or (N, 3) box-unit points with unit normals: the
    points, or with ``disc`` > 0 their tangent discs (``discs.tangent_discs``, radius ``disc`` x
    each point's spacing, a dot where that is under the cloud's smoothing ``sigma``, box units,
    one or one per cloud; a batch's clouds padded to one length with points of value 0, which
    splat nothing), and the normals weighted by their points' areas (``area_weighted``;
    ``area_k``, ``area_far``), shared among each disc. ``neighbours``: for a single cloud, its
    ``knn.neighbours``."""
    values = area_weighted(points, normals, area_k, neighbours, area_far)
    if not disc:
        return points, values
    flat = lambda a: a.reshape(-1, *a.shape[-2:])
    if neighbours is not None and flat(points).shape[0] != 1:
        raise ValueError("neighbours are for a single cloud")
    floors = sigma if isinstance(sigma, (list, tuple)) else [sigma] * flat(points).shape[0]
    out = [tangent_discs(p, v, u, disc_radius(p, disc, neighbours, s))
           for p, v, u, s in zip(flat(points), flat(values), flat(normals), floors)]
    if points.dim() == 2:
        return out[0]
    size = max(len(p) for p, _ in out)  # clouds with fewer discs are padded with points of value 0
    pad = lambda a, first: torch.cat([a, first.expand(size - len(a), -1)])
    return (torch.stack([pad(p, p[:1]) for p, _ in out]).reshape(*points.shape[:-2], size, 3),
            torch.stack([pad(v, torch.zeros_like(v[:1])) for _, v in out]).reshape(*points.shape[:-2], size, 3))


def smoothing(points: torch.Tensor | np.ndarray, n: int, sigma: float, sigma_voxels: float = 0.0,
              sigma_noise: float = 0.0) -> float:
    """Rasteriser smoothing in box units for one (N, 3) box-unit cloud (tensor or array) at grid size ``n``."""
    s = max(sigma, sigma_voxels / n)
    if sigma_noise > 0:
        p = _float64(points)
        s = max(s, sigma_noise * estimate_noise(p[np.isfinite(p).all(axis=1)]))
    if not s > 0:
        raise ValueError("the rasteriser needs a positive smoothing (sigma, sigma_voxels or sigma_noise)")
    return s


def shared_neighbours(points: np.ndarray, area_k: int, at_least: int = 0) -> np.ndarray:
    """(N, K) ``knn.neighbours`` of the (N, 3) points, the one query that the denoising, the area
    weights (``area_k``) and the tangent discs' spacing share: K = max(DENOISE_K, 2 area_k + 1,
    SPACING_K + 1, ``at_least``)."""
    return knn_neighbours(points, max(DENOISE_K, 2 * area_k + 1, SPACING_K + 1, at_least))


def cloud_sigma(points: torch.Tensor | np.ndarray, n: int, cfg: FNOConfig) -> float:
    """``smoothing`` with the model's settings."""
    return smoothing(points, n, cfg.sigma, cfg.sigma_voxels, cfg.sigma_noise)


def make_inputs(points: torch.Tensor, normals: torch.Tensor, n: int, cfg: FNOConfig, noise: float = 0.0,
                generator: torch.Generator | None = None, neighbours: np.ndarray | None = None) -> torch.Tensor:
    """Channels-last input grid for ``FNO3d``.

    Args:
        points, normals: (B, N, 3) or (N, 3), box units (already normalised).
        n: grid size.
        cfg: the model's config (input kind, DPSR channel, coordinates, smoothing, area weights).
        noise: Gaussian noise, as a fraction of the mean absolute value of each field
            channel (paper: 0.05 while training, 0 at inference).
        neighbours: for a single cloud, its ``knn.neighbours`` for the area weights (``point_areas``)
            and the tangent discs (``splatted``).
    Returns:
        (B, cfg.in_channels, n, n, n), channels-first.
    """
    points, normals = as_batch(points, normals)
    sig = [cloud_sigma(p, n, cfg) for p in points]
    points, normals = splatted(points, normals, cfg.area_k, cfg.area_far, cfg.disc, neighbours, sig)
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
