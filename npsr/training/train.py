"""Training, top to bottom: config, data, model, loop (MSE, Adam), validation, checkpoints.

Every random choice of step ``s`` (shapes, point count, noise, symmetry) is drawn from
a generator seeded with ``(seed, s)``, so a resumed run sees exactly the data it would
have seen without the interruption.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from npsr.common.checks import check_fields, check_resolution
from npsr.training.data import load_records, prepare_generated, prepare_meshes, read_mesh_list
from npsr.field.denoise import denoise
from npsr.errors import NpsrError
from npsr.meshing.extract import extract_mesh
from npsr.models.features import make_inputs, shared_neighbours
from npsr.common.atomic import LOCK_NAME, check_folder, hold_folder, missing_folders, remove_empty, write_atomic
from npsr.evaluation.metrics import compare_points, sample_surface
from npsr.models.fno import RETIRED, FNO3d, FNOConfig
from npsr.synthetic.occupancy import narrow_thin
from npsr.common.ranks import rank_and_world
from npsr.common.threads import cap_at_cores
from npsr.synthetic.sampling import VIEW_DISTANCE, corrupt, occlude, random_viewpoints, uneven_keep
from npsr.synthetic.shapes import CAD_SEED0, WALLED_SEED0
from npsr.common.tensorfile import atomic_save_file
from npsr.models.weights import load_model, save_model

VAL_SEED0 = 10_000_000  # generated shapes from this seed on are never trained on
RUN_FIELDS = ("out", "cache", "val_every", "ckpt_every", "threads", "workers", "device", "loader_workers", "init", "mesh_root",
              "val_meshes", "val_resolution")  # how a run executes
MESH_VAL = ((3000, 0.005), (3000, 0.025))  # (points, noise in unit-box units) of the validation on real meshes


def shipped_model() -> FNOConfig:
    """The model of the shipped weights' recipe: the paper's FNO, trained with the smoothing floor it
    runs with, whose lifting reads the fields' slope and curvature, the divergence's after two passes
    of blur (docs/design.md, "Slope and curvature at the lifting")."""
    return FNOConfig(sigma=3 / 512, local=True, local_blur=2)


@dataclass
class TrainConfig:
    out: str = "runs/default"
    cache: str = "cache"
    shapes: int = 320            # generated training shapes (seeds 0 .. shapes-1)
    walled: int = 160            # thin-walled training parts besides them (seeds shapes.WALLED_SEED0 ..)
    cad: int = 0                 # machined parts besides them (seeds shapes.CAD_SEED0 ..)
    exact_surface: bool = False  # generated samples on the SDF's surface with its normals (data.onto_surface)
    val_shapes: int = 8          # held-back generated shapes (seeds VAL_SEED0 ..)
    seed: int = 41
    steps: int = 900
    batch: int = 4
    resolution: int = 64
    fine_resolution: int = 0     # > 0: every fine_every-th step trains at this grid instead (the grid of inference)
    fine_every: int = 2
    fine_batch: int = 1          # the batch of those steps
    fine_shapes: int = 96        # training shapes with a target at that grid (evenly among generated and walled)
    fine_target_width: float = 0.0  # the ramp width of that grid's target, box units (0: one voxel of it)
    lr: float = 0.0005
    weight_decay: float = 1e-4
    lr_final: float = 0.1        # cosine decay to lr * lr_final
    min_points: int = 300
    max_points: int = 50000
    noise_max: float = 0.025     # position noise std, unit-box units (longest edge 1)
    clean_prob: float = 0.3      # share of clean samples
    heavy_noise_prob: float = 0.0  # share of the noisy samples whose noise std is drawn from (noise_max, heavy_noise_max)
    heavy_noise_max: float = 0.05  # unit-box units
    normal_noise_max: float = 0.1
    outlier_max: float = 0.0     # > 0: half the samples get a share in [0, outlier_max] of points moved to random places
    flip_patch_prob: float = 0.0  # share of samples with a patch of flipped normals (a ball around a random point)
    occlusion_prob: float = 0.0  # share of samples reduced to the points seen from 1-4 random sensor positions
    uneven_prob: float = 0.0     # share of samples whose density falls across the shape (by a ratio in DENSITY_RATIO)
    field_noise: float = 0.05    # paper 3.1, step 3
    denoise: int = 3             # passes of denoise.denoise on each training cloud (as reconstruct does)
    target_width: float = 1 / 32  # occupancy ramp width, box units (0: one voxel of the training grid)
    surface_weight: float = 0.0  # extra loss weight on voxels inside the ramp (0 < target < 1)
    target_gain: float = 1.0     # steepen the cached ramp: clip(0.5 + gain (occ - 0.5)), i.e. width / gain
    level_weight: float = 0.1    # weight of the mean (f - 0.5)^2 of the prediction at true surface samples
    normal_weight: float = 0.1   # weight of the mean 1 - cos(-grad f, true normal) at those samples
    surface_samples: int = 4096  # true surface samples per item for those two terms
    thin_walls: bool = False     # narrow the ramp to the local thickness where a body is thinner (occupancy.narrow_thin)
    meshes: str = ""             # a list of closed training meshes, lines "path licence" (data.read_mesh_list)
    mesh_root: str = "../shared/data/meshes"  # the folder those paths are relative to
    mesh_share: float = 0.0      # share of batch items drawn from those meshes rather than generated shapes
    scenes: int = 0              # > 0: train on windows of this many scanned streets (npsr.training.scene_data), not shapes
    rooms: int = 0               # > 0: and on windows of this many rooms scanned from inside (scene_data.scan_room)
    scene_windows: int = 16      # windows cut from each scene
    voxel_size: float = 0.15     # metres, the voxel of the street windows
    room_voxel_size: float = 0.05  # metres, the voxel of the room windows
    val_meshes: str = ""         # closed real meshes to validate on (one path a line, under mesh_root; never trained on)
    val_resolution: int = 0      # > 0: validate on them at this grid (the grid of inference) instead of the training grid
    val_every: int = 450
    ckpt_every: int = 25
    threads: int = 2
    workers: int = 2             # processes preparing shapes
    device: str = "cpu"          # where the network trains, "cpu" or "cuda" (the batches are rasterised on the CPU)
    loader_workers: int = 1      # processes rasterising the batches, each every loader_workers-th step (same batches)
    surface_points: int = 50000  # Poisson-disk samples cached per shape
    model: FNOConfig = field(default_factory=shipped_model)
    init: str = ""               # weights to start from (fine-tuning, e.g. the shipped model); same architecture

    SPEC = {"out": ("str", None), "cache": ("str", None), "shapes": ("int", 1, 10 ** 7), "val_shapes": ("int", 1, 10 ** 5),
            "walled": ("int", 0, 10 ** 7), "cad": ("int", 0, 10 ** 7), "exact_surface": ("bool",),
            "seed": ("int", 0, 2 ** 63 - 1), "steps": ("int", 1, 10 ** 9), "batch": ("int", 1, 4096),
            "resolution": ("int", 8, 4096), "fine_resolution": ("int", 0, 4096), "fine_every": ("int", 1, 10 ** 6),
            "fine_batch": ("int", 1, 4096), "fine_shapes": ("int", 1, 10 ** 7),
            "fine_target_width": ("float", 0.0, 0.5), "lr": ("float", 0.0, 10.0, True), "weight_decay": ("float", 0.0, 1.0),
            "lr_final": ("float", 0.0, 1.0), "min_points": ("int", 10, 10 ** 7), "max_points": ("int", 10, 10 ** 7),
            "noise_max": ("float", 0.0, 0.5), "clean_prob": ("float", 0.0, 1.0),
            "heavy_noise_prob": ("float", 0.0, 1.0), "heavy_noise_max": ("float", 0.0, 0.5), "normal_noise_max": ("float", 0.0, 10.0),
            "outlier_max": ("float", 0.0, 0.5), "flip_patch_prob": ("float", 0.0, 1.0),
            "occlusion_prob": ("float", 0.0, 1.0), "uneven_prob": ("float", 0.0, 1.0),
            "field_noise": ("float", 0.0, 10.0), "denoise": ("int", 0, 100), "target_width": ("float", 0.0, 0.5),
            "surface_weight": ("float", 0.0, 1e6), "target_gain": ("float", 1.0, 64.0),
            "thin_walls": ("bool",), "level_weight": ("float", 0.0, 1e6), "normal_weight": ("float", 0.0, 1e6),
            "surface_samples": ("int", 1, 10 ** 7), "meshes": ("str", None), "mesh_root": ("str", None),
            "mesh_share": ("float", 0.0, 1.0), "val_meshes": ("str", None), "val_resolution": ("int", 0, 4096),
            "scenes": ("int", 0, 10 ** 6), "rooms": ("int", 0, 10 ** 6),
            "scene_windows": ("int", 1, 10 ** 4), "voxel_size": ("float", 0.0, 100.0, True),
            "room_voxel_size": ("float", 0.0, 100.0, True),
            "val_every": ("int", 1, 10 ** 9), "ckpt_every": ("int", 1, 10 ** 9),
            "threads": ("int", 1, 4096), "workers": ("int", 1, 1024), "device": ("str", None),
            "loader_workers": ("int", 1, 256), "surface_points": ("int", 100, 10 ** 7),
            "init": ("str", None)}

    def __post_init__(self) -> None:
        check_fields(self, self.SPEC)
        if not isinstance(self.model, FNOConfig):
            raise NpsrError(f"model must be a model config, got {self.model!r}")
        if self.heavy_noise_prob and self.heavy_noise_max < self.noise_max:
            raise NpsrError(f"heavy_noise_max ({self.heavy_noise_max}) must be at least noise_max ({self.noise_max})")
        if self.max_points < self.min_points:
            raise NpsrError(f"max_points ({self.max_points}) must be at least min_points ({self.min_points})")
        if self.resolution % 8 or self.fine_resolution % 8 or self.val_resolution % 8:
            raise NpsrError(f"resolution, fine_resolution and val_resolution must be multiples of 8, got "
                            f"{self.resolution}, {self.fine_resolution} and {self.val_resolution}")
        if self.fine_resolution and self.on_scenes:
            raise NpsrError("fine_resolution trains on generated shapes only, not on scenes")
        if self.device not in ("cpu", "cuda"):
            raise NpsrError(f"device must be cpu or cuda, got {self.device!r}")
        if not self.out:
            raise NpsrError("out must name a folder")
        if bool(self.meshes) != (self.mesh_share > 0):
            raise NpsrError(f"meshes ({self.meshes!r}) and mesh_share ({self.mesh_share}) go together: "
                            "a list of training meshes needs a share above 0, and a share needs the list")
        if self.meshes and (self.on_scenes or self.fine_resolution):
            raise NpsrError("meshes train at resolution only, not with scenes or a fine_resolution")

    def is_fine(self, step: int) -> bool:
        """Whether training step ``step`` (0-based) is one at ``fine_resolution`` (every ``fine_every``-th)."""
        return bool(self.fine_resolution) and step % self.fine_every == self.fine_every - 1

    def grid(self, step: int) -> tuple[int, int]:
        """(grid size, batch) of training step ``step``: ``fine_resolution`` and ``fine_batch`` on a fine
        step (``is_fine``), else ``resolution`` and ``batch``."""
        return (self.fine_resolution, self.fine_batch) if self.is_fine(step) else (self.resolution, self.batch)

    @property
    def on_scenes(self) -> bool:
        """Whether this run trains on scanned scene windows (streets, rooms) rather than shapes."""
        return self.scenes > 0 or self.rooms > 0

    def recipe(self) -> dict:
        """The fields that decide the trained weights (all but ``RUN_FIELDS``), the model's included:
        what a model card records, and what the defaults of this class are for the shipped model."""
        d = asdict(self)
        return {k: v for k, v in d.items() if k not in RUN_FIELDS}

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        if not isinstance(d, dict):
            raise NpsrError(f"a training config is a JSON object of fields, got {type(d).__name__}")
        d = dict(d)
        model = d.pop("model", {})
        if not isinstance(model, dict):
            raise NpsrError(f"model must be an object of model fields, got {model!r}")
        try:  # the fields given change those of the default model
            m = FNOConfig.from_dict(shipped_model().to_dict() | model)
        except NpsrError as e:
            raise NpsrError(f"model.{e}") from None
        known = {f.name for f in fields(TrainConfig)}
        if set(d) - known:
            raise ValueError(f"unknown training config keys: {sorted(set(d) - known)}")
        return TrainConfig(model=m, **d)

    def override(self, assignments: list[str]) -> "TrainConfig":
        """Apply ``key=value`` (or ``model.key=value``) strings, with values parsed as JSON where possible."""
        d = asdict(self)
        for a in assignments:
            if "=" not in a:
                raise ValueError(f"expected key=value, got {a!r}")
            k, v = a.split("=", 1)
            try:
                val = json.loads(v)
            except json.JSONDecodeError:
                val = v
            target = d
            *path, last = k.split(".")
            for p in path:
                target = target.get(p) if isinstance(target, dict) else None
                if not isinstance(target, dict):
                    raise ValueError(f"unknown config key {k!r}")
            if last not in target:
                raise ValueError(f"unknown config key {k!r}")
            target[last] = val
        return TrainConfig.from_dict(d)


def _symmetry(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return rng.permutation(3), rng.choice([-1.0, 1.0], size=3)


def _apply_symmetry(points, normals, occ, perm, signs):
    points, normals = points[:, perm] * signs, normals[:, perm] * signs
    occ = np.transpose(occ, perm)
    for ax in range(3):
        if signs[ax] < 0:
            occ = np.flip(occ, axis=ax)
    return points, normals, np.ascontiguousarray(occ)


FLIP_PATCH_RADIUS = (0.05, 0.15)  # of the extent: the range of a flipped patch's radius
OUTLIER_BOX = 0.55                # outliers fill this share of the extent either side of the centre


def _gross_errors(p: np.ndarray, n: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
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


def _coverage(p: np.ndarray, n: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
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
    term is weighted. N_i is the step's point count, less what holes and thinning (``_coverage``) remove.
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
        perm, signs = _symmetry(rng)
        if cfg.occlusion_prob or cfg.uneven_prob:  # each its own generator: without them, batches are as before
            p, n = _coverage(p, n, cfg, np.random.default_rng([cfg.seed, step, i, 4]))
        if cfg.outlier_max or cfg.flip_patch_prob:
            p, n = _gross_errors(p, n, cfg, np.random.default_rng([cfg.seed, step, i, 3]))
        p, n, o = _apply_symmetry(p, n, rec[f"occ{res}"], perm, signs)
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
        p, n, o = _apply_symmetry(rec["points"], rec["normals"], rec["occ"], perm, signs)
        items.append((torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(n, dtype=torch.float32),
                      float(rec["sigma"])))
        occs.append(o)
    return items, torch.as_tensor(np.stack(occs), dtype=torch.float32) / 255.0


def scene_inputs(items, cfg: TrainConfig, noise: float, gens) -> torch.Tensor:
    """(b, C, n, n, n) inputs of scene windows, each with its scene's smoothing (as reconstruct_scene)."""
    return torch.cat([make_inputs(p[None], n[None], cfg.resolution,
                                  replace(cfg.model, sigma=sig, sigma_voxels=0.0, sigma_noise=0.0), noise, g)
                      for (p, n, sig), g in zip(items, gens)])


