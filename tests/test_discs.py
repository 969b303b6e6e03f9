"""Tangent discs (npsr.field.discs): against a slow reference, their gradients, and what they do to a sparse box."""
import numpy as np
import pytest
import torch
import trimesh

from npsr.field.discs import RING, SPACING_K, disc_radius, tangent_discs
from npsr.models.features import area_weighted, splatted
from npsr.common.knn import neighbours as knn_neighbours


def _cloud(n=300, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    nrm = p / np.linalg.norm(p, axis=1, keepdims=True)
    return torch.tensor(0.3 * nrm), torch.tensor(nrm)


def test_each_disc_lies_in_its_tangent_plane_and_shares_its_value():
    p, n = _cloud()
    r = disc_radius(p, 0.5)
    v = torch.rand(len(p), 3, dtype=torch.float64)
    q, w = tangent_discs(p, v, n * 2.0, r)  # the normals' length does not matter
    assert q.shape == (len(p) * (RING + 1), 3) and w.shape == q.shape
    assert torch.equal(q[:len(p)], p)
    for j in range(1, RING + 1):
        d = q[j * len(p):(j + 1) * len(p)] - p
        assert torch.allclose((d * n).sum(1), torch.zeros(len(p), dtype=d.dtype), atol=1e-12)  # in the plane
        assert torch.allclose(d.norm(dim=1), r, rtol=1e-12)                                     # on the circle
    assert torch.allclose(w.view(RING + 1, len(p), 3).sum(0), v, rtol=1e-12)                    # the value is shared
    ring = q[len(p):].view(RING, len(p), 3) - p
    assert torch.allclose(ring.sum(0), torch.zeros_like(p), atol=1e-12)                        # centred on the point


def test_the_radius_is_the_spacing_against_a_brute_force_reference():
    p, _ = _cloud(200, seed=1)
    d = torch.cdist(p, p).sort(dim=1).values[:, SPACING_K]  # 0 is the point itself
    assert torch.allclose(disc_radius(p, 0.5), 0.5 * d, rtol=1e-9)
    idx = knn_neighbours(p.numpy(), 17)
    assert torch.allclose(disc_radius(p, 0.5, idx), 0.5 * d, rtol=1e-9)
    moved = p + 1e-4 * torch.randn(p.shape, generator=torch.Generator().manual_seed(0), dtype=p.dtype)
    ranked = torch.as_tensor(idx[:, SPACING_K], dtype=torch.int64)      # ranked before a small move
    assert torch.allclose(disc_radius(moved, 1.0, idx), (moved[ranked] - moved).norm(dim=1), rtol=1e-12)
    ref = torch.cdist(moved, moved).sort(dim=1).values[:, SPACING_K]
    assert torch.allclose(disc_radius(moved, 1.0, idx), ref, rtol=0.05)
    assert disc_radius(p[:SPACING_K], 0.5).eq(0).all()                   # too few points: no discs


def test_discs_are_differentiable_in_points_normals_and_values():
    p, n = _cloud(40)
    p, n = p.clone().requires_grad_(), n.clone().requires_grad_()
    v = torch.rand(40, 3, dtype=torch.float64, requires_grad=True)
    r = disc_radius(p, 0.5)
    torch.autograd.gradcheck(lambda a, b, c: tangent_discs(a, c, b, r), (p, n, v))


def test_splatted_without_discs_is_the_area_weighted_cloud_and_batches_match_single_clouds():
    p, n = _cloud(120)
    q, w = splatted(p, n, 8)
    assert torch.equal(q, p) and torch.equal(w, area_weighted(p, n, 8))
    p2, n2 = _cloud(120, seed=3)
    qb, wb = splatted(torch.stack([p, p2]), torch.stack([n, n2]), 8, disc=0.5)
    for i, (a, b) in enumerate(((p, n), (p2, n2))):
        qs, ws = splatted(a, b, 8, disc=0.5)
        assert torch.equal(qb[i], qs) and torch.equal(wb[i], ws)
    with pytest.raises(ValueError, match="single cloud"):
        splatted(torch.stack([p, p2]), torch.stack([n, n2]), 8, disc=0.5, neighbours=knn_neighbours(p.numpy(), 17))


def test_discs_make_a_sparse_box_flatter_and_closer():
    """A box from 400 points: DPSR on discs is nearer the truth, and its faces flatter, than on dots."""
    from npsr.evaluation.metrics import compare_meshes
    from npsr.reconstruct import DPSR
    box = trimesh.creation.box((0.8, 0.6, 0.5))
    p, face = trimesh.sample.sample_surface_even(box, 400, seed=0)
    n = box.face_normals[face]
    scores = {}
    for disc in (0.0, 0.5):
        mesh = DPSR(denoise=3, area_k=8, disc=disc).reconstruct(p, n, 64)
        s = compare_meshes(mesh, box, samples=50_000)
        scores[disc] = (s.chamfer_l1, s.normal_consistency)
    assert scores[0.5][0] < 0.9 * scores[0.0][0], scores
    assert scores[0.5][1] > scores[0.0][1], scores


def test_discs_narrower_than_the_smoothing_stay_dots():
    p, n = _cloud(300)
    r = disc_radius(p, 0.5)
    floor = float(r.median())
    rf = disc_radius(p, 0.5, floor=floor)
    dots = r < floor
    assert dots.any() and (rf[dots] == 0).all() and torch.equal(rf[~dots], r[~dots])
    v = torch.rand(len(p), 3, dtype=torch.float64)
    q, w = tangent_discs(p, v, n, rf)
    m = int((~dots).sum())
    assert q.shape == w.shape == (len(p) + RING * m, 3) and torch.equal(q[:len(p)], p)
    assert torch.equal(w[:len(p)][dots], v[dots])                                   # a dot keeps its value
    assert torch.allclose(w[:len(p)][~dots] + w[len(p):].view(RING, m, 3).sum(0), v[~dots], rtol=1e-12)
    full, _ = tangent_discs(p, v, n, r)                                             # the same discs, all of them
    assert torch.equal(q[len(p):].view(RING, m, 3), full[len(p):].view(RING, len(p), 3)[:, ~dots])
    # a batch of clouds with different numbers of discs: each padded with points of value 0
    p2, n2 = _cloud(300, seed=5)
    qb, wb = splatted(torch.stack([p, p2]), torch.stack([n, n2]), 8, disc=0.5, sigma=[floor, 0.0])
    for i, (a, b, s) in enumerate(((p, n, floor), (p2, n2, 0.0))):
        qs, ws = splatted(a, b, 8, disc=0.5, sigma=s)
        assert torch.equal(qb[i, :len(qs)], qs) and torch.equal(wb[i, :len(ws)], ws)
        assert (wb[i, len(ws):] == 0).all()


def test_the_refinement_reaches_a_vertex_over_a_disc_but_not_past_its_rim():
    """One point at the origin, normal +z, a disc 5 voxels across; vertices 4 voxels along its plane,
    0.3 voxel above it, are beyond the refinement's 3-voxel radius from the point but on its disc."""
    from npsr.meshing.refine import vertex_moves
    voxel = 1.0
    pts, nrm = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    v = np.array([[4.0, 0.0, 0.3], [0.0, 4.0, -0.3], [9.0, 0.0, 0.3]])
    vn = np.tile([0.0, 0.0, 1.0], (3, 1))
    assert np.array_equal(vertex_moves(v, vn, pts, nrm, voxel), np.zeros((3, 3)))      # a dot: out of reach
    moved = vertex_moves(v, vn, pts, nrm, voxel, radius=np.array([5.0]))
    assert moved[0, 2] < 0 < moved[1, 2] and np.allclose(moved[:2, :2], 0)              # towards the plane
    assert np.array_equal(moved[2], np.zeros(3))                                        # 4 voxels past the rim
    assert np.array_equal(vertex_moves(v, vn, pts, nrm, voxel, radius=np.zeros(1)), np.zeros((3, 3)))
