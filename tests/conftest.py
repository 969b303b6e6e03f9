import numpy as np
import pytest
import torch
import trimesh

from npsr.models.fno import FNO3d, FNOConfig
from npsr.models.weights import save_model


def sphere_cloud(n=2000, r=0.3, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * r, v.copy()


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory):
    """A tiny random FNO saved as a real weights file (fast CLI tests)."""
    torch.manual_seed(0)
    model = FNO3d(FNOConfig(width=4, modes=2, proj_hidden=4, dropout=0.0))
    path = tmp_path_factory.mktemp("w") / "tiny.safetensors"
    save_model(model, path)
    return path


@pytest.fixture(scope="session")
def sphere_mesh():
    return trimesh.creation.icosphere(subdivisions=3, radius=0.4)


@pytest.fixture(scope="session")
def train_cache(tmp_path_factory):
    """A cache of 3 training and 1 validation generated shapes, made once (training tests)."""
    from npsr.training.data import prepare_generated
    from npsr.training.train import VAL_SEED0
    cache = tmp_path_factory.mktemp("cache")
    prepare_generated(cache, range(3), [32, 64], 1, 4000)
    prepare_generated(cache, range(VAL_SEED0, VAL_SEED0 + 1), [32, 64], 1, 4000)
    return cache
