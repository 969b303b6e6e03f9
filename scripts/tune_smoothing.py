"""Choose the smoothing rule sigma = max(a voxels, b x estimated noise) on a tuning split of meshes.

    python scripts/tune_smoothing.py MESH_ROOT NAMES.txt --weights W --out tune.csv

Step 1 reconstructs every (mesh, condition) at 128³ with each fixed sigma of a grid (box units,
``--sigmas`` in 1/64ths) and writes one row per run (resumable: rows already in ``--out`` are kept).
Step 2 scores every rule (a, b) of a grid by interpolating each case's Chamfer-L1 and F-score in
log sigma, and prints the rules ranked by the mean, over conditions, of CD-L1 relative to the best
rule. The default rule was chosen this way on 14 development meshes that the benchmark does not use.
"""
from __future__ import annotations

import argparse
import collections
import csv
import dataclasses
import logging
from pathlib import Path

import numpy as np

from npsr.evaluation.evaluate import Condition, case_seed, load_shape, make_input
from npsr.evaluation.metrics import compare_meshes
from npsr.field.grid import UnitBox
from npsr.normals.estimate import estimate_noise
from npsr.reconstruct import Reconstructor

CONDITIONS = [Condition("500_clean", 500), Condition("1000_clean", 1000), Condition("25000_clean", 25000),
              Condition("3000_noise0.005", 3000, 0.005), Condition("3000_noise0.025", 3000, 0.025)]


def sweep(root: Path, names: list[str], weights: str | None, sigmas: list[float], out: Path, resolution: int,
          threshold: str = "otsu") -> None:
    done = set()
    if out.exists():
        done = {(r[0], r[1], float(r[2])) for r in csv.reader(open(out))}
    rec = Reconstructor.load(weights)
    base = rec.cfg
    with open(out, "a", newline="") as f:
        w = csv.writer(f)
        for name in names:
            gt = load_shape(root / name)
            if gt is None:
                continue
            for c in CONDITIONS:
                p, n = make_input(gt, c, case_seed(name, c))
                noise = estimate_noise(UnitBox.fit(p, base.extent).forward(p))
                for s in sigmas:
                    if (name, c.name, s) in done:
                        continue
                    rec.cfg = dataclasses.replace(base, sigma=s / 64, sigma_voxels=0.0, sigma_noise=0.0)
                    sc = compare_meshes(rec.reconstruct(p, n, resolution, threshold), gt)
                    w.writerow([name, c.name, s, f"{noise:.5f}", f"{sc.chamfer_l1:.6f}", f"{sc.fscore[0.01]:.5f}",
                                f"{sc.normal_consistency:.5f}"])
                    f.flush()
                print(name, c.name, flush=True)


def fit(out: Path, resolution: int) -> None:
    cases: dict[tuple[str, str], dict[float, tuple[float, ...]]] = collections.defaultdict(dict)
    noise = {}
    for name, cond, s, nz, *scores in csv.reader(open(out)):  # CD-L1, F@1% and, in newer files, NC
        cases[(name, cond)][float(s)] = tuple(float(x) for x in scores)
        noise[(name, cond)] = float(nz)
    keys = [k for k, v in cases.items() if len(v) >= 3 and min(x[0] for x in v.values()) < 0.05]  # failures say nothing
    metrics = min(len(x) for k in keys for x in cases[k].values())

    def at(sig, table):
        ss = sorted(table)
        x = np.clip(np.log(sig), np.log(ss[0]), np.log(ss[-1]))
        return tuple(float(np.interp(x, np.log(ss), [table[s][i] for s in ss])) for i in range(metrics))

    conds = sorted({k[1] for k in keys})
    rules = []
    for a in (0.4, 0.5, 0.6, 0.7, 0.8, 1.0, 1.2):
        for b in (0.0, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0):
            per = {c: [at(max(a / resolution, b * noise[k]) * 64, cases[k]) for k in keys if k[1] == c] for c in conds}
            rules.append((a, b, *({c: np.mean([x[i] for x in v]) for c, v in per.items()} for i in range(metrics))))
    best = {c: min(r[2][c] for r in rules) for c in conds}
    rules.sort(key=lambda r: np.mean([r[2][c] / best[c] for c in conds]))
    label = "CD-L1 / F@1%" + (" / NC" if metrics > 2 else "")
    print(f"{len(keys)} cases; rules ranked (a voxels, b x noise), mean {label} per condition:")
    for a, b, *ms in rules[:10]:
        print(f"a {a:.1f} b {b:.2f} regret {np.mean([ms[0][c] / best[c] for c in conds]):.3f} "
              + " ".join(f"{c} " + "/".join(f"{m[c]:.4f}" for m in ms) for c in conds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root")
    ap.add_argument("names", help="a text file of mesh paths relative to root, one per line")
    ap.add_argument("--weights")
    ap.add_argument("--sigmas", default="0.25,0.35,0.5,0.75,1.0")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--threshold", default="points", help="the level (reconstruct's default; the first rule was chosen with otsu)")
    ap.add_argument("--out", default="tune_smoothing.csv")
    a = ap.parse_args()
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    sweep(Path(a.root), Path(a.names).read_text().split(), a.weights, [float(s) for s in a.sigmas.split(",")],
          Path(a.out), a.resolution, a.threshold)
    fit(Path(a.out), a.resolution)


if __name__ == "__main__":
    main()
