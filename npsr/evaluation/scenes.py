"""Scores of scene reconstructions against generated ground truth (``npsr bench --scenes``).

A test scene is a generated street scanned along its road (``street``, ``scans.scan_scene``), a room
scanned from inside (``room``, ``scans.scan_room``; ``room_nosensors``: the same rooms with their sensor
positions thrown away, as an aggregated indoor scan has none), one turn of a spinning LiDAR of 16, 32, 64 or
128 beams in a street (``street16`` .. ``street128``, ``scans.scan_street_frame``), or a drive
(``drive``: ``DRIVE_FRAMES`` 64-beam frames at stops along a street's road, ``synthetic.drive``, fused
as ``npsr reconstruct DRIVE`` fuses them, each point keeping its own sensor), for seeds from
``scans.TEST_SCENE_SEED0``, which nothing trains on. Normals are estimated and oriented towards the
sensor of each point, as ``npsr reconstruct --estimate-normals`` does with a sensor; without sensors
(``room_nosensors``) as it does without one, towards the sensors it infers in the free space the
points enclose (``normals.interior``), which then cut the mesh as real ones do. npsr and DPSR run
in windows (``scene.reconstruct_scene``), cut by the free space of the rays from the sensors (the
default of a scan with sensors), or trimmed at ``trim`` voxels when asked; the Open3D methods run on
the whole cloud at the depth whose cells are at most the voxel size.

Scores, in metres: accuracy (the reconstruction to the true surface), completeness (the observed true
surface to the reconstruction), their mean (CD-L1), the F-score at ``tau``, the share of the observed
surface within ``tau`` of the reconstruction (``complete``), and the share of the reconstruction's
area farther than ``far`` from every scan point (``far``: surface the scan does not support). The
observed surface is the true surface within ``observed`` of a scan point; of a single frame, also in
the sensor's line of sight and its beams' field of view, so that the ground between two rings counts
as seen (a mesh of ribbons along the rings scores well on accuracy alone, not on completeness).
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import trimesh

from npsr.errors import OpenCloudWarning

SCENE_FIELDS = ["scene", "kind", "method", "cd_l1", "fscore", "complete", "far", "seconds", "points"]


@dataclass(frozen=True)
class SceneKind:
    """How scenes of one kind are made and scored (metres; ``density``: truth samples a square metre;
    ``far``: the distance from the scan beyond which surface counts as unsupported; ``beams``: a
    single frame of a spinning LiDAR of that many beams, 0 for the scans of several sensors;
    ``drive``: the frames of a drive; ``sensors``: whether the methods are given the sensor positions)."""

    voxel_size: float
    tau: float
    observed: float
    density: float
    far: float = 1.0
    beams: int = 0
    single_view: bool = False
    drive: bool = False
    sensors: bool = True     # False: the sensor positions are thrown away (an aggregated scan)


FRAME = dict(voxel_size=0.2, tau=0.2, observed=1.0, density=100.0, far=1.0)
DRIVE_FRAMES = 24                      # frames of a test drive
OBJECT_GRID = 128                      # a single-view object runs on one grid of this many voxels
OBJECT_VOXEL = 1.0 / (0.8 * OBJECT_GRID)   # its voxel: the longest edge, 1, spans 0.8 of the grid
SCENE_KINDS = {"street": SceneKind(voxel_size=0.15, tau=0.15, observed=0.5, density=400.0),
               "room": SceneKind(voxel_size=0.05, tau=0.05, observed=0.15, density=3600.0, far=0.25),
               "room_nosensors": SceneKind(voxel_size=0.05, tau=0.05, observed=0.15, density=3600.0, far=0.25, sensors=False),
               **{f"street{b}": SceneKind(**FRAME, beams=b) for b in (16, 32, 64, 128)},
               "drive": SceneKind(**FRAME, drive=True),
               "object1": SceneKind(voxel_size=OBJECT_VOXEL, tau=0.01, observed=0.02, density=40000.0, far=3 * OBJECT_VOXEL,
                                    single_view=True)}
VIEW_POINTS = 3000      # points of a single-view object scan ...
VIEW_NOISE = 0.002      # ... with this Gaussian noise (the longest edge is 1)


def single_view_sensor(seed: int) -> np.ndarray:
    """The (3,) sensor of single-view object scan ``seed``: 2 from the shape's centre (the origin), in a
    direction uniform on the sphere."""
    d = np.random.default_rng([seed, 21]).standard_normal(3)
    return 2.0 * d / np.linalg.norm(d)


def _single_view(seed: int):
    """(mesh, (M, 3) points, (M, 3) sensors, ((T, 3) true surface points, (T, 3) normals)) of generated
    shape ``seed`` (longest edge 1, centred) seen from ``single_view_sensor(seed)``: ``VIEW_POINTS`` of
    the surface samples it sees (hidden point removal), with noise."""
    from npsr.synthetic.sampling import visible_from
    from npsr.synthetic.generated import generated_mesh
    mesh, _, _ = generated_mesh(seed)
    mesh.vertices = (mesh.vertices - mesh.bounds.mean(axis=0)) / float(np.ptp(mesh.vertices, axis=0).max())
    rng = np.random.default_rng([seed, 22])
    o = single_view_sensor(seed)
    dense, _ = trimesh.sample.sample_surface_even(mesh, 60000, seed=int(rng.integers(2 ** 31)))
    seen = dense[visible_from(dense, o)]
    points = seen[rng.permutation(len(seen))[:VIEW_POINTS]] + rng.normal(0.0, VIEW_NOISE, (min(VIEW_POINTS, len(seen)), 3))
    truth, face = trimesh.sample.sample_surface(mesh, int(SCENE_KINDS["object1"].density * mesh.area), seed=int(rng.integers(2 ** 31)))
    return mesh, points, np.broadcast_to(o, points.shape).copy(), (truth, mesh.face_normals[face])


def make_test_scene(kind: str, seed: int):
    """(world, (M, 3) points, (M, 3) sensors, ((T, 3) true surface points, (T, 3) normals)), metres."""
    from npsr.synthetic.scans import scan_room, scan_scene, scan_street_frame
    k = SCENE_KINDS[kind]
    if k.single_view:
        return _single_view(seed)
    if k.drive:
        world, points, sensors = drive_scan(seed, k.voxel_size)
    elif k.beams:
        world, points, sensors = scan_street_frame(seed, k.beams)
    else:
        world, points, sensors = scan_scene(seed) if kind == "street" else scan_room(seed)   # room, room_nosensors
    truth = world.surface(int(k.density * _area(world)), np.random.default_rng([seed, 3]))
    return world, points, sensors, truth


def drive_scan(seed: int, voxel_size: float):
    """(world, (M, 3) points, (M, 3) sensors) of drive ``seed``: ``DRIVE_FRAMES`` frames written in the
    KITTI odometry layout to a temporary folder and fused from it as the command fuses a drive."""
    import tempfile
    from pathlib import Path
    from npsr.io.drives import write_kitti_drive
    from npsr.scenes.drive import drive_input, fuse_drive
    from npsr.synthetic.drive import KITTI_TR, generate_drive
    world, frames, poses = generate_drive(seed, frames=DRIVE_FRAMES)
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_kitti_drive(Path(tmp) / "drive", frames, poses, KITTI_TR)
        cloud = fuse_drive(drive_input(folder, voxel_size=voxel_size), voxel_size)[0]
    return world, cloud.points, cloud.viewpoint


def _area(world) -> float:
    """The surface area of the world's solids and of its ground, square metres (an upper bound of
    the union's boundary)."""
    e = world.boxes[:, 1] - world.boxes[:, 0]
    boxes = 2 * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 0] * e[:, 2]).sum()
    c, s = world.cylinders, world.spheres
    span = world.bounds[1, :2] - world.bounds[0, :2]
    return float(boxes + (2 * np.pi * c[:, 2] * (c[:, 4] - c[:, 3])).sum() + (4 * np.pi * s[:, 3] ** 2).sum()
                 + span.prod())


