"""The batches of object training: step ``s``'s clouds drawn from the cached records, with noise, symmetries,
outliers, flipped patches, holes and uneven density as the config asks.

Every random choice of step ``s`` (shapes, point count, noise, symmetry) is drawn from a generator seeded
with ``(seed, s)``, so a resumed run sees exactly the data it would have seen without the interruption.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from npsr.synthetic.occupancy import narrow_thin
from npsr.synthetic.sampling import VIEW_DISTANCE, corrupt, occlude, random_viewpoints, uneven_keep
from npsr.training.config import TrainConfig


def symmetry(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return rng.permutation(3), rng.choice([-1.0, 1.0], size=3)


def apply_symmetry(points, normals, occ, perm, signs):
    points, normals = points[:, perm] * signs, normals[:, perm] * signs
    occ = np.transpose(occ, perm)
    for ax in range(3):
        if signs[ax] < 0:
            occ = np.flip(occ, axis=ax)
    return points, normals, np.ascontiguousarray(occ)


FLIP_PATCH_RADIUS = (0.05, 0.15)  # of the extent: the range of a flipped patch's radius
OUTLIER_BOX = 0.55                # outliers fill this share of the extent either side of the centre


def gross_errors(p: np.ndarray, n: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Outliers and a patch of flipped normals on one training cloud ((N, 3) box-unit points and
    normals), drawn from ``rng`` with the shares of ``cfg``. An outlier gets a random position in the
    cube of half-edge ``OUTLIER_BOX`` x extent (inside the grid's box) and a random normal."""
    extent = cfg.model.extent
    share = rng.uniform(0, cfg.outlier_max) if cfg.outlier_max and rng.random() < 0.5 else 0.0
    p, n = corrupt(p, n, rng, outliers=share, outlier_box=OUTLIER_BOX * extent)  # copies
    if cfg.flip_patch_prob and rng.random() < cfg.flip_patch_prob:
        centre = p[rng.integers(len(p))]
        radius = rng.uniform(*FLIP_PATCH_RADIUS) * extent
        n[np.linalg.norm(p - centre, axis=1) < radius] *= -1
    return p, n


OCCLUSION_VIEWS = (1, 4)  # the range of a holed sample's sensor count
DENSITY_RATIO = (2.0, 30.0)  # the range (log-uniform) of an uneven sample's density ratio
MIN_KEPT = 100               # a sample keeps its points when holes or thinning would leave fewer


def coverage(p: np.ndarray, n: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Holes from occlusion and uneven density on one training cloud ((N, 3) box-unit points and
    normals, centred), drawn from ``rng`` with the shares of ``cfg``: the points seen from 1-4
    sensors at ``VIEW_DISTANCE`` x extent (``sampling.occlude``), and a thinning along a random
    direction (``sampling.uneven_keep``). The target stays the whole shape: the network learns to
    close what a scan leaves open."""
    keep = np.ones(len(p), dtype=bool)
    if cfg.uneven_prob and rng.random() < cfg.uneven_prob:
        keep &= uneven_keep(p, math.exp(rng.uniform(*np.log(DENSITY_RATIO))), rng)
    if cfg.occlusion_prob and rng.random() < cfg.occlusion_prob:
        views = random_viewpoints(int(rng.integers(OCCLUSION_VIEWS[0], OCCLUSION_VIEWS[1] + 1)), np.zeros(3),
                                  VIEW_DISTANCE * cfg.model.extent, rng)
        keep &= occlude(p, views)
    return (p[keep], n[keep]) if keep.sum() >= MIN_KEPT else (p, n)


def make_batch(records, cfg: TrainConfig, step: int, shard: tuple[int, int] = (0, 1), mesh_records=None
               ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """This process's share of the batch of step ``step``: (b (N_i, 3) point tensors, b (N_i, 3)
    normal tensors, (b, n, n, n) occupancy, (b, S, 3) clean true surface samples, (b, S, 3) their
    outward normals), box units, S = ``cfg.surface_samples``; the last two are None when no surface
    term is weighted. N_i is the step's point count, less what holes and thinning (``coverage``) remove.
    n and b are ``cfg.grid(step)``; ``records`` must hold that grid's occupancy (``occ{n}``).
    ``shard = (rank, world)`` takes items rank, rank + world, ...;
    every item has its own generator, so the union over ranks is the one-process batch.
    With ``mesh_records``, an item is drawn from them with probability ``cfg.mesh_share``."""
    rng = np.random.default_rng([cfg.seed, step])
    count = int(round(math.exp(rng.uniform(math.log(cfg.min_points), math.log(cfg.max_points)))))
    extent = cfg.model.extent
    res, batch = cfg.grid(step)
    ps, ns, os_, ss, sns = [], [], [], [], []
    for i in range(shard[0], batch, shard[1]):
        rng = np.random.default_rng([cfg.seed, step, i])
        pool = records
        if mesh_records and np.random.default_rng([cfg.seed, step, i, 2]).random() < cfg.mesh_share:
            pool = mesh_records
        rec = pool[rng.integers(len(pool))]
        noisy = rng.random() > cfg.clean_prob
        noise = rng.uniform(0, cfg.noise_max) * extent if noisy else 0.0
        if noisy and cfg.heavy_noise_prob:  # its own generator: without it, batches are as before
            heavy = np.random.default_rng([cfg.seed, step, i, 5])
            if heavy.random() < cfg.heavy_noise_prob:
                noise = heavy.uniform(cfg.noise_max, cfg.heavy_noise_max) * extent
        nnoise = rng.uniform(0, cfg.normal_noise_max) if noisy else 0.0
        p, n = corrupt(rec["points"], rec["normals"], rng, count, noise, nnoise)
        perm, signs = symmetry(rng)
        if cfg.occlusion_prob or cfg.uneven_prob:  # each its own generator: without them, batches are as before
            p, n = coverage(p, n, cfg, np.random.default_rng([cfg.seed, step, i, 4]))
        if cfg.outlier_max or cfg.flip_patch_prob:
            p, n = gross_errors(p, n, cfg, np.random.default_rng([cfg.seed, step, i, 3]))
        p, n, o = apply_symmetry(p, n, rec[f"occ{res}"], perm, signs)
        if cfg.level_weight or cfg.normal_weight:  # samples only for a loss that reads them
            pick = np.random.default_rng([cfg.seed, step, i, 1]).integers(len(rec["points"]), size=cfg.surface_samples)
            ss.append(rec["points"][pick][:, perm] * signs), sns.append(rec["normals"][pick][:, perm] * signs)
        ps.append(p), ns.append(n), os_.append(o)
    to = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32)
    each = lambda a: [torch.as_tensor(x, dtype=torch.float32) for x in a]
    occ = to(os_) / 255.0
    if cfg.target_gain != 1.0:
        occ = (0.5 + cfg.target_gain * (occ - 0.5)).clamp_(0.0, 1.0)
    if cfg.thin_walls:
        width = cfg.fine_target_width if cfg.is_fine(step) else cfg.target_width
        occ = narrow_thin(occ, (width or 1.0 / res) * res / cfg.target_gain)
    return each(ps), each(ns), occ, (to(ss) if ss else None), (to(sns) if sns else None)
