"""How the time grows: against the point count and against the resolution, for npsr, DPSR (with
npsr's denoising) and Open3D's screened Poisson, in one run.

    python bench/scaling.py --out runs/speed

Clouds are Poisson-disk samples (face normals) of generated shape 7 (a point count above the samples
drawn is reached by uniform area sampling). Points: 1k .. 2M at 128³ (screened Poisson at depth 7);
resolution: 32 .. 256 (depth log2 r) at 25k points. Medians of ``--repeats`` after a warm-up (one
run past 10 s). The peak RSS of one 128³ npsr run of the largest cloud is measured in a fresh
process. Writes ``scaling.md`` and ``scaling.png``.
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np
import torch
from timing import median_seconds

POINTS = (1_000, 10_000, 100_000, 1_000_000, 2_000_000)
RESOLUTIONS = (32, 64, 128, 256)


def _cloud(count: int):
    from npsr.synthetic.generated import generated_mesh
    from npsr.synthetic.sampling import uniform_sample
    mesh, _, _ = generated_mesh(7)
    return uniform_sample(mesh, count, np.random.default_rng(0), smooth_normals=True)


PEAK = """
import resource, sys
import npsr
import numpy as np
sys.path.insert(0, {root!r})
from scaling import _cloud
from npsr import Reconstructor
p, n = _cloud({count})
rec = Reconstructor.load(device="cpu")
rec.reconstruct(p, n, 128)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def main() -> None:
    from npsr.io import write_atomic
    from npsr.methods import make_method
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="runs/speed")
    ap.add_argument("--points", type=int, nargs="+", default=list(POINTS))
    ap.add_argument("--resolution", type=int, nargs="+", default=list(RESOLUTIONS))
    a = ap.parse_args()
    methods = {m: make_method(m) for m in ("npsr", "dpsr_denoise", "spsr")}
    by_points, by_res = {}, {}
    for count in a.points:
        p, n = _cloud(count)
        by_points[count] = {m: median_seconds(lambda: f.reconstruct(p, n, 128), a.repeats, once_after=10) for m, f in methods.items()}
        print(count, by_points[count], flush=True)
    p, n = _cloud(25_000)
    for r in a.resolution:
        by_res[r] = {m: median_seconds(lambda: f.reconstruct(p, n, r), a.repeats, once_after=10) for m, f in methods.items()}
        print(r, by_res[r], flush=True)
    root = str(Path(__file__).resolve().parent)  # bench/, so that the snippet imports this file as scaling
    big = max(a.points)
    rss = subprocess.run([sys.executable, "-c", PEAK.format(root=root, count=big)], capture_output=True, text=True)
    peak = int(rss.stdout.split()[-1]) / 2**20 if rss.returncode == 0 else float("nan")
    lines = [f"torch {torch.__version__}, {torch.get_num_threads()} threads, generated shape 7; medians of "
             f"{a.repeats} (s). `dpsr_denoise` is the classical solver with npsr's denoising; `spsr` is Open3D's "
             "screened Poisson at depth log2(resolution).\n",
             "| points (128³) | npsr | dpsr_denoise | spsr | npsr / spsr |", "|---|---|---|---|---|"]
    lines += [f"| {c:,} | {t['npsr']:.2f} | {t['dpsr_denoise']:.2f} | {t['spsr']:.2f} | {t['npsr'] / t['spsr']:.2f} |"
              for c, t in by_points.items()]
    lines += ["", "| resolution (25k points) | npsr | dpsr_denoise | spsr (depth) | npsr / spsr |", "|---|---|---|---|---|"]
    lines += [f"| {r} | {t['npsr']:.2f} | {t['dpsr_denoise']:.2f} | {t['spsr']:.2f} ({int(math.log2(r))}) | "
              f"{t['npsr'] / t['spsr']:.2f} |" for r, t in by_res.items()]
    lines += ["", f"Peak RSS of one npsr run of {big:,} points at 128³ (a fresh process, reading excluded): {peak:.2f} GiB."]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "scaling.md", ("\n".join(lines) + "\n").encode())
    import io
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, data, label in ((axes[0], by_points, "points (128³)"), (axes[1], by_res, "resolution (25k points)")):
        xs = list(data)
        for m in methods:
            ax.plot(xs, [data[x][m] for x in xs], marker="o", label=m)
        ax.set_xscale("log"), ax.set_yscale("log"), ax.set_xlabel(label), ax.set_ylabel("seconds")
        ax.grid(True, alpha=0.3), ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    write_atomic(out / "scaling.png", buf.getvalue())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
