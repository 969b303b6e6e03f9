import numpy as np
import pytest
import torch

from npsr.models.layers import SpectralConv3d, spectral_conv_reference
from npsr.models.fno import FNO3d, FNOConfig


@pytest.mark.parametrize("shape,modes", [((2, 12, 10, 8), 3), ((1, 6, 6, 6), 3), ((1, 16, 16, 16), 8), ((1, 8, 12, 9), 4)])
def test_fast_spectral_conv_matches_reference(shape, modes):
    torch.manual_seed(0)
    layer = SpectralConv3d(4, 5, modes)
    x = torch.randn(shape[0], 4, *shape[1:])
    fast = layer(x)
    ref = spectral_conv_reference(x, layer.weight, modes)
    assert fast.shape == (shape[0], 5, *shape[1:])
    assert torch.allclose(fast, ref, atol=1e-5 * ref.abs().max().item())


def test_fast_spectral_conv_gradients_match_reference():
    torch.manual_seed(1)
    layer = SpectralConv3d(3, 3, 3).double()
    x = torch.randn(1, 3, 8, 8, 8, dtype=torch.float64, requires_grad=True)
    g1 = torch.autograd.grad(layer(x).pow(2).sum(), (x, layer.weight))
    g2 = torch.autograd.grad(spectral_conv_reference(x, layer.weight, 3).pow(2).sum(), (x, layer.weight))
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, atol=1e-10)


def test_spectral_conv_is_resolution_agnostic():
    """A band-limited input sampled at two resolutions gives the same band-limited output."""
    torch.manual_seed(2)
    layer = SpectralConv3d(1, 1, 3).double()

    def signal(n):
        c = (torch.arange(n, dtype=torch.float64) + 0.5) / n
        x, y, z = torch.meshgrid(c, c, c, indexing="ij")
        return (torch.sin(2 * torch.pi * x) * torch.cos(4 * torch.pi * y) + torch.cos(2 * torch.pi * z))[None, None]

    a, b = layer(signal(16)), layer(signal(32))
    # compare at shared physical points: voxel centres of the 16-grid are midway between 32-grid centres
    b_at = 0.5 * (b[:, :, 0::2] + b[:, :, 1::2])
    b_at = 0.5 * (b_at[:, :, :, 0::2] + b_at[:, :, :, 1::2])
    b_at = 0.5 * (b_at[..., 0::2] + b_at[..., 1::2])
    # averaging neighbours of a smooth field is close to sampling it at the midpoint
    assert (a - b_at).abs().max() < 0.05 * a.abs().max()


@pytest.mark.parametrize("n", [8, 16, 24, 40])
def test_fno_runs_at_any_resolution(n):
    cfg = FNOConfig(width=4, modes=3, proj_hidden=4)
    out = FNO3d(cfg).eval()(torch.randn(2, cfg.in_channels, n, n, n))
    assert out.shape == (2, n, n, n)
    assert torch.isfinite(out).all()


def test_channels_first_model_matches_a_channels_last_reference():
    """The pointwise layers as batched matmuls equal nn.Linear on channels-last data."""
    torch.manual_seed(3)
    cfg = FNOConfig(width=6, modes=3, proj_hidden=5, dropout=0.0)
    net = FNO3d(cfg).eval()
    x = torch.randn(2, cfg.in_channels, 10, 12, 8)
    v = net.lift(x.permute(0, 2, 3, 4, 1))
    for spec, skip in zip(net.spectral, net.skip):
        s = spec(v.permute(0, 4, 1, 2, 3)).permute(0, 2, 3, 4, 1)
        v = torch.nn.functional.gelu(s + skip(v))
    ref = net.proj2(torch.nn.functional.gelu(net.proj1(v)))[..., 0]
    assert torch.allclose(net(x), ref, atol=1e-5)


@pytest.mark.parametrize("shape,slab,local", [((2, 10, 12, 8), 96, False), ((1, 16, 16, 16), 1 << 15, False),
                                              ((1, 12, 8, 6), 1, False), ((2, 10, 12, 8), 96, True), ((1, 12, 8, 6), 1, True)])
