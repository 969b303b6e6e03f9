"""Turn a finished training run into the shipped default model (float16 safetensors + model card).

    python scripts/ship_default.py runs/default --init-note "..."
    python scripts/ship_default.py --recard configs/default.json   # the shipped tensors, card refreshed
    python scripts/ship_default.py --recard configs/default.json --smoothing disc=0.5 --why "..."
    python scripts/ship_default.py runs/scene_rooms64 --scene --init-note "..."   # the scene model (scene.safetensors)
    python scripts/ship_default.py --recard configs/scene_rooms64.json --scene --smoothing area_k=8 area_far=40 --why "..."

    python scripts/ship_default.py --cards   # only MODEL_CARD.json, SCENE_CARD.json and docs/model_card*.md, again

The card's ``recipe`` is the run's ``TrainConfig.recipe()``; tests/test_default_model.py checks that
the ``TrainConfig`` defaults equal it. ``--recard`` rewrites the card of the shipped weights (tensors
unchanged) with the recipe of the config that trained them, for cards written before the field existed.
The whole card goes into the weights file's metadata; ``npsr/weights/*_CARD.json`` and
``docs/model_card*.md`` show ``card_view`` of it: the recipe fields that its run read, nothing retired.
"""
from __future__ import annotations

import argparse
import json
import platform
import re
from pathlib import Path

import torch

from npsr.field.denoise import DENOISE_ITERATIONS
from npsr.models.fno import RETIRED, FNOConfig
from npsr.synthetic.shapes import WALLED_SEED0
from npsr.training.config import RETIRED as TRAIN_RETIRED, TrainConfig
from npsr.common.tensorfile import read_metadata
from npsr.models.weights import default_weights_path, load_model, save_model, shipped_weights_path


ROOT = Path(__file__).resolve().parent.parent
# recipe fields that a run reads only while the field named is on (not 0, False or "")
NEEDS = {"fine_every": "fine_resolution", "fine_batch": "fine_resolution", "fine_shapes": "fine_resolution",
         "fine_target_width": "fine_resolution", "voxel_size": "scenes", "room_voxel_size": "rooms"}
ZERO_IS_A_VALUE = ("target_width",)  # 0: one voxel of the training grid, not off
# what a run on scene windows reads (``TrainConfig.on_scenes``): the shapes' fields are not read
SCENE_ONLY = ("scenes", "rooms", "scene_windows", "voxel_size", "room_voxel_size")
SCENE_RECIPE = ("val_shapes", "seed", "steps", "batch", "resolution", "lr", "weight_decay", "lr_final", "field_noise",
                *SCENE_ONLY, "model")
# names in cards written before 2026-12-25 that have moved since (experiments/2026-12-25-retired.md)
MOVED = (("configs/default.json at 32^3", "configs/sigma32.json at 32^3"), ("local64b2.json", "default.json"),
         ("npsr.features.", "npsr.models.features."), ("npsr.discs", "npsr.field.discs"),
         ("npsr.shapes", "npsr.synthetic.shapes"), ("npsr.scene_data", "npsr.training.scene_data"),
         ("(configs/disc64.json)", "(configs/disc64.json, retired: experiments/2026-12-25-retired.md)"))


def _is_off(key: str, value) -> bool:
    return key not in ZERO_IS_A_VALUE and (value is False or value == "" or (not isinstance(value, bool) and value == 0))


def live_recipe(recipe: dict) -> dict:
    """The fields of a ``TrainConfig.recipe()`` that its run read: not those of a switch that is off, nor
    those only such a switch reads, nor, for a run on scene windows, the shapes' fields, nor the retired
    switches (``training.config.RETIRED``, ``fno.RETIRED`` for the model's), off in every shipped recipe."""
    recipe = {k: v for k, v in recipe.items() if k not in TRAIN_RETIRED}
    if recipe.get("scenes") or recipe.get("rooms"):
        out = {k: v for k, v in recipe.items() if k in SCENE_RECIPE and not (k in NEEDS and _is_off(NEEDS[k], recipe[NEEDS[k]]))}
        out = {k: v for k, v in out.items() if k not in ("scenes", "rooms") or v}
    else:
        on = lambda k: not _is_off(k, recipe.get(k, 0))
        out = {k: v for k, v in recipe.items() if k not in SCENE_ONLY
               and not _is_off(k, v) and not (k in NEEDS and not on(NEEDS[k]))
               and not (k == "surface_samples" and not (on("level_weight") or on("normal_weight")))}
    if "model" in out:
        out["model"] = {k: v for k, v in out["model"].items() if k not in RETIRED}
    return out


