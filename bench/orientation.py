"""Orientation of estimated normals: the share that points the wrong way, and the time.

    python bench/orientation.py ../shared/data/meshes --limit 40 --out docs/orientation.md

For each of the first ``--limit`` watertight meshes (as ``npsr bench`` picks them) and each
condition (3 000 clean, 3 000 with noise 0.005, 10 000 clean points), the true normals are dropped,
normals are estimated and oriented by ``orientation.oriented_normals`` with each ``orient`` method
(virtual views, propagation), then checked for inverted parts (``fix_inverted``, as reconstruct
does), and the share of points whose normal points away from the true one is reported. The time
of the orientation is measured at 10 000 and 200 000 points on a generated shape.
``--names FILE`` takes the meshes listed in FILE instead (e.g. docs/tuning_split.txt).
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from npsr.data import generated_mesh
from npsr.evaluate import Condition, case_seed, make_input, usable_shapes
from npsr.io import write_atomic
from npsr.knn import knn
from npsr.defaults import ORIENT_METHODS
from npsr.orientation import fix_inverted, oriented_normals
from npsr.sampling import uniform_sample

CONDITIONS = (Condition("3000_clean", 3000, 0.0, 0.0), Condition("3000_noise0.005", 3000, 0.005, 0.0),
              Condition("10000_clean", 10000, 0.0, 0.0))


def coincident(points: np.ndarray, true_normals: np.ndarray, k: int = 16, offset: float = 0.05) -> np.ndarray:
    """(N,) mask of the points on coincident sheets of opposite true normals (touching faces of two
    bodies): a neighbour among the ``k`` nearest has the opposite normal (dot < -0.9) and lies within
    ``offset`` spacings of the point's tangent plane. x y z alone cannot tell such sheets' signs apart."""
    d, idx = knn(points, k=k + 1)
    spacing = np.median(d[:, 1])
    rel = points[idx[:, 1:]] - points[:, None]
    off = np.abs(np.einsum("nkj,nj->nk", rel, true_normals))
    opposite = np.einsum("nkj,nj->nk", true_normals[idx[:, 1:]], true_normals) < -0.9
    return (opposite & (off < offset * spacing)).any(axis=1)


def wrong_share(points: np.ndarray, true_normals: np.ndarray, orient: str) -> tuple[float, float]:
    """(share of all points, share of the points off coincident sheets) whose normal points the wrong way."""
    n = fix_inverted(points, oriented_normals(points, 16, orient=orient))[0]
    wrong = np.einsum("ni,ni->n", n, true_normals) < 0
    keep = ~coincident(points, true_normals)
    return float(wrong.mean()), float(wrong[keep].mean()) if keep.any() else 0.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--limit", type=int, default=40)
    ap.add_argument("--names", help="a file listing the meshes to use (paths under the folder), one a line")
    ap.add_argument("--out", default="docs/orientation.md")
    a = ap.parse_args()
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    folder = Path(a.folder)
    paths = [folder / line for line in Path(a.names).read_text().split()] if a.names else None
    shares = {(o, c.name): [] for o in ORIENT_METHODS for c in CONDITIONS}
    clear = {(o, c.name): [] for o in ORIENT_METHODS for c in CONDITIONS}
    used, sheets = 0, {}
    for name, gt in usable_shapes(folder, a.limit, paths):
        used += 1
        for c in CONDITIONS:
            p, n = make_input(gt, c, case_seed(name, c))
            sheets.setdefault(c.name, []).append(float(coincident(p, n).mean()))
            for o in ORIENT_METHODS:
                both, off_sheets = wrong_share(p, n, o)
                shares[o, c.name].append((name, both))
                clear[o, c.name].append((name, off_sheets))
    picked = f"--names {a.names}" if a.names else f"--limit {a.limit}"
    lines = [f"Share of estimated normals that point the wrong way after orientation and the inverted-part check, "
             f"{used} meshes (`python bench/orientation.py {a.folder} {picked}`).\n",
             "| orient | condition | median | mean | worst (mesh) | meshes over 10 % |", "|---|---|---|---|---|---|"]
    for (o, c), rows in shares.items():
        s = np.array([v for _, v in rows])
        worst = rows[int(np.argmax(s))]
        lines.append(f"| {o} | {c} | {np.median(s):.4f} | {s.mean():.4f} | {worst[1]:.3f} ({worst[0]}) | "
                     f"{(s > 0.1).sum()} |")
    lines += ["", "Meshes over 10 %:", ""]
    lines += [f"- {o}, {c}: " + ", ".join(f"{name} {v:.2f}" for name, v in rows if v > 0.1)
              for (o, c), rows in shares.items()]
    lines += ["", "The same share without the points on coincident sheets of opposite true normals (touching faces of "
              "two bodies, whose signs x y z cannot tell apart; `coincident`):", "",
              "| orient | condition | points on such sheets (mean share) | median | worst (mesh) | meshes over 10 % |",
              "|---|---|---|---|---|---|"]
    for (o, c), rows in clear.items():
        s = np.array([v for _, v in rows])
        worst = rows[int(np.argmax(s))]
        lines.append(f"| {o} | {c} | {np.mean(sheets[c]):.4f} | {np.median(s):.4f} | {worst[1]:.3f} ({worst[0]}) | "
                     f"{(s > 0.1).sum()} |")
    mesh, _, _ = generated_mesh(7)
    lines += ["", "Time of `oriented_normals` (estimation and orientation, k = 16) on generated shape 7, median of 3:", "",
              "| points | " + " | ".join(f"{o} (s)" for o in ORIENT_METHODS) + " |", "|---|" + "---|" * len(ORIENT_METHODS)]
    for count in (10_000, 200_000):
        p, _ = uniform_sample(mesh, count, np.random.default_rng(0))
        cells = []
        for o in ORIENT_METHODS:
            ts = []
            for _ in range(3):
                t = time.perf_counter()
                oriented_normals(p, 16, orient=o)
                ts.append(time.perf_counter() - t)
            cells.append(f"{np.median(ts):.2f}")
        lines.append(f"| {count} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    write_atomic(a.out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
