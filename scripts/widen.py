"""Widen trained FNO weights to more channels, keeping the function they compute (the start of a
capacity probe: configs/wide64.json, configs/widectl64.json; docs/results.md, "A wider network").

    python scripts/widen.py --width 24 --out runs/wide24_init.safetensors            # the shipped model
    python scripts/widen.py --width 24 --weights runs/x/model.safetensors --out runs/x24.safetensors

The new channels read the old ones through freshly initialised weights (halved), and nothing the
old channels or the projection compute reads the new ones (zeros), so the wide model's output
equals the narrow one's; training then grows the new channels from the gradients of their
outgoing weights. The script checks the equality on a random input before it writes.
"""
from __future__ import annotations

import argparse
import dataclasses

import torch

from npsr.models.fno import FNO3d
from npsr.models.weights import load_model, save_model


def widen(src: FNO3d, width: int, seed: int = 0) -> FNO3d:
    """A model of ``width`` channels (at least ``src``'s) that computes what ``src`` computes."""
    w0 = src.cfg.width
    if width < w0:
        raise SystemExit(f"--width {width} is narrower than the weights' {w0}")
    torch.manual_seed(seed)
    dst = FNO3d(dataclasses.replace(src.cfg, width=width))
    old, state = src.state_dict(), {}
    for k, fresh in dst.state_dict().items():
        t, o = fresh.clone() * 0.5, old[k]
        if k.startswith("spectral.") and k.endswith(".weight"):      # (in, out, modes...): old outputs ignore new inputs
            t[:w0, :w0], t[w0:, :w0] = o, 0
        elif k.startswith("skip.") and k.endswith(".weight"):        # (out, in)
            t[:w0, :w0], t[:w0, w0:] = o, 0
        elif (k.startswith("skip.") and k.endswith(".bias")) or k == "lift.bias":
            t[:w0], t[w0:] = o, 0
        elif k in ("lift.weight", "local.weight"):                   # (width, in): new rows read the inputs
            t[:w0] = o
        elif k == "proj1.weight":                                    # (hidden, width): the output ignores new channels
            t[:, :w0], t[:, w0:] = o, 0
        elif t.shape == o.shape:
            t = o.clone()
        else:
            raise SystemExit(f"cannot widen tensor {k} of shape {tuple(o.shape)}")
        state[k] = t
    dst.load_state_dict(state)
    return dst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, required=True)
    ap.add_argument("--weights", default=None, help="weights to widen (default: the shipped object model)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    src = load_model(a.weights)
    dst = widen(src, a.width)
    x = torch.randn(1, src.cfg.in_channels, 24, 24, 24, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        gap = float((src._forward_full(x) - dst._forward_full(x)).abs().max())
    if gap > 1e-5:
        raise SystemExit(f"the widened model differs from the weights by {gap:.3g}")
    save_model(dst, a.out)
    print(f"{a.out}: width {src.cfg.width} -> {a.width}, same output (max difference {gap:.1e})")


if __name__ == "__main__":
    main()