class _Batches(torch.utils.data.IterableDataset):
    """Batches for steps start.. in background workers, each with its inputs already rasterised. Worker w
    of W makes steps start + w, start + w + W, ...; the loader takes them from its workers in turn, so
    the steps come in order and each batch is the same for any W (it depends on the seed and step only)."""

    def __init__(self, records, cfg: TrainConfig, start: int, shard: tuple[int, int] = (0, 1), fine_records=None,
                 mesh_records=None):
        self.records, self.cfg, self.start, self.shard = records, cfg, start, shard
        self.fine_records = fine_records  # the records with a target at cfg.fine_resolution
        self.mesh_records = mesh_records  # the records of cfg.meshes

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
            p, n, occ, sp, sn = make_batch(recs, cfg, step, self.shard, self.mesh_records)
            # as reconstruct: one neighbour query of the cloud as given, for the denoising, the area
            # weights and the cloud channels
            idx = [shared_neighbours(q.double().numpy(), cfg.model.area_k) for q in p] if cfg.denoise else [None] * len(p)
            p = [denoise(q, m, cfg.denoise, neighbours=i) for q, m, i in zip(p, n, idx)]  # 0 passes: unchanged
            x = torch.cat([make_inputs(p[j][None], n[j][None], res, cfg.model, cfg.field_noise, g, idx[j])
                           for j, g in enumerate(gens)])
            yield step, x, occ, sp, sn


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
            x = make_inputs(pt, nt, resolution, cfg.model, neighbours=idx).to(_model_device(model))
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
            pred = model(scene_inputs(items, cfg, 0.0, [None]).to(_model_device(model)))[0].cpu()
            occ = torch.as_tensor(rec["occ"], dtype=torch.float32) / 255.0
            mse.append(float(((pred - occ) ** 2).mean()))
            inter += float(((pred > 0.5) & (occ > 0.5)).sum())
            union += float(((pred > 0.5) | (occ > 0.5)).sum())
    model.train()
    return {"val_mse": float(np.mean(mse)), "val_iou": inter / max(union, 1.0)}