def observed_surface(truth_points: np.ndarray, points: np.ndarray, kind: SceneKind, world=None, seed: int | None = None
                     ) -> np.ndarray:
    """The (T', 3) true surface points within ``kind.observed`` of some of the (M, 3) scan points; for a
    single frame (``kind.beams``, with its ``world`` and ``seed``), also those its sensor sees: in its
    line of sight (the first hit of the ray to the point is the point, to 2 cm) and within its
    beams' elevations in the sensor's tilted frame, half a beam step past the first and the last; for a
    single-view object (``kind.single_view``, with its ``seed``), those its sensor sees (hidden point
    removal)."""
    from npsr.common.knn import within
    seen = within(points, truth_points, kind.observed)
    if kind.single_view and seed is not None:
        from npsr.synthetic.sampling import visible_from
        seen &= visible_from(truth_points, single_view_sensor(seed))
    if kind.beams and world is not None:
        from npsr.synthetic.scans import street_frame_pose
        from npsr.synthetic.sensors import BEAMS, SPINNING, tilt_matrix
        o, tilt = street_frame_pose(world, seed)
        ray = truth_points[seen] - o
        dist = np.linalg.norm(ray, axis=1)
        d = ray / np.maximum(dist, 1e-12)[:, None]
        el = np.degrees(np.arcsin(np.clip(d @ tilt_matrix(tilt), -1.0, 1.0)[:, 2]))   # in the sensor's frame
        table = np.asarray(SPINNING[BEAMS[kind.beams]].elevations)
        half = 0.5 * float(np.diff(table).mean())
        t, _ = world.cast(o, d, float(dist.max(initial=0.0)) + 1.0)
        seen[np.flatnonzero(seen)] = (t >= dist - 0.02) & (el >= table[0] - half) & (el <= table[-1] + half)
    return truth_points[seen]


