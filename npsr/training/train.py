"""The training loop: ``train`` checks a config and holds its folder, ``_fit`` runs the steps (MSE, the
surface terms, Adam with a cosine schedule), validating, checkpointing and logging as the config asks.

The jobs around the loop are modules of their own: the recipe (``config``), the batches of shapes
(``batches``) and of scene windows (``scene_batches``, data from ``scene_data``), ``validation`` and the
run's files (``checkpoints``).
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from tqdm import tqdm

from npsr.common.atomic import LOCK_NAME, check_folder, hold_folder, missing_folders, remove_empty, write_atomic
from npsr.common.checks import check_resolution
from npsr.common.ranks import rank_and_world
from npsr.common.threads import cap_at_cores
from npsr.errors import NpsrError
from npsr.field.denoise import denoise
from npsr.models.features import make_inputs, shared_neighbours
from npsr.models.fno import FNO3d
from npsr.models.weights import save_model
from npsr.synthetic.shapes import WALLED_SEED0
from npsr.training.batches import make_batch
from npsr.training.checkpoints import init_from, load_checkpoint, log_rows, non_finite, save_checkpoint, trim_log
from npsr.training.config import VAL_SEED0, TrainConfig, cache_resolutions, fine_seeds
from npsr.training.data import load_records, prepare_generated, prepare_meshes, read_mesh_list
from npsr.training.scene_batches import make_scene_batch, scene_inputs, scene_records
from npsr.training.validation import mesh_score, validate, validate_meshes, validate_scenes


class Batches(torch.utils.data.IterableDataset):
    """Batches for steps start.. in background workers, each with its inputs already rasterised. Worker w
    of W makes steps start + w, start + w + W, ...; the loader takes them from its workers in turn, so
    the steps come in order and each batch is the same for any W (it depends on the seed and step only)."""

    def __init__(self, records, cfg: TrainConfig, start: int, shard: tuple[int, int] = (0, 1), fine_records=None):
        self.records, self.cfg, self.start, self.shard = records, cfg, start, shard
        self.fine_records = fine_records  # the records with a target at cfg.fine_resolution

    def __iter__(self):
        torch.set_num_threads(1)
        cfg = self.cfg
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        for step in range(self.start + worker, cfg.steps, workers):
            res, size = cfg.grid(step)
            items = range(self.shard[0], size, self.shard[1])
            gens = [torch.Generator().manual_seed((cfg.seed * 1_000_003 + step) * 1009 + i) for i in items]
            if cfg.on_scenes:  # windows already denoised, as the whole scene is
                batch, occ = make_scene_batch(self.records, cfg, step, self.shard)
                yield step, scene_inputs(batch, cfg, cfg.field_noise, gens), occ, None, None
                continue
            recs = self.fine_records if cfg.is_fine(step) else self.records
            p, n, occ, sp, sn = make_batch(recs, cfg, step, self.shard)
            # as reconstruct: one neighbour query of the cloud as given, for the denoising, the area
            # weights and the tangent discs
            idx = [shared_neighbours(q.double().numpy(), cfg.model.area_k) for q in p] if cfg.denoise else [None] * len(p)
            p = [denoise(q, m, cfg.denoise, neighbours=i) for q, m, i in zip(p, n, idx)]  # 0 passes: unchanged
            x = torch.cat([make_inputs(p[j][None], n[j][None], res, cfg.model, cfg.field_noise, g, idx[j])
                           for j, g in enumerate(gens)])
            yield step, x, occ, sp, sn


def _loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE between (B, n, n, n) grids."""
    return ((pred - target) ** 2).mean()


