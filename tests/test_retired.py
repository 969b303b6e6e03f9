"""Switches that did not ship are gone from the code (experiments/2026-12-25-retired.md): a config, a
weights file or a checkpoint may still name one at its inert value (the shipped weights files and their
cards do), and any other value is refused by name before any work: the model's (``fno.RETIRED``) and the
training recipe's (``training.config.RETIRED``)."""
import json
import re

import pytest
import torch
from safetensors.torch import load_file, save_file

from npsr.cli import main
from npsr.common.tensorfile import read_metadata
from npsr.errors import NpsrError
from npsr.models.fno import RETIRED, FNO3d, FNOConfig
from npsr.models.weights import load_model, read_config, save_model, shipped_weights_path
from npsr.training.config import RETIRED as TRAIN_RETIRED, TrainConfig


def test_the_shipped_weights_name_retired_switches_at_their_inert_values_and_load():
    for model in ("object", "scene"):
        path = shipped_weights_path(model)
        raw = json.loads(read_metadata(path)["npsr_config"])
        named = set(raw) & set(RETIRED)
        assert named and all(raw[k] == RETIRED[k] for k in named), raw  # what makes this test one of the loader
        cfg = read_config(path)
        assert cfg.to_dict() == {k: v for k, v in raw.items() if k not in RETIRED} | {
            k: v for k, v in FNOConfig().to_dict().items() if k not in raw}


def _with_config(tmp_path, change: dict):
    """A real weights file of a tiny model whose metadata config has ``change`` added."""
    torch.manual_seed(0)
    path = tmp_path / "m.safetensors"
    save_model(FNO3d(FNOConfig(width=4, modes=2, proj_hidden=4)), path)
    meta = read_metadata(path)
    meta["npsr_config"] = json.dumps(json.loads(meta["npsr_config"]) | change)
    out = tmp_path / "edited.safetensors"
    save_file(load_file(str(path)), str(out), metadata=meta)
    return out


@pytest.mark.parametrize("key", sorted(RETIRED))
def test_a_retired_switch_at_its_inert_value_loads(tmp_path, key):
    model = load_model(_with_config(tmp_path, {key: RETIRED[key]}))
    assert model.cfg == FNOConfig(width=4, modes=2, proj_hidden=4)


@pytest.mark.parametrize("key,value", [("residual", True), ("high_modes", 12), ("rank", 4), ("local_dpsr", True),
                                       ("local_wide", 2), ("cloud", True), ("cloud_gate", True), ("conv_blocks", 4),
                                       ("cloud", 0), ("high_modes", False)])
def test_a_retired_switch_at_any_other_value_is_refused_by_name(tmp_path, key, value):
    path = _with_config(tmp_path, {key: value})
    for read in (read_config, load_model):
        with pytest.raises(NpsrError, match=f"{key} = {json.dumps(value)} is a retired switch") as e:
            read(path)
        assert "\n" not in str(e.value)


def test_the_retired_indicator_input_is_refused_by_name(tmp_path):
    with pytest.raises(NpsrError, match="input_kind must be one of divergence, normals, got 'indicator'"):
        read_config(_with_config(tmp_path, {"input_kind": "indicator", "dpsr_channel": False}))


