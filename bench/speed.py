"""Per-stage timing of npsr beside Open3D screened Poisson, on one cloud, in one run.

    python bench/speed.py --points 25000 --resolution 32 64 128 256 --repeats 5 --out runs/speed

Stages: denoising along the normals (the model's passes), rasterise (splat + spectral divergence
+ DPSR channel), FNO, the threshold through the points (the default; with the normals),
marching cubes (with mesh building); the whole ``reconstruct`` call; Open3D screened
Poisson at depth log2(resolution). Medians of ``--repeats`` runs after a warm-up.
Writes ``speed.md`` (a table) and ``speed.png`` (time against resolution).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np
import torch
from timing import median_seconds


def main() -> None:
    from npsr import Reconstructor
    from npsr.field.denoise import denoise
    from npsr.synthetic.generated import generated_mesh
    from npsr.meshing.extract import extract_mesh, threshold
    from npsr.models.features import make_inputs
    from npsr.field.grid import UnitBox
    from npsr.synthetic.sampling import poisson_disk_sample

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=25000)
    ap.add_argument("--resolution", type=int, nargs="+", default=[32, 64, 128, 256])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="runs/speed")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    mesh, _, _ = generated_mesh(7)
    p, n = poisson_disk_sample(mesh, a.points, np.random.default_rng(0))
    rec = Reconstructor.load(device="cpu")
    box = UnitBox.fit(p, rec.extent)
    pt = torch.as_tensor(box.forward(p), dtype=torch.float32)
    nt = torch.as_tensor(n, dtype=torch.float32)
    try:
        from npsr.methods.baselines import ScreenedPoisson
        spsr = ScreenedPoisson()
    except Exception:  # Open3D missing
        spsr = None
    rows = []
    for r in a.resolution:
        with torch.inference_mode():
            x = make_inputs(pt, nt, r, rec.cfg)
            occ = rec.model(x)[0].numpy()
            row = {"resolution": r,
                   "rasterise": median_seconds(lambda: make_inputs(pt, nt, r, rec.cfg), a.repeats),
                   "fno": median_seconds(lambda: rec.model(x), a.repeats)}
        row["denoise"] = median_seconds(lambda: denoise(pt, nt, rec.denoise), a.repeats)
        pn, nn = pt.numpy(), nt.numpy()
        row["threshold"] = median_seconds(lambda: threshold(occ, "points", pn, nn), a.repeats)
        lvl = threshold(occ, "points", pn, nn)
        row["marching_cubes"] = median_seconds(lambda: extract_mesh(occ, level=lvl), a.repeats)
        row["reconstruct"] = median_seconds(lambda: rec.reconstruct(p, n, r), a.repeats)
        row["open3d_spsr"] = median_seconds(lambda: spsr.reconstruct(p, n, r), a.repeats) if spsr else float("nan")
        row["depth"] = int(round(math.log2(r)))
        rows.append(row)
        print(row, flush=True)
    lines = [f"{a.points} points, torch {torch.__version__}, {torch.get_num_threads()} threads; medians of {a.repeats} runs (s)\n",
             "| resolution | denoise | rasterise | FNO | points threshold | marching cubes | whole reconstruct | Open3D SPSR (depth) | ratio |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['resolution']} | {r['denoise']:.3f} | {r['rasterise']:.3f} | {r['fno']:.3f} | {r['threshold']:.3f} | "
                     f"{r['marching_cubes']:.3f} | {r['reconstruct']:.3f} | {r['open3d_spsr']:.3f} ({r['depth']}) | "
                     f"{r['reconstruct'] / r['open3d_spsr']:.2f} |")
    (out / "speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    res = [r["resolution"] for r in rows]
    for k in ("rasterise", "fno", "marching_cubes", "reconstruct", "open3d_spsr"):
        ax.plot(res, [r[k] for r in rows], marker="o", label=k)
    ax.set_xscale("log", base=2), ax.set_yscale("log"), ax.set_xlabel("resolution"), ax.set_ylabel("seconds")
    ax.legend(), ax.grid(True, alpha=0.3), fig.tight_layout(), fig.savefig(out / "speed.png", dpi=120)


if __name__ == "__main__":
    main()