def _model_device(model: torch.nn.Module) -> torch.device:
    """The device of ``model``'s parameters (where its inputs must be)."""
    return next(model.parameters()).device


def _loss(pred: torch.Tensor, target: torch.Tensor, surface_weight: float) -> torch.Tensor:
    """MSE between (B, n, n, n) grids, with voxels on the target's ramp weighted 1 + ``surface_weight``."""
    err = (pred - target) ** 2
    if surface_weight > 0:
        err = err * (1.0 + surface_weight * ((target > 0) & (target < 1)).to(err.dtype))
    return err.mean()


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


def save_checkpoint(out: Path, model: FNO3d, opt: torch.optim.Adam, step: int, cfg: TrainConfig) -> None:
    """``ckpt.safetensors`` (model + Adam moments) then ``ckpt.json`` (config, step), each written atomically."""
    tensors = {f"model.{k}": v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    names = dict(model.named_parameters())
    inv = {id(p): k for k, p in names.items()}
    adam_steps = {}
    for p, st in opt.state.items():
        k = inv[id(p)]
        tensors[f"adam.exp_avg.{k}"] = st["exp_avg"].contiguous().cpu()
        tensors[f"adam.exp_avg_sq.{k}"] = st["exp_avg_sq"].contiguous().cpu()
        adam_steps[k] = float(st["step"])
    meta = {"step": step, "config": asdict(cfg), "adam_steps": adam_steps}
    # one file holds everything, so a kill at any moment leaves the old checkpoint or the new one
    atomic_save_file(tensors, out / "ckpt.safetensors", {"step": str(step), "npsr_ckpt": json.dumps(meta)})
    write_atomic(out / "ckpt.json", json.dumps(meta, indent=1).encode())  # a readable copy


def _non_finite(tensors: dict[str, torch.Tensor]) -> str | None:
    """The name of the first floating tensor with a NaN or inf, else None."""
    return next((k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()), None)


def load_checkpoint(out: Path, model: FNO3d, opt: torch.optim.Adam) -> int:
    """Restore model and optimiser from ``ckpt.safetensors``; returns the step to continue from.

    Refused (NpsrError, with --no-resume as the way out): a torn or malformed file, metadata
    without an integer ``step`` or the ``adam_steps``, a checkpoint of another architecture
    (``ARCHITECTURE``) or of other tensor shapes, and non-finite weights or moments.
    """
    from safetensors.torch import load_file
    from npsr.common.tensorfile import read_metadata
    path = out / "ckpt.safetensors"
    again = "use `resume=False` to start over"
    try:
        meta = json.loads(read_metadata(path)["npsr_ckpt"])
        t = load_file(str(path))
    except Exception as e:
        raise NpsrError(f"cannot resume from {path} ({e}); {again}") from None
    step = meta.get("step") if isinstance(meta, dict) else None
    adam = meta.get("adam_steps") if isinstance(meta, dict) else None
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise NpsrError(f"cannot resume from {path}: its step is {step!r}, not a count of steps; {again}")
    if not isinstance(adam, dict) or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in adam.values()):
        raise NpsrError(f"cannot resume from {path}: its metadata has no valid adam_steps; {again}")
    saved = meta.get("config", {}).get("model", {}) if isinstance(meta.get("config"), dict) else {}
    diff = [k for k in ARCHITECTURE if k in saved and saved[k] != getattr(model.cfg, k)]
    diff += [k for k, inert in RETIRED.items() if k in saved and saved[k] != inert]  # this run has them at their inert value
    if diff:
        raise NpsrError(f"cannot resume from {path}: it was trained with " + ", ".join(
            f"model.{k}={saved[k]!r}" for k in diff) + " but this run has " + ", ".join(
            f"model.{k}={getattr(model.cfg, k, RETIRED.get(k))!r}" for k in diff) + f"; use the same model settings, or {again}")
    expected = model.state_dict()
    weights = {k[6:]: v for k, v in t.items() if k.startswith("model.")}
    wrong = [k for k in expected if k not in weights or tuple(weights[k].shape) != tuple(expected[k].shape)]
    if wrong or set(weights) - set(expected):
        raise NpsrError(f"cannot resume from {path}: its tensors do not match this model "
                        f"({(wrong or sorted(set(weights) - set(expected)))[0]}); {again}")
    bad = _non_finite(t)
    if bad:
        raise NpsrError(f"cannot resume from {path}: tensor {bad} has NaN or inf values (step {step}); {again}")
    model.load_state_dict(weights)
    for k, p in model.named_parameters():
        if f"adam.exp_avg.{k}" in t:
            if k not in adam:
                raise NpsrError(f"cannot resume from {path}: its metadata has no adam_steps for {k}; {again}")
            opt.state[p] = {"step": torch.tensor(float(adam[k])), "exp_avg": t[f"adam.exp_avg.{k}"].to(p.device),
                            "exp_avg_sq": t[f"adam.exp_avg_sq.{k}"].to(p.device)}
    return step