def _where(section: re.Match) -> str:
    """``docs/results.md, 'SECTION'`` as the file of experiments/ whose heading it is (that page moved there)."""
    title = section.group(1)
    for page in sorted((ROOT / "experiments").glob("*.md")):
        if any(line.startswith(f"## {title}") for line in page.read_text().splitlines()):
            return f"experiments/{page.name}, '{title}'"
    return f"experiments/, '{title}'"


def card_view(card: dict) -> dict:
    """The card as ``*_CARD.json`` and docs/model_card*.md show it: ``live_recipe`` of its recipe, its model
    without the retired switches, and the names that moved (``MOVED``) as they are now. The recipe's model
    is left out where it is the card's model with ``inference_smoothing.trained_with`` (it says so)."""
    view = dict(card)
    if "model" in view:
        view["model"] = {k: v for k, v in view["model"].items() if k not in RETIRED}
    if "recipe" in view:
        view["recipe"] = live_recipe(view["recipe"])
        trained = view.get("model", {}) | view.get("inference_smoothing", {}).get("trained_with", {})
        if view["recipe"].get("model") == trained:
            view["recipe"]["model"] = "the model above, with inference_smoothing.trained_with"
    text = json.dumps(view, ensure_ascii=False)
    for old, new in MOVED:
        text = text.replace(old, new)
    text = re.sub(r"docs/results\.md, '([^']+)'", lambda m: _where(m).replace('"', '\\"'), text)
    return json.loads(text)


def write_card_md(card: dict, path: Path, weights: str = "default.safetensors", card_json: str = "MODEL_CARD.json") -> None:
    """The model card as a Markdown page (docs/model_card.md), from the same dictionary (``card_view``)."""
    def rows(d: dict, prefix: str = "") -> list[str]:
        out = []
        for k, v in d.items():
            if isinstance(v, dict):
                out += rows(v, f"{prefix}{k}.")
            else:
                out.append(f"| {prefix}{k} | {v} |")
        return out
    text = (f"# Model card: {card['name']}\n\nThe weights ship inside the package as `npsr/weights/{weights}` "
            f"(float16, safetensors). The table is `npsr/weights/{card_json}`: the card of the file's metadata with "
            "the recipe fields that its training read (switches at their off value left out). Written by "
            "`scripts/ship_default.py`.\n\n| field | value |\n|---|---|\n" + "\n".join(rows(card_view(card))) + "\n")
    old = path.read_text() if path.exists() else ""
    if "\n## " in old:  # the hand-written sections after the table are kept
        text += old[old.index("\n## "):]
    path.write_text(text)


# what --smoothing may set: inputs, not tensors
SMOOTHING_FIELDS = ("sigma", "sigma_voxels", "sigma_noise", "area_k", "area_far", "local_grid", "disc")


