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


def test_residual_model_adds_the_classical_channel_to_its_correction():
    """With ``residual`` the output is 0.5 + a * (DPSR channel) + the plain network's output."""
    torch.manual_seed(6)
    cfg = FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, residual=True)
    net = FNO3d(cfg).eval()
    plain = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0)).eval()
    plain.load_state_dict({k: v for k, v in net.state_dict().items() if k != "res_scale"})
    x = torch.randn(1, cfg.in_channels, 8, 8, 8)
    assert cfg.dpsr_index == 1  # divergence, DPSR, then three coordinates
    with torch.no_grad():
        net.res_scale.fill_(0.7)
        assert torch.allclose(net._forward_full(x), plain._forward_full(x) + 0.5 + 0.7 * x[:, 1], atol=1e-6)
    with pytest.raises(ValueError, match="DPSR channel"):
        FNO3d(FNOConfig(dpsr_channel=False, residual=True))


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


@pytest.mark.parametrize("shape,slab,residual,local", [((2, 10, 12, 8), 96, False, False),
                                                       ((1, 16, 16, 16), 1 << 15, False, False),
                                                       ((1, 12, 8, 6), 1, False, False), ((2, 10, 12, 8), 96, True, False),
                                                       ((2, 10, 12, 8), 96, False, True), ((1, 12, 8, 6), 1, False, True)])
def test_slab_inference_path_matches_the_autograd_path(shape, slab, residual, local, monkeypatch):
    """The in-place, slab-by-slab inference pass is the same function as the plain pass."""
    import npsr.models.fno
    torch.manual_seed(4)
    cfg = FNOConfig(width=6, modes=3, proj_hidden=5, dropout=0.0, residual=residual, local=local)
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


def _high_layer(seed: int) -> SpectralConv3d:
    torch.manual_seed(seed)
    layer = SpectralConv3d(4, 5, 3, high_modes=5, rank=6).double()
    with torch.no_grad():
        layer.factor_out.normal_()  # nonzero, so that the low-rank term is exercised
    return layer


@pytest.mark.parametrize("shape", [(2, 12, 10, 8), (1, 16, 16, 16), (1, 8, 12, 9), (1, 6, 6, 6)])
def test_high_modes_match_the_reference_on_the_whole_weight(shape):
    """Full m box plus a low-rank M box: the fast path equals the plain spectral product of the
    summed weight, built here by a loop over the rank."""
    layer = _high_layer(7)
    x = torch.randn(shape[0], 4, *shape[1:], dtype=torch.float64)
    a, b, fx, fy, fz = (torch.view_as_complex(p) for p in (layer.factor_in, layer.factor_out, layer.factor_x,
                                                             layer.factor_y, layer.factor_z))
    low = sum(torch.einsum("i,o,x,y,z->ioxyz", a[:, r], b[:, r], fx[:, r], fy[:, r], fz[:, r]) for r in range(6))
    full = torch.zeros_like(low)
    w = torch.view_as_complex(layer.weight)
    for xs, wx in ((slice(0, 3), slice(0, 3)), (slice(7, 10), slice(3, 6))):
        for ys, wy in ((slice(0, 3), slice(0, 3)), (slice(7, 10), slice(3, 6))):
            full[:, :, xs, ys, :3] = w[:, :, wx, wy]
    assert torch.allclose(layer.complex_weight(), full + low, atol=1e-12)
    ref = spectral_conv_reference(x, full + low, 5)
    assert torch.allclose(layer(x), ref, atol=1e-9 * ref.abs().max().item())


def test_high_modes_gradients_match_the_reference():
    layer = _high_layer(8)
    x = torch.randn(1, 4, 12, 12, 12, dtype=torch.float64, requires_grad=True)
    params = (x, layer.weight, layer.factor_in, layer.factor_z)
    g1 = torch.autograd.grad(layer(x).pow(2).sum(), params)
    g2 = torch.autograd.grad(spectral_conv_reference(x, layer.complex_weight(), 5).pow(2).sum(), params)
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, atol=1e-8 * b.abs().max().item())


def test_a_new_high_mode_layer_starts_as_the_layer_without():
    torch.manual_seed(9)
    plain, high = SpectralConv3d(3, 3, 3), SpectralConv3d(3, 3, 3, high_modes=6, rank=4)
    high.weight.data.copy_(plain.weight.data)
    x = torch.randn(1, 3, 16, 16, 16)
    assert torch.allclose(plain(x), high(x), atol=1e-6)
    with pytest.raises(ValueError, match="high_modes"):
        SpectralConv3d(3, 3, 3, high_modes=3, rank=4)


