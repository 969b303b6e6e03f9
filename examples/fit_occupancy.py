"""Fit points and normals to a target shape through npsr's differentiable occupancy.

As in Shape As Points' optimisation setting: the cloud is the unknown, the solver is fixed.
Start from points on a sphere with radial normals, and move points and normals by Adam so
that ``Reconstructor.occupancy`` matches the occupancy of a generated target shape.

    python examples/fit_occupancy.py --steps 200 --out fitted.ply

About 1 s a step at 32^3 on a laptop CPU; a progress bar shows the loss as it goes.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from tqdm import tqdm

from npsr import Reconstructor
from npsr.evaluation.metrics import volume_iou
from npsr.field.grid import normalize_torch
from npsr.synthetic.occupancy import occupancy_from_sdf
from npsr.synthetic.generated import generated_mesh


def fit(target_seed: int = 3, points: int = 1000, resolution: int = 32, steps: int = 100, lr: float = 0.01,
        seed: int = 0, centre=(0.0, 0.0, 0.0), progress: bool = False):
    """Returns (the reconstructor, (N, 3) fitted points, (N, 3) normals, per-step losses, IoU at the start and end).

    The target is generated shape ``target_seed`` in the box frame (centred, longest edge the
    model's extent, 0.8). ``occupancy`` reads any cloud in its own such box, so the cloud's own
    scale and place are free while it is fitted; the points returned are mapped into that box, the
    target's coordinates, where their mesh lies on the target's. The start is a sphere of radius 0.4
    around ``centre`` (anywhere: the fit is the same). ``progress``: a bar on stderr.
    """
    torch.manual_seed(seed)
    rec = Reconstructor.load(device="cpu", denoise=0)
    _, sdf, _ = generated_mesh(target_seed, extent=rec.extent)
    target = torch.as_tensor(occupancy_from_sdf(sdf, resolution, width=2.0 / resolution))
    d = torch.nn.functional.normalize(torch.randn(points, 3), dim=1)
    p = (0.4 * d + torch.as_tensor(centre, dtype=torch.float32)).requires_grad_()
    n = d.clone().requires_grad_()
    opt = torch.optim.Adam([p, n], lr=lr)
    losses = []

    def iou() -> float:
        with torch.no_grad():
            return volume_iou(rec.occupancy(p, n, resolution).numpy() > 0.5, target.numpy() > 0.5)

    start = iou()
    bar = tqdm(range(steps), desc="fit", unit="step", disable=not progress, dynamic_ncols=True)
    for _ in bar:
        occ = rec.occupancy(p, n, resolution)
        loss = torch.nn.functional.mse_loss(occ, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    end = iou()
    with torch.no_grad():
        boxed = normalize_torch(p.detach(), rec.extent)  # the frame occupancy read the cloud in: the target's
    return rec, boxed, torch.nn.functional.normalize(n.detach(), dim=1), losses, start, end


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200, help="Adam steps (default 200)")
    ap.add_argument("--points", type=int, default=1000, help="points of the fitted cloud (default 1000)")
    ap.add_argument("--resolution", type=int, default=32, help="grid of the occupancy being fitted (default 32)")
    ap.add_argument("--target", type=int, default=3, help="seed of the generated target shape (default 3)")
    ap.add_argument("--mesh-resolution", type=int, default=64, help="grid of the mesh written with --out (default 64)")
    ap.add_argument("--out", help="write the mesh of the fitted cloud here, in the target's coordinates")
    a = ap.parse_args()
    rec, p, n, losses, start, end = fit(a.target, points=a.points, resolution=a.resolution, steps=a.steps, progress=True)
    print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f}; IoU with the target {start:.3f} -> {end:.3f}")
    if a.out:
        from npsr.common.progress import Stages
        from npsr.io import write_mesh
        with Stages(True) as stage:
            mesh = rec.reconstruct(p.numpy().astype(np.float64), n.numpy().astype(np.float64), a.mesh_resolution, progress=stage)
        write_mesh(mesh, a.out)
        target = generated_mesh(a.target, extent=rec.extent)[0]
        print(f"wrote {a.out}: bounds {np.round(mesh.bounds, 3).tolist()}, the target's {np.round(target.bounds, 3).tolist()}")


if __name__ == "__main__":
    main()
