"""Reconstruction methods behind one interface: the registry (``registry``) of the names the CLI, evaluate,
bench and scenes accept, and the classical baselines (``baselines``) beside npsr and DPSR."""
from __future__ import annotations

from npsr.methods.registry import (GRID_METHODS, METHODS, OPEN3D_METHODS, SCENE_METHODS, WEIGHTED_METHODS, FieldMethod, Method,
                                   check_method, check_weights_read, make_method)

__all__ = ["GRID_METHODS", "METHODS", "OPEN3D_METHODS", "SCENE_METHODS", "WEIGHTED_METHODS", "FieldMethod", "Method", "check_method",
           "check_weights_read", "make_method"]
