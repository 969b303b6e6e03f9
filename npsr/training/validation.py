"""Validation during training: Chamfer-L1 and F-score on held-back generated shapes and on real meshes (the
pipeline's extraction at the training or inference grid), and MSE / IoU on held-back scene windows."""
from __future__ import annotations

import math

import numpy as np
import torch

from npsr.evaluation.metrics import compare_points, sample_surface
from npsr.field.denoise import denoise
from npsr.meshing.extract import extract_mesh
from npsr.models.features import make_inputs, shared_neighbours
from npsr.models.fno import FNO3d
from npsr.synthetic.sampling import corrupt
from npsr.training.config import TrainConfig
from npsr.training.scene_batches import scene_inputs

MESH_VAL = ((3000, 0.005), (3000, 0.025))  # (points, noise in unit-box units) of the validation on real meshes


def val_fields(model: FNO3d, records, cfg: TrainConfig, resolution: int, count: int = 3000, noise: float = 0.005):
    """(index, record, (n, n, n) occupancy, (N, 3) input points, (N, 3) their normals) of each held-back
    shape, from ``count`` points with noise ``noise`` (unit-box units)."""
    with torch.inference_mode():
        for i, rec in enumerate(records):
            rng = np.random.default_rng([cfg.seed, 99, i])
            p, n = corrupt(rec["points"], rec["normals"], rng, count, noise * cfg.model.extent)
            pt, nt = torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(n, dtype=torch.float32)
            idx = shared_neighbours(p.astype(np.float64), cfg.model.area_k)  # as in training
            pt = denoise(pt, nt, cfg.denoise, neighbours=idx)
            x = make_inputs(pt, nt, resolution, cfg.model, neighbours=idx).to(model_device(model))
            yield i, rec, model(x)[0].cpu().numpy(), pt.numpy(), n


def score_field(occ, rec, cfg: TrainConfig, i: int, method: str = "points",
                points: np.ndarray | None = None, normals: np.ndarray | None = None) -> tuple[float, float]:
    """(Chamfer-L1, F-score@1%) in the unit box of the mesh of ``occ`` cut by ``method`` (as at inference)."""
    try:
        mesh = extract_mesh(occ, method=method, points=points, normals=normals)
        mp, mn = sample_surface(mesh, 20000, seed=i)
    except ValueError:
        mp, mn = np.zeros((0, 3)), None
    s = compare_points(mp / cfg.model.extent, mn, rec["points"] / cfg.model.extent, rec["normals"])
    return s.chamfer_l1, s.fscore[0.01]


def validate(model: FNO3d, records, cfg: TrainConfig, resolution: int, count: int = 3000, noise: float = 0.005,
             prefix: str = "val") -> dict[str, float]:
    """Chamfer-L1 and F-score@1% on held-back shapes from ``count`` points with noise ``noise``
    (unit-box units), as ``{prefix}_cd_{resolution}`` and ``{prefix}_f_{resolution}``."""
    model.eval()
    scores = [score_field(occ, rec, cfg, i, points=p, normals=n)
              for i, rec, occ, p, n in val_fields(model, records, cfg, resolution, count, noise)]
    model.train()
    return {f"{prefix}_cd_{resolution}": float(np.mean([c for c, _ in scores])),
            f"{prefix}_f_{resolution}": float(np.mean([f for _, f in scores]))}


def validate_meshes(model: FNO3d, records, cfg: TrainConfig) -> dict[str, float]:
    """``validate`` on the real meshes of ``cfg.val_meshes`` in each condition of ``MESH_VAL``, at
    ``cfg.val_resolution`` or else the training grid n (keys ``mesh{points}n{noise}_cd_{n}`` and ``..._f_{n}``)."""
    row = {}
    for count, noise in MESH_VAL:
        row |= validate(model, records, cfg, cfg.val_resolution or cfg.resolution, count, noise,
                        prefix=f"mesh{count}n{noise:g}")
    return row


def mesh_score(row: dict) -> float:
    """The geometric mean of a log row's real-mesh Chamfer-L1 values (``validate_meshes``), inf
    without them: the figure that picks ``best.safetensors`` (lower is better)."""
    cds = [v for k, v in row.items() if k.startswith("mesh") and "_cd_" in k]
    return math.exp(sum(math.log(max(c, 1e-12)) for c in cds) / len(cds)) if cds else math.inf


def validate_scenes(model: FNO3d, records, cfg: TrainConfig) -> dict[str, float]:
    """MSE and IoU (at 0.5) of the held-back scene windows' occupancy."""
    model.eval()
    mse, inter, union = [], 0.0, 0.0
    with torch.inference_mode():
        for rec in records:
            items = [(torch.as_tensor(rec["points"]), torch.as_tensor(rec["normals"]), float(rec["sigma"]))]
            pred = model(scene_inputs(items, cfg, 0.0, [None]).to(model_device(model)))[0].cpu()
            occ = torch.as_tensor(rec["occ"], dtype=torch.float32) / 255.0
            mse.append(float(((pred - occ) ** 2).mean()))
            inter += float(((pred > 0.5) & (occ > 0.5)).sum())
            union += float(((pred > 0.5) | (occ > 0.5)).sum())
    model.train()
    return {"val_mse": float(np.mean(mse)), "val_iou": inter / max(union, 1.0)}


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of ``model``'s parameters (where its inputs must be)."""
    return next(model.parameters()).device