def recard(config: Path, smoothing: list[str] = (), note: str = "", scene: bool = False) -> None:
    """Add the recipe of ``config`` to the shipped weights' card (the scene model's with ``scene``);
    the tensors are written back unchanged.

    ``smoothing`` (``key=value`` of ``SMOOTHING_FIELDS``) sets the rasteriser smoothing the shipped
    model runs with, where it differs from the one it was trained with; the card records both
    (``inference_smoothing``, added to what it recorded before) and ``note`` says why.
    """
    from dataclasses import replace
    out = shipped_weights_path("scene") if scene else default_weights_path()
    card = json.loads(read_metadata(out)["npsr_card"])
    card["recipe"] = TrainConfig.from_dict(json.loads(config.read_text())).recipe()
    model = load_model(out)
    if smoothing:
        pairs = dict(a.split("=", 1) for a in smoothing)
        bad = set(pairs) - set(SMOOTHING_FIELDS)
        if bad:
            raise SystemExit(f"--smoothing sets only {', '.join(SMOOTHING_FIELDS)}, not {', '.join(sorted(bad))}")
        values = {k: int(v) if FNOConfig.SPEC[k][0] == "int" else float(v) for k, v in pairs.items()}  # the field's own type
        cfg = replace(model.cfg, **values)
        tuned = type(model)(cfg)
        tuned.load_state_dict(model.state_dict())
        model = tuned
        before = card.get("inference_smoothing", {})
        card["inference_smoothing"] = {"set": {**before.get("set", {}), **values},
                                       "trained_with": {**before.get("trained_with", {}),
                                                        **{k: card["recipe"]["model"][k] for k in values}},
                                       "why": "; ".join(w for w in (before.get("why", ""), note) if w)}
    card["model"] = model.cfg.to_dict()  # fields added since the card was written included
    card["smoothing"] = ("sigma = max({sigma!r}, {sigma_voxels:g} voxel, {sigma_noise:g} x estimated noise) in box units "
                         "(npsr.models.features.smoothing)".format(**card["model"]))
    if card["model"].get("area_k"):
        far = card["model"].get("area_far", 9.0)
        card["smoothing"] += (f"; each normal weighted by its point's area from its {card['model']['area_k']} nearest "
                              "neighbours (npsr.models.features.point_areas; a point off its neighbours' planes"
                              + (f" or over {far:g} times the median area" if far else "") + " weighs as a typical one)")
    if card["model"].get("disc"):
        card["smoothing"] += (f"; each point splatted as a disc of its tangent plane, {card['model']['disc']:g} x its spacing "
                              "in radius (npsr.field.discs), a dot where that is under sigma")
    _write(model, card, out, scene)


