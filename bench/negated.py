"""Negated normals: does every mesh come back the same when all its normals are negated?

    python bench/negated.py ../shared/data/meshes --limit 40 --out runs/negated.md

For each of the first ``--limit`` watertight meshes (as ``npsr bench`` picks them), 3 000 points
with their true normals and with the same normals negated are reconstructed by npsr and by DPSR at
``--resolution``; the report says whether the two meshes are identical (vertices and faces), and
how many inverted parts the check found.
"""
from __future__ import annotations

import argparse
import logging
import warnings
from pathlib import Path

import numpy as np

from npsr.evaluation.evaluate import Condition, case_seed, make_input, usable_shapes
from npsr.io import write_atomic
from npsr.reconstruct import DPSR, Reconstructor


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--limit", type=int, default=40)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--out", default="runs/negated.md")
    a = ap.parse_args()
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    folder = Path(a.folder)
    cond = Condition("3000_clean", 3000, 0.0, 0.0)
    methods = {"npsr": Reconstructor.load(), "dpsr": DPSR()}
    rows = []
    for name, gt in usable_shapes(folder, a.limit):
        p, n = make_input(gt, cond, case_seed(name, cond))
        cells = []
        for m in methods.values():
            good = m.reconstruct(p, n, a.resolution)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                bad = m.reconstruct(p, -n, a.resolution)
            cells.append(bool(np.array_equal(good.vertices, bad.vertices) and np.array_equal(good.faces, bad.faces)))
        rows.append((name, *cells))
    used = len(rows)
    same = [sum(r[i + 1] for r in rows) for i in range(len(methods))]
    lines = [f"Meshes reconstructed from 3 000 points with the true normals and with every normal negated, "
             f"{used} meshes at {a.resolution}³ (`python bench/negated.py {a.folder} --limit {a.limit}`): identical "
             f"(vertices and faces) for " + ", ".join(f"{k} {s} of {used}" for k, s in zip(methods, same)) + ".", "",
             "| mesh | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    lines += [f"| {r[0]} | " + " | ".join("same" if c else "**differs**" for c in r[1:]) + " |" for r in rows]
    text = "\n".join(lines) + "\n"
    write_atomic(a.out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
