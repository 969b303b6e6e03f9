"""Training of the learned normal estimator (``normal_model.PatchNet``), top to bottom.

``python -m npsr.training.normals --out DIR [--set KEY=VALUE ...]`` writes DIR/normals.safetensors.

Data: clouds sampled on the project's generated shapes (``synthetic.generated.generated_mesh``), each point moved
onto the shape's SDF zero set, whose gradient there is the true normal (sharp at every edge, where
a mesh's vertex normals would round it). Each cloud has a random size (``points_min`` to
``points_max``, log-uniform) and, with probability ``1 - clean_prob``, Gaussian position noise
whose std is drawn log-uniform from (``noise_min``, ``noise_max``) of the shape's longest edge.
``patches`` points of each cloud give one patch each. The validation shapes are seeds that the
training never draws. The loss is the mean squared sine of the angle between the predicted and
the true normal (the sign is left to orientation).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from npsr.synthetic.generated import generated_mesh
from npsr.common.checks import check_fields
from npsr.errors import NpsrError
from npsr.field.grid import DEFAULT_EXTENT
from npsr.common.atomic import hold_folder
from npsr.normals.learned import PatchNet, PatchNetConfig, make_patches
from npsr.synthetic.sampling import poisson_disk_sample
from npsr.synthetic.shapes import WALLED_SEED0


VAL_SEED0 = 10_000  # validation seeds from here on (CSG) and from WALLED_SEED0 + here (walled)


@dataclass
class NormalTrainConfig:
    out: str = "runs/normals"
    cache: str = "cache"         # where the sampled patches are kept
    shapes: int = 160            # generated CSG shapes (seeds 0..shapes-1)
    walled: int = 40             # thin-walled parts (seeds WALLED_SEED0 + 0..walled-1)
    val_shapes: int = 16         # CSG seeds VAL_SEED0.. and walled seeds WALLED_SEED0 + VAL_SEED0.. (half each)
    clouds: int = 3              # clouds per shape
    patches: int = 1200          # patches per cloud
    points_min: int = 1000
    points_max: int = 20000
    clean_prob: float = 0.35
    noise_min: float = 0.001     # of the shape's longest edge
    noise_max: float = 0.012
    steps: int = 12000
    batch: int = 512
    lr: float = 1e-3
    seed: int = 0
    workers: int = 2             # run fields: how the sampling and the steps are spread, not the recipe
    threads: int = 2
    model: PatchNetConfig = PatchNetConfig()

    def check(self) -> None:
        """NpsrError naming the first value out of its range (``checks.check_fields``)."""
        big = 10 ** 6
        check_fields(self, {"shapes": ("int", 1, VAL_SEED0), "walled": ("int", 0, VAL_SEED0), "val_shapes": ("int", 1, 1000),
                            "clouds": ("int", 1, 100), "patches": ("int", 1, big), "points_min": ("int", self.model.k, 10 * big),
                            "points_max": ("int", self.points_min, 10 * big), "steps": ("int", 1, 100 * big),
                            "batch": ("int", 1, big), "workers": ("int", 1, 256), "threads": ("int", 1, 256),
                            "seed": ("int", 0, 2 ** 32 - 1), "clean_prob": ("float", 0, 1), "noise_min": ("float", 0, 0.5, True),
                            "noise_max": ("float", 0, 0.5, True), "lr": ("float", 0, 1, True)})
        if not 0 < self.noise_min <= self.noise_max < 0.5:
            raise NpsrError(f"noise_min and noise_max must satisfy 0 < noise_min <= noise_max < 0.5, got "
                            f"{self.noise_min!r} and {self.noise_max!r}")
        if not 0 < self.lr < 1:
            raise NpsrError(f"lr must be in (0, 1), got {self.lr!r}")


def _sdf_normals(sdf, p: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """(M, 3) unit gradients of ``sdf`` at (M, 3) points, by central differences."""
    g = np.stack([(sdf(p + h * e) - sdf(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    return g / np.linalg.norm(g, axis=1, keepdims=True).clip(min=1e-12)


def cloud_patches(seed: int, cfg: NormalTrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """((clouds * patches, k, 3) patches, (clouds * patches, 3) true normals in their frames) of one shape."""
    mesh, sdf, _ = generated_mesh(seed)
    xs, ys = [], []
    for c in range(cfg.clouds):
        rng = np.random.default_rng([seed, c, 7])
        count = int(round(math.exp(rng.uniform(math.log(cfg.points_min), math.log(cfg.points_max)))))
        p, _ = poisson_disk_sample(mesh, count, rng, smooth_normals=False)
        g = _sdf_normals(sdf, p)
        p = p - sdf(p)[:, None] * g                         # onto the zero set
        n = _sdf_normals(sdf, p)
        if rng.random() >= cfg.clean_prob:
            std = math.exp(rng.uniform(math.log(cfg.noise_min), math.log(cfg.noise_max))) * DEFAULT_EXTENT
            p = p + std * rng.standard_normal(p.shape)
        rows = rng.choice(len(p), size=min(cfg.patches, len(p)), replace=False)
        patch, frame = make_patches(p, cfg.model.k, rows)
        xs.append(patch)
        ys.append(np.einsum("mij,mi->mj", frame, n[rows]).astype(np.float32))
    return np.concatenate(xs), np.concatenate(ys)


def _job(args):
    torch.set_num_threads(1)
    return cloud_patches(*args)


DATA_FIELDS = ("clouds", "patches", "points_min", "points_max", "clean_prob", "noise_min", "noise_max")


def dataset(seeds: list[int], cfg: NormalTrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The patches and true normals of ``seeds``, kept in ``cfg.cache`` (a file named by everything
    that makes them) so that another recipe on the same data skips the sampling."""
    import hashlib
    from multiprocessing import Pool
    from npsr.common.tensorfile import atomic_save_file
    key = json.dumps([seeds, cfg.model.k] + [getattr(cfg, f) for f in DATA_FIELDS])
    path = Path(cfg.cache) / f"normals_{hashlib.sha1(key.encode()).hexdigest()[:16]}.safetensors"
    if path.is_file():
        from safetensors.torch import load_file
        d = load_file(str(path))
        return d["x"], d["y"]
    with Pool(cfg.workers) as pool:
        parts = pool.map(_job, [(s, cfg) for s in seeds], chunksize=1)
    x = torch.from_numpy(np.concatenate([a for a, _ in parts]))
    y = torch.from_numpy(np.concatenate([b for _, b in parts]))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_file({"x": x, "y": y}, path, {"key": key})
    return x, y


