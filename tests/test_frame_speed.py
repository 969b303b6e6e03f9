"""What makes a frame faster and must not change it: blocks in air are not blended, the closed-object
test answers a repeat without a solve, weights load without a random model first, and the denoising
by component planes gives the bits of the row-wise formula."""
import numpy as np
import pytest
import torch

import npsr.meshing.closed as closed
import npsr.scenes.sliding as sliding
from npsr.field.denoise import denoise
from npsr.methods import make_method


def _street(count=6000, seed=0):
    """Ground 4 x 4 with a pole 3 high at its middle and a wall along one edge: oriented points."""
    rng = np.random.default_rng(seed)
    g = np.c_[rng.random((count, 2)) * 4, np.zeros(count)]
    t = rng.random(count // 4) * 2 * np.pi
    pole = np.c_[2 + 0.15 * np.cos(t), 2 + 0.15 * np.sin(t), rng.random(count // 4) * 3]
    wall = np.c_[rng.random(count // 4) * 4, np.full(count // 4, 3.8), rng.random(count // 4) * 2]
    n = np.r_[np.tile([0, 0, 1.0], (count, 1)), np.c_[np.cos(t), np.sin(t), np.zeros(len(t))],
              np.tile([0, -1.0, 0], (count // 4, 1))]
    return np.r_[g, pole, wall], n


def test_blocks_in_air_are_skipped_and_the_mesh_is_the_same(monkeypatch):
    p, n = _street()
    dpsr = make_method("dpsr")
    calls = []
    blend = sliding._blend
    monkeypatch.setattr(sliding, "_blend", lambda *a: calls.append(1) or blend(*a))
    fast = sliding.reconstruct_scene(dpsr, p, n, 0.05, window=32, overlap=8, progress=False)
    skipped = len(calls)
    calls.clear()
    monkeypatch.setattr(sliding, "SKIP_MARGIN", np.inf)           # every block blended, as before the skip
    every = sliding.reconstruct_scene(dpsr, p, n, 0.05, window=32, overlap=8, progress=False)
    assert 0 < skipped < len(calls), (skipped, len(calls))
    assert np.array_equal(fast.vertices, every.vertices) and np.array_equal(fast.faces, every.faces)
    assert fast.is_watertight


def test_a_blend_of_fields_under_the_level_stays_under_it():
    rng = np.random.default_rng(3)
    level = 0.5
    below = level - sliding.SKIP_MARGIN * max(1.0, abs(level))
    for _ in range(20):
        parts = []
        for _ in range(rng.integers(1, 9)):
            lo = rng.integers(0, 5, 3)
            hi = lo + rng.integers(1, 9 - lo)
            dst = tuple(slice(a, b) for a, b in zip(lo, hi))
            part = np.nextafter(np.float32(below), np.float32(-1)) - rng.random(hi - lo).astype(np.float32) * rng.choice([0, 1e-3])
            parts.append((part.astype(np.float32), dst, [rng.random(b - a) + 1e-3 for a, b in zip(lo, hi)]))
        field = sliding._blend(parts, 9, level - 1.0).astype(np.float32)
        assert field.max() < level


def _sphere(count=3000, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(count, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v, v.copy()


def test_the_closed_object_test_answers_a_repeat_without_a_solve(monkeypatch):
    solves = []
    solve = closed.dpsr
    monkeypatch.setattr(closed, "dpsr", lambda *a, **k: solves.append(1) or solve(*a, **k))
    p, n = _sphere()
    why = closed.closed_object(p, n)
    assert why is not None and closed.closed_object(p.copy(), n.copy()) == why and len(solves) == 1
    assert closed.closed_object(p, -n) is None and len(solves) == 2        # another cloud: solved
    n2 = n.copy()
    n2[0, 0] = np.nextafter(n2[0, 0], 2.0)                                  # one bit of one normal: another cloud
    assert closed.closed_object(p, n2) is not None and len(solves) == 3


def test_loaded_weights_are_real_trainable_parameters(tmp_path):
    from npsr.models.fno import FNO3d, FNOConfig
    from npsr.models.weights import load_model, save_model
    torch.manual_seed(0)
    model = FNO3d(FNOConfig(width=4, modes=2, proj_hidden=4))
    save_model(model, tmp_path / "m.safetensors", half=True)
    back = load_model(tmp_path / "m.safetensors")
    assert all(q.device.type == "cpu" and q.dtype == torch.float32 and q.requires_grad for q in back.parameters())
    x = torch.randn(1, model.cfg.in_channels, 8, 8, 8)
    back.train()
    back(x).sum().backward()
    assert all(q.grad is not None and torch.isfinite(q.grad).all() for q in back.parameters())
    with torch.no_grad():
        back.eval()
        assert torch.allclose(back(x), model.eval()(x), atol=1e-2)


def _rowwise(p, n, k=16, sharpness=32.0, passes=2):
    """The denoising in its (M, k, 3) row-wise form, with its neighbours found the same way."""
    from npsr.common.knn import neighbours
    idx = torch.as_tensor(neighbours(p.numpy(), k)).long()
    nj, ni = n[idx], n[:, None]
    nsum, wn = ni + nj, (ni * nj).sum(-1).clamp_min(0) ** sharpness
    for _ in range(passes):
        diff = p[idx] - p[:, None]
        d2 = (diff * diff).sum(-1)
        h = d2[:, 1:].sqrt().mean(1, keepdim=True).clamp_min(1e-12)
        x, w = (diff * nsum).sum(-1) / 2, torch.exp(-0.5 * d2 / h ** 2) * wn
        xs, order = x.sort(dim=1)
        cw = w.gather(1, order).cumsum(1)
        first = (cw >= 0.5 * cw[:, -1:]).float().argmax(dim=1, keepdim=True)
        p = p + n * xs.gather(1, first)
    return p


@pytest.mark.parametrize("seed", [0, 1])
def test_denoising_by_component_planes_gives_the_row_wise_bits(seed):
    rng = np.random.default_rng(seed)
    p, n = _sphere(4000, seed)
    p = torch.as_tensor(p + 0.01 * rng.normal(size=p.shape))
    n = torch.as_tensor(n)
    assert torch.equal(denoise(p, n, 2), _rowwise(p, n))


def test_a_scene_file_pays_one_closed_object_solve(tmp_path, monkeypatch):
    """The pipeline's routing and the scene model's refusal ask the same question of the same cloud."""
    from npsr.pipeline import reconstruct_file
    p, _ = _street(3000)
    np.c_[p, np.zeros(len(p))].astype("<f4").tofile(tmp_path / "frame.bin")
    solves = []
    solve = closed.dpsr
    monkeypatch.setattr(closed, "dpsr", lambda *a, **k: solves.append(1) or solve(*a, **k))
    mesh = reconstruct_file(tmp_path / "frame.bin", tmp_path / "mesh.ply", voxel_size=0.1, estimate_normals=True,
                            viewpoint="2,2,1.5", trim=3)
    assert len(mesh.faces) > 100 and (tmp_path / "mesh.ply").is_file()
    assert len(solves) == 1


@pytest.mark.parametrize("shape,modes", [((2, 4, 16, 12, 10), 3), ((1, 5, 8, 8, 8), 4)])
def test_mixing_with_y_last_gives_the_bits_of_mix(shape, modes):
    from npsr.models.layers import SpectralConv3d
    torch.manual_seed(0)
    conv = SpectralConv3d(shape[1], shape[1], modes)
    x = torch.randn(shape)
    with torch.no_grad():
        fwd, _ = conv.z_matrices(shape[-1], x.dtype, x.device)
        fz = x @ fwd                                                       # (B, C, X, Y, 2mz)
        plain = conv.mix(fz, shape[-1])
        mz = fz.shape[-1] // 2
        ylast = torch.view_as_complex(fz.unflatten(-1, (mz, 2)).transpose(3, 4).contiguous())   # (B, C, X, mz, Y)
        out = torch.view_as_real(conv.mix_y_last(ylast)).transpose(3, 4).flatten(-2)
    assert torch.equal(out, plain)


def test_the_scene_model_gives_the_same_bits_in_slabs_of_any_size(monkeypatch):
    """The fused slab loop (the next block's z transform taken slab by slab) does not depend on the slabs."""
    import npsr.models.fno as fno
    net = make_method("npsr", None, model="scene").model
    x = torch.randn(1, net.cfg.in_channels, 24, 16, 20, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        whole = net(x)
        monkeypatch.setattr(fno, "SLAB_VOXELS", 16 * 20 * 2)
        slabs = net(x)
        full = net._forward_full(x)
    assert torch.equal(whole, slabs) and torch.allclose(whole, full, atol=1e-5)
