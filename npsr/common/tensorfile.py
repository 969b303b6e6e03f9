"""safetensors files: written atomically, their metadata read without loading the tensors."""
from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import save

from npsr.common.atomic import write_atomic


def atomic_save_file(tensors: dict[str, torch.Tensor], path: str | Path, metadata: dict[str, str]) -> None:
    """Serialise to safetensors and write atomically (see ``common.atomic.write_atomic``)."""
    write_atomic(path, save(tensors, metadata=metadata))


def read_metadata(path: str | Path) -> dict[str, str]:
    """The file's string metadata (an empty dict when it has none)."""
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})