def augment(x: torch.Tensor, y: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """A random turn about the normal axis and random signs of the three axes, the same for patch and normal."""
    b = len(x)
    t = torch.rand(b, generator=gen) * (2 * math.pi)
    c, s = torch.cos(t), torch.sin(t)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1
    rot = rot * (torch.randint(0, 2, (b, 1, 3), generator=gen) * 2 - 1)
    return torch.einsum("bki,bij->bkj", x, rot), torch.einsum("bi,bij->bj", y, rot)


def sin2(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """(B,) squared sine of the angle between unit vectors, blind to their signs."""
    return 1 - (pred * true).sum(dim=1) ** 2


def evaluate(model: PatchNet, x: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    with torch.inference_mode():
        pred = torch.cat([model(x[i:i + 8192]) for i in range(0, len(x), 8192)])
    ang = torch.rad2deg(torch.asin(sin2(pred, y).clamp(0, 1).sqrt()))
    pca = torch.rad2deg(torch.acos(y[:, 2].abs().clamp(0, 1)))
    return {"loss": float(sin2(pred, y).mean()), "median_deg": float(ang.median()), "mean_deg": float(ang.mean()),
            "pca_median_deg": float(pca.median()), "pca_mean_deg": float(pca.mean()),
            "over30": float((ang > 30).float().mean()), "pca_over30": float((pca > 30).float().mean())}


def seeds(cfg: NormalTrainConfig) -> tuple[list[int], list[int]]:
    """The generated seeds of the training and of the validation (VAL_SEED0 on: never trained on)."""
    half = cfg.val_shapes // 2
    return (list(range(cfg.shapes)) + [WALLED_SEED0 + i for i in range(cfg.walled)],
            [VAL_SEED0 + i for i in range(cfg.val_shapes - half)] + [WALLED_SEED0 + VAL_SEED0 + i for i in range(half)])


def card(cfg: NormalTrainConfig, train_seeds: list[int], val_seeds: list[int]) -> dict[str, str]:
    """What the weights are and what they were trained on, kept in the file's metadata."""
    def span(seeds):
        return f"{seeds[0]}..{seeds[-1]}" if seeds else "none"
    csg, walled = [s for s in train_seeds if s < WALLED_SEED0], [s for s in train_seeds if s >= WALLED_SEED0]
    return {"name": "npsr-normals", "licence": "MIT (weights and the code that generated all of their training data)",
            "training_data": f"procedurally generated shapes only (npsr.synthetic.shapes seeds {span(csg)}, thin-walled parts "
                             f"{span(walled)}); no third-party meshes",
            "validation_data": f"generated seeds {span([s for s in val_seeds if s < WALLED_SEED0])} and "
                               f"{span([s for s in val_seeds if s >= WALLED_SEED0])}, never trained on",
            "trained_with": "python -m npsr.training.normals"}


def train(cfg: NormalTrainConfig) -> Path:
    from npsr.common.tensorfile import atomic_save_file
    from npsr.common.threads import cap_at_cores
    cfg.check()
    cfg = replace(cfg, threads=cap_at_cores(cfg.threads, "threads"), workers=cap_at_cores(cfg.workers, "workers"))
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    lock = hold_folder(out, "out")  # held to the end: a second run into this folder is refused
    train_seeds, val_seeds = seeds(cfg)
    t0 = time.time()
    x, y = dataset(train_seeds, cfg)
    vx, vy = dataset(val_seeds, cfg)
    print(f"{len(x)} training and {len(vx)} validation patches in {time.time() - t0:.0f} s", flush=True)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = PatchNet(cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.05)
    log = open(out / "log.jsonl", "w")
    best = float("inf")
    for step in range(1, cfg.steps + 1):
        i = torch.randint(0, len(x), (cfg.batch,), generator=gen)
        bx, by = augment(x[i], y[i], gen)
        loss = sin2(model(bx), by).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0 or step == cfg.steps:
            model.eval()
            val = evaluate(model, vx, vy)
            model.train()
            rec = {"step": step, "train_loss": float(loss.detach()), **val, "time": time.time() - t0}
            print(json.dumps(rec), flush=True)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if val["loss"] < best:
                best = val["loss"]
                meta = {"npsr_normals": json.dumps({"model": cfg.model.to_dict(), "step": step, "val": val,
                                                    "recipe": {k: v for k, v in asdict(cfg).items() if k not in ("out", "cache")},
                                                    "card": card(cfg, train_seeds, val_seeds)})}
                atomic_save_file({k: v.detach().clone() for k, v in model.state_dict().items()},
                                 out / "normals.safetensors", meta)
    log.close()
    if lock is not None:
        lock.close()
    return out / "normals.safetensors"


def ship(run_file: str | Path, dest: str | Path) -> None:
    """Copy a run's weights to ``dest`` with the card of its recipe in the metadata (tensors unchanged)."""
    from safetensors.torch import load_file
    from npsr.common.tensorfile import atomic_save_file, read_metadata
    from npsr.normals.learned import load_normal_model
    load_normal_model(run_file)                                      # checked first
    meta = json.loads(read_metadata(run_file)["npsr_normals"])
    recipe = dict(meta["recipe"])
    model = PatchNetConfig.from_dict(recipe.pop("model"))
    cfg = NormalTrainConfig(**recipe, model=model)
    meta["card"] = card(cfg, *seeds(cfg))
    atomic_save_file(load_file(str(run_file)), dest, {"npsr_normals": json.dumps(meta)})


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m npsr.training.normals", description=__doc__.splitlines()[0])
    ap.add_argument("--ship", metavar="RUN_FILE", help="copy RUN_FILE into the package (npsr/weights) with its card, and stop")
    ap.add_argument("--out", default=NormalTrainConfig.out)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--width", type=int, default=PatchNetConfig.width, help="the model's first width")
    ap.add_argument("--head", type=int, default=PatchNetConfig.head, help="the model's head width")
    a = ap.parse_args(argv)
    if a.ship:
        from npsr.normals.learned import SHIPPED
        ship(a.ship, Path(__file__).parent / "weights" / SHIPPED)
        return
    try:
        model = PatchNetConfig.from_dict({"k": PatchNetConfig.k, "width": a.width, "head": a.head})
    except NpsrError as e:
        ap.error(str(e))
    cfg = NormalTrainConfig(out=a.out, model=model)
    kinds = {f.name: f.type for f in fields(NormalTrainConfig)}
    for item in a.set:
        key, _, value = item.partition("=")
        if key not in kinds or key in ("model", "out", "cache"):
            ap.error(f"--set: unknown key {key!r}")
        try:
            setattr(cfg, key, type(getattr(cfg, key))(value))
        except ValueError:
            ap.error(f"--set: {key} must be a {type(getattr(cfg, key)).__name__}, got {value!r}")
    try:
        cfg.check()
    except NpsrError as e:
        ap.error(str(e))
    train(cfg)


if __name__ == "__main__":
    main()
