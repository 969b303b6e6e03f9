"""The scene model's training data as the loop reads it: a config's windows of scanned streets and rooms
(``scene_records``, made by ``scene_data``), a step's batch of them (``make_scene_batch``: symmetries that
keep z up) and their input grids, each with its scene's smoothing (``scene_inputs``)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from npsr.models.features import make_inputs
from npsr.training.batches import apply_symmetry
from npsr.training.config import TrainConfig


def make_scene_batch(records, cfg: TrainConfig, step: int, shard: tuple[int, int] = (0, 1)):
    """This process's share of step ``step``'s batch of scene windows: a list of ((N, 3) points,
    (N, 3) normals, smoothing) and the (b, n, n, n) occupancy. Symmetries keep z up: x and y swap
    and flip."""
    items, occs = [], []
    for i in range(shard[0], cfg.batch, shard[1]):
        rng = np.random.default_rng([cfg.seed, step, i])
        rec = records[rng.integers(len(records))]
        perm = np.r_[rng.permutation(2), 2]
        signs = np.r_[rng.choice([-1.0, 1.0], size=2), 1.0]
        p, n, o = apply_symmetry(rec["points"], rec["normals"], rec["occ"], perm, signs)
        items.append((torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(n, dtype=torch.float32),
                      float(rec["sigma"])))
        occs.append(o)
    return items, torch.as_tensor(np.stack(occs), dtype=torch.float32) / 255.0


def scene_inputs(items, cfg: TrainConfig, noise: float, gens) -> torch.Tensor:
    """(b, C, n, n, n) inputs of scene windows, each with its scene's smoothing (as reconstruct_scene)."""
    return torch.cat([make_inputs(p[None], n[None], cfg.resolution,
                                  replace(cfg.model, sigma=sig, sigma_voxels=0.0, sigma_noise=0.0), noise, g)
                      for (p, n, sig), g in zip(items, gens)])


def scene_records(cfg: TrainConfig):
    """(training windows, {kind: held-back windows}) of the scanned streets and rooms (``scene_data``)."""
    from functools import partial

    from npsr.models.features import cloud_sigma
    from npsr.synthetic.scans import TRAIN_SCENE_SEED0, VAL_SCENE_SEED0
    from npsr.training.scene_data import load_scene_records, prepare_scenes
    sigma_of = partial(cloud_sigma, n=cfg.resolution, cfg=cfg.model)  # pickles, for cfg.workers processes
    val_scenes = max(1, min(cfg.val_shapes, 4))
    windows = lambda kind, voxel, seed0, count: load_scene_records(prepare_scenes(
        cfg.cache, range(seed0, seed0 + count), voxel, cfg.resolution, cfg.scene_windows, sigma_of, kind, cfg.workers))
    train_recs, val_recs = [], {}
    for kind, count, voxel in (("street", cfg.scenes, cfg.voxel_size), ("room", cfg.rooms, cfg.room_voxel_size)):
        if count:
            train_recs += windows(kind, voxel, TRAIN_SCENE_SEED0, count)
            val_recs[kind] = windows(kind, voxel, VAL_SCENE_SEED0, val_scenes)
    return train_recs, val_recs
