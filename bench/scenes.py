"""Scenes with ground truth: generated streets or rooms, scanned, reconstructed in windows.

    python bench/scenes.py --scenes 10                    # streets -> docs/scenes.md
    python bench/scenes.py --kind room --scenes 10        # rooms -> docs/rooms.md

Each test scene is ``scene_data.scan_scene(seed)`` (``worlds.city_block`` scanned by
``scanner.spin_lidar`` along its street) or ``scene_data.scan_room(seed)`` (``worlds.room``
scanned from inside by a tripod LiDAR and depth-camera views), for seeds from
``scene_data.TEST_SCENE_SEED0``, which nothing trains on. Normals are estimated and oriented
towards the sensor of each point, as ``npsr reconstruct --estimate-normals`` does with a sensor.
Methods: npsr's object model and its shipped scene model, a candidate scene model
(``--scene-weights``, if given), DPSR alone and DPSR given npsr's denoising (its classical twin),
all in windows (``--voxel-size``, ``--trim 3``), and Open3D's screened Poisson with density
trimming (the Open3D recipe: vertices below the 5 % density quantile dropped). Scores in metres:
accuracy (reconstruction to the true surface), completeness (the observed true surface, within
``--observed`` of a scan point, to the reconstruction), their mean (CD-L1), F-score at ``--tau``
and the share of the observed surface within ``--tau`` (completeness).
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from npsr.baselines import ScreenedPoisson
from npsr.denoise import DENOISE_ITERATIONS
from npsr.io import write_atomic
from npsr.knn import knn
from npsr.metrics import sample_surface
from npsr.orientation import oriented_normals
from npsr.reconstruct import DPSR, Reconstructor
from npsr.scene import reconstruct_scene
from npsr.scene_data import TEST_SCENE_SEED0, scan_room, scan_scene

# per kind: voxel size, F-score distance and observed radius (metres), surface samples a square metre
KINDS = {"street": {"voxel_size": 0.15, "tau": 0.15, "observed": 0.5, "density": 400.0},
         "room": {"voxel_size": 0.05, "tau": 0.05, "observed": 0.15, "density": 3600.0}}


def scan(kind: str, seed: int, size: float, positions: int, density: float):
    world, points, sensors = scan_scene(seed, size, positions) if kind == "street" else scan_room(seed)
    truth = world.surface(int(density * _area(world)), np.random.default_rng([seed, 3]))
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


def scores(mesh, truth: tuple[np.ndarray, np.ndarray], points: np.ndarray, tau: float, observed_radius: float,
           density: float) -> dict[str, float]:
    gt, _ = truth
    observed = gt[np.isfinite(knn(points, gt, max_distance=observed_radius)[0])]
    if mesh is None or not len(mesh.faces):
        return {"cd": math.inf, "f": 0.0, "complete": 0.0}
    pred, _ = sample_surface(mesh, int(density * mesh.area), seed=0)
    acc = knn(gt, pred)[0]
    comp = knn(pred, observed)[0]
    prec, rec = (acc < tau).mean(), (comp < tau).mean()
    return {"cd": float(0.5 * (acc.mean() + comp.mean())), "f": float(2 * prec * rec / max(prec + rec, 1e-12)),
            "complete": float(rec)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kind", choices=sorted(KINDS), default="street")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--size", type=float, default=40.0, help="edge of each street block, metres")
    ap.add_argument("--positions", type=int, default=10, help="scanner positions along the street")
    ap.add_argument("--voxel-size", type=float, help="metres (default: 0.15 for streets, 0.05 for rooms)")
    ap.add_argument("--tau", type=float, help="F-score distance, metres (default: the voxel size)")
    ap.add_argument("--observed", type=float, help="radius around the scan points of the observed true surface, "
                                                   "metres (default: 0.5 for streets, 0.15 for rooms)")
    ap.add_argument("--scene-weights", help="a candidate scene model's weights: one more row")
    ap.add_argument("--out", help="default: docs/scenes.md for streets, docs/rooms.md for rooms")
    a = ap.parse_args()
    k = KINDS[a.kind]
    voxel = a.voxel_size or k["voxel_size"]
    tau, observed = a.tau or k["tau"], a.observed or k["observed"]
    out = a.out or ("docs/scenes.md" if a.kind == "street" else "docs/rooms.md")
    scenes = [scan(a.kind, TEST_SCENE_SEED0 + s, a.size, a.positions, k["density"]) for s in range(a.scenes)]
    extent = max(float(np.ptp(pts, axis=0).max()) for _, pts, _, _ in scenes)
    depth = int(math.ceil(math.log2(extent * 1.1 / voxel)))
    windows = lambda method: lambda p, n: reconstruct_scene(method, p, n, voxel, trim=3.0, progress=False)
    methods = {"npsr, object model (windows)": windows(Reconstructor.load(model="object")),
               "npsr, scene model (windows)": windows(Reconstructor.load(model="scene")),
               **({f"npsr, candidate {a.scene_weights} (windows)": windows(Reconstructor.load(a.scene_weights))}
                  if a.scene_weights else {}),
               "dpsr (windows)": windows(DPSR()),
               "dpsr + npsr's denoising (windows)": windows(DPSR(denoise=DENOISE_ITERATIONS)),
               f"spsr, density trim 0.05 (depth {depth})": lambda p, n: ScreenedPoisson(trim=0.05).reconstruct(
                   p, n, 2 ** depth)}
    table = {m: [] for m in methods}
    counts = []
    for s, (_, points, sensors, truth) in enumerate(scenes):
        seed = TEST_SCENE_SEED0 + s
        normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
        counts.append(len(points))
        for name, run in methods.items():
            t = time.perf_counter()
            mesh = run(points, normals)
            sc = scores(mesh, truth, points, tau, observed, k["density"])
            sc["seconds"] = time.perf_counter() - t
            table[name].append(sc)
            print(seed, name, {k: round(v, 4) for k, v in sc.items()}, flush=True)
    seeds = f"seeds {TEST_SCENE_SEED0}..{TEST_SCENE_SEED0 + a.scenes - 1}"
    what = (f"Generated street scenes (`worlds.city_block`, {seeds}, {a.size:g} m blocks) scanned by a 32-beam LiDAR "
            f"from {a.positions} positions along the street" if a.kind == "street" else
            f"Generated furnished rooms (`worlds.room`, {seeds}) scanned from inside by a tripod LiDAR and depth-camera "
            f"views (`scene_data.scan_room`)")
    lines = [f"{what} ({int(np.mean(counts))} points on average), voxel size {voxel:g} m; `python bench/scenes.py "
             f"--kind {a.kind} --scenes {a.scenes}" + (f" --size {a.size:g} --positions {a.positions}" if a.kind == "street"
                                                      else "") + f" --voxel-size {voxel:g}`. Means over the scenes; "
             f"CD-L1 in metres, F-score and completeness at {tau:g} m; the observed surface is the true surface "
             f"within {observed:g} m of a scan point.", "",
             "| method | CD-L1 (m) | F-score | completeness | seconds | scenes won on CD-L1 |", "|---|---|---|---|---|---|"]
    cds = np.array([[sc["cd"] for sc in rows] for rows in table.values()])
    wins = (cds == cds.min(axis=0)).sum(axis=1)
    for (name, rows), w in zip(table.items(), wins):
        mean = lambda k: np.mean([sc[k] for sc in rows])
        lines.append(f"| {name} | {mean('cd'):.4f} | {mean('f'):.3f} | {mean('complete'):.3f} | {mean('seconds'):.1f} | "
                     f"{w} of {a.scenes} |")
    text = "\n".join(lines) + "\n"
    write_atomic(out, text.encode())
    print(text)


if __name__ == "__main__":
    main()