def _log_rows(path: Path) -> list[dict]:
    """The rows of a run's log that parse (none when it does not exist)."""
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def _trim_log(path: Path, step: int) -> None:
    """Keep the log rows of steps 1..step (those the checkpoint has seen); drop a torn last line."""
    if path.exists():
        write_atomic(path, "".join(json.dumps(r) + "\n" for r in _log_rows(path) if r.get("step", step + 1) <= step).encode())


def fine_seeds(cfg: TrainConfig) -> list[int]:
    """The ``fine_shapes`` training seeds that also get a target at ``fine_resolution``: the first
    generated and thin-walled seeds, in the proportion of ``shapes`` to ``walled`` (no machined parts)."""
    k = min(cfg.fine_shapes, cfg.shapes + cfg.walled)
    walled = round(k * cfg.walled / (cfg.shapes + cfg.walled))
    return [*range(k - walled), *range(WALLED_SEED0, WALLED_SEED0 + walled)]


def cache_resolutions(cfg: TrainConfig) -> list[int]:
    """Occupancy grids cached per shape: the usual training grids (one cache for both) and this run's."""
    return sorted({32, 64, cfg.resolution})


ARCHITECTURE = ("width", "modes", "blocks", "proj_hidden", "input_kind", "dpsr_channel", "coords", "block", "local",
                "local_blur")
