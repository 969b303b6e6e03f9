"""The GPU recipes (configs/gpu_*.json, run by scripts/train_gpu.sh; docs/training.md) on a machine without one:
they parse and validate, they train the shipped models' architectures at the grids of inference, and the same
recipe shrunk to a few steps at 16^3 runs end to end on the CPU through the same script."""
import json
import math
import subprocess
from pathlib import Path

import pytest
import torch

from npsr.common.defaults import RESOLUTION, SCENE_WINDOW
from npsr.errors import NpsrError
from npsr.models.weights import load_model, read_config, shipped_weights_path
from npsr.training.checkpoints import ARCHITECTURE
from npsr.training.config import TrainConfig
from npsr.training.train import train

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)

ROOT = Path(__file__).resolve().parent.parent
RECIPES = {"object": ROOT / "configs" / "gpu_object128.json", "scene": ROOT / "configs" / "gpu_scene.json"}
# the recipe shrunk: a few steps on a few shapes or one room, at 16^3, on the CPU (the model stays the recipe's)
SHRINK = {"object": ["steps=2", "resolution=16", "fine_resolution=16", "val_resolution=16", "shapes=1", "walled=1",
                     "fine_shapes=2", "val_shapes=1", "min_points=300", "max_points=1500", "surface_points=1500",
                     "surface_samples=256"],
          "scene": ["steps=2", "resolution=16", "batch=2", "scenes=0", "rooms=1", "scene_windows=2", "val_shapes=1"]}
RUN = ["val_every=2", "ckpt_every=1", "workers=1", "loader_workers=2", "threads=1"]


def recipe(kind: str) -> TrainConfig:
    return TrainConfig.from_dict(json.loads(RECIPES[kind].read_text()))


def test_the_object_recipe_trains_the_shipped_model_on_14000_clouds_at_the_grid_of_inference():
    cfg = recipe("object")
    assert cfg.device == "cuda" and cfg.init == "default" and not cfg.on_scenes
    assert cfg.fine_resolution == RESOLUTION and all(cfg.is_fine(s) for s in range(cfg.steps))
    assert 13_000 <= cfg.steps * cfg.fine_batch <= 15_000
    shipped = read_config(shipped_weights_path("object"))
    assert {k: getattr(cfg.model, k) for k in ARCHITECTURE} == {k: getattr(shipped, k) for k in ARCHITECTURE}
    assert cfg.model == shipped  # the smoothing, areas, discs and local grid it runs with, too


def test_the_scene_recipe_trains_the_scene_model_on_windows_of_the_inference_size():
    cfg = recipe("scene")
    assert cfg.device == "cuda" and cfg.on_scenes and cfg.scenes > 0 and cfg.rooms > 0
    assert cfg.resolution == SCENE_WINDOW   # the scene model's windows (defaults.SCENE_WINDOW), not the object model's
    assert (ROOT / cfg.init).resolve() == shipped_weights_path("scene").resolve()
    assert cfg.model == read_config(shipped_weights_path("scene"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_refused_before_any_work(tmp_path):
    cfg = recipe("object").override([f"out={tmp_path / 'run'}", f"cache={tmp_path / 'cache'}"])
    with pytest.raises(NpsrError, match="no CUDA device"):
        train(cfg)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kind", ["object", "scene"])
def test_the_recipe_shrunk_runs_end_to_end_on_the_cpu(tmp_path, kind):
    out, cache = tmp_path / "run", tmp_path / "cache"
    sets = [a for s in [f"out={out}", f"cache={cache}", *SHRINK[kind], *RUN] for a in ("--set", s)]
    r = subprocess.run(["bash", str(ROOT / "scripts" / "train_gpu.sh"), kind, "--device", "cpu", *sets],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"weights: {out / 'model.safetensors'}" in r.stdout
    model = load_model(out / "model.safetensors")
    assert model.cfg == recipe(kind).model
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [1, 2] and all(math.isfinite(row["loss"]) for row in rows)
    assert ("val_iou" in rows[-1]) if kind == "scene" else ("val_cd_16" in rows[-1])
    assert json.loads((out / "config.json").read_text())["device"] == "cpu"


def test_the_batches_are_the_same_for_any_number_of_loader_workers(tmp_path, train_cache):
    """Each loader worker makes every W-th step; the loader takes them in turn, so a run's losses do not
    depend on how many processes rasterise its batches."""
    def losses(workers: int) -> list[float]:
        cfg = TrainConfig(out=str(tmp_path / f"w{workers}"), cache=str(train_cache), shapes=3, walled=0, val_shapes=1,
                          steps=5, batch=2, resolution=32, val_every=100, ckpt_every=100, max_points=3000, workers=1,
                          threads=1, surface_points=4000, loader_workers=workers
                          ).override(["model.width=4", "model.modes=3", "model.proj_hidden=4"])
        train(cfg)
        return [json.loads(line)["loss"] for line in (tmp_path / f"w{workers}" / "log.jsonl").read_text().splitlines()]

    one, two = losses(1), losses(2)  # 5 steps: the second worker makes one fewer
    assert len(one) == 5 and one == two
