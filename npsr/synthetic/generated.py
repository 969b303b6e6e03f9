"""One generated shape as a mesh: the procedural SDF of ``shapes``, meshed by marching cubes and moved into
the box frame, with the SDF in the same frame (training data, the demo, benches and tests)."""
from __future__ import annotations

import numpy as np
import trimesh

from npsr.field.grid import DEFAULT_EXTENT, centers, fit_bounds
from npsr.synthetic.occupancy import mesh_from_field
from npsr.synthetic.shapes import random_spec


def into_box(mesh: trimesh.Trimesh, extent: float) -> tuple[np.ndarray, float]:
    """Move and scale ``mesh`` in place into the box frame; returns (center, scale), box = (x - center) * scale."""
    center, scale = fit_bounds(*mesh.bounds, extent)
    mesh.apply_translation(-center)
    mesh.apply_scale(scale)
    return center, scale


def generated_mesh(seed: int, extent: float = DEFAULT_EXTENT, mc_resolution: int = 128):
    """One procedural shape, deterministic in ``seed``, in the box frame.

    Returns (mesh, sdf_box, description): the marching-cubes surface of the SDF
    (longest edge ``extent``, centred), the SDF in the same frame, and what it is made of.
    """
    rng = np.random.default_rng(seed)
    for _ in range(20):
        spec = random_spec(seed, rng)
        # surface by marching cubes on the SDF over [-1, 1]^3
        field = -spec.sdf(centers(mc_resolution) * 2.0).reshape((mc_resolution,) * 3)
        if (field > 0).mean() < 0.002:
            continue
        mesh = mesh_from_field(field, 0.0, lo=-1.0, hi=1.0)
        if mesh.area > 0 and len(mesh.faces) >= 50:
            break
    center, scale = into_box(mesh, extent)

    def sdf_box(y):
        return spec.sdf(y / scale + center) * scale

    return mesh, sdf_box, spec.description
