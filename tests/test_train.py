import json

import pytest

from npsr.train import TrainConfig, train
from npsr.weights import load_model


def tiny_cfg(tmp_path, out, cache):
    return TrainConfig(out=str(tmp_path / out), cache=str(cache), shapes=3, val_shapes=1, steps=4, batch=2, resolution=32,
                       val_every=2, ckpt_every=1, max_points=3000, workers=1, threads=1, surface_points=4000).override(
        ["model.width=4", "model.modes=3", "model.proj_hidden=4"])


def losses(path):
    return [json.loads(l)["loss"] for l in (path / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, train_cache):
    tmp = tmp_path_factory.mktemp("train")
    whole = tiny_cfg(tmp, "whole", train_cache)
    train(whole)
    split = tiny_cfg(tmp, "split", train_cache)
    train(split, stop_at=2)       # interrupted after step 2
    train(split)                  # resumed
    return tmp


def test_resume_continues_the_same_run(runs):
    a, b = losses(runs / "whole"), losses(runs / "split")
    assert len(a) == len(b) == 4
    assert a == pytest.approx(b, rel=1e-5, abs=1e-7)


def test_training_writes_weights_config_and_validation(runs):
    model = load_model(runs / "whole" / "model.safetensors")
    assert model.cfg.width == 4
    rows = [json.loads(l) for l in (runs / "whole" / "log.jsonl").read_text().splitlines()]
    assert "val_cd_32" in rows[1] and "val_f_32" in rows[1] and rows[-1]["samples_per_s"] > 0
    assert json.loads((runs / "whole" / "ckpt.json").read_text())["step"] == 4


def test_config_overrides_are_checked():
    with pytest.raises(ValueError, match="unknown"):
        TrainConfig().override(["nope=1"])
    assert TrainConfig().override(["model.width=24", "steps=7"]).model.width == 24


def test_fine_tuning_starts_from_the_init_weights(runs, train_cache):
    import torch
    from npsr.errors import NpsrError
    src = runs / "whole" / "model.safetensors"
    # a learning rate of 1e-30 (it must be positive) moves no float32 weight: the run's weights are the init
    # weights, with the new smoothing rule in its config
    cfg = tiny_cfg(runs, "tuned", train_cache).override(
        [f"init={src}", "lr=1e-30", "steps=1", "val_every=1000", "model.sigma=0", "model.sigma_voxels=0.5", "model.sigma_noise=0.75"])
    train(cfg)
    a, b = load_model(src), load_model(runs / "tuned" / "model.safetensors")
    assert b.cfg.sigma_voxels == 0.5 and b.cfg.sigma_noise == 0.75
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(NpsrError, match="width"):
        train(tiny_cfg(runs, "bad", train_cache).override([f"init={src}", "model.width=6"]))
