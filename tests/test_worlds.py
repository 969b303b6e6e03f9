"""Generated worlds and virtual scanners: exact ray hits against a slow marching reference."""
import pytest
import numpy as np

from npsr.synthetic.scanner import depth_camera, spin_lidar, street_path
from npsr.synthetic.worlds import city_block, room


def _march(world, origin, dirs, max_range, step=0.01):
    """Slow reference: the first sample along each ray, ``step`` metres apart, inside the world."""
    t = np.full(len(dirs), np.inf)
    for s in np.arange(step, max_range, step):
        hit = np.isinf(t) & world.inside(origin + s * dirs)
        t[hit] = s
    return t


@pytest.mark.slow
def test_cast_matches_marching():
    w = city_block(1, size=30.0)
    rng = np.random.default_rng(0)
    o = street_path(w, 3)[1]
    d = rng.normal(size=(300, 3))
    d[:, 2] = -np.abs(d[:, 2]) * 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, n = w.cast(o, d, 25.0)
    ref = _march(w, o, d, 25.0)
    both = np.isfinite(t) & np.isfinite(ref)
    assert (np.isfinite(t) == np.isfinite(ref)).mean() > 0.98  # grazing rays may differ by one step
    assert both.sum() > 200 and np.abs(t[both] - ref[both]).max() <= 0.011
    hit = np.isfinite(t)
    assert np.allclose(np.linalg.norm(n[hit], axis=1), 1.0) and ((n[hit] * d[hit]).sum(axis=1) < 0).all()


def test_scans_see_the_surface_from_outside():
    w = city_block(2, size=30.0)
    rng = np.random.default_rng(1)
    p, s = spin_lidar(w, street_path(w, 2), rng, beams=16, azimuths=360, noise=0.0, noise_share=0.0, dropout=0.0)
    assert len(p) > 5000 and p.shape == s.shape
    toward = (s - p) / np.linalg.norm(s - p, axis=1, keepdims=True)
    assert not w.inside(p + 1e-4 * toward).any() and w.inside(p - 1e-4 * toward).mean() > 0.99
    assert ((p >= w.bounds[0]) & (p <= w.bounds[1])).all()
    r = room(3)
    q, qs = depth_camera(r, np.array([0.0, 0.0, 1.4]), np.array([1.0, 0.5, 1.0]), rng)
    assert len(q) > 0.8 * 160 * 120 and (np.linalg.norm(q - qs, axis=1) < 8.0).all()


def test_surface_samples_bound_the_solids():
    w = room(0)
    p, n = w.surface(20000, np.random.default_rng(2))
    assert len(p) > 5000
    assert not w.inside(p + 1e-3 * n).any() and w.inside(p - 1e-3 * n).all()
