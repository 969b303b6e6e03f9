"""Model weights as safetensors (no pickle anywhere), with the config in the file's metadata.

A weights file holds every tensor of ``FNO3d`` (stored as float16 or float32) and, in
its metadata, ``npsr_config`` (the ``FNOConfig`` as JSON) and ``npsr_format`` = "1".
Loading checks the config and the name and shape of every tensor.
"""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from npsr.errors import NpsrError
from npsr.common.checks import check_regular_file
from npsr.common.tensorfile import atomic_save_file
from npsr.models.fno import FNO3d, FNOConfig

FORMAT = "1"


SHIPPED = {"object": "default.safetensors", "scene": "scene.safetensors"}  # the models inside the package


def shipped_weights_path(model: str = "object") -> Path:
    """A model shipped inside the package: "object" (closed objects, the default) or "scene"
    (windows of scans, for ``--voxel-size``; docs/model_card_scene.md)."""
    if model not in SHIPPED:
        raise NpsrError(f"unknown model {model!r}; expected one of {', '.join(SHIPPED)}")
    return Path(str(resources.files("npsr") / "weights" / SHIPPED[model]))


def default_weights_path() -> Path:
    """The object model shipped inside the package."""
    return shipped_weights_path("object")


def save_model(model: FNO3d, path: str | Path, half: bool = False, extra: dict[str, str] | None = None) -> None:
    """Write the model's weights and config; ``half`` stores float16 (loaded back as float32)."""
    sd = {k: (v.detach().half() if half and v.is_floating_point() else v.detach()).contiguous().cpu()
          for k, v in model.state_dict().items()}
    meta = {"npsr_format": FORMAT, "npsr_config": json.dumps(model.cfg.to_dict())}
    meta.update(extra or {})
    atomic_save_file(sd, path, meta)


FLOAT_DTYPES = ("F16", "BF16", "F32", "F64")  # safetensors' names of the dtypes a weights file may hold


def read_config(path: str | Path | None = None) -> FNOConfig:
    """The ``FNOConfig`` of a weights file (default: the shipped one), read from its header only.

    The config (``FNOConfig``'s bounds) and every tensor's name, shape and dtype are checked
    against a model built on the meta device; no tensor is read. Raises NpsrError for a
    missing, corrupt or mismatched file.
    """
    from safetensors import safe_open
    path = Path(path) if path is not None else default_weights_path()
    check_regular_file(path, "weights file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            header = {k: (f.get_slice(k).get_dtype(), tuple(f.get_slice(k).get_shape())) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise NpsrError(f"cannot read weights file {path}: not a valid safetensors file ({e})") from None
    if meta.get("npsr_format") != FORMAT or "npsr_config" not in meta:
        raise NpsrError(f"weights file {path} has no npsr config (format {FORMAT}) in its metadata")
    try:
        raw = json.loads(meta["npsr_config"])
        if not isinstance(raw, dict):
            raise ValueError("not a JSON object")
        cfg = FNOConfig.from_dict(raw)
        with torch.device("meta"):
            expected = {k: tuple(v.shape) for k, v in FNO3d(cfg).state_dict().items()}
    except (ValueError, TypeError) as e:
        raise NpsrError(f"weights file {path} has an invalid config: {e}") from None
    missing, unexpected = set(expected) - set(header), set(header) - set(expected)
    if missing or unexpected:
        raise NpsrError(f"weights file {path} does not match its config: missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]}")
    for k, shape in expected.items():
        dtype, got = header[k]
        if got != shape:
            raise NpsrError(f"weights file {path}: tensor {k} has shape {got}, expected {shape}")
        if dtype not in FLOAT_DTYPES:
            raise NpsrError(f"weights file {path}: tensor {k} has dtype {dtype}; weights are floating point "
                            f"({', '.join(FLOAT_DTYPES)})")
    return cfg


def load_model(path: str | Path | None = None, device: str | torch.device = "cpu") -> FNO3d:
    """Load a model from a weights file (default: the shipped one), in eval mode, float32.

    Everything ``read_config`` checks is checked before any tensor is read or any model memory
    is allocated, and then every tensor's values are checked to be finite. Raises NpsrError for
    a missing, corrupt or mismatched file.
    """
    path = Path(path) if path is not None else default_weights_path()
    cfg = read_config(path)
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise NpsrError(f"cannot read weights file {path}: not a valid safetensors file ({e})") from None
    # float32 once, and checked, in numpy: torch's threaded element-wise kernels cost ~100x more on these few MB
    tensors = {k: torch.from_numpy(t.numpy().astype(np.float32, copy=False)) if t.dtype != torch.bfloat16 else t.float()
               for k, t in tensors.items()}
    for k, t in tensors.items():
        if not np.isfinite(t.numpy()).all():
            raise NpsrError(f"weights file {path}: tensor {k} has non-finite values")
    with torch.device("meta"):   # no random initial weights to make and overwrite: the file's tensors become the parameters
        model = FNO3d(cfg)
    model.load_state_dict(tensors, assign=True)
    return model.to(device).eval()
