"""The per-cloud smoothing rule: noise estimate, max of the three terms, batches, the DPSR baseline."""

import numpy as np
from scipy.spatial import cKDTree
import pytest
import torch

from npsr.models.features import cloud_sigma, make_inputs, smoothing
from npsr.models.fno import FNOConfig
from npsr.normals.estimate import estimate_noise
from npsr.reconstruct import DPSR

from conftest import sphere_cloud


def _plane(count, noise, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-0.4, 0.4, (count, 2)), noise * rng.standard_normal(count)]
    return p


def test_noise_estimate_grows_with_the_noise_and_not_with_the_density():
    levels = [0.002, 0.005, 0.01, 0.02]
    for count in (3000, 30000):
        est = [estimate_noise(_plane(count, s)) for s in levels]
        assert all(a < b for a, b in zip(est, est[1:]))
        # a little under the true std: the fitted planes follow their noisy neighbours
        assert all(0.5 * s < e < s for s, e in zip(levels, est))
    assert estimate_noise(_plane(3000, 0.01, seed=1)) == pytest.approx(estimate_noise(_plane(30000, 0.01, seed=2)), rel=0.05)


def test_noise_estimate_of_clean_surfaces_is_small_and_deterministic():
    assert estimate_noise(_plane(5000, 0.0)) < 1e-9
    p, _ = sphere_cloud(20000, r=0.3)
    a = estimate_noise(p)
    assert a < 0.001  # curvature only: far below any noise level of the benchmark
    assert a == estimate_noise(p)


def test_noise_estimate_of_sparse_clean_curved_or_edged_surfaces_is_small():
    import trimesh
    # 1 000 points: 16-neighbour patches are wide, so a plane fit would see curvature and edges
    p, _ = sphere_cloud(1000, r=0.3)
    cube, _ = trimesh.sample.sample_surface_even(trimesh.creation.box((0.8, 0.8, 0.8)), 1000, seed=0)
    torus, _ = trimesh.sample.sample_surface_even(trimesh.creation.torus(0.3, 0.08), 1000, seed=0)
    for clean in (p, cube, torus):
        assert estimate_noise(clean) < 0.001
    noisy = cube + 0.005 * np.random.default_rng(1).standard_normal(cube.shape)
    assert 0.0025 < estimate_noise(noisy) < 0.005


def test_rule_is_the_largest_of_its_three_terms():
    p = torch.as_tensor(_plane(4000, 0.01))
    assert smoothing(p, 64, 0.01) == 0.01
    assert smoothing(p, 64, 0.0, sigma_voxels=1.0) == pytest.approx(1 / 64)
    assert smoothing(p, 128, 0.0, sigma_voxels=1.0) == pytest.approx(1 / 128)
    s = smoothing(p, 128, 0.0, sigma_voxels=1.0, sigma_noise=2.0)
    assert s == pytest.approx(2 * estimate_noise(p.numpy()))
    assert s > 1 / 128
    with pytest.raises(ValueError):
        smoothing(p, 64, 0.0)


def test_a_batch_with_different_smoothings_equals_its_items_one_by_one():
    cfg = FNOConfig(sigma=0.0, sigma_voxels=0.5, sigma_noise=1.0)
    clean, nc = sphere_cloud(3000, r=0.3)
    rng = np.random.default_rng(1)
    noisy = clean + 0.02 * rng.standard_normal(clean.shape)
    p = torch.as_tensor(np.stack([clean, noisy]), dtype=torch.float32)
    n = torch.as_tensor(np.stack([nc, nc]), dtype=torch.float32)
    s0, s1 = cloud_sigma(p[0], 32, cfg), cloud_sigma(p[1], 32, cfg)
    assert s0 == pytest.approx(0.5 / 32) and s1 > 0.015
    both = make_inputs(p, n, 32, cfg)
    for i in range(2):
        assert torch.allclose(both[i], make_inputs(p[i], n[i], 32, cfg)[0], atol=1e-5)
    assert not torch.allclose(both[0, 0], make_inputs(p[1], n[0], 32, cfg)[0, 0])


def test_dpsr_baseline_reads_the_models_field():
    cfg = FNOConfig(sigma=0.0, sigma_voxels=1.0, sigma_noise=1.5)
    d = DPSR.like(cfg)
    p, n = sphere_cloud(2000, r=0.3)
    pt, nt = torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(n, dtype=torch.float32)
    from npsr.field.poisson import dpsr
    assert torch.allclose(d.field(pt, nt, 32), dpsr(pt, nt, 32, cloud_sigma(pt, 32, cfg)))


