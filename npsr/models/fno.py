"""The Fourier Neural Operator of nPSR (paper 3.2), in one file.

lifting (Linear) -> 4 Fourier blocks -> projection (Linear, GELU, Linear).
With ``local`` the lifting also reads each field channel's slope |grad f| and curvature
(the 7-point Laplacian), in voxel units: what the pointwise layers need to place a ramp a
fixed number of voxels wide, and what 8 global modes cannot resolve. With ``local_grid`` the
units on finer grids are that grid's voxels, so a finer grid shows the network the scale it knows.
With ``local_wide`` S it also reads them after Gaussian blurs of 2, 4, .. 2^S voxels, computed on
the grid halved and interpolated back: the scale of a sparse cloud's spacing, between what one voxel's
neighbours and the 8 global modes show.
A block is ``GELU(SpectralConv3d(v) + W v + b)``, with dropout after all but the last.
With ``conv_blocks`` K the last K blocks also add a learned 3x3x3 convolution (per voxel, the
border voxels repeated): local kernels beside the global ones.
With ``residual`` the projection is a correction to the classical solution: the output is
``0.5 + a * chi + projection``, where chi is the DPSR input channel (unit RMS, 0 at the
points) and ``a`` a learned scalar, so a finer grid keeps the finer detail of the classical
field it runs on. With ``cloud`` two more input channels hold the cloud's estimated noise and point
spacing, constant over the grid (``features.cloud_stats``): they shift the lifting per cloud, and with
``cloud_gate`` they also scale the local layer's output channels per cloud, so that one network can
treat a noisy or a sparse cloud otherwise than a clean dense one. Tensors are channels-first
(B, C, X, Y, Z); the pointwise layers are ``nn.Linear`` parameters applied as one batched matrix
product over the channels (``pointwise``), which needs no layout copies. The output is the
occupancy grid (B, X, Y, Z), about 1 inside and 0 outside.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from npsr.common.checks import check_fields, check_resolution
from npsr.errors import NpsrError
from npsr.models.layers import SpectralConv3d
from npsr.field.grid import DEFAULT_EXTENT

CLOUD_CHANNELS = 2  # with ``cloud``: the estimated noise and the point spacing, each constant over the grid
GATE_GAIN = 8.0     # the cloud gate is 1 + this x a linear map: under Adam its weights then move as fast as this x the others


@dataclass
class FNOConfig:
    """Everything that defines a model and the inputs it expects (saved beside its weights)."""

    width: int = 16
    modes: int = 8           # +-8 frequencies per axis
    blocks: int = 4
    dropout: float = 0.0
    proj_hidden: int = 32
    input_kind: str = "divergence"  # "divergence" (paper), "normals" (ablation, Table 8) or "indicator"
    dpsr_channel: bool = True       # the classical solution as an extra input channel (implied by "indicator")
    coords: bool = True             # three grid-coordinate channels
    sigma: float = 0.0              # rasteriser smoothing, box units (a floor when the two below are set)
    sigma_voxels: float = 0.5       # ... at least this many voxels of the grid being built
    sigma_noise: float = 0.0        # ... at least this multiple of the cloud's estimated noise (box units)
    area_k: int = 0                 # > 0: each normal weighs the area its point stands for (features.point_areas, k neighbours)
    area_far: float = 9.0           # ... and a point whose area is over this x the median is a stray (0: no such test)
    disc: float = 0.0               # > 0: each point splats as a disc of its tangent plane, this x its spacing (npsr.field.discs)
    block: str = "fourier"          # "fourier" (paper) or "conv3d" (3x3x3 periodic convolutions, Table 6)
    extent: float = DEFAULT_EXTENT  # longest edge of the cloud inside the unit box (0.1 to 1)
    residual: bool = False          # output 0.5 + a * (DPSR channel) + network: the network learns a correction
    high_modes: int = 0             # frequencies up to +-high_modes also mixed, by a rank-``rank`` weight (0: none)
    rank: int = 0                   # rank of that low-rank (CP) weight
    local: bool = False             # the lifting also reads the field channels' slope and curvature
    local_dpsr: bool = False        # ... of the DPSR channel only
    local_blur: int = 0             # passes of a [1, 2, 1] / 4 filter per axis on the other field channels first
    local_grid: int = 0             # > 0: on finer grids, slope, curvature and blur in the voxels of this grid (0: per voxel)
    local_wide: int = 0             # the local features also after blurs of 2, 4, .. 2^local_wide voxels (a second layer)
    cloud: bool = False             # two constant channels after the coordinates: the cloud's noise and spacing (features.cloud_stats)
    cloud_gate: bool = False        # ... which also scale the local layer per cloud and channel (needs cloud and local)
    conv_blocks: int = 0            # the last this many Fourier blocks also add a learned 3x3x3 convolution (0: none)

    # the bounds of every field (checks.check_fields): a value outside them is an NpsrError naming it
    SPEC = {"width": ("int", 1, 1024), "modes": ("int", 1, 64), "blocks": ("int", 1, 32),
            "dropout": ("float", 0.0, 0.99), "proj_hidden": ("int", 1, 4096),
            "input_kind": ("str", ("divergence", "normals", "indicator")), "dpsr_channel": ("bool",),
            "coords": ("bool",), "sigma": ("float", 0.0, 0.25), "sigma_voxels": ("float", 0.0, 64.0),
            "sigma_noise": ("float", 0.0, 100.0), "area_k": ("int", 0, 64), "area_far": ("float", 0.0, 1e6),
            "disc": ("float", 0.0, 4.0), "block": ("str", ("fourier", "conv3d")),
            "extent": ("float", 0.1, 1.0), "residual": ("bool",), "high_modes": ("int", 0, 64),
            "rank": ("int", 0, 4096), "local": ("bool",), "local_dpsr": ("bool",),
            "local_blur": ("int", 0, 8), "local_grid": ("int", 0, 4096), "local_wide": ("int", 0, 3), "cloud": ("bool",),
            "cloud_gate": ("bool",), "conv_blocks": ("int", 0, 32)}

    def __post_init__(self) -> None:
        check_fields(self, self.SPEC)
        if not (self.sigma > 0 or self.sigma_voxels > 0 or self.sigma_noise > 0):
            raise NpsrError("one of sigma, sigma_voxels and sigma_noise must be positive (the rasteriser's smoothing)")
        if self.residual and not self.has_dpsr:
            raise NpsrError("residual needs the DPSR channel (dpsr_channel or input_kind 'indicator')")
        if self.local_dpsr and not (self.local and self.has_dpsr):
            raise NpsrError("local_dpsr needs local and the DPSR channel")
        if self.local_blur and not (self.local and not self.local_dpsr and self.field_channels > int(self.has_dpsr)):
            raise NpsrError("local_blur needs local and a field channel besides the DPSR one (not local_dpsr)")
        if self.local_grid and not self.local:
            raise NpsrError("local_grid needs local")
        if self.local_wide and not self.local:
            raise NpsrError("local_wide needs local")
        if self.cloud_gate and not (self.cloud and self.local):
            raise NpsrError("cloud_gate needs cloud and local")
        if self.conv_blocks > self.blocks or (self.conv_blocks and self.block != "fourier"):
            raise NpsrError(f"conv_blocks ({self.conv_blocks}) must be at most blocks ({self.blocks}), with block 'fourier'")
        if self.high_modes and (self.high_modes <= self.modes or self.rank < 1 or self.block != "fourier"):
            raise NpsrError(f"high_modes ({self.high_modes}) must exceed modes ({self.modes}), with rank >= 1 and "
                            "block 'fourier'")

    @property
    def in_channels(self) -> int:
        field = {"normals": 3, "indicator": 0}.get(self.input_kind, 1)
        return field + int(self.has_dpsr) + 3 * int(self.coords) + CLOUD_CHANNELS * int(self.cloud)

    @property
    def field_channels(self) -> int:
        """Input channels before the coordinates."""
        return self.in_channels - 3 * int(self.coords) - CLOUD_CHANNELS * int(self.cloud)

    @property
    def local_channels(self) -> slice:
        """The input channels whose slope and curvature ``local`` reads."""
        return slice(self.dpsr_index, self.dpsr_index + 1) if self.local_dpsr else slice(0, self.field_channels)

    @property
    def has_dpsr(self) -> bool:
        return self.dpsr_channel or self.input_kind == "indicator"

    @property
    def dpsr_index(self) -> int:
        """Input channel holding the DPSR indicator (the last field channel, before the coordinates)."""
        if not self.has_dpsr:
            raise ValueError("this model has no DPSR channel")
        return self.field_channels - 1

    def to_dict(self) -> dict:
        return asdict(self)

    def parameter_count(self) -> int:
        """Parameters of ``FNO3d(self)``, counted on the meta device (nothing is allocated)."""
        with torch.device("meta"):
            return sum(p.numel() for p in FNO3d(self).parameters())

    @staticmethod
    def from_dict(d: dict) -> "FNOConfig":
        known = {f.name for f in fields(FNOConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        return FNOConfig(**d)  # checked in __post_init__


def pointwise(layer: nn.Linear, x: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """``layer`` over the channels of (B, Ci, X, Y, Z) -> (B, Co, X, Y, Z), plus ``add`` if given."""
    b, c = x.shape[:2]
    flat = x.reshape(b, c, -1)
    w = layer.weight.expand(b, -1, -1)
    if add is None:
        y = torch.bmm(w, flat)
    else:  # accumulate into ``add`` in place: no copy of a full-size tensor
        y = add.reshape(b, add.shape[1], -1).baddbmm_(w, flat)
    return y.add_(layer.bias[None, :, None]).view(b, -1, *x.shape[2:])


SLAB_VOXELS = 1 << 15  # voxels per slab of the inference path


class FNO3d(nn.Module):
    """(B, in_channels, X, Y, Z) -> (B, X, Y, Z) occupancy."""

    def __init__(self, cfg: FNOConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.lift = nn.Linear(cfg.in_channels, w)
        if cfg.local:
            c = cfg.local_channels
            self.local = nn.Linear(2 * (c.stop - c.start), w, bias=False)
        if cfg.local_wide:
            self.local_wide = nn.Linear(2 * (c.stop - c.start) * cfg.local_wide, w, bias=False)
        if cfg.cloud_gate:
            self.gate = nn.Linear(CLOUD_CHANNELS, w)
            nn.init.zeros_(self.gate.weight)
            nn.init.zeros_(self.gate.bias)
        if cfg.block == "fourier":
            self.spectral = nn.ModuleList(SpectralConv3d(w, w, cfg.modes, cfg.high_modes, cfg.rank)
                                          for _ in range(cfg.blocks))
        elif cfg.block == "conv3d":  # the ablation: local instead of global operators
            self.spectral = nn.ModuleList(nn.Conv3d(w, w, 3, padding=1, padding_mode="circular", bias=False)
                                          for _ in range(cfg.blocks))
        else:
            raise ValueError(f"unknown block {cfg.block!r}")
        self.skip = nn.ModuleList(nn.Linear(w, w) for _ in range(cfg.blocks))
        if cfg.conv_blocks:  # zero at the start: weights without them start the same function
            self.conv = nn.ModuleList(nn.Conv3d(w, w, 3, bias=False) for _ in range(cfg.conv_blocks))
            for c in self.conv:
                nn.init.zeros_(c.weight)
        self.drop = nn.Dropout(cfg.dropout)
        self.proj1 = nn.Linear(w, cfg.proj_hidden)
        self.proj2 = nn.Linear(cfg.proj_hidden, 1)
        self.act = nn.GELU()
        if cfg.residual:
            if not cfg.has_dpsr:
                raise ValueError("residual needs the DPSR channel (dpsr_channel or input_kind 'indicator')")
            self.res_scale = nn.Parameter(torch.tensor(0.5))

    def _local_unit(self, n: int) -> float:
        """Voxels of an n-voxel grid per unit of the local features: n / ``local_grid`` on grids
        finer than it, else 1 (per voxel)."""
        return n / self.cfg.local_grid if self.cfg.local_grid and n > self.cfg.local_grid else 1.0

    @staticmethod
    def _slope_and_curvature(fp: torch.Tensor, unit: float = 1.0) -> torch.Tensor:
        """(B, F, X+2, Y+2, Z+2) fields with a one-voxel border -> (B, 2F, X, Y, Z): |grad f| by
        central differences, then the 7-point Laplacian, per ``unit`` voxels (slope x unit,
        curvature x unit²)."""
        c = fp[:, :, 1:-1, 1:-1, 1:-1]
        ends = [(fp[:, :, 2:, 1:-1, 1:-1], fp[:, :, :-2, 1:-1, 1:-1]), (fp[:, :, 1:-1, 2:, 1:-1], fp[:, :, 1:-1, :-2, 1:-1]),
                (fp[:, :, 1:-1, 1:-1, 2:], fp[:, :, 1:-1, 1:-1, :-2])]
        slope = torch.sqrt(sum(((hi - lo) * 0.5) ** 2 for hi, lo in ends))
        curvature = sum(hi + lo for hi, lo in ends) - 6.0 * c
        if unit != 1.0:
            slope, curvature = slope * unit, curvature * (unit * unit)
        return torch.cat([slope, curvature], dim=1)

    def _local_weight(self, x: torch.Tensor) -> torch.Tensor:
        """(B, width, 2F) weight of the ``local`` layer for each cloud of (B, C, X, Y, Z) ``x``: with
        ``cloud_gate`` each output channel scaled by 1 + GATE_GAIN x a linear map of the cloud channels."""
        w = self.local.weight.expand(x.shape[0], -1, -1)
        if not self.cfg.cloud_gate:
            return w
        stats = x[:, -CLOUD_CHANNELS:, 0, 0, 0]                       # (B, 2): constant over the grid
        return w * (1.0 + GATE_GAIN * self.gate(stats))[:, :, None]

    def _local(self, fields: torch.Tensor, add: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """``add`` (B, width, X, Y, Z) plus the ``local`` layer of the padded fields' slope and curvature
        (``weight``: the layer's (B, width, 2F) weight, default the layer's own for every cloud)."""
        f = self._slope_and_curvature(fields, self._local_unit(add.shape[-1]))
        b = f.shape[0]
        weight = self.local.weight.expand(b, -1, -1) if weight is None else weight
        return add.reshape(b, add.shape[1], -1).baddbmm(weight,
                                                        f.reshape(b, f.shape[1], -1)).view(add.shape)

    @staticmethod
    def _blur(f: torch.Tensor, passes: int) -> torch.Tensor:
        """(B, F, X, Y, Z) -> the same shape: ``passes`` times a [1, 2, 1] / 4 filter along each axis,
        each border voxel read again past the edge."""
        pad = torch.nn.functional.pad
        for _ in range(passes):
            for d in (2, 3, 4):
                fp = pad(f, [int(a == d) for a in (4, 4, 3, 3, 2, 2)], mode="replicate")  # pad's last-dim-first order
                n = f.shape[d]
                f = (fp.narrow(d, 0, n) + 2.0 * fp.narrow(d, 1, n) + fp.narrow(d, 2, n)) * 0.25
        return f

    def _padded_fields(self, x: torch.Tensor) -> torch.Tensor:
        """The field channels of (B, C, X, Y, Z) ``x`` that ``local`` reads, the channels before the
        DPSR one blurred ``local_blur`` times (times unit², ``_local_unit``: the same blur in box units),
        with their border voxels repeated once."""
        f = x[:, self.cfg.local_channels]
        if self.cfg.local_blur:
            k = self.cfg.field_channels - int(self.cfg.has_dpsr)
            passes = max(1, round(self.cfg.local_blur * self._local_unit(x.shape[-1]) ** 2))
            f = torch.cat([self._blur(f[:, :k], passes), f[:, k:]], dim=1)
        return torch.nn.functional.pad(f, (1,) * 6, mode="replicate")

    def _wide_fields(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 2F x local_wide, X/2, Y/2, Z/2): the slope and curvature (per voxel of ``x``'s grid, or of
        ``local_grid``'s, as ``_local``) of the ``local`` channels of (B, C, X, Y, Z) ``x`` after Gaussian
        blurs of 2, 4, .. voxels, on the grid halved by a mean of 2 x 2 x 2 voxels. A blur of s voxels
        is 2 (s / 2)^2 passes of ``_blur`` on the halved grid (each pass a variance of a half voxel
        there). ``_wide_at`` brings them back to the full grid."""
        unit = self._local_unit(x.shape[-1])
        c = torch.nn.functional.avg_pool3d(x[:, self.cfg.local_channels], 2)
        out, done = [], 0
        for k in range(self.cfg.local_wide):
            passes = max(1, round(2 * (2 ** k * unit) ** 2))  # a blur of 2^(k+1) unit voxels = 2^k halved ones
            c = self._blur(c, passes - done)
            done = passes
            # the halved grid's slope and curvature per voxel of the full grid: x 1/2 and x 1/4, times unit
            out.append(self._slope_and_curvature(torch.nn.functional.pad(c, (1,) * 6, mode="replicate"), 0.5 * unit))
        return torch.cat(out, dim=1)

    @staticmethod
    def _wide_at(g: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
        """Rows lo..hi - 1 along x of the trilinear doubling of the halved-grid features ``g`` (B, K,
        X/2, Y/2, Z/2) to (B, K, X, Y, Z): the rows of the whole doubling (align_corners False), from
        the block of ``g`` that they read plus one row each side."""
        a, b = max(0, lo // 2 - 1), min(g.shape[2], (hi + 1) // 2 + 1)
        up = torch.nn.functional.interpolate(g[:, :, a:b], scale_factor=2, mode="trilinear", align_corners=False)
        # a block's first and last doubled rows clamp at its own edge, unless that is the grid's: the
        # rows kept are at least one in from them (lo - 2a >= 1 unless a == 0, and likewise at b)
        return up[:, :, lo - 2 * a:hi - 2 * a]

    def _add_residual(self, out: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(B, X, Y, Z) projection + 0.5 + a * (B, X, Y, Z) DPSR channel of ``x`` (the same slab)."""
        return out + (0.5 + self.res_scale * x[:, self.cfg.dpsr_index])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training or torch.is_grad_enabled() or self.cfg.block != "fourier" or self.cfg.conv_blocks:
            return self._forward_full(x)
        return self._forward_slabs(x)

    def _forward_full(self, x: torch.Tensor) -> torch.Tensor:
        """The plain forward pass, with autograd (training, gradients of the occupancy)."""
        v = pointwise(self.lift, x)
        if self.cfg.local:
            v = self._local(self._padded_fields(x), v, self._local_weight(x))
        if self.cfg.local_wide:
            g = self._wide_at(self._wide_fields(x), 0, x.shape[2])
            v = v + torch.einsum("wk,bkxyz->bwxyz", self.local_wide.weight, g)
        first_conv = self.cfg.blocks - self.cfg.conv_blocks
        for i, (spec, skip) in enumerate(zip(self.spectral, self.skip)):
            s = spec(v)
            if i >= first_conv:  # a learned 3x3x3 stencil, each border voxel read again past the edge
                s = s + self.conv[i - first_conv](torch.nn.functional.pad(v, (1,) * 6, mode="replicate"))
            v = self.act(pointwise(skip, v, add=s))
            if i < len(self.spectral) - 1:
                v = self.drop(v)
        out = pointwise(self.proj2, self.act(pointwise(self.proj1, v)))[:, 0]
        return self._add_residual(out, x) if self.cfg.residual else out

    def _forward_slabs(self, x: torch.Tensor) -> torch.Tensor:
        """The same function without autograd, computed in x-slabs of about ``SLAB_VOXELS`` voxels.

        Features live in one buffer of shape (S, B, width, X/S, Y, Z), so that every slab is
        contiguous. A block first mixes the whole grid's few kept modes; then every pointwise
        layer, activation and inverse z transform runs on one slab at a time, and the slab's
        output overwrites its input (nothing else reads it), so intermediates stay in cache
        and the grid costs ``width`` floats a voxel. Numerically it is the plain pass up
        to float round-off (tests/test_layers.py).
        """
        b, _, nx, ny, nz = x.shape
        step = max(d for d in range(1, nx + 1) if nx % d == 0 and (d == 1 or d * ny * nz <= SLAB_VOXELS))
        s_count, w = nx // step, self.cfg.width
        v = x.new_empty(s_count, b, w, step, ny, nz)
        for s in range(s_count):
            flat = x[:, :, s * step:(s + 1) * step].reshape(b, x.shape[1], -1)
            torch.bmm(self.lift.weight.expand(b, -1, -1), flat, out=v[s].view(b, w, -1))
            v[s].view(b, w, -1).add_(self.lift.bias[None, :, None])
        if self.cfg.local:
            xp = self._padded_fields(x)
            wl = self._local_weight(x)
            for s in range(s_count):
                f = self._slope_and_curvature(xp[:, :, s * step:(s + 1) * step + 2], self._local_unit(nz))
                v[s].view(b, w, -1).baddbmm_(wl, f.reshape(b, f.shape[1], -1))
            del xp
        if self.cfg.local_wide:
            g = self._wide_fields(x)
            ww = self.local_wide.weight.expand(b, -1, -1)
            for s in range(s_count):
                f = self._wide_at(g, s * step, (s + 1) * step)
                v[s].view(b, w, -1).baddbmm_(ww, f.reshape(b, f.shape[1], -1))
            del g
        tmp = x.new_empty(b, w, step, ny, nz)
        for spec, skip in zip(self.spectral, self.skip):
            fwd, inv = spec.z_matrices(nz, x.dtype, x.device)
            fz = (v @ fwd).permute(1, 2, 0, 3, 4, 5).reshape(b, w, nx, ny, fwd.shape[1])
            f = spec.mix(fz, nz).reshape(b, w, s_count, step, ny, -1).permute(2, 0, 1, 3, 4, 5).contiguous()
            # the skip's bias is constant along z: add it to the z mode 0 (inverse weight 1/nz)
            f[..., 0] += nz * skip.bias.view(1, 1, w, 1, 1)
            wk = skip.weight.expand(b, -1, -1)
            for s in range(s_count):  # slab s of the output needs only slab s of the input: overwrite it
                torch.mm(f[s].view(-1, inv.shape[0]), inv, out=tmp.view(-1, nz))
                torch.ops.aten.gelu_(tmp.view(b, w, -1).baddbmm_(wk, v[s].view(b, w, -1)))
                v[s].copy_(tmp)
        del tmp
        out = x.new_empty(s_count, b, step, ny, nz)
        for s in range(s_count):
            h = torch.ops.aten.gelu_(pointwise(self.proj1, v[s]))
            out[s] = pointwise(self.proj2, h)[:, 0]
            if self.cfg.residual:
                out[s] = self._add_residual(out[s], x[:, :, s * step:(s + 1) * step])
        return out.permute(1, 0, 2, 3, 4).reshape(b, nx, ny, nz)


def check_model_grid(resolution, cfg: FNOConfig | None = None, **kwargs) -> int:
    """``checks.check_resolution`` with the sizes of ``cfg`` (default: the shipped architecture's)."""
    c = FNOConfig() if cfg is None else cfg
    return check_resolution(resolution, c.width, c.proj_hidden, c.in_channels, **kwargs)
