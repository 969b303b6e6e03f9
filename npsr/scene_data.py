"""Training windows cut from virtual scans of generated scenes (paper 4.5: LiDAR subscenes).

A scene is of one of two kinds (``KINDS``): a street, ``worlds.city_block(seed)`` scanned by
``scanner.spin_lidar`` along its road, or a room, ``worlds.room(seed)`` scanned from inside by a
tripod LiDAR and a few depth-camera views (``scan_room``). Its normals are estimated and
oriented towards the sensor of each point, and the cloud is denoised, as ``npsr reconstruct
--estimate-normals --voxel-size`` does with a sensor. A record is one window
of ``window`` voxels of ``voxel_size`` metres, in the frame ``scene.reconstruct_scene`` gives its
windows: the scan's points inside it in window box units ((N, 3) float32, the window's centre at
0 and its edge 1), their (N, 3) unit normals, the target occupancy ``occ`` (window,)*3 uint8
(0-255) of the world's solids at the voxel centres, averaged over 2 x 2 x 2 samples a voxel (a ramp
one voxel wide), and ``sigma``, the whole scene's smoothing in window box units (the one every
window of a reconstruction shares).

Seeds: training scenes from ``TRAIN_SCENE_SEED0``, held-back ones from ``VAL_SCENE_SEED0``, and the
test scenes of ``bench/scenes.py`` from ``TEST_SCENE_SEED0``, which nothing trains on.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

TRAIN_SCENE_SEED0 = 0
VAL_SCENE_SEED0 = 500_000
TEST_SCENE_SEED0 = 1_000_000
SCENE_SIZE = 40.0        # metres, the edge of a block
SCAN_POSITIONS = 10      # scanner positions along the street
MIN_WINDOW_POINTS = 500  # a training window holds at least this many scan points
KINDS = ("street", "room")


def scan_room(seed: int):
    """(world, (M, 3) points, (M, 3) sensor positions) of room ``seed`` scanned from inside, metres.

    A tripod LiDAR (96 beams from 60 degrees down to 75 up) stands in the room with probability
    0.7, and 2 to 6 depth-camera views look from head height at random points of the room; every
    sensor stands in the air of the room, away from the walls.
    """
    from .scanner import depth_camera, spin_lidar
    from .worlds import room
    world = room(seed)
    rng = np.random.default_rng([seed, 4])
    lo, hi = world.bounds[0] + [1.3, 1.3, 0.5], world.bounds[1] - [1.3, 1.3, 0.5]  # the interior, 0.3 m from the walls

    def free_position(z0: float, z1: float) -> np.ndarray:
        for _ in range(100):
            q = np.r_[rng.uniform(lo[:2], hi[:2]), rng.uniform(z0, z1)]
            if not world.inside(q[None])[0]:
                return q
        raise RuntimeError(f"room {seed} has no free sensor position")  # furniture never fills a room

    parts = []
    if rng.random() < 0.7:
        parts.append(spin_lidar(world, free_position(1.0, 1.7)[None], rng, beams=96, elevation=(-60.0, 75.0),
                                azimuths=1200, max_range=20.0, noise=0.004, noise_share=0.0005, dropout=0.03))
    for _ in range(int(rng.integers(2, 7))):
        o = free_position(1.2, 1.8)
        target = np.r_[rng.uniform(lo[:2] - 1, hi[:2] + 1), rng.uniform(0.0, hi[2])]
        parts.append(depth_camera(world, o, target, rng))
    return world, np.concatenate([p for p, _ in parts]), np.concatenate([s for _, s in parts])


def scan_scene(seed: int, size: float = SCENE_SIZE, positions: int = SCAN_POSITIONS):
    """(world, (M, 3) points, (M, 3) sensor positions) of street scene ``seed``, metres."""
    from .scanner import spin_lidar, street_path
    from .worlds import city_block
    world = city_block(seed, size)
    rng = np.random.default_rng([seed, 1])
    points, sensors = spin_lidar(world, street_path(world, positions), rng)
    return world, points, sensors


def scene_windows(seed: int, voxel_size: float, window: int, count: int, sigma_of,
                  kind: str = "street") -> list[dict[str, np.ndarray]]:
    """``count`` training windows of scene ``seed`` of ``kind`` (records as in the module docstring).

    ``sigma_of``: (M, 3) cloud in window box units -> its smoothing (the model's rule, as
    ``reconstruct_scene`` applies it to the whole cloud). Windows are centred on random scan
    points, with a random offset of up to a quarter window.
    """
    import torch

    from .denoise import DENOISE_ITERATIONS, denoise
    from .orientation import oriented_normals
    from .scene import scene_voxels, window_points
    world, raw, sensors = scan_scene(seed) if kind == "street" else scan_room(seed)
    n = oriented_normals(raw, 16, viewpoint=sensors, scene=True)
    p = denoise(torch.as_tensor(raw), torch.as_tensor(n), DENOISE_ITERATIONS).numpy()
    origin, g = scene_voxels(p, voxel_size)
    sigma = float(sigma_of(g / window))
    rng = np.random.default_rng([seed, 2, window])
    sub = (np.stack(np.meshgrid(*[np.arange(2 * window)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / 2
    out: list[dict[str, np.ndarray]] = []
    for _ in range(50 * count):
        if len(out) == count:
            break
        lo = np.floor(g[rng.integers(len(g))] - window / 2 + rng.uniform(-window / 4, window / 4, 3))
        box, inside = window_points(g, lo, window)
        if inside.sum() < MIN_WINDOW_POINTS:
            continue
        lo_m = origin + lo * voxel_size
        part = world.crop(lo_m, lo_m + window * voxel_size)
        occ = part.inside(lo_m + sub * voxel_size).reshape((window, 2, window, 2, window, 2)).mean(axis=(1, 3, 5))
        out.append({"points": box[inside].astype(np.float32), "normals": n[inside].astype(np.float32),
                    "occ": np.round(255 * occ).astype(np.uint8), "sigma": np.float32(sigma)})
    return out


def prepare_scenes(cache: str | Path, seeds, voxel_size: float, window: int, count: int, sigma_of,
                   kind: str = "street") -> list[Path]:
    """Make (or reuse) one cached file of ``count`` windows per scene seed of ``kind``; returns their paths."""
    from tqdm import tqdm

    from .io import write_atomic
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    prefix = "scene" if kind == "street" else kind
    paths = [cache / f"{prefix}_v{voxel_size:g}_w{window}_c{count}_{s:07d}.npz" for s in seeds]
    for s, path in tqdm(list(zip(seeds, paths)), desc=f"preparing {kind}s", unit="scene"):
        if path.exists():
            continue
        recs = scene_windows(s, voxel_size, window, count, sigma_of, kind)
        buf = io.BytesIO()
        np.savez(buf, **{f"{k}_{i}": v for i, r in enumerate(recs) for k, v in r.items()}, count=np.int64(len(recs)))
        write_atomic(path, buf.getvalue())
    return paths


def load_scene_records(paths) -> list[dict[str, np.ndarray]]:
    """The windows of the cached scene files, one record each."""
    out = []
    for p in paths:
        with np.load(p) as z:
            out += [{k: z[f"{k}_{i}"] for k in ("points", "normals", "occ", "sigma")} for i in range(int(z["count"]))]
    return out
