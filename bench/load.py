"""Time under load, as users run it: npsr against screened Poisson on real clouds, idle and beside a
competing CPU-bound process, in one run.

    python bench/load.py ../shared/data/meshes --meshes cad/fuze.obj abc/abc4.stl cad/ballA.off --out runs/load.md

Each mesh gives 25 000 points (Poisson-disk, face normals, as ``npsr bench`` samples them). For each
cloud, in the same run: npsr's ``reconstruct`` at 128³ with ``threads="auto"`` (the default) and with
torch's own thread count (the old behaviour), and Open3D's screened Poisson at depth 7; medians of
``--repeats`` after a warm-up. Then the same with one competing process (a pure-Python busy loop)
holding a core. The table gives each time and the ratio npsr / screened Poisson, idle and loaded.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np
import torch
from timing import busy_core, median_seconds


def _times(rec, spsr, p, n, res: int, repeats: int) -> dict[str, float]:
    out = {}
    rec.threads = "auto"
    out["npsr_auto"] = median_seconds(lambda: rec.reconstruct(p, n, res), repeats)
    rec.threads = None
    out["npsr_fixed"] = median_seconds(lambda: rec.reconstruct(p, n, res), repeats)
    rec.threads = "auto"
    out["spsr"] = median_seconds(lambda: spsr.reconstruct(p, n, res), repeats)
    return out


def main() -> None:
    from npsr import Reconstructor
    from npsr.methods.baselines import ScreenedPoisson
    from npsr.evaluation.evaluate import Condition, case_seed, load_shape, make_input
    from npsr.io import write_atomic

    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--meshes", nargs="+", required=True)
    ap.add_argument("--points", type=int, default=25000)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="runs/load.md")
    a = ap.parse_args()
    rec, spsr = Reconstructor.load(device="cpu"), ScreenedPoisson()
    cond = Condition(f"{a.points}_clean", a.points, 0.0, 0.0)
    clouds = {}
    for m in a.meshes:
        gt = load_shape(Path(a.folder) / m)
        clouds[m] = make_input(gt, cond, case_seed(m, cond))
    rows = {}
    for state in ("idle", "loaded"):
        with busy_core(state == "loaded"):
            for m, (p, n) in clouds.items():
                rows[(m, state)] = _times(rec, spsr, np.asarray(p), np.asarray(n), a.resolution, a.repeats)
                print(m, state, rows[(m, state)], flush=True)
    lines = [f"{a.points} points at {a.resolution}³ (screened Poisson at depth {a.resolution.bit_length() - 1}); "
             f"torch {torch.__version__}, torch threads {torch.get_num_threads()}; medians of {a.repeats} (s). "
             f"`auto`: `threads=\"auto\"` (the default); `fixed`: torch's own count. Loaded: one busy process.\n",
             "| cloud | state | npsr auto | npsr fixed | screened Poisson | ratio auto | ratio fixed |",
             "|---|---|---|---|---|---|---|"]
    for (m, state), r in rows.items():
        lines.append(f"| {m} | {state} | {r['npsr_auto']:.3f} | {r['npsr_fixed']:.3f} | {r['spsr']:.3f} | "
                     f"{r['npsr_auto'] / r['spsr']:.2f} | {r['npsr_fixed'] / r['spsr']:.2f} |")
    lines += ["", "| cloud | loaded ratio / idle ratio, auto | the same, fixed |", "|---|---|---|"]
    for m in clouds:
        i, l_ = rows[(m, "idle")], rows[(m, "loaded")]
        lines.append(f"| {m} | {(l_['npsr_auto'] / l_['spsr']) / (i['npsr_auto'] / i['spsr']):.2f} | "
                     f"{(l_['npsr_fixed'] / l_['spsr']) / (i['npsr_fixed'] / i['spsr']):.2f} |")
    text = "\n".join(lines) + "\n"
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