def scene_scores(mesh, truth_points: np.ndarray, observed: np.ndarray, kind: SceneKind,
                 points: np.ndarray | None = None) -> dict[str, float]:
    """CD-L1, F-score and completeness (metres, ``kind``'s tau) of a mesh (None: nothing made)
    against the (T, 3) true surface points and the (T', 3) part of them the scan sees
    (``observed_surface``), and, given the (M, 3) scan ``points``, the share of the mesh's area
    farther than ``kind.far`` from all of them (``far``; NaN without the points)."""
    from npsr.common.knn import knn, within
    from npsr.evaluation.metrics import sample_surface
    if mesh is None or not len(mesh.faces):
        return {"cd_l1": math.inf, "fscore": 0.0, "complete": 0.0, "far": math.nan}
    pred, _ = sample_surface(mesh, int(kind.density * mesh.area), seed=0)
    acc = knn(truth_points, pred)[0]
    comp = knn(pred, observed)[0]
    prec, rec = (acc < kind.tau).mean(), (comp < kind.tau).mean()
    far = float((~within(points, pred, kind.far)).mean()) if points is not None else math.nan
    return {"cd_l1": float(0.5 * (acc.mean() + comp.mean())), "fscore": float(2 * prec * rec / max(prec + rec, 1e-12)),
            "complete": float(rec), "far": far}


def object_runner(method, trim: float | None = None):
    """(points, normals) -> mesh of a single-view object on one grid of ``OBJECT_GRID``: a FieldMethod
    as ``npsr reconstruct`` runs it (an open cloud trimmed at 3 voxels; ``trim`` voxels if given), an
    Open3D method at the depth of that grid."""
    from npsr.methods import FieldMethod
    if isinstance(method, FieldMethod):
        return lambda p, n: method.reconstruct(p, n, OBJECT_GRID, trim="auto" if trim is None else trim)
    return lambda p, n: method.reconstruct(p, n, OBJECT_GRID)


