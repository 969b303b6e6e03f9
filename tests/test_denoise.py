"""Denoising along the normals: against a slow per-point reference, and on surfaces whose answer is known."""
import numpy as np
import pytest
import torch

from npsr.field.denoise import denoise


def _sphere(n, seed, r=0.3):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return torch.tensor(r * v), torch.tensor(v)


def _reference(p, n, k=16, sharpness=32.0):
    """One pass, point by point: brute-force neighbours and an explicit weighted median."""
    p, n = p.numpy(), n.numpy()
    out = p.copy()
    for i in range(len(p)):
        d = np.linalg.norm(p - p[i], axis=1)
        nb = np.argsort(d)[:k]
        h = d[nb[1:]].mean()
        o = [(p[j] - p[i]) @ (n[i] + n[j]) / 2 for j in nb]
        w = [np.exp(-0.5 * (d[j] / h) ** 2) * max(0.0, n[i] @ n[j]) ** sharpness for j in nb]
        order = np.argsort(o)
        cw = np.cumsum(np.array(w)[order])
        out[i] = p[i] + n[i] * np.array(o)[order][np.searchsorted(cw, 0.5 * cw[-1])]
    return out


def test_one_pass_matches_the_slow_reference():
    p, n = _sphere(300, 0)
    p = p + 0.01 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1), dtype=p.dtype)
    np.testing.assert_allclose(denoise(p, n, 1).numpy(), _reference(p, n), atol=1e-12)


def test_noise_free_sphere_does_not_move():
    # the offset averages both normals: zero on a sphere, where p_j - p_i is orthogonal to n_i + n_j
    p, n = _sphere(2000, 2)
    assert float((denoise(p, n, 2) - p).norm(dim=1).max()) < 1e-12


def test_noisy_plane_gets_flatter():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.4, 0.4, size=(3000, 2))
    z = 0.01 * rng.normal(size=3000)
    p = torch.tensor(np.column_stack([xy, z]))
    n = torch.tensor([[0.0, 0.0, 1.0]]).double().expand(3000, 3).contiguous()
    q = denoise(p, n, 2)
    assert float(q[:, 2].std()) < 0.4 * float(p[:, 2].std())
    assert torch.equal(q[:, :2], p[:, :2])  # points move along their normals only


def test_a_step_between_parallel_faces_stays_sharp():
    # two terraces 0.05 apart with the same normal: a weighted mean pulls the points near the
    # riser up to 0.014 towards the other terrace; the median keeps every point on its own
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.4, 0.4, size=(2000, 2))
    z = np.where(xy[:, 0] > 0, 0.05, 0.0)
    p = torch.tensor(np.column_stack([xy, z]))
    n = torch.tensor([[0.0, 0.0, 1.0]]).double().expand(2000, 3).contiguous()
    moved = (denoise(p, n, 2) - p).norm(dim=1)
    assert float(moved.max()) < 1e-9


def test_gradients_reach_points_and_normals():
    p, n = _sphere(200, 5)
    p = (p + 0.01 * torch.randn(p.shape, generator=torch.Generator().manual_seed(6), dtype=p.dtype)).requires_grad_()
    n = n.clone().requires_grad_()
    denoise(p, n, 2).pow(2).sum().backward()
    assert torch.isfinite(p.grad).all() and torch.isfinite(n.grad).all()
    assert float(n.grad.abs().sum()) > 0


def test_zero_passes_and_bad_shapes():
    p, n = _sphere(50, 7)
    assert denoise(p, n, 0) is p
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        denoise(p[:, :2], n[:, :2], 1)
