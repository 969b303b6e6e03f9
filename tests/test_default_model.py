"""The shipped model: it loads, runs at several resolutions, and beats the classical solver on a held-out shape."""
import json

import numpy as np
import pytest

from npsr import DPSR, Reconstructor
from npsr.synthetic.generated import generated_mesh
from npsr.evaluation.metrics import compare_meshes
from npsr.synthetic.sampling import corrupt, poisson_disk_sample
from npsr.training.train import VAL_SEED0
from npsr.common.tensorfile import read_metadata
from npsr.models.weights import default_weights_path


@pytest.fixture(scope="module")
def rec():
    return Reconstructor.load(device="cpu")


def test_default_weights_are_small_and_described():
    path = default_weights_path()
    assert path.stat().st_size < 20 * 2 ** 20
    meta = read_metadata(path)
    card = json.loads(meta["npsr_card"])
    assert card["training"]["data"].startswith("procedurally generated")
    assert card["licence"]


def test_beats_dpsr_on_held_out_noisy_sparse_shape(rec):
    # seeds from VAL_SEED0 + 1000 on are never used by training or its validation
    scores = {"npsr": [], "dpsr": []}
    for seed in (VAL_SEED0 + 1000, VAL_SEED0 + 1001):
        gt, _, _ = generated_mesh(seed)
        rng = np.random.default_rng(seed)
        p, n = poisson_disk_sample(gt, 3000, rng)
        p, n = corrupt(p, n, rng, noise=0.005 * 0.8)
        for name, method in (("npsr", rec), ("dpsr", DPSR())):
            mesh = method.reconstruct(p, n, 64)
            assert mesh.is_watertight
            scores[name].append(compare_meshes(mesh, gt, samples=30_000))
    cd = {k: np.mean([s.chamfer_l1 for s in v]) for k, v in scores.items()}
    f = {k: np.mean([s.fscore[0.01] for s in v]) for k, v in scores.items()}
    assert cd["npsr"] < cd["dpsr"] and f["npsr"] > f["dpsr"], (cd, f)


def test_denoising_along_the_normals_helps_on_a_noisy_held_out_shape(rec):
    gt, _, _ = generated_mesh(VAL_SEED0 + 1003)
    rng = np.random.default_rng(1)
    p, n = poisson_disk_sample(gt, 3000, rng)
    p, n = corrupt(p, n, rng, noise=0.025 * 0.8)
    raw = Reconstructor(rec.model, "cpu", denoise=0)
    cd = {name: compare_meshes(m.reconstruct(p, n, 64), gt, samples=30_000).chamfer_l1
          for name, m in (("denoised", rec), ("raw", raw))}
    assert rec.denoise > 0 and cd["denoised"] < 0.95 * cd["raw"], cd


def test_runs_at_32_48_and_96_without_retraining(rec):
    gt, _, _ = generated_mesh(VAL_SEED0 + 1002)
    p, n = poisson_disk_sample(gt, 5000, np.random.default_rng(0))
    for res in (32, 48, 96):
        mesh = rec.reconstruct(p, n, res)
        assert mesh.is_watertight
        assert compare_meshes(mesh, gt, samples=20_000).chamfer_l1 < 0.01


def test_the_training_defaults_are_the_shipped_models_recipe():
    """`npsr train` with no flags runs the recipe of the shipped weights' last stage: the dataclass
    defaults equal the recipe recorded in the card inside the weights file."""
    import json

    from npsr.models.fno import RETIRED
    from npsr.training.config import RETIRED as TRAIN_RETIRED
    from npsr.training.train import TrainConfig
    from npsr.common.tensorfile import read_metadata
    from npsr.models.weights import default_weights_path
    card = json.loads(read_metadata(default_weights_path())["npsr_card"])
    recipe = TrainConfig().recipe()
    # a field added after the card was written reads as its default, as load_model reads a model config
    added = set(recipe) - set(card["recipe"]) | {f"model.{k}" for k in set(recipe["model"]) - set(card["recipe"]["model"])}
    assert added <= {"model.disc"}  # 0 or off
    assert recipe == TrainConfig.from_dict(card["recipe"]).recipe()
    # and training switches retired since, each at its off value (config.RETIRED)
    assert {k: v for k, v in card["recipe"].items() if k in TRAIN_RETIRED}.items() <= TRAIN_RETIRED.items()
    assert all(recipe[k] == v for k, v in card["recipe"].items() if k != "model" and k not in TRAIN_RETIRED)
    # the card names switches retired since, each at the value this version runs (fno.RETIRED)
    assert {k: v for k, v in card["recipe"]["model"].items() if k in RETIRED}.items() <= RETIRED.items()
    assert all(recipe["model"][k] == v for k, v in card["recipe"]["model"].items() if k not in RETIRED)
    # the shipped model runs with the smoothing it was trained with, except where the card sets another
    changed = card.get("inference_smoothing", {}).get("set", {})
    assert set(changed) <= {"sigma", "sigma_voxels", "sigma_noise", "area_k", "area_far", "local_grid", "disc"}  # inputs, not tensors
    assert card["recipe"]["model"] | changed == card["model"] | {"residual": False}
    assert all(card["inference_smoothing"]["trained_with"][k] == card["recipe"]["model"][k] for k in changed)
