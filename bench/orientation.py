"""Orientation of estimated normals: the share that points the wrong way, and the time.

    python bench/orientation.py ../shared/data/meshes --limit 40 --out docs/orientation.md

For each of the first ``--limit`` watertight meshes (as ``npsr bench`` picks them) and each
condition (3 000 clean, 3 000 with noise 0.005, 10 000 clean points), the true normals are dropped,
normals are estimated and oriented by ``orientation.oriented_normals`` with each ``orient`` method
(virtual views, propagation), then checked for inverted parts (``fix_inverted``, as reconstruct
does), and the share of points whose normal points away from the true one is reported. The time
of the orientation is measured at 10 000 and 200 000 points on a generated shape, as the CLI runs
it (``threads="auto"``), alone and beside a busy loop.

Two references say which flips no method could avoid. The nearest-surface oracle gives each
point the true normal of the surface nearest to it (of 400 000 samples of the truth): where noise
carries a point across the midplane of a thin wall, that is the other side's normal, and its share
is a floor for any method working from x y z. Points on faces inside another body (overlapping
bodies: the truth's winding number just outside the face, at the noise-free position, exceeds 1/2)
lie inside the solid, which no view reaches and no reconstruction of the union keeps. The last table
reports the share wrong among the points that are neither (``excess``).
``--names FILE`` takes the meshes listed in FILE instead (e.g. docs/tuning_split.txt).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from npsr.synthetic.generated import generated_mesh
from npsr.evaluation.evaluate import Condition, case_seed, make_input, usable_shapes
from npsr.io import write_atomic
from npsr.common.knn import knn, nearest
from npsr.evaluation.metrics import winding_numbers
from npsr.common.defaults import ORIENT_METHODS
from npsr.normals.orientation import fix_inverted, oriented_normals
from npsr.synthetic.sampling import uniform_sample
from npsr.common.threads import limited_threads
from timing import busy_core, median_seconds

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


ORACLE_SAMPLES = 400_000


def oracle_wrong(samples: tuple[np.ndarray, np.ndarray], points: np.ndarray, true_normals: np.ndarray) -> np.ndarray:
    """(N,) mask of the points that the nearest-surface oracle signs wrongly: the face normal at the
    nearest of the truth's (S, 3) ``samples`` (points, normals) points against the point's own true normal."""
    q, qn = samples
    return np.einsum("ni,ni->n", qn[nearest(q, points)], true_normals) < 0


def interior(gt, clean: np.ndarray, true_normals: np.ndarray, bodies: int, offset: float = 0.002) -> np.ndarray:
    """(N,) mask of the noise-free points on faces inside another body of ``gt`` (winding number
    ``offset`` outside them over 1/2). A mesh of one body (``bodies``: how many ``gt`` has) has none:
    its faces are its boundary."""
    if bodies <= 1:
        return np.zeros(len(clean), dtype=bool)
    return winding_numbers(gt, clean + offset * true_normals) > 0.5


def wrong_mask(points: np.ndarray, true_normals: np.ndarray, orient: str) -> np.ndarray:
    """(N,) mask of the points whose oriented normal (then ``fix_inverted``) points the wrong way."""
    n = fix_inverted(points, oriented_normals(points, 16, orient=orient))[0]
    return np.einsum("ni,ni->n", n, true_normals) < 0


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
    excess = {(o, c.name): [] for o in ORIENT_METHODS for c in CONDITIONS}
    used, sheets, floors = 0, {}, {}
    for name, gt in usable_shapes(folder, a.limit, paths):
        used += 1
        samples = uniform_sample(gt, ORACLE_SAMPLES, np.random.default_rng(1))
        bodies = len(gt.split(only_watertight=False))
        for c in CONDITIONS:
            p, n, clean = make_input(gt, c, case_seed(name, c), with_clean=True)
            on_sheet = coincident(p, n)
            flips = oracle_wrong(samples, p, n)
            unavoidable = flips | interior(gt, clean, n, bodies)
            sheets.setdefault(c.name, []).append(float(on_sheet.mean()))
            floors.setdefault(c.name, []).append((name, float(flips.mean()), float(unavoidable.mean())))
            for o in ORIENT_METHODS:
                wrong = wrong_mask(p, n, o)
                shares[o, c.name].append((name, float(wrong.mean())))
                clear[o, c.name].append((name, float(wrong[~on_sheet].mean()) if (~on_sheet).any() else 0.0))
                excess[o, c.name].append((name, float(wrong[~unavoidable].mean()) if (~unavoidable).any() else 0.0))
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
    lines += ["", "The nearest-surface oracle's share (a floor for any method) and the share wrong among the points "
              "neither it nor a view could sign (off the oracle's flips and off faces inside another body; `excess`):", "",
              "| condition | oracle: median | oracle: worst (mesh) | oracle or interior: worst (mesh) |", "|---|---|---|---|"]
    for c, rows in floors.items():
        o, u = np.array([v[1] for v in rows]), np.array([v[2] for v in rows])
        lines.append(f"| {c} | {np.median(o):.4f} | {o.max():.3f} ({rows[int(o.argmax())][0]}) | "
                     f"{u.max():.3f} ({rows[int(u.argmax())][0]}) |")
    lines += ["", "| orient | condition | excess: median | mean | worst (mesh) | meshes over 10 % |", "|---|---|---|---|---|---|"]
    for (o, c), rows in excess.items():
        s = np.array([v for _, v in rows])
        worst = rows[int(np.argmax(s))]
        lines.append(f"| {o} | {c} | {np.median(s):.4f} | {s.mean():.4f} | {worst[1]:.3f} ({worst[0]}) | {(s > 0.1).sum()} |")
    lines += ["", "Meshes whose excess is over 5 %:", ""]
    lines += [f"- {o}, {c}: " + (", ".join(f"{name} {v:.3f}" for name, v in rows if v > 0.05) or "none")
              for (o, c), rows in excess.items()]
    mesh, _, _ = generated_mesh(7)
    runs = [(o, "learned") for o in ORIENT_METHODS] + [(ORIENT_METHODS[0], "pca")]
    lines += ["", "Time of `oriented_normals` (estimation, orientation, sharpening; k = 16) on generated shape 7, "
              "median of 3 after a warm-up, with torch's threads as the CLI sets them (`threads=\"auto\"`), "
              "alone and beside a busy loop holding one core:", "",
              "| points | state | " + " | ".join(f"{o}, {e} (s)" for o, e in runs) + " |",
              "|---|---|" + "---|" * len(runs)]
    for count in (10_000, 200_000):
        p, _ = uniform_sample(mesh, count, np.random.default_rng(0))
        for state in ("alone", "loaded"):
            cells = []
            with busy_core(state == "loaded"):
                for o, e in runs:
                    with limited_threads("auto"):
                        cells.append(f"{median_seconds(lambda: oriented_normals(p, 16, orient=o, estimator=e), 3):.2f}")
            lines.append(f"| {count} | {state} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    lines += ["", "What these shares leave out, the cases no method can sign, and the ideas measured and not adopted "
              "are in the experiments log (experiments/, the sections from docs/orientation_notes.md; this file is rewritten by the bench)."]
    text = "\n".join(lines) + "\n"
    write_atomic(a.out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