def test_high_mode_model_slab_path_and_init_from_plain_weights(tmp_path):
    """The inference path equals the autograd path with high modes, and plain weights start a
    high-mode model that computes the same function (train.init)."""
    from npsr.training.train import _init_from
    from npsr.models.weights import save_model
    torch.manual_seed(10)
    plain = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0)).eval()
    save_model(plain, tmp_path / "plain.safetensors")
    cfg = FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, high_modes=5, rank=3)
    high = FNO3d(cfg).eval()
    _init_from(high, str(tmp_path / "plain.safetensors"))
    x = torch.randn(1, cfg.in_channels, 12, 10, 8)
    with torch.no_grad():
        assert torch.allclose(high._forward_full(x), plain._forward_full(x), atol=1e-5)
        for spec in high.spectral:
            spec.factor_out.normal_()
        full = high._forward_full(x)
    with torch.inference_mode():
        assert torch.allclose(high(x), full, atol=1e-5 * full.abs().max().item())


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
    from npsr.training.train import _init_from
    from npsr.models.weights import save_model
    torch.manual_seed(12)
    plain = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0)).eval()
    save_model(plain, tmp_path / "plain.safetensors")
    grown = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True)).eval()
    _init_from(grown, str(tmp_path / "plain.safetensors"))
    x = torch.randn(1, grown.cfg.in_channels, 12, 10, 8)
    with torch.inference_mode():
        assert torch.equal(grown.local.weight, torch.zeros_like(grown.local.weight))
        assert torch.allclose(grown(x), plain(x), atol=1e-6)


def test_local_dpsr_reads_the_dpsr_channel_alone():
    """``local_dpsr``: the slope and curvature of the DPSR channel only; the slab path agrees, and
    the option is refused without ``local``."""
    from npsr.errors import NpsrError
    torch.manual_seed(13)
    cfg = FNOConfig(width=4, modes=2, proj_hidden=4, dropout=0.0, local=True, local_dpsr=True)
    net = FNO3d(cfg).eval()
    assert net.local.weight.shape == (4, 2)
    x = torch.randn(1, cfg.in_channels, 10, 8, 6)
    y = x.clone()
    y[:, 0] += torch.randn(10, 8, 6)                     # the divergence channel: not read by local
    with torch.no_grad():
        base = net._local(net._padded_fields(x), torch.zeros(1, 4, 10, 8, 6))
        assert torch.equal(base, net._local(net._padded_fields(y), torch.zeros(1, 4, 10, 8, 6)))
        full = net._forward_full(x)
    with torch.inference_mode():
        assert torch.allclose(net(x), full, atol=1e-5 * full.abs().max().item())
    with pytest.raises(NpsrError, match="local_dpsr"):
        FNOConfig(local_dpsr=True)


def test_local_blur_smooths_the_divergence_before_its_slope_and_keeps_the_dpsr_channel():
    """``local_blur``: passes of [1, 2, 1] / 4 along each axis (scipy's convolve1d, the border
    voxel read again) on the channels before the DPSR one; the slab path agrees; refused without
    a channel to blur."""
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
    assert torch.equal(got[1], x[0, cfg.dpsr_index])
    with torch.no_grad():
        full = net._forward_full(x)
    with torch.inference_mode():
        assert torch.allclose(net(x), full, atol=1e-9 * full.abs().max().item())
    for bad in ({"local_blur": 1}, {"local": True, "local_dpsr": True, "local_blur": 1},
                {"local": True, "input_kind": "indicator", "local_blur": 1}):
        with pytest.raises(NpsrError, match="local_blur"):
            FNOConfig(**bad)