def test_the_cli_refuses_such_weights_in_one_line_before_reading_the_cloud(tmp_path, capsys):
    weights = _with_config(tmp_path, {"conv_blocks": 4})
    cloud, out = tmp_path / "c.xyz", tmp_path / "out.ply"
    cloud.write_text("".join(f"{i % 7} {i % 5} {i % 3} 0 0 1\n" for i in range(200)))
    code = main(["reconstruct", str(cloud), "-o", str(out), "--weights", str(weights)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "conv_blocks = 4 is a retired switch" in err[0], err
    assert not out.exists()


def test_training_configs_and_checkpoints_refuse_a_retired_switch(tmp_path):
    from npsr.training.checkpoints import load_checkpoint, save_checkpoint
    assert TrainConfig.from_dict({"model": {"residual": False, "cloud": False}}).model == TrainConfig().model
    with pytest.raises(NpsrError, match=r"^model\.local_wide = 2 is a retired switch"):
        TrainConfig.from_dict({"model": {"local_wide": 2}})
    cfg = TrainConfig(out=str(tmp_path)).override(["model.width=4", "model.modes=2", "model.proj_hidden=4"])
    model = FNO3d(cfg.model)
    opt = torch.optim.Adam(model.parameters())
    save_checkpoint(tmp_path, model, opt, 1, cfg)
    path = tmp_path / "ckpt.safetensors"
    meta = read_metadata(path)
    ckpt = json.loads(meta["npsr_ckpt"])
    ckpt["config"]["model"] |= {"residual": False, "high_modes": 0}  # a checkpoint of the version before: resumes
    save_file(load_file(str(path)), str(path), metadata=meta | {"npsr_ckpt": json.dumps(ckpt)})
    assert load_checkpoint(tmp_path, FNO3d(cfg.model), torch.optim.Adam(model.parameters())) == 1
    ckpt["config"]["model"]["residual"] = True
    save_file(load_file(str(path)), str(path), metadata=meta | {"npsr_ckpt": json.dumps(ckpt)})
    with pytest.raises(NpsrError, match="model.residual=True but this run has model.residual=False"):
        load_checkpoint(tmp_path, FNO3d(cfg.model), torch.optim.Adam(model.parameters()))


@pytest.mark.parametrize("key", sorted(TRAIN_RETIRED))
def test_a_retired_training_switch_at_its_off_value_is_dropped(key):
    off = TRAIN_RETIRED[key]
    assert TrainConfig.from_dict({key: off}) == TrainConfig()
    assert TrainConfig().override([f"{key}={json.dumps(off)}"]) == TrainConfig()
    assert key not in TrainConfig().recipe()


@pytest.mark.parametrize("key,value", [("cad", 240), ("exact_surface", True), ("heavy_noise_prob", 0.25),
                                       ("heavy_noise_max", 0.03), ("outlier_max", 0.05), ("flip_patch_prob", 1.0),
                                       ("occlusion_prob", 0.3), ("uneven_prob", 0.3), ("surface_weight", 4.0),
                                       ("target_gain", 2.0), ("thin_walls", True), ("meshes", "configs/train_meshes.txt"),
                                       ("mesh_share", 0.35), ("thin_walls", 0), ("cad", False)])
def test_a_retired_training_switch_at_any_other_value_is_refused_by_name(key, value):
    for make in (lambda: TrainConfig.from_dict({key: value}), lambda: TrainConfig().override([f"{key}={json.dumps(value)}"])):
        with pytest.raises(NpsrError, match=rf"^{key} = {re.escape(json.dumps(value))} is a retired switch "
                                            r"\(experiments/2026-12-25-retired\.md\)") as e:
            make()
        assert "\n" not in str(e.value)


def test_a_float_switch_given_an_int_zero_is_off():
    assert TrainConfig.from_dict({"outlier_max": 0, "surface_weight": 0}) == TrainConfig()


def test_a_checkpoint_trained_with_a_retired_training_switch_on_is_refused(tmp_path):
    from npsr.training.checkpoints import load_checkpoint, save_checkpoint
    cfg = TrainConfig(out=str(tmp_path)).override(["model.width=4", "model.modes=2", "model.proj_hidden=4"])
    model = FNO3d(cfg.model)
    save_checkpoint(tmp_path, model, torch.optim.Adam(model.parameters()), 3, cfg)
    path = tmp_path / "ckpt.safetensors"
    meta = read_metadata(path)
    ckpt = json.loads(meta["npsr_ckpt"])
    ckpt["config"] |= dict(TRAIN_RETIRED)  # a checkpoint of the version before, every switch off: resumes
    save_file(load_file(str(path)), str(path), metadata=meta | {"npsr_ckpt": json.dumps(ckpt)})
    assert load_checkpoint(tmp_path, FNO3d(cfg.model), torch.optim.Adam(model.parameters())) == 3
    ckpt["config"]["occlusion_prob"] = 0.3
    save_file(load_file(str(path)), str(path), metadata=meta | {"npsr_ckpt": json.dumps(ckpt)})
    with pytest.raises(NpsrError, match=r"^cannot resume from .*: occlusion_prob = 0.3 is a retired switch .*resume=False") as e:
        load_checkpoint(tmp_path, FNO3d(cfg.model), torch.optim.Adam(model.parameters()))
    assert "\n" not in str(e.value)
