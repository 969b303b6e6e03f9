"""The model cards beside the weights (npsr/weights/*_CARD.json, docs/model_card*.md) are the cards of the
weights files' metadata as scripts/ship_default.py shows them: the recipe fields that the training read, and
no retired switch."""
import importlib.util
import json
from pathlib import Path

import pytest

from npsr.common.tensorfile import read_metadata
from npsr.models.fno import RETIRED
from npsr.models.weights import shipped_weights_path
from npsr.training.config import TrainConfig

ROOT = Path(__file__).resolve().parent.parent


def _ship():
    spec = importlib.util.spec_from_file_location("ship_default", ROOT / "scripts" / "ship_default.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("model,card_json,page", [("object", "MODEL_CARD.json", "model_card.md"),
                                                  ("scene", "SCENE_CARD.json", "model_card_scene.md")])
def test_the_cards_are_the_weights_cards_without_what_their_run_did_not_read(model, card_json, page):
    ship = _ship()
    full = json.loads(read_metadata(shipped_weights_path(model))["npsr_card"])
    card = json.loads((ROOT / "npsr" / "weights" / card_json).read_text())
    assert card == ship.card_view(full)
    assert not set(card["model"]) & set(RETIRED) and "docs/results.md" not in json.dumps(card)
    left_out = set(full["recipe"]) - set(card["recipe"])
    if model == "scene":  # a run on scene windows reads none of the shapes' fields
        assert left_out and not left_out & set(ship.SCENE_RECIPE)
    else:  # a switch at its off value, or what only such a switch reads: the card's fields give the whole recipe back
        assert left_out and TrainConfig.from_dict(card["recipe"] | {"model": full["recipe"]["model"]}).recipe() == \
            TrainConfig.from_dict(full["recipe"]).recipe()
    text = (ROOT / "docs" / page).read_text()
    assert f"| recipe.steps | {card['recipe']['steps']} |" in text and "| model.residual |" not in text


def test_live_recipe_keeps_a_switch_that_is_on_and_what_it_reads():
    ship = _ship()
    recipe = TrainConfig().override(["fine_resolution=128"]).recipe()
    live = ship.live_recipe(recipe)
    assert {"fine_resolution", "fine_every", "fine_batch", "target_width"} <= set(live)
    assert not {"scenes", "voxel_size", "rooms"} & set(live)
    assert "fine_every" not in ship.live_recipe(TrainConfig().recipe())  # what only an off switch reads
    # a card written before the training switches left names them, off: the view leaves them out
    old = recipe | {"heavy_noise_prob": 0.0, "heavy_noise_max": 0.05, "target_gain": 1.0, "meshes": ""}
    assert ship.live_recipe(old) == live
    scene = ship.live_recipe(TrainConfig().override(["scenes=4", "walled=0"]).recipe())
    assert {"scenes", "voxel_size", "scene_windows"} <= set(scene) and not {"rooms", "room_voxel_size", "shapes"} & set(scene)
