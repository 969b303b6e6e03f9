"""The Fourier Neural Operator of nPSR (paper 3.2), in one file.

lifting (Linear) -> 4 Fourier blocks -> projection (Linear, GELU, Linear).
With ``local`` the lifting also reads each field channel's slope |grad f| and curvature
(the 7-point Laplacian), in voxel units: what the pointwise layers need to place a ramp a
fixed number of voxels wide, and what 8 global modes cannot resolve. With ``local_grid`` the
units on finer grids are that grid's voxels, so a finer grid shows the network the scale it knows.
A block is ``GELU(SpectralConv3d(v) + W v + b)``, with dropout after all but the last.
Tensors are channels-first (B, C, X, Y, Z); the pointwise layers are ``nn.Linear`` parameters
applied as one batched matrix product over the channels (``pointwise``), which needs no layout
copies. The output is the occupancy grid (B, X, Y, Z), about 1 inside and 0 outside.

Switches that were tried and not shipped are gone from the code (experiments/2026-12-25-retired.md);
a weights file may still name them, at their inert value only (``RETIRED``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from npsr.common.checks import check_fields, check_resolution, drop_retired
from npsr.errors import NpsrError
from npsr.models.layers import SpectralConv3d
from npsr.field.grid import DEFAULT_EXTENT

# config fields of switches that did not ship (experiments/2026-12-25-retired.md), each with the one value a
# config may still give it (weights files written before their removal name them all, at that value)
RETIRED = {"residual": False, "high_modes": 0, "rank": 0, "local_dpsr": False, "local_wide": 0, "cloud": False,
           "cloud_gate": False, "conv_blocks": 0}


@dataclass
class FNOConfig:
    """Everything that defines a model and the inputs it expects (saved beside its weights)."""

    width: int = 16
    modes: int = 8           # +-8 frequencies per axis
    blocks: int = 4
    dropout: float = 0.0
    proj_hidden: int = 32
    input_kind: str = "divergence"  # "divergence" (paper) or "normals" (ablation, Table 8)
    dpsr_channel: bool = True       # the classical solution as an extra input channel
    coords: bool = True             # three grid-coordinate channels
    sigma: float = 0.0              # rasteriser smoothing, box units (a floor when the two below are set)
    sigma_voxels: float = 0.5       # ... at least this many voxels of the grid being built
    sigma_noise: float = 0.0        # ... at least this multiple of the cloud's estimated noise (box units)
    area_k: int = 0                 # > 0: each normal weighs the area its point stands for (features.point_areas, k neighbours)
    area_far: float = 9.0           # ... and a point whose area is over this x the median is a stray (0: no such test)
    disc: float = 0.0               # > 0: each point splats as a disc of its tangent plane, this x its spacing (npsr.field.discs)
    block: str = "fourier"          # "fourier" (paper) or "conv3d" (3x3x3 periodic convolutions, Table 6)
    extent: float = DEFAULT_EXTENT  # longest edge of the cloud inside the unit box (0.1 to 1)
    local: bool = False             # the lifting also reads the field channels' slope and curvature
    local_blur: int = 0             # passes of a [1, 2, 1] / 4 filter per axis on the field channels before the DPSR one first
    local_grid: int = 0             # > 0: on finer grids, slope, curvature and blur in the voxels of this grid (0: per voxel)

    # the bounds of every field (checks.check_fields): a value outside them is an NpsrError naming it
    SPEC = {"width": ("int", 1, 1024), "modes": ("int", 1, 64), "blocks": ("int", 1, 32),
            "dropout": ("float", 0.0, 0.99), "proj_hidden": ("int", 1, 4096),
            "input_kind": ("str", ("divergence", "normals")), "dpsr_channel": ("bool",),
            "coords": ("bool",), "sigma": ("float", 0.0, 0.25), "sigma_voxels": ("float", 0.0, 64.0),
            "sigma_noise": ("float", 0.0, 100.0), "area_k": ("int", 0, 64), "area_far": ("float", 0.0, 1e6),
            "disc": ("float", 0.0, 4.0), "block": ("str", ("fourier", "conv3d")),
            "extent": ("float", 0.1, 1.0), "local": ("bool",), "local_blur": ("int", 0, 8),
            "local_grid": ("int", 0, 4096)}

    def __post_init__(self) -> None:
        check_fields(self, self.SPEC)
        if not (self.sigma > 0 or self.sigma_voxels > 0 or self.sigma_noise > 0):
            raise NpsrError("one of sigma, sigma_voxels and sigma_noise must be positive (the rasteriser's smoothing)")
        if self.local_blur and not self.local:
            raise NpsrError("local_blur needs local")
        if self.local_grid and not self.local:
            raise NpsrError("local_grid needs local")

    @property
    def in_channels(self) -> int:
        return (3 if self.input_kind == "normals" else 1) + int(self.dpsr_channel) + 3 * int(self.coords)

    @property
    def field_channels(self) -> int:
        """Input channels before the coordinates: those whose slope and curvature ``local`` reads."""
        return self.in_channels - 3 * int(self.coords)

    def to_dict(self) -> dict:
        return asdict(self)

    def parameter_count(self) -> int:
        """Parameters of ``FNO3d(self)``, counted on the meta device (nothing is allocated)."""
        with torch.device("meta"):
            return sum(p.numel() for p in FNO3d(self).parameters())

    @staticmethod
    def from_dict(d: dict) -> "FNOConfig":
        """The config of a dict of its fields (a weights file's, a training config's ``model``). A
        retired field (``RETIRED``) is accepted at its inert value only and dropped; any other value
        is refused (NpsrError naming it), as is an unknown key (ValueError)."""
        d = drop_retired(d, RETIRED)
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
            self.local = nn.Linear(2 * cfg.field_channels, w, bias=False)
        if cfg.block == "fourier":
            self.spectral = nn.ModuleList(SpectralConv3d(w, w, cfg.modes) for _ in range(cfg.blocks))
        elif cfg.block == "conv3d":  # the ablation: local instead of global operators
            self.spectral = nn.ModuleList(nn.Conv3d(w, w, 3, padding=1, padding_mode="circular", bias=False)
                                          for _ in range(cfg.blocks))
        else:
            raise ValueError(f"unknown block {cfg.block!r}")
        self.skip = nn.ModuleList(nn.Linear(w, w) for _ in range(cfg.blocks))
        self.drop = nn.Dropout(cfg.dropout)
        self.proj1 = nn.Linear(w, cfg.proj_hidden)
        self.proj2 = nn.Linear(cfg.proj_hidden, 1)
        self.act = nn.GELU()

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

    def _local(self, fields: torch.Tensor, add: torch.Tensor) -> torch.Tensor:
        """``add`` (B, width, X, Y, Z) plus the ``local`` layer of the padded fields' slope and curvature."""
        f = self._slope_and_curvature(fields, self._local_unit(add.shape[-1]))
        b = f.shape[0]
        return add.reshape(b, add.shape[1], -1).baddbmm(self.local.weight.expand(b, -1, -1),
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
        f = x[:, :self.cfg.field_channels]
        if self.cfg.local_blur:
            k = self.cfg.field_channels - int(self.cfg.dpsr_channel)
            passes = max(1, round(self.cfg.local_blur * self._local_unit(x.shape[-1]) ** 2))
            f = torch.cat([self._blur(f[:, :k], passes), f[:, k:]], dim=1)
        return torch.nn.functional.pad(f, (1,) * 6, mode="replicate")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training or torch.is_grad_enabled() or self.cfg.block != "fourier":
            return self._forward_full(x)
        return self._forward_slabs(x)

    def _forward_full(self, x: torch.Tensor) -> torch.Tensor:
        """The plain forward pass, with autograd (training, gradients of the occupancy)."""
        v = pointwise(self.lift, x)
        if self.cfg.local:
            v = self._local(self._padded_fields(x), v)
        for i, (spec, skip) in enumerate(zip(self.spectral, self.skip)):
            v = self.act(pointwise(skip, v, add=spec(v)))
            if i < len(self.spectral) - 1:
                v = self.drop(v)
        return pointwise(self.proj2, self.act(pointwise(self.proj1, v)))[:, 0]

    def _forward_slabs(self, x: torch.Tensor) -> torch.Tensor:
        """The same function without autograd, computed in x-slabs of about ``SLAB_VOXELS`` voxels.

        Features live in one buffer of shape (S, B, width, X/S, Y, Z), so that every slab is
        contiguous. A block first mixes the whole grid's few kept modes; then every pointwise
        layer, activation and inverse z transform runs on one slab at a time, and the slab's
        output overwrites its input (nothing else reads it), so intermediates stay in cache
        and the grid costs ``width`` floats a voxel; the next block's forward z transform of
        the slab is taken there too, into its kept modes laid out with y last
        (``SpectralConv3d.mix_y_last``). Numerically it is the plain pass up to float
        round-off (tests/test_layers.py).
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
            wl = self.local.weight.expand(b, -1, -1)
            for s in range(s_count):
                f = self._slope_and_curvature(xp[:, :, s * step:(s + 1) * step + 2], self._local_unit(nz))
                v[s].view(b, w, -1).baddbmm_(wl, f.reshape(b, f.shape[1], -1))
            del xp
        tmp = x.new_empty(b, w, step, ny, nz)
        fwd = self.spectral[0].z_matrices(nz, x.dtype, x.device)[0]
        mz = fwd.shape[1] // 2
        # a block's z modes, laid out (B, w, X, mz, Y, 2): y last, so that its transforms run on contiguous lines
        fz = x.new_empty(b, w, nx, mz, ny, 2)

        def z_modes(s: int, fwd: torch.Tensor) -> None:   # slab s of the features into fz, while it is in cache
            fz[:, :, s * step:(s + 1) * step] = (v[s] @ fwd).view(b, w, step, ny, mz, 2).transpose(3, 4)

        for s in range(s_count):
            z_modes(s, fwd)
        for i, (spec, skip) in enumerate(zip(self.spectral, self.skip)):
            inv = spec.z_matrices(nz, x.dtype, x.device)[1]
            nxt = self.spectral[i + 1].z_matrices(nz, x.dtype, x.device)[0] if i + 1 < len(self.spectral) else None
            f = torch.view_as_real(spec.mix_y_last(torch.view_as_complex(fz)))
            f = f.view(b, w, s_count, step, mz, ny, 2).permute(2, 0, 1, 3, 5, 4, 6).contiguous().view(s_count, b, w, step, ny, 2 * mz)
            # the skip's bias is constant along z: add it to the z mode 0 (inverse weight 1/nz)
            f[..., 0] += nz * skip.bias.view(1, 1, w, 1, 1)
            wk = skip.weight.expand(b, -1, -1)
            for s in range(s_count):  # slab s of the output needs only slab s of the input: overwrite it
                torch.mm(f[s].view(-1, inv.shape[0]), inv, out=tmp.view(-1, nz))
                torch.ops.aten.gelu_(tmp.view(b, w, -1).baddbmm_(wk, v[s].view(b, w, -1)))
                v[s].copy_(tmp)
                if nxt is not None:
                    z_modes(s, nxt)
        del tmp
        out = x.new_empty(s_count, b, step, ny, nz)
        for s in range(s_count):
            h = torch.ops.aten.gelu_(pointwise(self.proj1, v[s]))
            out[s] = pointwise(self.proj2, h)[:, 0]
        return out.permute(1, 0, 2, 3, 4).reshape(b, nx, ny, nz)


def check_model_grid(resolution, cfg: FNOConfig | None = None, **kwargs) -> int:
    """``checks.check_resolution`` with the sizes of ``cfg`` (default: the shipped architecture's)."""
    c = FNOConfig() if cfg is None else cfg
    return check_resolution(resolution, c.width, c.proj_hidden, c.in_channels, **kwargs)