def test_slab_inference_path_matches_the_autograd_path(shape, slab, local, monkeypatch):
    """The in-place, slab-by-slab inference pass is the same function as the plain pass."""
    import npsr.models.fno
    torch.manual_seed(4)
    cfg = FNOConfig(width=6, modes=3, proj_hidden=5, dropout=0.0, local=local)
    net = FNO3d(cfg).eval()
    x = torch.randn(shape[0], cfg.in_channels, *shape[1:])
    with torch.no_grad():
        full = net._forward_full(x)
    monkeypatch.setattr(npsr.models.fno, "SLAB_VOXELS", slab)
    with torch.inference_mode():
        fast = net(x)
    assert fast.shape == full.shape
    assert torch.allclose(fast, full, atol=1e-5 * full.abs().max().item())
    assert net(x).requires_grad  # with grad enabled, the autograd path runs


def test_inference_caches_are_safe_with_autograd_and_follow_weight_updates():
    """Matrices cached during inference_mode work later with autograd, and a changed weight
    invalidates the cached mixing blocks."""
    torch.manual_seed(5)
    layer = SpectralConv3d(3, 3, 3)
    x = torch.randn(1, 3, 10, 10, 10)
    with torch.inference_mode():
        a = layer(x)
    b = layer(x)
    b.sum().backward()  # would fail on an inference tensor saved for backward
    assert torch.allclose(a, b, atol=1e-6) and layer.weight.grad is not None
    with torch.no_grad():
        layer.weight.mul_(2)
        assert torch.allclose(layer(x), 2 * b, atol=1e-5)


def test_local_lifting_reads_each_field_channels_slope_and_curvature():
    """``local`` adds a linear map of |grad f| (central differences) and the 7-point Laplacian of
    each field channel, per voxel, a border voxel reading itself past the edge; not the coordinates."""
    torch.manual_seed(11)
    cfg = FNOConfig(width=3, modes=2, proj_hidden=3, dropout=0.0, local=True)
    net = FNO3d(cfg).double()
    x = torch.randn(1, cfg.in_channels, 5, 4, 3, dtype=torch.float64)
    got = net._local(net._padded_fields(x), torch.zeros(1, cfg.width, 5, 4, 3, dtype=torch.float64))
    f = x[0, :cfg.field_channels]
    at = lambda c, i, j, k: f[c, min(max(i, 0), 4), min(max(j, 0), 3), min(max(k, 0), 2)]
    ref = torch.zeros(1, cfg.width, 5, 4, 3, dtype=torch.float64)
    for i in range(5):
        for j in range(4):
            for k in range(3):
                feats = []
                for c in range(cfg.field_channels):
                    g = [(at(c, i + 1, j, k) - at(c, i - 1, j, k)) / 2, (at(c, i, j + 1, k) - at(c, i, j - 1, k)) / 2,
                         (at(c, i, j, k + 1) - at(c, i, j, k - 1)) / 2]
                    feats.append(torch.sqrt(sum(t * t for t in g)))
                for c in range(cfg.field_channels):
                    feats.append(at(c, i + 1, j, k) + at(c, i - 1, j, k) + at(c, i, j + 1, k) + at(c, i, j - 1, k)
                                 + at(c, i, j, k + 1) + at(c, i, j, k - 1) - 6 * at(c, i, j, k))
                ref[0, :, i, j, k] = net.local.weight @ torch.stack(feats)
    assert torch.allclose(got, ref, atol=1e-12)
    assert cfg.field_channels == cfg.in_channels - 3


def test_weights_without_local_start_a_local_model_as_the_same_function(tmp_path):
    """train.init: the new convolution starts at zero, so the grown model computes the old one's field."""
    from npsr.training.checkpoints import init_from
    from npsr.models.weights import save_model
    torch.manual_seed(12)
    plain = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0)).eval()
    save_model(plain, tmp_path / "plain.safetensors")
    grown = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True)).eval()
    init_from(grown, str(tmp_path / "plain.safetensors"))
    x = torch.randn(1, grown.cfg.in_channels, 12, 10, 8)
    with torch.inference_mode():
        assert torch.equal(grown.local.weight, torch.zeros_like(grown.local.weight))
        assert torch.allclose(grown(x), plain(x), atol=1e-6)


