"""A learned normal estimator: a small PointNet on each point's neighbourhood.

PCA fits one plane to a point's k nearest neighbours, so under position noise and beside sharp
edges its direction is off by tens of degrees (experiments/2026-12-21.md). ``PatchNet`` reads the
same neighbourhood and predicts the direction of the surface normal, with a prior learned from the
project's generated shapes (``npsr.training.normals``): flat faces meeting at edges, thin walls, curved
parts, with and without noise.

A patch is the point's ``k`` nearest neighbours (itself included), centred on the point, scaled by
their RMS distance from it, and turned into the frame of their PCA (tangent, tangent, normal), so
the network sees neither the cloud's scale nor its pose. It predicts an unsigned direction in that
frame, as a correction of the PCA normal (0, 0, 1); the sign is left to orientation. The frame's
axes have arbitrary signs and the tangents an arbitrary turn, so training draws them at random.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from npsr.common.checks import check_fields
from npsr.errors import NpsrError
from npsr.common.knn import neighbours as knn_neighbours

PATCH_CHUNK = 1 << 12  # patches built and run at once
SHIPPED = "normals.safetensors"  # inside npsr/weights (docs/model_card_normals.md)


@dataclass(frozen=True)
class PatchNetConfig:
    k: int = 32           # neighbours in a patch, the point itself included
    width: int = 32       # channels of the first per-point layer; then 2x and 4x
    head: int = 128       # channels of the head's first layer

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "PatchNetConfig":
        """Checked: exactly the fields, each an int in its range (NpsrError otherwise)."""
        spec = {"k": ("int", 8, 128), "width": ("int", 4, 512), "head": ("int", 8, 2048)}
        if not isinstance(d, dict) or set(d) != set(spec):
            raise NpsrError(f"a normal model's config must have the fields {', '.join(spec)}, got {d!r}")
        cfg = PatchNetConfig(**d)
        check_fields(cfg, spec, prefix="a normal model's ")
        if cfg.head % 2:
            raise NpsrError(f"a normal model's head must be even, got {cfg.head}")
        return cfg


class PatchNet(nn.Module):
    """(B, k, 3) patches in their PCA frames -> (B, 3) unit normals in the same frames.

    A per-point MLP (3 -> w -> 2w -> 4w), max- and mean-pooled over the patch, then a head (8w ->
    h -> h/2 -> 3) whose output is added to (0, 0, 1), the PCA normal; the head's last layer starts
    at zero, so an untrained net returns the PCA normal."""

    def __init__(self, cfg: PatchNetConfig = PatchNetConfig()):
        super().__init__()
        self.cfg = cfg
        w, h = cfg.width, cfg.head
        self.point = nn.Sequential(nn.Linear(3, w), nn.ReLU(inplace=True), nn.Linear(w, 2 * w), nn.ReLU(inplace=True),
                                   nn.Linear(2 * w, 4 * w), nn.ReLU(inplace=True))
        self.head = nn.Sequential(nn.Linear(8 * w, h), nn.ReLU(), nn.Linear(h, h // 2), nn.ReLU(),
                                  nn.Linear(h // 2, 3))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        f = self.point(patches)                                        # (B, k, 4w)
        g = torch.cat([f.amax(dim=1), f.mean(dim=1)], dim=1)     # (B, 8w)
        v = self.head(g) + torch.tensor([0.0, 0.0, 1.0], dtype=patches.dtype, device=patches.device)
        return v / v.norm(dim=1, keepdim=True).clamp_min(1e-12)


def make_patches(points: np.ndarray, k: int, rows: np.ndarray | None = None,
                 neighbours: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The patches of (N, 3) points at ``rows`` (default: all): ((M, k, 3) float32 patches, (M, 3, 3)
    frames whose columns are the two tangents and the PCA normal, in the points' units).
    ``neighbours``: (N, >= k) kNN indices, each point first, if already found."""
    p = np.asarray(points, dtype=np.float64)
    rows = np.arange(len(p)) if rows is None else np.asarray(rows)
    idx = knn_neighbours(p, k) if neighbours is None else np.asarray(neighbours)[:, :k]
    q = p[idx[rows]] - p[rows, None]                                   # (M, k, 3)
    scale = np.sqrt((q ** 2).sum(axis=2).mean(axis=1)).clip(min=1e-300)
    q /= scale[:, None, None]
    c = q - q.mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("mki,mkj->mij", c, c))          # ascending: normal first
    frame = vec[:, :, ::-1].copy()                                      # tangent, tangent, normal
    return np.einsum("mki,mij->mkj", q, frame).astype(np.float32), frame


def learned_normals(model: PatchNet, points: np.ndarray, neighbours: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) unit normals (unsigned) of (N, 3) points from ``model``; no gradients."""
    p = np.asarray(points, dtype=np.float64)
    k = model.cfg.k
    if len(p) < k:
        raise ValueError(f"a learned normal needs at least {k} points, got {len(p)}")
    idx = knn_neighbours(p, k) if neighbours is None or neighbours.shape[1] < k else neighbours
    out = np.empty_like(p)
    with torch.inference_mode():
        for start in range(0, len(p), PATCH_CHUNK):
            rows = np.arange(start, min(start + PATCH_CHUNK, len(p)))
            patch, frame = make_patches(p, k, rows, idx)
            v = model(torch.from_numpy(patch)).double().numpy()
            out[rows] = np.einsum("mij,mj->mi", frame, v)
    return out / np.linalg.norm(out, axis=1, keepdims=True).clip(min=1e-300)


def load_normal_model(path: str | Path | None = None) -> PatchNet:
    """The ``PatchNet`` in a safetensors file (default: the one shipped in npsr/weights), its config
    read from the ``npsr_normals`` metadata and every tensor's name and shape checked; NpsrError for
    a missing, corrupt or mismatched file. Loaded once per path."""
    key = str(Path(path).resolve()) if path is not None else ""
    if key not in _LOADED:
        _LOADED[key] = _load(Path(path) if path is not None else Path(str(resources.files("npsr") / "weights" / SHIPPED)))
    return _LOADED[key]


_LOADED: dict[str, PatchNet] = {}


def _load(path: Path) -> PatchNet:
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    from npsr.common.tensorfile import read_metadata
    from npsr.common.checks import check_regular_file
    check_regular_file(path, "normal model file")
    try:
        meta = read_metadata(path)
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise NpsrError(f"cannot read normal model {path}: not a valid safetensors file ({e})") from None
    try:
        cfg = PatchNetConfig.from_dict(json.loads(meta["npsr_normals"])["model"])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise NpsrError(f"{path} is not a normal model: its metadata has no valid npsr_normals") from None
    model = PatchNet(cfg)
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if want != got:
        raise NpsrError(f"{path}: its tensors do not match a normal model with config {cfg.to_dict()}")
    if not all(torch.isfinite(v).all() for v in tensors.values()):
        raise NpsrError(f"{path}: a tensor has NaN or inf values")
    model.load_state_dict({k: v.float() for k, v in tensors.items()})
    return model.eval()
