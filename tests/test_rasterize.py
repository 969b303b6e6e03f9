import numpy as np
import pytest
import torch

from npsr.field.poisson import dpsr
from npsr.field.grid import grid_centers
from npsr.field.rasterize import rasterize, sample_grid, splat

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


def test_point_areas_match_a_slow_reference_and_follow_the_density():
    """``point_areas``: per point, the squared distance to its k-th nearest neighbour among those with
    agreeing normals (within its 2k nearest), the median for a stray (far, or off its neighbours'
    tangent planes), averaged over those neighbours, clipped about the median, mean 1. A cloud
    twice as dense on one side: its sparse side's points stand for about twice the area. Two sheets
    of a thin wall do not count each other. Outliers weigh as typical points."""
    from npsr.models.features import AREA_CLIP, AREA_OFF, AREA_STRAY, point_areas
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (400, 3))
    n = rng.standard_normal((400, 3))
    k = 8
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    ref = np.empty(len(p))
    own, nearest = [], []
    for i in range(len(p)):
        near = np.argsort(d[i], kind="stable")[: 2 * k + 1]
        ok = [j for j in near if j == i or n[j] @ n[i] > 0]
        own.append(ok[: k + 1])
        nearest.append(near[1: k + 1])
        ref[i] = d[i, ok[k]] ** 2 if len(ok) > k else d[i, near[-1]] ** 2
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    off = np.array([np.median([abs(unit[j] @ (p[i] - p[j])) for j in nearest[i]]) for i in range(len(p))])
    local = np.array([np.sqrt(np.median(ref[o])) for o in nearest])
    stray = (ref > np.median(ref) * AREA_STRAY) | (off > AREA_OFF * local)
    assert 0 < stray.sum() < len(p)  # the reference tests both kinds of point
    ref = np.where(stray, np.median(ref), ref)
    ref = np.array([ref[o].mean() for o in own])
    ref = np.maximum(ref, np.median(ref) / AREA_CLIP)
    np.testing.assert_allclose(point_areas(p, n, k).numpy(), ref / ref.mean(), rtol=1e-5)
    q = rng.uniform(-0.5, 0.5, (30000, 2))
    q = q[(q[:, 0] < 0) | (rng.random(len(q)) < 0.5)]
    up = np.tile([0.0, 0.0, 1.0], (len(q), 1))
    w = point_areas(np.c_[q, np.zeros(len(q))], up, k).numpy()
    ratio = np.median(w[q[:, 0] > 0.1]) / np.median(w[q[:, 0] < -0.1])
    assert 1.8 < ratio < 2.2 and abs(w.mean() - 1) < 1e-5
    # a wall 0.002 thick, far thinner than the spacing: each sheet's areas are those of a sheet alone
    wall = np.r_[np.c_[q, np.zeros(len(q))], np.c_[q, np.full(len(q), 0.002)]]
    both = point_areas(wall, np.r_[-up, up], k).numpy()
    np.testing.assert_allclose(both[: len(q)], w, rtol=0.02)
    # strays far off the plane (spacing about 100 times the plane's) weigh about as typical points,
    # not as the area their distance suggests, and the plane's points beside them are not inflated
    flat = np.c_[q, np.zeros(len(q))]
    far = np.c_[rng.uniform(-0.5, 0.5, (20, 2)), rng.uniform(0.3, 0.6, 20)]
    ws = point_areas(np.r_[flat, far], np.r_[up, rng.standard_normal((20, 3))], k).numpy()
    assert ws[-20:].max() < 4 * np.median(ws[:-20])
    np.testing.assert_allclose(ws[:-20] / ws[:-20].mean(), w, rtol=0.02)
    # outliers 3 spacings off the plane, near enough for their distance to look like a sparse patch,
    # are off its tangent planes: they too weigh about as typical points (over 4 times without that test)
    hover = np.c_[rng.uniform(-0.4, -0.1, (30, 2)), np.full(30, 0.02)]
    wh = point_areas(np.r_[flat, hover], np.r_[up, rng.standard_normal((30, 3))], k).numpy()
    assert wh[-30:].max() < 1.5 * np.median(wh[:-30])
    assert torch.equal(point_areas(p[:5], n[:5], k), torch.ones(5))  # too few points to judge
    # a part of a sheet 25 times sparser than the rest: over 9 times the median, its points are strays
    # and weigh as typical points; without the distance test (far 0, for scans) they weigh their area
    thin = rng.uniform(-0.5, 0.5, (40000, 2))
    thin = thin[(thin[:, 0] < 0.2) | (rng.random(len(thin)) < 1 / 25)]
    sheet, thin_up = np.c_[thin, np.zeros(len(thin))], np.tile([0.0, 0.0, 1.0], (len(thin), 1))
    sparse, dense = thin[:, 0] > 0.3, thin[:, 0] < 0.1
    ratio = lambda w: np.median(w[sparse]) / np.median(w[dense])
    assert ratio(point_areas(sheet, thin_up, k).numpy()) < 1.5
    assert 18 < ratio(point_areas(sheet, thin_up, k, far=0.0).numpy()) < 35


def test_point_areas_reuse_a_neighbour_graph():
    """Given the graph of the same points (more columns than needed, shuffled past the first),
    ``point_areas`` reads as with its own query; given the graph of the points before a small move
    along their normals (what denoising does), it reads as a query of the moved points would."""
    from npsr.models.features import area_weighted, point_areas
    from npsr.common.knn import neighbours
    rng = np.random.default_rng(1)
    u, v = rng.uniform(0, 2 * np.pi, 3000), np.arccos(rng.uniform(-1, 1, 3000))
    n = np.c_[np.sin(v) * np.cos(u), np.sin(v) * np.sin(u), np.cos(v)]
    p = 0.4 * n
    own = point_areas(p, n, 8).numpy()
    idx = neighbours(p, 20)
    idx[:, 1:] = idx[:, 1:][:, rng.permutation(19)]
    np.testing.assert_allclose(point_areas(p, n, 8, idx).numpy(), own, rtol=1e-6)
    moved = p + n * rng.normal(0, 0.001, (3000, 1))
    np.testing.assert_allclose(point_areas(moved, n, 8, idx).numpy(), point_areas(moved, n, 8).numpy(), rtol=0.02)
    with pytest.raises(ValueError, match="neighbours must be"):  # the graph is read, and checked
        point_areas(p, n, 8, idx[:, :10])
    with pytest.raises(ValueError, match="single cloud"):
        area_weighted(torch.as_tensor(p[None].repeat(2, 0)), torch.as_tensor(n[None].repeat(2, 0)), 8, idx)


def test_area_weights_level_an_unevenly_sampled_sphere():
    """A sphere sampled ten times as densely on one side: unweighted, the sparse side's divergence is
    weaker and the mesh cut at one level is off there; weighted by area it is round again."""
    import trimesh
    from npsr.evaluation.metrics import compare_meshes
    from npsr.reconstruct import DPSR
    from npsr.synthetic.sampling import uneven_keep, uniform_sample
    ball = trimesh.creation.icosphere(4, radius=0.5)
    rng = np.random.default_rng(3)
    p, n = uniform_sample(ball, 30000, rng)
    keep = uneven_keep(p, 10.0, rng)
    p, n = p[keep], n[keep]
    plain = compare_meshes(DPSR().reconstruct(p, n, 48), ball).chamfer_l1
    weighted = compare_meshes(DPSR(area_k=8).reconstruct(p, n, 48), ball).chamfer_l1
    assert weighted < 0.7 * plain, (weighted, plain)
