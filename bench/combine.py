"""Three ways to combine the network with a second grid or with the classical field at inference.

    npsr bench ../shared/data/meshes --limit 40 --points 500 1000 25000 --noise 0 --resolution 128 --method npsr dpsr_denoise --out runs/combine_clean
    python bench/combine.py ../shared/data/meshes --points 500 1000 25000 --out runs/combine_clean

Each variant is the shipped model and pipeline (denoising, points threshold, marching cubes) with
one change in the field it cuts, at the grid n (128 above):

- ``npsr_twogrid``: the network runs at n/2 only. Its output, trilinearly upsampled, gets the
  classical detail that the coarse grid misses: ``up(N_c) + s (chi_n - up(chi_c))``, chi the DPSR
  input channel, s the slope of N_c against chi_c over the voxels near the surface. A seventh of
  the network's cost at n.
- ``npsr_lowblend``: the network at n, with its lowest frequencies (those of the n/2 grid) taken
  from the network run at n/2, where it was trained: ``N_n - up(down(N_n)) + up(N_c)``.
- ``npsr_flip2``, ``npsr_flip8``: the mean of the network's outputs over mirror images of the
  cloud (the identity and the point reflection; or all 8 sign changes of the axes), each
  mirrored back. The box is centred and the grid cell-centred, so a mirror maps voxels onto
  voxels. DPSR is mirror-symmetric, so this measures the network's own variance; it costs 2 or 8
  network passes.
- ``npsr_hybrid``: which voxels are inside comes from the network (cut at its own points level);
  where the surface crosses each voxel edge comes from the DPSR channel: marching cubes at 0 on
  ``sign(N_n - level) * |chi_n|``. Applied to DPSR itself, this is DPSR unchanged.

Rows go to ``OUT/results.csv`` in ``npsr bench``'s format (shapes and seeds as it picks them), so
``npsr bench`` rows for npsr and dpsr_denoise in the same folder give the comparison; the means are
written to ``OUT/summary.md``. experiments/2026-12-17.md ("Combining grids at inference") has the figures.

    python bench/combine.py --gallery runs/combine --meshes ../shared/data/meshes/cad/fuze.obj ...

draws the sphere, torus and box of ``bench/gallery.py`` and the given meshes at 25 000 clean points
and 3 000 with noise 0.005 and 0.025, as npsr / the variants / dpsr_denoise / the truth, into
``OUT/gallery.png``, with the median face-normal angles in ``OUT/smoothness.md``.
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import torch
import torch.nn.functional as F

from npsr.evaluation.bench import conditions
from npsr.evaluation.evaluate import append_row, case_seed, make_input, open_results, summarise, usable_shapes, write_report
from npsr.meshing.extract import threshold
from npsr.models.features import make_inputs
from npsr.evaluation.metrics import compare_meshes
from npsr.reconstruct import Reconstructor

VARIANTS = ("npsr_twogrid", "npsr_lowblend", "npsr_hybrid", "npsr_flip2", "npsr_flip8")
FLIPS = {"npsr_flip2": ((), (0, 1, 2)),
         "npsr_flip8": tuple(tuple(a for a in range(3) if m >> a & 1) for m in range(8))}
NEAR = 1.0  # voxels near the surface for the slope: |chi_c| under this multiple of its median


def _up(t: torch.Tensor, n: int) -> torch.Tensor:
    """(B, c, c, c) -> (B, n, n, n), trilinear on the cell-centred grid."""
    return F.interpolate(t[:, None], size=(n, n, n), mode="trilinear", align_corners=False)[:, 0]


class Combined(Reconstructor):
    """The shipped reconstructor with the field of one ``variant``."""

    variant = "npsr_twogrid"

    def level(self, field, threshold_name):
        return 0.0 if self.variant == "npsr_hybrid" else None

    def _solve(self, p, n, r, progress, neighbours=None):  # the flips and grids move the points: own queries
        k = self.cfg.dpsr_index
        if self.variant in FLIPS:  # the mean over mirror images of the cloud, each output mirrored back
            out = 0
            for axes in FLIPS[self.variant]:
                s = torch.ones(3)
                s[list(axes)] = -1
                f = self.model(make_inputs(p * s, n * s, r, self.cfg))
                out = out + (f.flip([a + 1 for a in axes]) if axes else f)
            return out / len(FLIPS[self.variant])
        x = make_inputs(p, n, r, self.cfg)
        if self.variant == "npsr_hybrid":
            f = self.model(x)
            lv = threshold(f[0].numpy(), "points", p.numpy(), n.numpy())
            mag = x[:, k].abs() + 1e-6  # strictly signed: the network's inside is exactly the mesh's inside
            return torch.where(f > lv, mag, -mag)
        xc = make_inputs(p, n, r // 2, self.cfg)
        nc = self.model(xc)
        if self.variant == "npsr_lowblend":
            f = self.model(x)
            return f + _up(nc, r) - _up(F.avg_pool3d(f[:, None], 2)[:, 0], r)
        chic = xc[:, k]
        near = chic.abs() < NEAR * chic.abs().median()
        a, b = chic[near], nc[near]
        slope = float(((a - a.mean()) * (b - b.mean())).sum() / ((a - a.mean()) ** 2).sum())
        return _up(nc, r) + slope * (x[:, k] - _up(chic, r))


def gallery(out: Path, meshes: list[str], variants: list[str], resolution: int, size: int = 224) -> None:
    """The picture grid and the smoothness table described in the module docstring."""
    from gallery import draw_grid, made_shapes
    from npsr.evaluation.evaluate import Condition
    from npsr.io import write_atomic
    from npsr.reconstruct import DPSR
    conds = (Condition("25000_clean", 25000, 0.0, 0.0), Condition("3000_noise0.005", 3000, 0.005, 0.0),
             Condition("3000_noise0.025", 3000, 0.025, 0.0))
    shapes = made_shapes(meshes)
    methods = {"npsr": Reconstructor.load(device="cpu")}
    for v in variants:
        methods[v] = Combined.load(device="cpu")
        methods[v].variant = v
    methods["dpsr_denoise"] = DPSR(denoise=3)
    png, table = draw_grid(shapes, conds, methods, resolution, size)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "gallery.png", png)
    write_atomic(out / "smoothness.md", (f"Median angle (degrees) between output face normals and the true normals, "
                                         f"{resolution}³ (`python bench/combine.py --gallery {out} --meshes "
                                         f"{' '.join(meshes)}`).\n\n" + "\n".join(table) + "\n").encode())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", nargs="?")
    ap.add_argument("--gallery", metavar="OUT", help="draw the picture grid into OUT instead of scoring")
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--limit", type=int, default=40)
    ap.add_argument("--points", type=int, nargs="+", default=[500, 1000, 25000])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0])
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--out")
    a = ap.parse_args()
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    if a.gallery:
        return gallery(Path(a.gallery), a.meshes, a.variants, a.resolution)
    if not (a.folder and a.out):
        ap.error("scoring needs a folder and --out")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    recs = {}
    for v in a.variants:
        recs[v] = Combined.load(device="cpu")
        recs[v].variant = v
    done, f = open_results(out / "results.csv")
    with f:
        for name, gt in usable_shapes(a.folder, a.limit):
            for cond in conditions(a.points, a.noise):
                pts = nrm = None
                for v, rec in recs.items():
                    if (name, cond.name, v, str(a.resolution)) in done:
                        continue
                    if pts is None:
                        pts, nrm = make_input(gt, cond, case_seed(name, cond))
                    t = time.perf_counter()
                    mesh = rec.reconstruct(pts, nrm, a.resolution)
                    dt = time.perf_counter() - t
                    s = compare_meshes(mesh, gt)
                    append_row(f, {"shape": name, "condition": cond.name, "method": v, "resolution": a.resolution,
                                   "chamfer_l1": f"{s.chamfer_l1:.6f}", "fscore@0.01": f"{s.fscore[0.01]:.5f}",
                                   "fscore@0.015": f"{s.fscore[0.015]:.5f}", "fscore@0.02": f"{s.fscore[0.02]:.5f}",
                                   "normal_consistency": f"{s.normal_consistency:.5f}",
                                   "watertight": bool(mesh.is_watertight), "seconds": f"{dt:.3f}"})
    summary = summarise(out / "results.csv")
    write_report(out, "summary.md", summary)
    print(summary)


if __name__ == "__main__":
    main()
