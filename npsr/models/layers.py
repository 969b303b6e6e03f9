"""The spectral convolution layer of the FNO, kept apart from the model built from it.

Tensors are channels-first: (B, C, X, Y, Z), so that every FFT runs over contiguous
spatial axes and the pointwise layers are plain matrix products (no layout copies). The layer keeps frequencies
``-m..m-1`` on the x and y axes and ``0..m-1`` on the z axis of the real FFT
(``2m x 2m x m`` coefficients, the four "corners" of the original FNO code), and
multiplies them by a learned complex matrix per frequency.

``SpectralConv3d`` computes only what the kept modes need: the z axis is transformed
by a real matrix product with the ``m`` kept DFT rows (cheaper than a full FFT when
``m`` is small, and no zero-filled half spectrum on the way back); y is then FFT'd on
those modes only, x on the kept y modes only; the inverse runs the same way, so no
full-size spectrum is ever built.
``spectral_conv_reference`` is the plain version (full rfftn, zero-filled spectrum)
used by the tests.

Frequencies are integers in cycles per box, so a weight acts on the same physical
frequency at every grid size: the layer is resolution agnostic.
"""
from __future__ import annotations

import torch
from torch import nn


def _kept(n_axis: int, m: int) -> int:
    return min(m, n_axis // 2)


def _gather_axis(x: torch.Tensor, dim: int, m: int) -> torch.Tensor:
    """Keep the m lowest non-negative and m lowest negative frequencies along dim."""
    n = x.shape[dim]
    return torch.cat([x.narrow(dim, 0, m), x.narrow(dim, n - m, m)], dim=dim)


def _scatter_axis(x: torch.Tensor, dim: int, n: int) -> torch.Tensor:
    """Inverse of _gather_axis: zero-fill the middle of the axis back to length n."""
    m = x.shape[dim] // 2
    shape = list(x.shape)
    shape[dim] = n - 2 * m
    return torch.cat([x.narrow(dim, 0, m), x.new_zeros(shape), x.narrow(dim, m, m)], dim=dim)


def _weights_for(weight: torch.Tensor, mx: int, my: int, mz: int) -> torch.Tensor:
    """Slice a (Ci, Co, 2m, 2m, m) complex weight for a grid that keeps fewer modes."""
    m = weight.shape[-1]
    w = torch.cat([weight[:, :, :mx], weight[:, :, 2 * m - mx:]], dim=2) if mx < m else weight
    w = torch.cat([w[:, :, :, :my], w[:, :, :, 2 * m - my:]], dim=3) if my < m else w
    return w[..., :mz]


class _Bmm(torch.autograd.Function):
    """``torch.bmm`` whose backward makes the incoming gradient contiguous first.

    With a permuted gradient and thousands of tiny matrices, CPU bmm copies matrix by
    matrix; one contiguous copy of the whole gradient is far cheaper.
    """

    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(a, b)
        return torch.bmm(a, b)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        a, b = ctx.saved_tensors
        g = g.contiguous()
        ga = torch.bmm(g, b.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        gb = torch.bmm(a.transpose(1, 2), g) if ctx.needs_input_grad[1] else None
        return ga, gb


def _mode_matrices(w: torch.Tensor) -> torch.Tensor:
    """(Ci, Co, *F) complex weights -> (K, 2Ci, 2Co) real blocks [[Re w, Im w], [-Im w, Re w]]."""
    wr = torch.view_as_real(w).flatten(2, -2)                        # (Ci, Co, K, 2)
    re, im = wr[..., 0], wr[..., 1]
    m = torch.cat([torch.cat([re, im], dim=1), torch.cat([-im, re], dim=1)], dim=0)  # (2Ci, 2Co, K)
    return m.permute(2, 0, 1).contiguous()


def _mix_modes(f: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Per-frequency channel mixing, (B, Ci, *F) complex x (K, 2Ci, 2Co) blocks -> (B, Co, *F) complex.

    Computed as one real batched matmul over the K kept frequencies,
    ``[Re f, Im f] (K, B, 2Ci) @ m``: a complex einsum becomes K small complex products whose
    backward pass on CPU copies per frequency.
    """
    b, ci, *fs = f.shape
    co = m.shape[2] // 2
    fr = torch.view_as_real(f).flatten(2, -2)                        # (B, Ci, K, 2)
    a = torch.cat([fr[..., 0], fr[..., 1]], dim=1).permute(2, 0, 1)  # (K, B, 2Ci)
    out = _Bmm.apply(a.contiguous(), m).permute(1, 2, 0)             # (B, 2Co, K)
    return torch.complex(out[:, :co], out[:, co:]).unflatten(-1, fs)


_DFT_CACHE: dict = {}


def _dft_matrices(n: int, m: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Real matrices of the first m rfft modes of length n: forward (n, 2m), inverse (2m, n).

    Columns/rows interleave (real, imaginary), the layout of ``torch.view_as_real``. The
    inverse equals ``irfft(c, n)`` of the zero-padded spectrum: weights 1 for k = 0 and
    k = n/2, 2 otherwise, divided by n; the imaginary parts of k = 0 and n/2 drop out.
    """
    key = (n, m, dtype, device)
    if key not in _DFT_CACHE:
        with torch.inference_mode(False):  # normal tensors, usable later with autograd
            _DFT_CACHE[key] = _make_dft(n, m, dtype, device)
    return _DFT_CACHE[key]


def _make_dft(n: int, m: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    z = torch.arange(n, dtype=torch.float64)
    k = torch.arange(m, dtype=torch.float64)
    ang = 2 * torch.pi * z[:, None] * k[None, :] / n  # (n, m)
    fwd = torch.stack([torch.cos(ang), -torch.sin(ang)], dim=-1).reshape(n, 2 * m)
    a = torch.where((k == 0) | (2 * k == n), 1.0, 2.0) / n
    inv = torch.stack([a * torch.cos(ang), -a * torch.sin(ang)], dim=-1).reshape(n, 2 * m).T.contiguous()
    return fwd.to(device=device, dtype=dtype), inv.to(device=device, dtype=dtype)


class SpectralConv3d(nn.Module):
    """Spectral convolution: (B, Ci, X, Y, Z) -> (B, Co, X, Y, Z).

    Args:
        in_channels, out_channels: channel counts.
        modes: m, frequencies kept per axis with a full complex matrix each (+-m on x and y,
            0..m-1 on z).
    """

    def __init__(self, in_channels: int, out_channels: int, modes: int):
        super().__init__()
        self.in_channels, self.out_channels, self.modes = in_channels, out_channels, modes
        scale = 1.0 / (in_channels * out_channels)
        # stored as real (..., 2) so safetensors and every optimiser handle it
        self.weight = nn.Parameter(torch.rand(in_channels, out_channels, 2 * modes, 2 * modes, modes, 2).mul_(scale))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        nz = x.shape[-1]
        fwd, inv = self.z_matrices(nz, x.dtype, x.device)
        return self.mix(x @ fwd, nz) @ inv                           # (B, Co, X, Y, Z)

    def z_matrices(self, nz: int, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """The real DFT matrices of the kept z modes: forward (Z, 2mz) and inverse (2mz, Z)."""
        return _dft_matrices(nz, min(self.modes, nz // 2 + 1), dtype, device)

    def mix(self, fz: torch.Tensor, nz: int) -> torch.Tensor:
        """(B, Ci, X, Y, 2mz) z-transformed input -> (B, Co, X, Y, 2mz), ready for the inverse z matrix.

        The x and y transforms, the learned mixing and their inverses all run on the kept
        z modes only. ``forward`` is ``mix(x @ fwd) @ inv``; the model's inference path calls
        the three parts itself so that it can run the full-size ones slab by slab.
        """
        b, _, nx, ny, m2 = fz.shape
        mx, my, mz = _kept(nx, self.modes), _kept(ny, self.modes), m2 // 2
        m = self._mode_matrices(mx, my, mz)
        f = torch.view_as_complex(fz.unflatten(-1, (mz, 2)))         # (B, Ci, X, Y, mz)
        f = _gather_axis(torch.fft.fft(f, dim=3), 3, my)             # (B, Ci, X, 2my, mz)
        f = _gather_axis(torch.fft.fft(f, dim=2), 2, mx)             # (B, Ci, 2mx, 2my, mz)
        f = _mix_modes(f, m)                                         # (B, Co, 2mx, 2my, mz)
        f = torch.fft.ifft(_scatter_axis(f, 2, nx), dim=2)           # (B, Co, X, 2my, mz)
        f = torch.fft.ifft(_scatter_axis(f, 3, ny), dim=3)           # (B, Co, X, Y, mz)
        return torch.view_as_real(f).flatten(-2)

    def mix_y_last(self, f: torch.Tensor) -> torch.Tensor:
        """``mix`` on the complex z modes laid out (B, Ci, X, mz, Y), y last -> (B, Co, X, mz, Y): the
        same numbers, with the y transforms on contiguous lines (torch copies a strided axis to the
        last place first, which cost as much as the transform)."""
        b, _, nx, mz, ny = f.shape
        mx, my = _kept(nx, self.modes), _kept(ny, self.modes)
        m = self._mode_matrices(mx, my, mz)
        f = _gather_axis(torch.fft.fft(f, dim=4), 4, my)             # (B, Ci, X, mz, 2my)
        f = _gather_axis(torch.fft.fft(f, dim=2), 2, mx)             # (B, Ci, 2mx, mz, 2my)
        f = _mix_modes(f.transpose(3, 4), m)                         # (B, Co, 2mx, 2my, mz)
        f = torch.fft.ifft(_scatter_axis(f, 2, nx), dim=2)           # (B, Co, X, 2my, mz)
        return torch.fft.ifft(_scatter_axis(f.transpose(3, 4), 4, ny), dim=4)   # (B, Co, X, mz, Y)

    def _mode_matrices(self, mx: int, my: int, mz: int) -> torch.Tensor:
        """The real mixing blocks of the kept modes; cached while no gradient is wanted
        (until the weight changes), since building them costs more than a small grid's pass."""
        if torch.is_grad_enabled():
            return _mode_matrices(_weights_for(torch.view_as_complex(self.weight), mx, my, mz))
        key = (tuple((p._version, p.data_ptr()) for p in self.parameters()), mx, my, mz, self.weight.dtype,
               self.weight.device)
        cache = self.__dict__.get("_mode_cache")
        if cache is None or cache[0] != key:
            with torch.inference_mode(False), torch.no_grad():
                m = _mode_matrices(_weights_for(torch.view_as_complex(self.weight), mx, my, mz))
            self.__dict__["_mode_cache"] = cache = (key, m)
        return cache[1]

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, modes={self.modes}"


def spectral_conv_reference(x: torch.Tensor, weight: torch.Tensor, modes: int) -> torch.Tensor:
    """Slow reference: full rfftn, four corners, full zero-filled spectrum. Same shapes as SpectralConv3d.

    ``weight`` is real (Ci, Co, 2m, 2m, m, 2) or complex (Ci, Co, 2m, 2m, m).
    """
    b, ci, nx, ny, nz = x.shape
    w = weight if weight.is_complex() else torch.view_as_complex(weight)
    mx, my, mz = _kept(nx, modes), _kept(ny, modes), min(modes, nz // 2 + 1)
    w = _weights_for(w, mx, my, mz)
    f = torch.fft.rfftn(x, dim=(2, 3, 4))
    out = torch.zeros(b, w.shape[1], nx, ny, nz // 2 + 1, dtype=f.dtype)
    for sx, wx in ((slice(0, mx), slice(0, mx)), (slice(nx - mx, nx), slice(mx, 2 * mx))):
        for sy, wy in ((slice(0, my), slice(0, my)), (slice(ny - my, ny), slice(my, 2 * my))):
            out[:, :, sx, sy, :mz] = torch.einsum("bixyz,ioxyz->boxyz", f[:, :, sx, sy, :mz], w[:, :, wx, wy])
    return torch.fft.irfftn(out, s=(nx, ny, nz), dim=(2, 3, 4))