def surface_terms(pred: torch.Tensor, points: torch.Tensor, normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean (f - 0.5)^2, mean 1 - cos(-grad f, normal)) of the (B, n, n, n) prediction f read
    trilinearly at (B, S, 3) box-unit surface samples with (B, S, 3) outward unit normals; the
    gradient is the central difference of f (f is 1 inside, so -grad f points outwards)."""
    n = pred.shape[-1]
    f = pred[:, None]
    g = torch.stack([torch.gradient(pred, dim=d)[0] for d in (1, 2, 3)], dim=1)  # (B, 3, n, n, n), per voxel
    loc = (2.0 * points).flip(-1)[:, :, None, None]  # grid_sample's (W, H, D) = array axes (z, y, x)
    read = lambda t: torch.nn.functional.grid_sample(t, loc, align_corners=False)[..., 0, 0]  # (B, C, S)
    level = ((read(f)[:, 0] - 0.5) ** 2).mean()
    cos = torch.nn.functional.cosine_similarity(-read(g), normals.transpose(1, 2), dim=1, eps=1e-3 / n)
    return level, (1.0 - cos).mean()


def _lr(cfg: TrainConfig, step: int) -> float:
    t = min(step / max(cfg.steps, 1), 1.0)
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))


def train(cfg: TrainConfig, resume: bool = True, stop_at: int | None = None) -> Path:
    """Run (or resume) a training run; returns the path of the final weights.

    ``stop_at`` ends this process after that step (checkpointed), as an interruption would.
    """
    out = check_folder(cfg.out, "out")
    check_folder(cfg.cache, "cache")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise NpsrError("device cuda was asked for, but no CUDA device is available: use device=cpu")
    rank, world = rank_and_world()
    if cfg.batch % world or (cfg.fine_resolution and cfg.fine_batch % world):
        raise NpsrError(f"batch {cfg.batch} (and fine_batch {cfg.fine_batch} with a fine_resolution) must be a "
                        f"multiple of the {world} processes")
    cfg = replace(cfg, **{k: cap_at_cores(getattr(cfg, k), k) for k in ("threads", "workers", "loader_workers")})
    torch.set_num_threads(max(1, cfg.threads // world))
    torch.manual_seed(cfg.seed)
    m = cfg.model
    check_resolution(cfg.resolution, m.width, m.proj_hidden, m.in_channels, autograd=True, batch=cfg.batch,
                     parameters=m.parameter_count(), name="resolution", suggest_windows=False)
    if cfg.fine_resolution:
        check_resolution(cfg.fine_resolution, m.width, m.proj_hidden, m.in_channels, autograd=True,
                         batch=cfg.fine_batch, parameters=m.parameter_count(), name="fine_resolution",
                         suggest_windows=False)
    val_names = read_mesh_list(cfg.val_meshes, cfg.mesh_root) if cfg.val_meshes else []
    if val_names and cfg.on_scenes:
        raise NpsrError("val_meshes validates shape models, not scene models")
    made, before = missing_folders(out), set(os.listdir(out)) if out.is_dir() else set()
    lock = hold_folder(out, "out") if rank == 0 else None  # one writer: two runs in one folder would mix their files
    try:
        return _fit(cfg, out, rank, world, val_names, resume, stop_at)
    except BaseException:
        if lock is not None and set(os.listdir(out)) <= before | {LOCK_NAME}:  # ended before it wrote: leave nothing
            lock.close()
            if LOCK_NAME not in before:
                (out / LOCK_NAME).unlink(missing_ok=True)
            remove_empty(made)
        raise
    finally:
        if lock is not None:
            lock.close()


def _fit(cfg: TrainConfig, out: Path, rank: int, world: int, val_names: list[str],
         resume: bool, stop_at: int | None) -> Path:
    """The training loop of ``train``, once its checks have passed and it holds ``out``."""
    model = FNO3d(cfg.model).to(cfg.device)  # under torchrun, "cuda" is this rank's GPU (ranks: LOCAL_RANK)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if resume and (out / "ckpt.safetensors").exists():  # before the data, so that a bad checkpoint fails fast
        start = load_checkpoint(out, model, opt)
        tqdm.write(f"resuming from step {start}")
    elif cfg.init:
        init_from(model, cfg.init)
    writer = rank == 0  # one process writes checkpoints, weights and the log (a kill's torn writes went with hold_folder)
    fine_recs = val_mesh_recs = None
    if cfg.on_scenes:
        train_recs, val_recs = scene_records(cfg)
    else:
        res = cache_resolutions(cfg)
        seeds = [*range(cfg.shapes), *range(WALLED_SEED0, WALLED_SEED0 + cfg.walled)]
        train_recs = load_records(prepare_generated(cfg.cache, seeds, res, cfg.workers, cfg.surface_points, cfg.target_width))
        val_recs = load_records(prepare_generated(cfg.cache, range(VAL_SEED0, VAL_SEED0 + cfg.val_shapes), res,
                                                  cfg.workers, cfg.surface_points, cfg.target_width))
        if val_names:
            val_mesh_recs = load_records(prepare_meshes(cfg.cache, cfg.mesh_root, val_names, res, cfg.workers,
                                                        cfg.surface_points, cfg.target_width))
        if cfg.fine_resolution:
            fine_recs = load_records(prepare_generated(cfg.cache, fine_seeds(cfg), sorted({*res, cfg.fine_resolution}),
                                                       cfg.workers, cfg.surface_points, cfg.fine_target_width))
    if writer:
        write_atomic(out / "config.json", json.dumps(asdict(cfg), indent=1).encode())
        trim_log(out / "log.jsonl", start)
    log = open(out / "log.jsonl", "a") if writer else None
    loader = torch.utils.data.DataLoader(Batches(train_recs, cfg, start, (rank, world), fine_recs), batch_size=None,
                                         num_workers=cfg.loader_workers, prefetch_factor=4 if cfg.loader_workers == 1 else 2,
                                         pin_memory=cfg.device == "cuda")
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model)  # averages gradients over the processes
    model.train()
    bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", dynamic_ncols=True, disable=not writer)
    t0, seen = time.time(), 0
    best = min((mesh_score(r) for r in log_rows(out / "log.jsonl")), default=math.inf) if writer else math.inf
    try:
        for step, x, occ, sp, sn in loader:
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, step)
            torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout masks depend on the step only
            x, occ = x.to(cfg.device, non_blocking=True), occ.to(cfg.device, non_blocking=True)  # on the cpu: no copy
            sp, sn = (None, None) if sp is None else (sp.to(cfg.device), sn.to(cfg.device))
            pred = net(x)
            loss = _loss(pred, occ)
            if sp is not None:
                level, normal = surface_terms(pred, sp, sn)
                loss = loss + cfg.level_weight * level + cfg.normal_weight * normal
            if not torch.isfinite(loss):
                raise NpsrError(f"training diverged at step {step + 1}: the loss is {loss.item()}; nothing of this step "
                                "was saved (the last checkpoint is intact): lower lr and resume")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if world > 1:  # the global batch's loss, for the log
                import torch.distributed as dist
                loss = loss.detach().clone()
                dist.all_reduce(loss)
                loss /= world
            seen += x.shape[0] * world
            if not writer:
                if stop_at is not None and step + 1 >= stop_at:
                    break
                continue
            rate = seen / (time.time() - t0)
            bar.set_postfix(loss=f"{loss.item():.4f}", samples_s=f"{rate:.1f}")
            bar.update(1)
            row = {"step": step + 1, "loss": loss.item(), "lr": _lr(cfg, step), "samples_per_s": rate, "time": time.time(),
                   "processes": world}
            if (step + 1) % cfg.val_every == 0 or step + 1 == cfg.steps:
                if cfg.on_scenes:
                    row.update(validate_scenes(model, [r for recs in val_recs.values() for r in recs], cfg))
                    if len(val_recs) > 1:  # each kind's own score too
                        for kind, recs in val_recs.items():
                            row.update({f"{k}_{kind}": v for k, v in validate_scenes(model, recs, cfg).items()})
                else:
                    row.update(validate(model, val_recs, cfg, cfg.resolution))
                    if cfg.resolution != 64:
                        row.update(validate(model, val_recs[:4], cfg, 64))
                    if cfg.fine_resolution:
                        row.update(validate(model, val_recs[:4], cfg, cfg.fine_resolution))
                    if val_mesh_recs:  # the real-mesh validation keeps the weights that did best on it
                        row.update(validate_meshes(model, val_mesh_recs, cfg))
                        score = mesh_score(row)
                        if score < best:
                            best = score
                            save_model(model, out / "best.safetensors")
                            row["best"] = True
                tqdm.write(json.dumps(row))
            log.write(json.dumps(row) + "\n")
            log.flush()
            if (step + 1) % cfg.ckpt_every == 0 or step + 1 == cfg.steps or step + 1 == stop_at:
                bad = non_finite(dict(model.named_parameters()))
                if bad:
                    raise NpsrError(f"training diverged at step {step + 1}: parameter {bad} has NaN or inf values; "
                                    "not saved (the last checkpoint is intact): lower lr and resume")
                save_checkpoint(out, model, opt, step + 1, cfg)
                save_model(model, out / "model.safetensors")
            if stop_at is not None and step + 1 >= stop_at:
                break
    finally:  # an error's line starts on a line of its own
        bar.close()
    if writer:
        log.close()
        save_model(model, out / "model.safetensors")
    if world > 1:
        import torch.distributed as dist
        dist.barrier()
        dist.destroy_process_group()
    return out / "model.safetensors"