GROWABLE = ("local", "local_blur")  # what weights without ``local`` may grow into: the new layer starts at zero


def _init_from(model: FNO3d, path: str) -> None:
    """Start from trained weights: the architecture must match; smoothing, dropout and extent may differ.
    Weights without ``local`` may start a model with it (``GROWABLE``: the new layer starts at zero, so
    the new model starts as the old one)."""
    src = load_model(path if path != "default" else None)
    grows = GROWABLE if not src.cfg.local else ()
    diff = [k for k in ARCHITECTURE if getattr(src.cfg, k) != getattr(model.cfg, k) and k not in grows]
    if diff:
        raise NpsrError(f"init weights {path} differ from the model config in " + ", ".join(
            f"{k} ({getattr(src.cfg, k)} vs {getattr(model.cfg, k)})" for k in diff))
    missing, unexpected = model.load_state_dict(src.state_dict(), strict=False)
    if unexpected or any(k != "local.weight" for k in missing):
        raise NpsrError(f"init weights {path} do not fit the model: missing {missing}, unexpected {unexpected}")
    if missing:
        with torch.no_grad():
            model.local.weight.zero_()


def _scene_records(cfg: TrainConfig):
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
    mesh_names = [name for name, _ in read_mesh_list(cfg.meshes, cfg.mesh_root)] if cfg.meshes else []
    val_names = [name for name, _ in read_mesh_list(cfg.val_meshes, cfg.mesh_root, licences=False, kind="validation")
                 ] if cfg.val_meshes else []
    if set(val_names) & set(mesh_names):
        raise NpsrError(f"val_meshes and meshes share {sorted(set(val_names) & set(mesh_names))[0]}: never validate on "
                        "a training mesh")
    if val_names and cfg.on_scenes:
        raise NpsrError("val_meshes validates shape models, not scene models")
    made, had_lock = missing_folders(out), (out / LOCK_NAME).exists()
    lock = hold_folder(out, "out") if rank == 0 else None  # one writer: two runs in one folder would mix their files
    try:
        return _fit(cfg, out, rank, world, mesh_names, val_names, resume, stop_at)
    except BaseException:
        if lock is not None and [q.name for q in out.iterdir()] == [LOCK_NAME]:  # refused before it wrote: leave nothing
            lock.close()
            if not had_lock:
                (out / LOCK_NAME).unlink(missing_ok=True)
            remove_empty(made)
        raise
    finally:
        if lock is not None:
            lock.close()


