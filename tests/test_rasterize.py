import numpy as np
import torch

from npsr.poisson import dpsr
from npsr.grid import grid_centers
from npsr.rasterize import rasterize, sample_grid, splat

from conftest import sphere_cloud


def slow_splat(points, values, n):
    """Reference: loop over points and the 8 corners."""
    out = np.zeros((values.shape[1], n, n, n))
    for p, v in zip(points, values):
        u = (p + 0.5) * n - 0.5
        i0 = np.floor(u).astype(int)
        f = u - i0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    w = (f[0] if dx else 1 - f[0]) * (f[1] if dy else 1 - f[1]) * (f[2] if dz else 1 - f[2])
                    out[:, (i0[0] + dx) % n, (i0[1] + dy) % n, (i0[2] + dz) % n] += w * v
    return out * n ** 3


def test_splat_matches_slow_reference_and_conserves_mass():
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (50, 3))
    v = rng.standard_normal((50, 3))
    fast = splat(torch.tensor(p)[None], torch.tensor(v)[None], 8)[0].numpy()
    assert np.allclose(fast, slow_splat(p, v, 8))
    assert np.allclose(fast.sum(axis=(1, 2, 3)) / 8 ** 3, v.sum(axis=0))


def test_batched_rasterize_equals_one_by_one():
    p1, n1 = sphere_cloud(500, seed=1)
    p2, n2 = sphere_cloud(500, r=0.2, seed=2)
    P = torch.tensor(np.stack([p1, p2]), dtype=torch.float32)
    N = torch.tensor(np.stack([n1, n2]), dtype=torch.float32)
    both = rasterize(P, N, 16)
    assert torch.allclose(both[1], rasterize(P[1], N[1], 16)[0], atol=1e-5)


def test_field_is_the_same_continuous_field_at_every_resolution():
    p, n = sphere_cloud(4000)
    p, n = torch.tensor(p, dtype=torch.float32), torch.tensor(n, dtype=torch.float32)
    q = torch.rand(1, 2000, 3) * 0.8 - 0.4
    ref = sample_grid(rasterize(p, n, 128), q)
    for res in (32, 64):
        got = sample_grid(rasterize(p, n, res), q)
        corr = torch.corrcoef(torch.stack([got[0], ref[0]]))[0, 1]
        assert corr > 0.97, (res, corr)
        assert abs(got.std() / ref.std() - 1) < 0.15


def test_dpsr_indicator_is_positive_inside():
    p, n = sphere_cloud(3000, r=0.3)
    chi = dpsr(torch.tensor(p, dtype=torch.float32), torch.tensor(n, dtype=torch.float32), 32)[0]
    c = grid_centers(32)
    r = c.norm(dim=-1)
    assert (chi[r < 0.2] > 0).all()
    assert (chi[r > 0.4] < 0).all()
