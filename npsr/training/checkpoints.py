"""What a run keeps in its folder: checkpoints (model and Adam moments, one atomic file), the log's rows,
and the start from trained weights (``init_from``), each checked before it is used."""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import torch

from npsr.common.atomic import write_atomic
from npsr.common.checks import drop_retired
from npsr.common.tensorfile import atomic_save_file
from npsr.errors import NpsrError
from npsr.models.fno import RETIRED, FNO3d
from npsr.models.weights import load_model
from npsr.training.config import RETIRED as TRAIN_RETIRED, TrainConfig


def save_checkpoint(out: Path, model: FNO3d, opt: torch.optim.Adam, step: int, cfg: TrainConfig) -> None:
    """``ckpt.safetensors`` (model + Adam moments) then ``ckpt.json`` (config, step), each written atomically."""
    tensors = {f"model.{k}": v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    names = dict(model.named_parameters())
    inv = {id(p): k for k, p in names.items()}
    adam_steps = {}
    for p, st in opt.state.items():
        k = inv[id(p)]
        tensors[f"adam.exp_avg.{k}"] = st["exp_avg"].contiguous().cpu()
        tensors[f"adam.exp_avg_sq.{k}"] = st["exp_avg_sq"].contiguous().cpu()
        adam_steps[k] = float(st["step"])
    meta = {"step": step, "config": asdict(cfg), "adam_steps": adam_steps}
    # one file holds everything, so a kill at any moment leaves the old checkpoint or the new one
    atomic_save_file(tensors, out / "ckpt.safetensors", {"step": str(step), "npsr_ckpt": json.dumps(meta)})
    write_atomic(out / "ckpt.json", json.dumps(meta, indent=1).encode())  # a readable copy


def non_finite(tensors: dict[str, torch.Tensor]) -> str | None:
    """The name of the first floating tensor with a NaN or inf, else None."""
    return next((k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()), None)


def load_checkpoint(out: Path, model: FNO3d, opt: torch.optim.Adam) -> int:
    """Restore model and optimiser from ``ckpt.safetensors``; returns the step to continue from.

    Refused (NpsrError, with --no-resume as the way out): a torn or malformed file, metadata
    without an integer ``step`` or the ``adam_steps``, a checkpoint of another architecture
    (``ARCHITECTURE``) or of other tensor shapes, one trained with a retired switch on (``config.RETIRED``),
    and non-finite weights or moments.
    """
    from safetensors.torch import load_file

    from npsr.common.tensorfile import read_metadata
    path = out / "ckpt.safetensors"
    again = "use `resume=False` to start over"
    try:
        meta = json.loads(read_metadata(path)["npsr_ckpt"])
        t = load_file(str(path))
    except Exception as e:
        raise NpsrError(f"cannot resume from {path} ({e}); {again}") from None
    step = meta.get("step") if isinstance(meta, dict) else None
    adam = meta.get("adam_steps") if isinstance(meta, dict) else None
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise NpsrError(f"cannot resume from {path}: its step is {step!r}, not a count of steps; {again}")
    if not isinstance(adam, dict) or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in adam.values()):
        raise NpsrError(f"cannot resume from {path}: its metadata has no valid adam_steps; {again}")
    try:  # trained with a switch this version no longer has: its data would change under it
        drop_retired(meta["config"] if isinstance(meta.get("config"), dict) else {}, TRAIN_RETIRED)
    except NpsrError as e:
        raise NpsrError(f"cannot resume from {path}: {e}; {again}") from None
    saved = meta.get("config", {}).get("model", {}) if isinstance(meta.get("config"), dict) else {}
    diff = [k for k in ARCHITECTURE if k in saved and saved[k] != getattr(model.cfg, k)]
    diff += [k for k, inert in RETIRED.items() if k in saved and saved[k] != inert]  # this run has them at their inert value
    if diff:
        raise NpsrError(f"cannot resume from {path}: it was trained with " + ", ".join(
            f"model.{k}={saved[k]!r}" for k in diff) + " but this run has " + ", ".join(
            f"model.{k}={getattr(model.cfg, k, RETIRED.get(k))!r}" for k in diff) + f"; use the same model settings, or {again}")
    expected = model.state_dict()
    weights = {k[6:]: v for k, v in t.items() if k.startswith("model.")}
    wrong = [k for k in expected if k not in weights or tuple(weights[k].shape) != tuple(expected[k].shape)]
    if wrong or set(weights) - set(expected):
        raise NpsrError(f"cannot resume from {path}: its tensors do not match this model "
                        f"({(wrong or sorted(set(weights) - set(expected)))[0]}); {again}")
    bad = non_finite(t)
    if bad:
        raise NpsrError(f"cannot resume from {path}: tensor {bad} has NaN or inf values (step {step}); {again}")
    model.load_state_dict(weights)
    for k, p in model.named_parameters():
        if f"adam.exp_avg.{k}" in t:
            if k not in adam:
                raise NpsrError(f"cannot resume from {path}: its metadata has no adam_steps for {k}; {again}")
            opt.state[p] = {"step": torch.tensor(float(adam[k])), "exp_avg": t[f"adam.exp_avg.{k}"].to(p.device),
                            "exp_avg_sq": t[f"adam.exp_avg_sq.{k}"].to(p.device)}
    return step


def log_rows(path: Path) -> list[dict]:
    """The rows of a run's log that parse (none when it does not exist)."""
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def trim_log(path: Path, step: int) -> None:
    """Keep the log rows of steps 1..step (those the checkpoint has seen); drop a torn last line."""
    if path.exists():
        write_atomic(path, "".join(json.dumps(r) + "\n" for r in log_rows(path) if r.get("step", step + 1) <= step).encode())


ARCHITECTURE = ("width", "modes", "blocks", "proj_hidden", "input_kind", "dpsr_channel", "coords", "block", "local",
                "local_blur")
GROWABLE = ("local", "local_blur")  # what weights without ``local`` may grow into: the new layer starts at zero


def init_from(model: FNO3d, path: str) -> None:
    """Start from trained weights: the architecture must match; smoothing, dropout and extent may differ.
    Weights without ``local`` may start a model with it (``GROWABLE``: the new layer starts at zero, so
    the new model starts as the old one)."""
    src = load_model(path if path != "default" else None)
    grows = GROWABLE if not src.cfg.local else ()
    diff = [k for k in ARCHITECTURE if getattr(src.cfg, k) != getattr(model.cfg, k) and k not in grows]
    if diff:
        raise NpsrError(f"init weights {path} differ from the model config in " + ", ".join(
            f"{k} ({getattr(src.cfg, k)} vs {getattr(model.cfg, k)})" for k in diff))
    missing, unexpected = model.load_state_dict(src.state_dict(), strict=False)
    if unexpected or any(k != "local.weight" for k in missing):
        raise NpsrError(f"init weights {path} do not fit the model: missing {missing}, unexpected {unexpected}")
    if missing:
        with torch.no_grad():
            model.local.weight.zero_()
