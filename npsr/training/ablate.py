"""``npsr ablate``: the paper's ablations at small scale, on models trained for the purpose.

One small base recipe (``base_config``) is trained once per variant, each variant changing
one thing, and every model is scored on the same held-out generated shapes (seeds from
``VAL_SEED0``, never trained on) with ``npsr.training.validation.validate`` (3 000 points, noise 0.005,
Chamfer-L1 and F@1% in the unit box) at the training resolution and at 64^3:

- Table 8, input: the divergence field (paper) against the smoothed normal field;
- Table 5, smoothing: sigma = 1/64, 2/64 (the default) and 4/64 of the box, and the rule that
  adapts to the grid and the cloud (max(0.5 voxel, 0.75 x estimated noise), ``features.smoothing``);
- Table 6, operator: Fourier blocks against 3x3x3 periodic convolutions whose width
  matches the Fourier model's parameter count;
- Table 7, threshold: Otsu (paper) against the 0.5 iso-value, the mean and the field's median at
  the input points (``extract.threshold``), on the base model.

Models and logs go to ``OUT/<variant>/``; a rerun skips variants already trained.
Writes ``OUT/ablations.md``.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from npsr.training.data import load_records, prepare_generated
from npsr.common.atomic import check_folder, write_atomic
from npsr.models.fno import FNO3d, FNOConfig
from npsr.training.config import VAL_SEED0, TrainConfig, cache_resolutions
from npsr.training.train import train
from npsr.training.validation import score_field, val_fields, validate
from npsr.models.weights import load_model


def base_config(out: Path, steps: int, cache: str) -> TrainConfig:
    """The small recipe every variant starts from."""
    return TrainConfig(out=str(out), cache=cache, shapes=64, val_shapes=8, steps=steps, batch=4, resolution=32,
                       val_every=10 ** 9, ckpt_every=max(1, steps // 4), max_points=20000,
                       model=FNOConfig(width=8, modes=4, proj_hidden=16, dropout=0.0))


def _params(cfg: FNOConfig) -> int:
    return sum(p.numel() for p in FNO3d(cfg).parameters())


def matched_conv(cfg: FNOConfig) -> FNOConfig:
    """The conv3d model whose parameter count is closest to the Fourier model's."""
    target = _params(cfg)
    best = min(range(4, 257, 2), key=lambda w: abs(_params(replace(cfg, block="conv3d", width=w)) - target))
    return replace(cfg, block="conv3d", width=best)


def variants(base: TrainConfig) -> dict[str, tuple[str, TrainConfig]]:
    """name -> (table, config)."""
    m = base.model
    return {
        "base": ("base", base),
        "normals_input": ("Table 8", replace(base, model=replace(m, input_kind="normals"))),
        "sigma_1_64": ("Table 5", replace(base, model=replace(m, sigma=1 / 64))),
        "sigma_4_64": ("Table 5", replace(base, model=replace(m, sigma=4 / 64))),
        "sigma_rule": ("Table 5", replace(base, model=replace(m, sigma=0.0, sigma_voxels=0.5, sigma_noise=0.75))),
        "conv3d": ("Table 6", replace(base, model=matched_conv(m))),
    }


def _threshold_scores(model: FNO3d, records, cfg: TrainConfig, resolution: int) -> dict[str, tuple[float, float]]:
    """Table 7: CD-L1 and F@1% of the same fields cut at each threshold."""
    out: dict[str, list[tuple[float, float]]] = {"otsu": [], "iso": [], "mean": [], "points": []}
    model.eval()
    for i, rec, occ, p, n in val_fields(model, records, cfg, resolution):
        for method in out:
            out[method].append(score_field(occ, rec, cfg, i, method, p, n))
    return {k: (float(np.mean([a for a, _ in v])), float(np.mean([b for _, b in v]))) for k, v in out.items()}


def run_ablations(out: str | Path, steps: int = 300, cache: str = "cache", only: list[str] | None = None,
                  overrides: list[str] | None = None) -> Path:
    """Train (or reuse) every variant, score them, write ``OUT/ablations.md``; ``overrides`` are
    ``key=value`` changes to the base recipe (``TrainConfig.override``)."""
    out = check_folder(out, "`out`")
    base = base_config(out / "base", steps, cache).override(overrides or [])
    table = variants(base)  # each variant's training makes its folder (and OUT), once its checks have passed
    rows = []
    val = None
    for name, (tab, cfg) in table.items():
        if only and name not in only and name != "base":
            continue
        cfg = replace(cfg, out=str(out / name))
        weights = Path(cfg.out) / "model.safetensors"
        done = Path(cfg.out) / "ckpt.json"
        if not (done.exists() and json.loads(done.read_text())["step"] >= cfg.steps):
            train(cfg)
        model = load_model(weights)
        if val is None:
            res = cache_resolutions(cfg)
            val = load_records(prepare_generated(cfg.cache, range(VAL_SEED0, VAL_SEED0 + cfg.val_shapes), res,
                                                 cfg.workers, cfg.surface_points))
        scores = validate(model, val, cfg, cfg.resolution) | validate(model, val, cfg, 64)
        rows.append((tab, name, _params(model.cfg), scores))
        if name == "base":
            thr = _threshold_scores(model, val, cfg, 64)
    lines = [f"Small-scale ablations: every model trained {steps} steps x batch {base.batch} at {base.resolution}³ on "
             f"{base.shapes} generated shapes; scored on {base.val_shapes} held-out generated shapes "
             "(3 000 points, noise 0.005; Chamfer-L1 and F@1% in the unit box).\n",
             "| table | variant | parameters | CD-L1 32³ | F@1% 32³ | CD-L1 64³ | F@1% 64³ |", "|---|---|---|---|---|---|---|"]
    for tab, name, n, s in rows:
        lines.append(f"| {tab} | {name} | {n} | {s['val_cd_32']:.4f} | {s['val_f_32']:.3f} | {s['val_cd_64']:.4f} | "
                     f"{s['val_f_64']:.3f} |")
    lines += ["", "Table 7 (threshold, base model, 64³):", "", "| threshold | CD-L1 | F@1% |", "|---|---|---|"]
    lines += [f"| {k} | {cd:.4f} | {f:.3f} |" for k, (cd, f) in thr.items()]
    write_atomic(out / "ablations.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return out / "ablations.md"
