"""A training run's recipe: ``TrainConfig`` (every field checked on construction, ``key=value`` overrides),
the shipped model's recipe as its defaults (``shipped_model``), and what follows from a config alone (the
grids to cache, the shapes with a fine-grid target)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

from npsr.common.checks import check_fields, drop_retired
from npsr.errors import NpsrError
from npsr.models.fno import FNOConfig
from npsr.synthetic.shapes import WALLED_SEED0

VAL_SEED0 = 10_000_000  # generated shapes from this seed on are never trained on
RUN_FIELDS = ("out", "cache", "val_every", "ckpt_every", "threads", "workers", "device", "loader_workers", "init", "mesh_root",
              "val_meshes", "val_resolution")  # how a run executes
# fields of switches that no shipped recipe turned on (experiments/2026-12-25-retired.md), each with the one
# value a config, a run's config.json or a card's recipe may still give it (checks.drop_retired)
RETIRED = {"cad": 0, "exact_surface": False, "heavy_noise_prob": 0.0, "heavy_noise_max": 0.05, "outlier_max": 0.0,
           "flip_patch_prob": 0.0, "occlusion_prob": 0.0, "uneven_prob": 0.0, "surface_weight": 0.0, "target_gain": 1.0,
           "thin_walls": False, "meshes": "", "mesh_share": 0.0}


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
    normal_noise_max: float = 0.1
    field_noise: float = 0.05    # paper 3.1, step 3
    denoise: int = 3             # passes of denoise.denoise on each training cloud (as reconstruct does)
    target_width: float = 1 / 32  # occupancy ramp width, box units (0: one voxel of the training grid)
    level_weight: float = 0.1    # weight of the mean (f - 0.5)^2 of the prediction at true surface samples
    normal_weight: float = 0.1   # weight of the mean 1 - cos(-grad f, true normal) at those samples
    surface_samples: int = 4096  # true surface samples per item for those two terms
    scenes: int = 0              # > 0: train on windows of this many scanned streets (npsr.training.scene_data), not shapes
    rooms: int = 0               # > 0: and on windows of this many rooms scanned from inside (scene_data.scan_room)
    scene_windows: int = 16      # windows cut from each scene
    voxel_size: float = 0.15     # metres, the voxel of the street windows
    room_voxel_size: float = 0.05  # metres, the voxel of the room windows
    mesh_root: str = "../shared/data/meshes"  # the folder the paths of val_meshes are relative to
    val_meshes: str = ""         # closed real meshes to validate on (one path a line, under mesh_root)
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
            "walled": ("int", 0, 10 ** 7), "seed": ("int", 0, 2 ** 63 - 1), "steps": ("int", 1, 10 ** 9), "batch": ("int", 1, 4096),
            "resolution": ("int", 8, 4096), "fine_resolution": ("int", 0, 4096), "fine_every": ("int", 1, 10 ** 6),
            "fine_batch": ("int", 1, 4096), "fine_shapes": ("int", 1, 10 ** 7),
            "fine_target_width": ("float", 0.0, 0.5), "lr": ("float", 0.0, 10.0, True), "weight_decay": ("float", 0.0, 1.0),
            "lr_final": ("float", 0.0, 1.0), "min_points": ("int", 10, 10 ** 7), "max_points": ("int", 10, 10 ** 7),
            "noise_max": ("float", 0.0, 0.5), "clean_prob": ("float", 0.0, 1.0),
            "normal_noise_max": ("float", 0.0, 10.0),
            "field_noise": ("float", 0.0, 10.0), "denoise": ("int", 0, 100), "target_width": ("float", 0.0, 0.5),
            "level_weight": ("float", 0.0, 1e6), "normal_weight": ("float", 0.0, 1e6),
            "surface_samples": ("int", 1, 10 ** 7), "mesh_root": ("str", None),
            "val_meshes": ("str", None), "val_resolution": ("int", 0, 4096),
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
        d = drop_retired(d, RETIRED)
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
            if last not in target and not (not path and last in RETIRED):  # a retired one: from_dict says so
                raise ValueError(f"unknown config key {k!r}")
            target[last] = val
        return TrainConfig.from_dict(d)


def fine_seeds(cfg: TrainConfig) -> list[int]:
    """The ``fine_shapes`` training seeds that also get a target at ``fine_resolution``: the first
    generated and thin-walled seeds, in the proportion of ``shapes`` to ``walled``."""
    k = min(cfg.fine_shapes, cfg.shapes + cfg.walled)
    walled = round(k * cfg.walled / (cfg.shapes + cfg.walled))
    return [*range(k - walled), *range(WALLED_SEED0, WALLED_SEED0 + walled)]


def cache_resolutions(cfg: TrainConfig) -> list[int]:
    """Occupancy grids cached per shape: the usual training grids (one cache for both) and this run's."""
    return sorted({32, 64, cfg.resolution})