def scene_runner(method, voxel_size: float, extent: float, sensors: np.ndarray | None = None, trim: float | None = None):
    """(points, normals) -> mesh: a FieldMethod in windows of ``voxel_size``, cut by the free space of
    the rays from the (M, 3) ``sensors`` where they are given and ``trim`` is None, else trimmed at
    ``trim`` voxels (3 without sensors); or an Open3D method on the whole cloud at the depth whose
    cells are at most the voxel size."""
    from npsr.common.defaults import AUTO_TRIM
    from npsr.methods import FieldMethod
    from npsr.methods.baselines import octree_depth
    from npsr.scenes.sliding import reconstruct_scene
    if isinstance(method, FieldMethod):
        if sensors is not None and trim is None:
            return lambda p, n: reconstruct_scene(method, p, n, voxel_size, progress=False, sensors=sensors)
        cut = AUTO_TRIM if trim is None else trim
        return lambda p, n: reconstruct_scene(method, p, n, voxel_size, trim=cut, progress=False)
    depth = octree_depth(extent, voxel_size)
    return lambda p, n: method.reconstruct(p, n, 2 ** depth)


def run_scene_bench(kind: str, count: int, out, methods=("npsr", "dpsr_denoise", "spsr_trim0.05"),
                    weights=None, extra: dict | None = None, trim: float | None = None, first: int = 0) -> list[dict]:
    """Score each method on ``count`` test scenes of ``kind`` (seeds ``TEST_SCENE_SEED0 + first`` on);
    writes OUT/scenes.csv and OUT/scenes.md and returns the rows. ``npsr`` is the shipped scene model
    (or ``weights``); ``extra`` maps more row names to ready method objects; ``trim``: trim npsr's and
    DPSR's meshes at this many voxels from the points instead of cutting them by free space."""
    from npsr.evaluation.evaluate import write_report
    from npsr.io import check_folder
    from npsr.methods import check_weights_read, make_method
    from npsr.normals.orientation import oriented_normals
    from npsr.synthetic.scans import TEST_SCENE_SEED0
    out = check_folder(out, "`out`")  # before the scenes: a file in the way is refused at once
    check_weights_read(methods, weights)
    k = SCENE_KINDS[kind]
    made = {name: make_method(name, weights, model="object" if k.single_view else "scene") for name in methods}
    made.update(extra or {})
    rows = []
    for s in range(first, first + count):
        seed = TEST_SCENE_SEED0 + s
        world, points, sensors, (truth, _) = make_test_scene(kind, seed)
        if k.sensors:
            normals = oriented_normals(points, 16, viewpoint=sensors[0] if k.single_view else sensors, scene=not k.single_view)
        else:   # as the command orients a scene without sensors; the sensors it infers (or None) cut the mesh
            normals, sensors = oriented_normals(points, 16, scene=True, return_sensors=True)
        observed = observed_surface(truth, points, k, world, seed)       # the same for every method
        extent = float(np.ptp(points, axis=0).max())
        for name, method in made.items():
            t = time.perf_counter()
            runner = object_runner(method, trim) if k.single_view else scene_runner(method, k.voxel_size, extent, sensors, trim)
            with warnings.catch_warnings():   # an open cloud's warning is the point of a single view
                warnings.simplefilter("ignore", OpenCloudWarning)
                mesh = runner(points, normals)
            row = {"scene": seed, "kind": kind, "method": name, **scene_scores(mesh, truth, observed, k, points),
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
    out = [f"| method | CD-L1 (m) | F-score at {k.tau:g} m | completeness at {k.tau:g} m | area over {k.far:.3g} m from the scan "
           "| seconds | scenes won on CD-L1 |", "|---|---|---|---|---|---|---|"]
    for name, w in zip(names, wins):
        mean = lambda key: np.mean([r[key] for r in rows if r["method"] == name])
        out.append(f"| {name} | {mean('cd_l1'):.4f} | {mean('fscore'):.3f} | {mean('complete'):.3f} | {mean('far'):.3f} | "
                   f"{mean('seconds'):.1f} | {w} of {len(scenes)} |")
    return "\n".join(out) + "\n"