def test_weights_without_cloud_channels_start_a_cloud_model_as_the_same_function(tmp_path):
    """train.init: the lifting's columns of the two cloud channels start at zero, so the grown model
    computes the old one's field whatever those channels hold; the field channels stay where they were."""
    from npsr.training.train import _init_from
    from npsr.models.weights import save_model
    torch.manual_seed(14)
    plain = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True)).eval()
    save_model(plain, tmp_path / "plain.safetensors")
    cfg = FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True, cloud=True)
    assert (cfg.in_channels, cfg.field_channels, cfg.dpsr_index) == (plain.cfg.in_channels + 2, 2, 1)
    grown = FNO3d(cfg).eval()
    _init_from(grown, str(tmp_path / "plain.safetensors"))
    x = torch.randn(1, plain.cfg.in_channels, 12, 10, 8)
    stats = torch.tensor([0.7, -1.5])[None, :, None, None, None].expand(1, 2, 12, 10, 8)
    with torch.inference_mode():
        assert torch.equal(grown.lift.weight[:, -2:], torch.zeros(4, 2))
        assert torch.allclose(grown(torch.cat([x, stats], dim=1)), plain(x), atol=1e-6)


def test_cloud_gate_scales_the_local_layer_per_cloud_and_the_slab_path_agrees(tmp_path):
    """``cloud_gate``: the local layer's output channels are scaled by 1 + GATE_GAIN x a linear map of
    each cloud's two constant channels; it starts at zero (the grown model is the old function), and
    the inference path equals the autograd path with a gate that differs between two clouds."""
    from npsr.errors import NpsrError
    from npsr.models.fno import GATE_GAIN
    from npsr.training.train import _init_from
    from npsr.models.weights import save_model
    torch.manual_seed(15)
    plain = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True)).eval()
    with torch.no_grad():
        plain.local.weight.normal_()
    save_model(plain, tmp_path / "plain.safetensors")
    net = FNO3d(FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True, cloud=True, cloud_gate=True)).eval()
    _init_from(net, str(tmp_path / "plain.safetensors"))
    x = torch.randn(2, plain.cfg.in_channels, 12, 10, 8)
    stats = torch.tensor([[0.2, 1.0], [1.5, -1.0]])[:, :, None, None, None].expand(2, 2, 12, 10, 8)
    xs = torch.cat([x, stats], dim=1)
    with torch.inference_mode():
        assert torch.allclose(net(xs), plain(x), atol=1e-6)
    with torch.no_grad():
        net.gate.weight.normal_()
        net.gate.bias.normal_()
        w = net._local_weight(xs)
        for b in range(2):
            want = net.local.weight * (1 + GATE_GAIN * (net.gate.weight @ stats[b, :, 0, 0, 0] + net.gate.bias))[:, None]
            assert torch.allclose(w[b], want, atol=1e-6)
        full = net._forward_full(xs)
    with torch.inference_mode():
        assert torch.allclose(net(xs), full, atol=1e-5 * full.abs().max().item())
    with pytest.raises(NpsrError, match="cloud_gate"):
        FNOConfig(local=True, cloud_gate=True)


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


@pytest.mark.parametrize("shape,slab", [((1, 16, 8, 8), 64), ((2, 8, 8, 16), 1), ((1, 16, 16, 8), 1 << 15)])
def test_local_wide_reads_blurred_slopes_and_the_slab_path_agrees(shape, slab, monkeypatch):
    """``local_wide`` S: the local channels' slope and curvature after blurs of 2 .. 2^S voxels on the
    halved grid, doubled back by trilinear interpolation; any slab of the doubling equals those rows
    of the whole doubling (odd slab edges too), and the slab pass is the plain one."""
    import npsr.models.fno
    from npsr.errors import NpsrError
    torch.manual_seed(21)
    cfg = FNOConfig(width=5, modes=2, proj_hidden=4, dropout=0.0, local=True, local_blur=1, local_wide=2)
    net = FNO3d(cfg).double().eval()
    torch.nn.init.normal_(net.local_wide.weight)
    x = torch.randn(shape[0], cfg.in_channels, *shape[1:], dtype=torch.float64)
    g = net._wide_fields(x)
    assert g.shape == (shape[0], 2 * 2 * 2, shape[1] // 2, shape[2] // 2, shape[3] // 2)
    whole = torch.nn.functional.interpolate(g, scale_factor=2, mode="trilinear", align_corners=False)
    for lo, hi in [(0, 1), (1, 4), (3, 8), (5, 7), (shape[1] - 3, shape[1])]:
        assert torch.allclose(FNO3d._wide_at(g, lo, hi), whole[:, :, lo:hi], atol=1e-12)
    # the first scale is a Gaussian of 2 voxels: 2 passes of [1, 2, 1] / 4 on the halved grid
    c = torch.nn.functional.avg_pool3d(x[:, cfg.local_channels], 2)
    ref = FNO3d._slope_and_curvature(torch.nn.functional.pad(FNO3d._blur(c, 2), (1,) * 6, mode="replicate"), 0.5)
    assert torch.allclose(g[:, :4], ref, atol=1e-12)
    with torch.no_grad():
        full = net._forward_full(x)
        plain = FNO3d(FNOConfig(**{**cfg.to_dict(), "local_wide": 0})).double().eval()
        plain.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("local_wide")})
        assert not torch.allclose(full, plain._forward_full(x))
    monkeypatch.setattr(npsr.models.fno, "SLAB_VOXELS", slab)
    with torch.inference_mode():
        assert torch.allclose(net(x), full, atol=1e-9 * full.abs().max().item())
    with pytest.raises(NpsrError, match="local_wide needs local"):
        FNOConfig(local_wide=1)


