"""Scores of scene reconstructions against generated ground truth (``npsr bench --scenes``).

A test scene is a generated street (``scans.scan_scene``) or room (``scans.scan_room``)
for seeds from ``scans.TEST_SCENE_SEED0``, which nothing trains on. Normals are estimated and
oriented towards the sensor of each point, as ``npsr reconstruct --estimate-normals`` does with a
sensor. npsr and DPSR run in windows (``scene.reconstruct_scene``, ``trim`` 3 voxels); the Open3D
methods run on the whole cloud at the depth whose cells are at most the voxel size. Scores, in
metres: accuracy (the reconstruction to the true surface), completeness (the observed true surface,
within ``observed`` of a scan point, to the reconstruction), their mean (CD-L1), the F-score at
``tau`` and the share of the observed surface within ``tau`` (``complete``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

SCENE_FIELDS = ["scene", "kind", "method", "cd_l1", "fscore", "complete", "seconds", "points"]


@dataclass(frozen=True)
class SceneKind:
    """How scenes of one kind are made and scored (metres; ``density``: truth samples a square metre)."""

    voxel_size: float
    tau: float
    observed: float
    density: float


SCENE_KINDS = {"street": SceneKind(voxel_size=0.15, tau=0.15, observed=0.5, density=400.0),
               "room": SceneKind(voxel_size=0.05, tau=0.05, observed=0.15, density=3600.0)}


def make_test_scene(kind: str, seed: int):
    """(world, (M, 3) points, (M, 3) sensors, ((T, 3) true surface points, (T, 3) normals)), metres."""
    from npsr.synthetic.scans import scan_room, scan_scene
    world, points, sensors = scan_scene(seed) if kind == "street" else scan_room(seed)
    truth = world.surface(int(SCENE_KINDS[kind].density * _area(world)), np.random.default_rng([seed, 3]))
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


def observed_surface(truth_points: np.ndarray, points: np.ndarray, kind: SceneKind) -> np.ndarray:
    """The (T', 3) true surface points within ``kind.observed`` of some of the (M, 3) scan points."""
    from npsr.common.knn import within
    return truth_points[within(points, truth_points, kind.observed)]


def scene_scores(mesh, truth_points: np.ndarray, observed: np.ndarray, kind: SceneKind) -> dict[str, float]:
    """CD-L1, F-score and completeness (metres, ``kind``'s tau) of a mesh (None: nothing made)
    against the (T, 3) true surface points and the (T', 3) part of them the scan sees
    (``observed_surface``)."""
    from npsr.common.knn import knn
    from npsr.evaluation.metrics import sample_surface
    if mesh is None or not len(mesh.faces):
        return {"cd_l1": math.inf, "fscore": 0.0, "complete": 0.0}
    pred, _ = sample_surface(mesh, int(kind.density * mesh.area), seed=0)
    acc = knn(truth_points, pred)[0]
    comp = knn(pred, observed)[0]
    prec, rec = (acc < kind.tau).mean(), (comp < kind.tau).mean()
    return {"cd_l1": float(0.5 * (acc.mean() + comp.mean())), "fscore": float(2 * prec * rec / max(prec + rec, 1e-12)),
            "complete": float(rec)}


def scene_runner(method, voxel_size: float, extent: float):
    """(points, normals) -> mesh: a FieldMethod in windows of ``voxel_size`` trimmed at 3 voxels, or
    an Open3D method on the whole cloud at the depth whose cells are at most the voxel size."""
    from npsr.methods import FieldMethod
    from npsr.scenes.sliding import reconstruct_scene
    if isinstance(method, FieldMethod):
        return lambda p, n: reconstruct_scene(method, p, n, voxel_size, trim=3.0, progress=False)
    depth = int(math.ceil(math.log2(extent * 1.1 / voxel_size)))
    return lambda p, n: method.reconstruct(p, n, 2 ** depth)


def run_scene_bench(kind: str, count: int, out, methods=("npsr", "dpsr_denoise", "spsr_trim0.05"),
                    weights=None, extra: dict | None = None) -> list[dict]:
    """Score each method on ``count`` test scenes of ``kind``; writes OUT/scenes.csv and
    OUT/scenes.md and returns the rows. ``npsr`` is the shipped scene model (or ``weights``);
    ``extra`` maps more row names to ready method objects."""
    from npsr.evaluation.evaluate import write_report
    from npsr.io import check_folder
    from npsr.methods import check_weights_read, make_method
    from npsr.normals.orientation import oriented_normals
    from npsr.synthetic.scans import TEST_SCENE_SEED0
    out = check_folder(out, "`out`")  # before the scenes: a file in the way is refused at once
    check_weights_read(methods, weights)
    k = SCENE_KINDS[kind]
    made = {name: make_method(name, weights, model="scene") for name in methods}
    made.update(extra or {})
    rows = []
    for s in range(count):
        seed = TEST_SCENE_SEED0 + s
        _, points, sensors, (truth, _) = make_test_scene(kind, seed)
        normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
        observed = observed_surface(truth, points, k)       # the same for every method
        extent = float(np.ptp(points, axis=0).max())
        for name, method in made.items():
            t = time.perf_counter()
            mesh = scene_runner(method, k.voxel_size, extent)(points, normals)
            row = {"scene": seed, "kind": kind, "method": name, **scene_scores(mesh, truth, observed, k),
                   "seconds": time.perf_counter() - t, "points": len(points)}
            rows.append(row)
            print(" ".join(f"{key}={v:.4f}" if isinstance(v, float) else f"{key}={v}" for key, v in row.items()), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    lines = [",".join(SCENE_FIELDS)] + [",".join(str(r[f]) for f in SCENE_FIELDS) for r in rows]
    write_report(out, "scenes.csv", "\n".join(lines) + "\n")
    write_report(out, "scenes.md", scene_table(rows, kind))
    return rows


def scene_table(rows: list[dict], kind: str) -> str:
    """Means over the scenes, one line a method, and how many scenes each wins on CD-L1."""
    k = SCENE_KINDS[kind]
    names = list(dict.fromkeys(r["method"] for r in rows))
    scenes = sorted({r["scene"] for r in rows})
    cd = np.array([[next(r["cd_l1"] for r in rows if r["method"] == m and r["scene"] == s) for s in scenes] for m in names])
    wins = (cd == cd.min(axis=0)).sum(axis=1)
    out = [f"| method | CD-L1 (m) | F-score at {k.tau:g} m | completeness | seconds | scenes won on CD-L1 |",
           "|---|---|---|---|---|---|"]
    for name, w in zip(names, wins):
        mean = lambda key: np.mean([r[key] for r in rows if r["method"] == name])
        out.append(f"| {name} | {mean('cd_l1'):.4f} | {mean('fscore'):.3f} | {mean('complete'):.3f} | "
                   f"{mean('seconds'):.1f} | {w} of {len(scenes)} |")
    return "\n".join(out) + "\n"
