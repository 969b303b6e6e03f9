"""configs/ holds the recipes of the shipped models and nothing else: default.json is the object model's last
stage (the recipe in its card and the TrainConfig defaults), and every `init` is the output of another kept
recipe or a shipped model, so the chains rerun from scratch with `npsr train --config`."""
import json
from pathlib import Path

from npsr.common.tensorfile import read_metadata
from npsr.models.fno import RETIRED
from npsr.models.weights import shipped_weights_path
from npsr.training.config import TrainConfig

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _configs() -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(CONFIGS.glob("*.json"))}


def test_default_json_is_the_shipped_object_models_recipe():
    card = json.loads(read_metadata(shipped_weights_path("object"))["npsr_card"])
    recipe = TrainConfig.from_dict(_configs()["default"]).recipe()
    assert recipe == TrainConfig().recipe()
    want = TrainConfig.from_dict(card["recipe"]).recipe()
    assert recipe == want
    assert {k: v for k, v in card["recipe"]["model"].items() if k in RETIRED}.items() <= RETIRED.items()


def test_the_scene_models_last_recipe_is_the_one_its_card_records():
    card = json.loads(read_metadata(shipped_weights_path("scene"))["npsr_card"])
    assert TrainConfig.from_dict(_configs()["scene_rooms64"]).recipe() == TrainConfig.from_dict(card["recipe"]).recipe()


def test_every_init_is_the_output_of_another_kept_recipe_or_a_shipped_model():
    configs = _configs()
    outs = {c["out"]: name for name, c in configs.items()}
    assert len(outs) == len(configs) and all(c["out"] == f"runs/{name}" for name, c in configs.items())
    shipped = {"default", *(f"npsr/weights/{shipped_weights_path(m).name}" for m in ("object", "scene"))}
    roots = []
    for name, c in configs.items():
        init = c.get("init", "")
        if not init:
            roots.append(name)
        elif init not in shipped:
            assert init.endswith("/model.safetensors") and init.removesuffix("/model.safetensors") in outs, (name, init)
    assert roots == ["sigma32"]  # one chain start: the object model's first stage at 32³, trained from scratch