def _grown(tmp_path, base: FNOConfig, **change) -> tuple[FNO3d, FNO3d]:
    """(a model of ``base``, a model of ``base`` with ``change`` started from its saved weights by train.init)."""
    from npsr.training.train import _init_from
    from npsr.models.weights import save_model
    plain = FNO3d(base).eval()
    save_model(plain, tmp_path / "plain.safetensors")
    grown = FNO3d(FNOConfig(**{**base.to_dict(), **change})).eval()
    _init_from(grown, str(tmp_path / "plain.safetensors"))
    return plain, grown


def test_weights_without_local_wide_start_a_wide_model_as_the_same_function(tmp_path):
    """train.init: the wide layer starts at zero, so the grown model computes the old one's field."""
    torch.manual_seed(22)
    plain, grown = _grown(tmp_path, FNOConfig(width=4, modes=3, proj_hidden=4, dropout=0.0, local=True), local_wide=1)
    x = torch.randn(1, grown.cfg.in_channels, 12, 10, 8)
    with torch.inference_mode():
        assert torch.equal(grown.local_wide.weight, torch.zeros_like(grown.local_wide.weight))
        assert torch.allclose(grown(x), plain(x), atol=1e-6)


def test_conv_blocks_add_a_learned_stencil_and_grow_from_weights_without_them(tmp_path):
    """``conv_blocks``: the last K blocks add a 3x3x3 convolution of the block's input with its border
    voxels repeated (checked against a direct sum over the 27 offsets); weights without them start
    the grown model as the same function, with the convolutions at zero."""
    from npsr.errors import NpsrError
    torch.manual_seed(23)
    plain, grown = _grown(tmp_path, FNOConfig(width=3, modes=2, proj_hidden=4, dropout=0.0, blocks=2), conv_blocks=1)
    x = torch.randn(1, grown.cfg.in_channels, 7, 6, 5)
    with torch.inference_mode():
        assert torch.equal(grown.conv[0].weight, torch.zeros_like(grown.conv[0].weight))
        assert torch.allclose(grown(x), plain(x), atol=1e-6)
    net = grown.double()
    torch.nn.init.normal_(net.conv[0].weight)
    xd = x.double()
    with torch.no_grad():  # the reference: the blocks by hand, the stencil as a sum over offsets
        v = torch.einsum("oc,bcxyz->boxyz", net.lift.weight, xd) + net.lift.bias.view(1, -1, 1, 1, 1)
        for i in range(2):
            s = net.spectral[i](v)
            if i == 1:
                vp = torch.nn.functional.pad(v, (1,) * 6, mode="replicate")
                k = net.conv[0].weight
                for a in range(3):
                    for b in range(3):
                        for c in range(3):
                            s = s + torch.einsum("oc,bcxyz->boxyz", k[:, :, a, b, c],
                                                 vp[:, :, a:a + 7, b:b + 6, c:c + 5])
            v = torch.nn.functional.gelu(s + torch.einsum("oc,bcxyz->boxyz", net.skip[i].weight, v)
                                         + net.skip[i].bias.view(1, -1, 1, 1, 1))
        h = torch.nn.functional.gelu(torch.einsum("oc,bcxyz->boxyz", net.proj1.weight, v)
                                     + net.proj1.bias.view(1, -1, 1, 1, 1))
        ref = (torch.einsum("oc,bcxyz->boxyz", net.proj2.weight, h) + net.proj2.bias.view(1, -1, 1, 1, 1))[:, 0]
        assert torch.allclose(net(xd), ref, atol=1e-10)
    with pytest.raises(NpsrError, match="conv_blocks"):
        FNOConfig(blocks=2, conv_blocks=3)
