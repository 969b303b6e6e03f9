"""Fit points and normals to a target shape through npsr's differentiable occupancy.

As in Shape As Points' optimisation setting: the cloud is the unknown, the solver is fixed.
Start from points on a sphere with radial normals, and move points and normals by Adam so
that ``Reconstructor.occupancy`` matches the occupancy of a generated target shape.

    python examples/fit_occupancy.py --steps 200 --out fitted.ply
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from npsr import Reconstructor
from npsr.training.data import generated_mesh
from npsr.evaluation.metrics import volume_iou
from npsr.synthetic.occupancy import occupancy_from_sdf


def fit(target_seed: int = 3, points: int = 1000, resolution: int = 32, steps: int = 100, lr: float = 0.01,
        seed: int = 0):
    """Returns (the reconstructor, (N, 3) fitted points, (N, 3) normals, per-step losses, IoU at the start and end).

    The target is generated shape ``target_seed`` in the box frame (longest edge 0.8, centred),
    which is the frame ``occupancy`` normalises any cloud into.
    """
    torch.manual_seed(seed)
    _, sdf, _ = generated_mesh(target_seed)
    target = torch.as_tensor(occupancy_from_sdf(sdf, resolution, width=2.0 / resolution))
    rec = Reconstructor.load(device="cpu", denoise=0)
    d = torch.nn.functional.normalize(torch.randn(points, 3), dim=1)
    p = (0.4 * d).requires_grad_()
    n = d.clone().requires_grad_()
    opt = torch.optim.Adam([p, n], lr=lr)
    losses = []

    def iou() -> float:
        with torch.no_grad():
            return volume_iou(rec.occupancy(p, n, resolution).numpy() > 0.5, target.numpy() > 0.5)

    start = iou()
    for _ in range(steps):
        occ = rec.occupancy(p, n, resolution)
        loss = torch.nn.functional.mse_loss(occ, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return rec, p.detach(), torch.nn.functional.normalize(n.detach(), dim=1), losses, start, iou()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--out", help="write the mesh of the fitted cloud here")
    a = ap.parse_args()
    rec, p, n, losses, start, end = fit(points=a.points, resolution=a.resolution, steps=a.steps)
    print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f}; IoU with the target {start:.3f} -> {end:.3f}")
    if a.out:
        from npsr.io import write_mesh
        write_mesh(rec.reconstruct(p.numpy().astype(np.float64), n.numpy().astype(np.float64), 64), a.out)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
