"""Scenes with ground truth: generated streets scanned by a virtual LiDAR, reconstructed in windows.

    python bench/scenes.py --scenes 10 --out docs/scenes.md

Each test scene is ``scene_data.scan_scene(seed)`` (``worlds.city_block`` scanned by
``scanner.spin_lidar`` along its street) for seeds from ``scene_data.TEST_SCENE_SEED0``, which
nothing trains on. Normals are estimated and oriented towards the
sensor of each point, as ``npsr reconstruct --estimate-normals`` does with a sensor. Methods: npsr's
object model, the scene model (``--scene-weights``, if given) and DPSR in windows (``--voxel-size``,
``--trim 3``), and Open3D's screened Poisson with
density trimming (the Open3D recipe: vertices below the 5 % density quantile dropped). Scores in
metres: accuracy (reconstruction to the true surface), completeness (the observed true surface,
within 0.5 m of a scan point, to the reconstruction), their mean (CD-L1), F-score at ``--tau`` and
the share of the observed surface within ``--tau`` (completeness).
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from npsr.baselines import ScreenedPoisson
from npsr.io import write_atomic
from npsr.knn import knn
from npsr.metrics import sample_surface
from npsr.orientation import oriented_normals
from npsr.reconstruct import DPSR, Reconstructor
from npsr.scene import reconstruct_scene
from npsr.scene_data import TEST_SCENE_SEED0, scan_scene

DENSITY = 400.0         # surface samples per square metre (5 cm apart) for the scores


def scan(seed: int, size: float, positions: int):
    world, points, sensors = scan_scene(seed, size, positions)
    truth = world.surface(int(DENSITY * _area(world)), np.random.default_rng([seed, 3]))
    return world, points, sensors, truth


def _area(world) -> float:
    """The surface area of the world's solids and of its ground, square metres (an upper bound of
    the union's boundary)."""
    e = world.boxes[:, 1] - world.boxes[:, 0]
    boxes = 2 * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 0] * e[:, 2]).sum()
    c, s = world.cylinders, world.spheres
    span = world.bounds[1, :2] - world.bounds[0, :2]
    return float(boxes + (2 * np.pi * c[:, 2] * (c[:, 4] - c[:, 3])).sum() + (4 * np.pi * s[:, 3] ** 2).sum()
                 + span.prod())


def scores(mesh, truth: tuple[np.ndarray, np.ndarray], points: np.ndarray, tau: float) -> dict[str, float]:
    gt, _ = truth
    observed = gt[np.isfinite(knn(points, gt, max_distance=0.5)[0])]
    if mesh is None or not len(mesh.faces):
        return {"cd": math.inf, "f": 0.0, "complete": 0.0}
    pred, _ = sample_surface(mesh, int(DENSITY * mesh.area), seed=0)
    acc = knn(gt, pred)[0]
    comp = knn(pred, observed)[0]
    prec, rec = (acc < tau).mean(), (comp < tau).mean()
    return {"cd": float(0.5 * (acc.mean() + comp.mean())), "f": float(2 * prec * rec / max(prec + rec, 1e-12)),
            "complete": float(rec)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--size", type=float, default=40.0, help="edge of each block, metres")
    ap.add_argument("--positions", type=int, default=10, help="scanner positions along the street")
    ap.add_argument("--voxel-size", type=float, default=0.15)
    ap.add_argument("--tau", type=float, default=0.15, help="F-score distance, metres")
    ap.add_argument("--scene-weights", help="a scene model's weights: one more row")
    ap.add_argument("--out", default="docs/scenes.md")
    a = ap.parse_args()
    depth = int(math.ceil(math.log2(a.size * 1.1 / a.voxel_size)))
    methods = {"npsr (object model, windows)": lambda p, n: reconstruct_scene(Reconstructor.load(), p, n, a.voxel_size,
                                                                               trim=3.0, progress=False),
               **({"npsr (scene model, windows)": lambda p, n: reconstruct_scene(
                   Reconstructor.load(a.scene_weights), p, n, a.voxel_size, trim=3.0, progress=False)}
                  if a.scene_weights else {}),
               "dpsr (windows)": lambda p, n: reconstruct_scene(DPSR(), p, n, a.voxel_size, trim=3.0, progress=False),
               f"spsr, density trim 0.05 (depth {depth})": lambda p, n: ScreenedPoisson(trim=0.05).reconstruct(
                   p, n, 2 ** depth)}
    table = {m: [] for m in methods}
    counts = []
    for s in range(a.scenes):
        seed = TEST_SCENE_SEED0 + s
        _, points, sensors, truth = scan(seed, a.size, a.positions)
        normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
        counts.append(len(points))
        for name, run in methods.items():
            t = time.perf_counter()
            mesh = run(points, normals)
            sc = scores(mesh, truth, points, a.tau)
            sc["seconds"] = time.perf_counter() - t
            table[name].append(sc)
            print(seed, name, {k: round(v, 4) for k, v in sc.items()}, flush=True)
    lines = [f"Generated street scenes (`worlds.city_block`, seeds {TEST_SCENE_SEED0}..{TEST_SCENE_SEED0 + a.scenes - 1}, "
             f"{a.size:g} m blocks) scanned by a 32-beam LiDAR from {a.positions} positions along the street "
             f"({int(np.mean(counts))} points on average), voxel size {a.voxel_size:g} m; `python bench/scenes.py "
             f"--scenes {a.scenes} --size {a.size:g} --positions {a.positions} --voxel-size {a.voxel_size:g}`. "
             f"Means over the scenes; CD-L1 in metres, F-score and completeness at {a.tau:g} m.", "",
             "| method | CD-L1 (m) | F-score | completeness | seconds | scenes won on CD-L1 |", "|---|---|---|---|---|---|"]
    cds = np.array([[sc["cd"] for sc in rows] for rows in table.values()])
    wins = (cds == cds.min(axis=0)).sum(axis=1)
    for (name, rows), w in zip(table.items(), wins):
        mean = lambda k: np.mean([sc[k] for sc in rows])
        lines.append(f"| {name} | {mean('cd'):.4f} | {mean('f'):.3f} | {mean('complete'):.3f} | {mean('seconds'):.1f} | "
                     f"{w} of {a.scenes} |")
    text = "\n".join(lines) + "\n"
    write_atomic(a.out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
