"""Issue 14's speed bar: the shipped pipeline's time against the pipeline of the issue's day.

    python bench/baseline_ratio.py --resolution 64 128 --pairs 21 --out runs/ratio
    python bench/baseline_ratio.py --resolution 64 128 --pairs 15 --busy --out runs/ratio_busy

In one process, in turn: the shipped tensors with no area weights (``area_k`` 0) and no
refinement (the baseline: the pipeline when issue 14 was filed), the same with the area weights
only, and the shipped pipeline. Each reconstructs ``--points`` Poisson-disk points of generated
shape 7; the ratios are the medians of the per-turn ratios to the baseline, so a slow spell of the
machine touches both sides. ``--busy`` runs a CPU-bound process beside it (a busy laptop).
Writes ``OUT/ratio.md``.
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np
from timing import busy_core


def main() -> None:
    from npsr import Reconstructor
    from npsr.training.data import generated_mesh
    from npsr.synthetic.sampling import poisson_disk_sample

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=25000)
    ap.add_argument("--resolution", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--pairs", type=int, default=21)
    ap.add_argument("--busy", action="store_true", help="a CPU-bound process runs beside the timing")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    mesh = generated_mesh(7)
    mesh = mesh[0] if isinstance(mesh, tuple) else mesh
    p, n = poisson_disk_sample(mesh, a.points, np.random.default_rng(0), smooth_normals=False)
    ship = Reconstructor.load()
    area = Reconstructor.load()
    area.refine = False
    base = Reconstructor.load()
    base.cfg, base.area_k, base.refine = dataclasses.replace(base.cfg, area_k=0), 0, False
    runs = {"baseline": base, "area weights only": area, "shipped": ship}
    rows = []
    with busy_core(a.busy):
        for r in a.resolution:
            for rec in runs.values():  # warm-up
                rec.reconstruct(p, n, r)
            t = {k: [] for k in runs}
            for _ in range(a.pairs):
                for k, rec in runs.items():
                    s = time.perf_counter()
                    rec.reconstruct(p, n, r)
                    t[k].append(time.perf_counter() - s)
            b = np.array(t["baseline"])
            rows.append(f"| {r}³ | {np.median(b):.3f} | " + " | ".join(
                f"{np.median(t[k]):.3f} ({np.median(np.array(t[k]) / b):.3f}×)" for k in list(runs)[1:]) + " |")
            print(rows[-1], flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    head = (f"{a.points} points of generated shape 7, {a.pairs} turns{', beside a busy loop' if a.busy else ''}; "
            "median seconds, and the median per-turn ratio to the baseline\n\n"
            "| grid | baseline (s) | area weights only | shipped |\n|---|---|---|---|\n")
    (out / "ratio.md").write_text(head + "\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
