"""The grid and box convention (npsr.field.grid) and the kNN helper (npsr.common.knn), against direct formulas."""
import numpy as np
import torch

from npsr.field.grid import (UnitBox, box_to_index, cell_centres, centers, fit_bounds, grid_centers, index_to_box,
                       normalize_torch, to_unit_cube)
from npsr.common.knn import knn, nearest, neighbours, pairs_within, tree, within


def test_centres_agree_and_invert():
    n = 12
    c = centers(n).reshape(n, n, n, 3)
    assert np.allclose(c, grid_centers(n, dtype=torch.float64).numpy())
    assert np.allclose(c[3, 5, 7], [-0.5 + 3.5 / n, -0.5 + 5.5 / n, -0.5 + 7.5 / n])
    assert np.allclose(box_to_index(index_to_box(np.arange(n), n), n), np.arange(n))
    assert np.allclose(cell_centres(np.arange(n), -0.5, 1.0 / n), index_to_box(np.arange(n), n))


def test_box_fit_numpy_torch_and_unit_cube():
    p = np.random.default_rng(0).normal(size=(200, 3)) * [3.0, 1.0, 0.5] + 7.0
    box = UnitBox.fit(p, 0.8)
    q = box.forward(p)
    assert np.isclose(np.ptp(q, axis=0).max(), 0.8) and np.allclose((q.min(0) + q.max(0)) / 2, 0)
    assert np.allclose(box.inverse(q), p)
    t = torch.tensor(p, requires_grad=True)
    qt = normalize_torch(t, 0.8)
    assert np.allclose(qt.detach().numpy(), q)
    qt.sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all()
    u, centre, scale = to_unit_cube(p)
    assert np.isclose(np.ptp(u, axis=0).max(), 1.0) and np.allclose(u, (p - centre) * scale)
    assert fit_bounds(np.zeros(3), np.zeros(3), 0.8)[1] == 1.0  # a point-like box is not scaled


def test_knn_against_brute_force():
    rng = np.random.default_rng(1)
    p, q = rng.random((300, 3)), rng.random((40, 3))
    d_all = np.linalg.norm(q[:, None] - p[None], axis=-1)
    d, i = knn(p, q, k=4)
    assert np.allclose(d, np.sort(d_all, axis=1)[:, :4]) and np.array_equal(i, np.argsort(d_all, axis=1)[:, :4])
    assert np.array_equal(nearest(p, q), d_all.argmin(axis=1))
    nb = neighbours(p, 5)
    assert nb.shape == (300, 5) and np.array_equal(nb[:, 0], np.arange(300))
    assert neighbours(p[:3], 5).shape == (3, 3)
    r = 0.05
    assert np.array_equal(within(p, q, r), d_all.min(axis=1) <= r)
    t = tree(p)                                                   # a tree answers as its points do
    assert np.array_equal(within(t, q, r), within(p, q, r)) and np.array_equal(knn(t, q, k=4)[1], i)
    assert np.array_equal(knn(t)[1], knn(p)[1]) and np.array_equal(knn(p)[1], np.arange(300))
    pairs = pairs_within(p, r)
    dp = np.linalg.norm(p[:, None] - p[None], axis=-1)
    iu = np.argwhere(np.triu(dp <= r, 1))
    assert {tuple(x) for x in pairs} == {tuple(x) for x in iu}