def _fit(cfg: TrainConfig, out: Path, rank: int, world: int, mesh_names: list[str], val_names: list[str],
         resume: bool, stop_at: int | None) -> Path:
    """The training loop of ``train``, once its checks have passed and it holds ``out``."""
    model = FNO3d(cfg.model).to(cfg.device)  # under torchrun, "cuda" is this rank's GPU (ranks: LOCAL_RANK)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if resume and (out / "ckpt.safetensors").exists():  # before the data, so that a bad checkpoint fails fast
        start = load_checkpoint(out, model, opt)
        tqdm.write(f"resuming from step {start}")
    elif cfg.init:
        _init_from(model, cfg.init)
    writer = rank == 0  # one process writes checkpoints, weights and the log (a kill's torn writes went with hold_folder)
    fine_recs = mesh_recs = val_mesh_recs = None
    if cfg.on_scenes:
        train_recs, val_recs = _scene_records(cfg)
    else:
        res = cache_resolutions(cfg)
        seeds = [*range(cfg.shapes), *range(WALLED_SEED0, WALLED_SEED0 + cfg.walled),
                 *range(CAD_SEED0, CAD_SEED0 + cfg.cad)]
        train_recs = load_records(prepare_generated(cfg.cache, seeds, res, cfg.workers, cfg.surface_points,
                                                    cfg.target_width, cfg.exact_surface))
        val_recs = load_records(prepare_generated(cfg.cache, range(VAL_SEED0, VAL_SEED0 + cfg.val_shapes), res,
                                                  cfg.workers, cfg.surface_points, cfg.target_width, cfg.exact_surface))
        if val_names:
            val_mesh_recs = load_records(prepare_meshes(cfg.cache, cfg.mesh_root, val_names, res, cfg.workers,
                                                        cfg.surface_points, cfg.target_width))
        if mesh_names:
            mesh_recs = load_records(prepare_meshes(cfg.cache, cfg.mesh_root, mesh_names, res, cfg.workers,
                                                    cfg.surface_points, cfg.target_width))
        if cfg.fine_resolution:
            fine_recs = load_records(prepare_generated(cfg.cache, fine_seeds(cfg), sorted({*res, cfg.fine_resolution}),
                                                       cfg.workers, cfg.surface_points, cfg.fine_target_width,
                                                       cfg.exact_surface))
    if writer:
        write_atomic(out / "config.json", json.dumps(asdict(cfg), indent=1).encode())
        _trim_log(out / "log.jsonl", start)
    log = open(out / "log.jsonl", "a") if writer else None
    loader = torch.utils.data.DataLoader(_Batches(train_recs, cfg, start, (rank, world), fine_recs, mesh_recs), batch_size=None,
                                         num_workers=cfg.loader_workers, prefetch_factor=4 if cfg.loader_workers == 1 else 2,
                                         pin_memory=cfg.device == "cuda")
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model)  # averages gradients over the processes
    model.train()
    bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", dynamic_ncols=True, disable=not writer)
    t0, seen = time.time(), 0
    best = min((mesh_score(r) for r in _log_rows(out / "log.jsonl")), default=math.inf) if writer else math.inf
    try:
        for step, x, occ, sp, sn in loader:
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, step)
            torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout masks depend on the step only
            x, occ = x.to(cfg.device, non_blocking=True), occ.to(cfg.device, non_blocking=True)  # on the cpu: no copy
            sp, sn = (None, None) if sp is None else (sp.to(cfg.device), sn.to(cfg.device))
            pred = net(x)
            loss = _loss(pred, occ, cfg.surface_weight)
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
                bad = _non_finite(dict(model.named_parameters()))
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
