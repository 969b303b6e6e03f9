"""The batches of object training: step ``s``'s clouds drawn from the cached records, with noise and
symmetries as the config asks.

Every random choice of step ``s`` (shapes, point count, noise, symmetry) is drawn from a generator seeded
with ``(seed, s)``, so a resumed run sees exactly the data it would have seen without the interruption.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from npsr.synthetic.sampling import corrupt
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


def make_batch(records, cfg: TrainConfig, step: int, shard: tuple[int, int] = (0, 1)
               ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """This process's share of the batch of step ``step``: (b (N_i, 3) point tensors, b (N_i, 3)
    normal tensors, (b, n, n, n) occupancy, (b, S, 3) clean true surface samples, (b, S, 3) their
    outward normals), box units, S = ``cfg.surface_samples``; the last two are None when no surface
    term is weighted. N_i is the step's point count.
    n and b are ``cfg.grid(step)``; ``records`` must hold that grid's occupancy (``occ{n}``).
    ``shard = (rank, world)`` takes items rank, rank + world, ...;
    every item has its own generator, so the union over ranks is the one-process batch."""
    rng = np.random.default_rng([cfg.seed, step])
    count = int(round(math.exp(rng.uniform(math.log(cfg.min_points), math.log(cfg.max_points)))))
    extent = cfg.model.extent
    res, batch = cfg.grid(step)
    ps, ns, os_, ss, sns = [], [], [], [], []
    for i in range(shard[0], batch, shard[1]):
        rng = np.random.default_rng([cfg.seed, step, i])
        rec = records[rng.integers(len(records))]
        noisy = rng.random() > cfg.clean_prob
        noise = rng.uniform(0, cfg.noise_max) * extent if noisy else 0.0
        nnoise = rng.uniform(0, cfg.normal_noise_max) if noisy else 0.0
        p, n = corrupt(rec["points"], rec["normals"], rng, count, noise, nnoise)
        perm, signs = symmetry(rng)
        p, n, o = apply_symmetry(p, n, rec[f"occ{res}"], perm, signs)
        if cfg.level_weight or cfg.normal_weight:  # samples only for a loss that reads them
            pick = np.random.default_rng([cfg.seed, step, i, 1]).integers(len(rec["points"]), size=cfg.surface_samples)
            ss.append(rec["points"][pick][:, perm] * signs), sns.append(rec["normals"][pick][:, perm] * signs)
        ps.append(p), ns.append(n), os_.append(o)
    to = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32)
    each = lambda a: [torch.as_tensor(x, dtype=torch.float32) for x in a]
    return each(ps), each(ns), to(os_) / 255.0, (to(ss) if ss else None), (to(sns) if sns else None)