def test_local_blur_smooths_the_divergence_before_its_slope_and_keeps_the_dpsr_channel():
    """``local_blur``: passes of [1, 2, 1] / 4 along each axis (scipy's convolve1d, the border
    voxel read again) on the channels before the DPSR one; the slab path agrees; refused without
    ``local``."""
    from scipy.ndimage import convolve1d

    from npsr.errors import NpsrError
    torch.manual_seed(14)
    cfg = FNOConfig(width=4, modes=2, proj_hidden=4, dropout=0.0, local=True, local_blur=2)
    net = FNO3d(cfg).double().eval()
    x = torch.randn(1, cfg.in_channels, 7, 6, 5, dtype=torch.float64)
    ref = x[0, 0].numpy()
    for _ in range(2):
        for axis in range(3):
            ref = convolve1d(ref, [0.25, 0.5, 0.25], axis=axis, mode="nearest")
    got = net._padded_fields(x)[0, :, 1:-1, 1:-1, 1:-1]
    assert np.allclose(got[0].numpy(), ref, atol=1e-12)
    assert torch.equal(got[1], x[0, 1])  # the DPSR channel, after the divergence
    with torch.no_grad():
        full = net._forward_full(x)
    with torch.inference_mode():
        assert torch.allclose(net(x), full, atol=1e-9 * full.abs().max().item())
    with pytest.raises(NpsrError, match="local_blur needs local"):
        FNOConfig(local_blur=1)


def test_local_grid_reads_finer_grids_in_its_own_voxels():
    """``local_grid`` g: on an n > g grid the slope is read per n / g voxels (x n / g), the
    curvature per (n / g)² and the divergence blurred (n / g)² times as often, so that a smooth field
    reads the same at n as at g; at n <= g nothing changes. The slab path agrees; refused without local."""
    from scipy.ndimage import convolve1d

    from npsr.errors import NpsrError
    torch.manual_seed(15)
    plain = FNOConfig(width=4, modes=2, proj_hidden=4, dropout=0.0, local=True, local_blur=1)
    cfg = FNOConfig(**{**plain.to_dict(), "local_grid": 8})
    net, ref_net = FNO3d(cfg).double().eval(), FNO3d(plain).double().eval()
    ref_net.load_state_dict(net.state_dict())
    small = torch.randn(1, cfg.in_channels, 8, 8, 8, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(net._forward_full(small), ref_net._forward_full(small))  # n = g: per voxel
    x = torch.randn(1, cfg.in_channels, 16, 16, 16, dtype=torch.float64)
    blurred = x[0, 0].numpy()
    for _ in range(4):  # 1 pass x (16 / 8)²
        for axis in range(3):
            blurred = convolve1d(blurred, [0.25, 0.5, 0.25], axis=axis, mode="nearest")
    fields = net._padded_fields(x)
    assert np.allclose(fields[0, 0, 1:-1, 1:-1, 1:-1].numpy(), blurred, atol=1e-12)
    per_voxel = FNO3d._slope_and_curvature(fields)
    assert torch.allclose(FNO3d._slope_and_curvature(fields, 2.0), torch.cat([2 * per_voxel[:, :2], 4 * per_voxel[:, 2:]], 1))
    # a smooth field's slope and curvature agree across grids: sin(2 pi x) sampled at 8 and at 16 voxels
    def wave(n):
        t = (torch.arange(n, dtype=torch.float64) + 0.5) / n
        f = torch.sin(2 * np.pi * t)[:, None, None].expand(n, n, n)
        return torch.nn.functional.pad(f[None, None], (1,) * 6, mode="replicate")
    coarse = FNO3d._slope_and_curvature(wave(8))[0, :, 2, 4, 4]
    fine = FNO3d._slope_and_curvature(wave(16), net._local_unit(16))[0, :, 4:6, 8, 8].mean(dim=1)
    assert torch.allclose(coarse, fine, rtol=0.15), (coarse, fine)
    with torch.no_grad():
        full = net._forward_full(x)
        assert not torch.allclose(full, ref_net._forward_full(x))
    with torch.inference_mode():
        assert torch.allclose(net(x), full, atol=1e-9 * full.abs().max().item())
    with pytest.raises(NpsrError, match="local_grid needs local"):
        FNOConfig(local_grid=8)