def _write(model, card: dict, out: Path, scene: bool = False) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, out, half=True, extra={"npsr_card": json.dumps(card)})
    write_cards(card, out, scene)
    print(json.dumps(card, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB)")


def write_cards(card: dict, weights: Path, scene: bool = False) -> None:
    """``*_CARD.json`` beside ``weights`` and its docs/ page, from ``card_view(card)``."""
    card_json = "SCENE_CARD.json" if scene else "MODEL_CARD.json"
    (weights.parent / card_json).write_text(json.dumps(card_view(card), indent=1, ensure_ascii=False) + "\n")
    write_card_md(card, ROOT / "docs" / ("model_card_scene.md" if scene else "model_card.md"), weights.name, card_json)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", nargs="?")
    ap.add_argument("--cards", action="store_true", help="write the JSON and Markdown cards of the shipped weights again")
    ap.add_argument("--recard", type=Path, help="a config: refresh the shipped card's recipe from it, tensors unchanged")
    ap.add_argument("--init-note", default="", help="how the init weights of a fine-tuning run were trained")
    ap.add_argument("--smoothing", nargs="+", default=[], metavar="KEY=VALUE",
                    help="with --recard: the rasteriser settings the shipped model runs with (sigma, sigma_voxels, "
                         "sigma_noise, area_k, area_far, local_grid, disc)")
    ap.add_argument("--why", default="", help="with --smoothing: why it differs from the training's (for the card)")
    ap.add_argument("--scene", action="store_true", help="the run trained on scene windows: ship it as the scene model")
    ap.add_argument("--machine", default=f"{platform.machine()} CPU, {torch.get_num_threads()} threads, no GPU")
    a = ap.parse_args()
    if a.cards:  # the shipped files' cards, shown again; tensors and metadata untouched
        for scene in (False, True):
            path = shipped_weights_path("scene" if scene else "object")
            write_cards(json.loads(read_metadata(path)["npsr_card"]), path, scene)
            print(f"wrote the cards of {path}")
        return None
    if a.recard:
        return recard(a.recard, a.smoothing, a.why, a.scene)
    run = Path(a.run)
    cfg = json.loads((run / "config.json").read_text())
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    val = [r for r in rows if any(k.startswith("val_cd_") or k == "val_iou" for k in r)][-1]
    t0 = rows[0]["time"]
    wall = sum(max(0.0, b["time"] - a_["time"]) for a_, b in zip(rows, rows[1:]) if b["time"] - a_["time"] < 600)
    TrainConfig.from_dict(cfg)  # a run with a retired switch on is refused here, by name
    data = (f"procedurally generated shapes only (npsr.synthetic.shapes, seeds 0..{cfg['shapes'] - 1}): "
            "unions and differences of "
            "spheres, ellipsoids, rounded boxes, cylinders, capsules, tori, thin plates and rods, smooth blobs; "
            "random rotations, scales and the 48 symmetries of the cube"
            + (f"; and {cfg['walled']} thin-walled parts (npsr.synthetic.shapes.random_walled_shape, seeds {WALLED_SEED0}.."
               f"{WALLED_SEED0 + cfg['walled'] - 1}): shells of boxes, cylinders and spheres, mostly open on one side, "
               "some ribbed" if cfg.get("walled") else "")
            + "; no third-party meshes")
    if a.scene:
        kinds = [f"generated streets (worlds.city_block seeds 0..{cfg['scenes'] - 1} scanned by scanner.spin_lidar "
                 f"along the road, voxels of {cfg['voxel_size']} m)"] if cfg.get("scenes") else []
        kinds += [f"generated furnished rooms (worlds.room seeds 0..{cfg['rooms'] - 1} scanned from inside by a "
                  f"tripod LiDAR and depth-camera views, scene_data.scan_room, voxels of {cfg['room_voxel_size']} m)"
                  ] if cfg.get("rooms") else []
        data = (f"windows of virtual scans only (npsr.training.scene_data): {' and '.join(kinds)}, {cfg['scene_windows']} "
                f"windows of {cfg['resolution']}^3 voxels from each; targets: the occupancy of the solids; "
                "symmetries that keep z up; no third-party data")
    card = {
        "name": "npsr-scene" if a.scene else "npsr-default",
        "licence": "MIT (weights and the code that generated all of their training data)",
        "training": {
            "data": data,
            **({} if a.scene else {
                "points_per_sample": f"{cfg['min_points']}..{cfg['max_points']} (log-uniform)",
                "position_noise": f"0..{cfg['noise_max']} of the box edge, {1 - cfg['clean_prob']:.0%} of samples"}),
            "resolution": cfg["resolution"],
            "steps": rows[-1]["step"],
            "batch": cfg["batch"],
            "optimiser": f"Adam lr {cfg['lr']} (cosine to {cfg['lr_final']}x), weight decay {cfg['weight_decay']}, MSE loss"
                         + (f", plus {cfg['level_weight']:g} x (f - 0.5)^2 and {cfg['normal_weight']:g} x (1 - cos(-grad f, "
                            f"normal)) at {cfg['surface_samples']} true surface samples (train.surface_terms)"
                            if cfg.get("level_weight") or cfg.get("normal_weight") else ""),
            "target": ("the occupancy of the solids, averaged over 2 x 2 x 2 samples a voxel" if a.scene else
                       f"occupancy ramp clip(0.5 - sdf / w, 0, 1), w = {cfg['target_width']:g} box units"
                       if cfg.get("target_width") else "occupancy ramp one voxel wide at the training grid"),
            "denoise_passes": (f"{DENOISE_ITERATIONS}, on the whole scan before the windows are cut (as "
                               "reconstruct_scene does)" if a.scene else cfg.get("denoise", 0)),
            "wall_time_minutes": round(wall / 60, 1),
            "machine": a.machine,
            **({"started_from": a.init_note or cfg["init"]} if cfg.get("init") else {}),
            "started_unix": t0,
        },
        "validation": {k: round(v, 5) for k, v in val.items() if k.startswith("val_")},
        "validation_protocol": ("the windows of 2 held-out scanned scenes of each kind (seeds 500000..): MSE and IoU "
                                "at 0.5 of the occupancy" if a.scene else
                                "8 held-out generated shapes (seeds 10000000..), 3000 points, noise 0.005, "
                                "Chamfer-L1 and F-score@1% in the unit box"),
        "model": cfg["model"],
        "recipe": TrainConfig.from_dict(cfg).recipe(),
        "smoothing": "sigma = max({sigma}, {sigma_voxels} voxel, {sigma_noise} x estimated noise) in box units "
                     "(npsr.models.features.smoothing)".format(**{k: cfg["model"].get(k, 0) for k in ("sigma", "sigma_voxels", "sigma_noise")}),
    }
    _write(load_model(run / "model.safetensors"), card, shipped_weights_path("scene" if a.scene else "object"), a.scene)


if __name__ == "__main__":
    main()
