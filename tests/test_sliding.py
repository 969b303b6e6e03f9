"""The windows' mesh (npsr.scenes.sliding): closed pieces that too few points support are dropped, and a
scene left with none is one NpsrError."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from npsr import DPSR, NpsrError
from npsr.scenes import sliding


def _two_spheres(far_points: int):
    """Two spheres of radius 4 voxels, 20 voxels apart: 400 points on the first one's surface and
    ``far_points`` on the second's (voxel units), with the vertices and faces of both."""
    a = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    b = a.copy()
    b.apply_translation([20.0, 0.0, 0.0])
    both = trimesh.util.concatenate([a, b])
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400 + far_points, 3))
    d = 4.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    d[400:] += [20.0, 0.0, 0.0]
    return np.asarray(both.vertices), np.asarray(both.faces), d, len(a.faces)


def test_a_piece_that_fewer_than_piece_points_support_is_dropped():
    """A blob round a few stray points goes; the piece the other points support stays whole."""
    v, f, pts, first = _two_spheres(sliding.PIECE_POINTS - 1)
    kept_v, kept_f = sliding._drop_unsupported(v, f, pts)
    assert len(kept_f) == first and np.abs(kept_v).max() <= 4.0 + 1e-9


def test_a_piece_that_piece_points_support_stays():
    v, f, pts, _ = _two_spheres(sliding.PIECE_POINTS)
    kept_v, kept_f = sliding._drop_unsupported(v, f, pts)
    assert len(kept_f) == len(f)


def test_a_point_supports_only_the_piece_nearest_it():
    """An inner shell 2 voxels inside a sampled sphere lies within reach of its points, but each of
    them is nearer the outer shell: the inner one goes (a blob's inner body), the outer one stays."""
    outer = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    inner = trimesh.creation.icosphere(subdivisions=1, radius=2.0)
    both = trimesh.util.concatenate([outer, inner])
    d = np.random.default_rng(1).normal(size=(400, 3))
    pts = 4.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    assert (np.linalg.norm(pts, axis=1) - 2.0 <= sliding.REACH + 1.0).all()   # the inner shell is within reach
    kept_v, kept_f = sliding._drop_unsupported(np.asarray(both.vertices), np.asarray(both.faces), pts)
    assert len(kept_f) == len(outer.faces) and np.linalg.norm(kept_v, axis=1).min() > 3.9


def test_a_scene_whose_every_piece_goes_is_one_line(monkeypatch):
    """Where no piece keeps enough points the run ends in one NpsrError, not a failure in a later stage."""
    rng = np.random.default_rng(2)
    p = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)]
    n = np.tile([0.0, 0.0, 1.0], (500, 1))
    assert len(sliding.reconstruct_scene(DPSR(), p, n, 0.1, 32, 8, trim=3.0, progress=False).faces)
    monkeypatch.setattr(sliding, "PIECE_POINTS", 501)
    for kw in (dict(trim=3.0), dict(sensors=np.array([0.0, 0.0, 2.0]))):
        with pytest.raises(NpsrError, match="no surface found near the points"):
            sliding.reconstruct_scene(DPSR(), p, n, 0.1, 32, 8, progress=False, **kw)