def test_points_threshold_puts_the_surface_through_the_points_and_ignores_outliers():
    from npsr.meshing.extract import extract_mesh, threshold
    from npsr.field.grid import grid_centers
    g = grid_centers(48).numpy()
    occ = np.clip(0.5 + (0.3 - np.linalg.norm(g, axis=-1)) / 0.1, 0, 1).astype(np.float32)  # 0.5 at r = 0.3
    on, _ = sphere_cloud(2000, r=0.32)                      # the points say r = 0.32: occ 0.3 there
    rng = np.random.default_rng(0)
    far = rng.uniform(0.4, 0.5, (2000, 3)) * rng.choice([-1, 1], (2000, 3))  # outliers in the empty corners
    assert threshold(occ, "points", on) == pytest.approx(0.3, abs=0.01)
    assert threshold(occ, "points", np.r_[on, far]) == pytest.approx(0.3, abs=0.01)
    r = np.linalg.norm(extract_mesh(occ, method="points", points=on).vertices, axis=1)
    assert abs(r.mean() - 0.32) < 0.003
    assert abs(np.linalg.norm(extract_mesh(occ, method="otsu").vertices, axis=1).mean() - 0.3) < 0.01
    with pytest.raises(ValueError):
        threshold(occ, "points")


def test_points_threshold_is_not_pulled_by_noise_where_the_field_saturates_on_one_side():
    from npsr.meshing.extract import extract_mesh
    from npsr.field.grid import grid_centers
    g = grid_centers(64).numpy()
    d = 0.3 - np.linalg.norm(g, axis=-1)                    # > 0 inside the sphere r = 0.3
    occ = np.where(d > 0, np.clip(0.5 + d / 0.01, 0, 1), np.clip(0.5 + d / 0.08, 0, 1)).astype(np.float32)
    on, _ = sphere_cloud(4000, r=0.3)
    rng = np.random.default_rng(1)  # not the sphere's seed 0: its draws would be the directions
    noisy = on + 0.02 * rng.standard_normal(on.shape)       # symmetric about the surface
    r = np.linalg.norm(extract_mesh(occ, method="points", points=noisy).vertices, axis=1)
    assert abs(r.mean() - 0.3) < 0.002  # the old in-band median gave 0.3056


def test_points_threshold_is_not_set_by_the_fields_response_at_each_point():
    """Sparse points on a fine grid: the field dips at each point's own splat (as the network's
    does at 1 000 points and 128^3) and is 0.5 between them; the level must follow the surface."""
    from npsr.meshing.extract import extract_mesh, threshold
    from npsr.field.grid import grid_centers
    n = 96
    g = grid_centers(n).numpy()
    on, _ = sphere_cloud(600, r=0.3)                         # about 7 voxels apart
    occ = np.clip(0.5 + (0.3 - np.linalg.norm(g, axis=-1)) / 0.05, 0, 1)
    d2, _ = cKDTree(on).query(g.reshape(-1, 3))
    occ = (occ - 0.2 * np.exp(-0.5 * (d2.reshape(occ.shape) * n / 0.7) ** 2)).astype(np.float32)  # dips of 0.2, 0.7 voxel wide
    assert threshold(occ, "points", on) == pytest.approx(0.5, abs=0.02)  # the points themselves read about 0.3
    r = np.linalg.norm(extract_mesh(occ, method="points", points=on).vertices, axis=1)
    assert abs(np.median(r) - 0.3) < 0.002


def test_points_threshold_with_normals_corrects_the_sagitta_of_sparse_points_on_a_curved_surface():
    """Midpoints of chords lie inside a sphere; the Hermite midpoints (with the normals) lie on it."""
    from npsr.meshing.extract import extract_mesh
    from npsr.field.grid import grid_centers
    g = grid_centers(64).numpy()
    occ = np.clip(0.5 + (0.3 - np.linalg.norm(g, axis=-1)) / 0.05, 0, 1).astype(np.float32)
    on, nrm = sphere_cloud(300, r=0.3)                        # about 0.06 apart: a sagitta of about 0.002
    plain = np.median(np.linalg.norm(extract_mesh(occ, method="points", points=on).vertices, axis=1))
    hermite = np.median(np.linalg.norm(extract_mesh(occ, method="points", points=on, normals=nrm).vertices, axis=1))
    assert 0.3 - plain > 0.0015
    assert abs(hermite - 0.3) < 0.0005
