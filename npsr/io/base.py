"""What the format modules share: ``extension_of``, the lower-case extension that picks a path's format,
and ``CloudFile``, what every cloud reader returns ((N, 3) float64 points, with normals, a sensor
position and RGB colours where the file has them).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


def extension_of(path: Path) -> str:
    return path.suffix.lower()


@dataclass
class CloudFile:
    """What a cloud file holds: (N, 3) float64 points, (N, 3) normals or None, and the
    sensor position ((3,) for the file or (N, 3) per point) where the format records one."""

    points: np.ndarray
    normals: np.ndarray | None = None
    viewpoint: np.ndarray | None = None
    colors: np.ndarray | None = None  # (N, 3) uint8 RGB, from a PLY's red green blue
