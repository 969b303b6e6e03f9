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

The scans and their seeds are ``synthetic.scans``'.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from npsr.synthetic.scans import KINDS, scan_room, scan_scene

MIN_WINDOW_POINTS = 500  # a training window holds at least this many scan points


def scene_windows(seed: int, voxel_size: float, window: int, count: int, sigma_of,
                  kind: str = "street") -> list[dict[str, np.ndarray]]:
    """``count`` training windows of scene ``seed`` of ``kind`` (records as in the module docstring).

    ``sigma_of``: (M, 3) cloud in window box units -> its smoothing (the model's rule, as
    ``reconstruct_scene`` applies it to the whole cloud). Windows are centred on random scan
    points, with a random offset of up to a quarter window.
    """
    import torch

    from npsr.field.denoise import DENOISE_ITERATIONS, denoise
    from npsr.normals.orientation import oriented_normals
    from npsr.scenes.sliding import scene_voxels, window_points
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


def _write_scene(job: tuple) -> None:
    """Make one scene's cached file: ``job`` is (path, seed, voxel_size, window, count, sigma_of, kind)."""
    from npsr.common.atomic import write_atomic
    path, seed, voxel_size, window, count, sigma_of, kind = job
    recs = scene_windows(seed, voxel_size, window, count, sigma_of, kind)
    buf = io.BytesIO()
    np.savez(buf, **{f"{k}_{i}": v for i, r in enumerate(recs) for k, v in r.items()}, count=np.int64(len(recs)))
    write_atomic(path, buf.getvalue())


def _write_scene_alone(job: tuple) -> None:
    """``_write_scene`` in a worker process of its own, on one thread (the pool's processes share the cores)."""
    import torch
    torch.set_num_threads(1)
    _write_scene(job)


def prepare_scenes(cache: str | Path, seeds, voxel_size: float, window: int, count: int, sigma_of,
                   kind: str = "street", workers: int = 1) -> list[Path]:
    """Make (or reuse) one cached file of ``count`` windows per scene seed of ``kind``; returns their paths.
    ``workers`` > 1: the missing files are made in that many processes (``sigma_of`` must then pickle,
    e.g. a ``functools.partial``); each file is a function of its seed alone."""
    from tqdm import tqdm
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    prefix = "scene" if kind == "street" else kind
    paths = [cache / f"{prefix}_v{voxel_size:g}_w{window}_c{count}_{s:07d}.npz" for s in seeds]
    jobs = [(path, s, voxel_size, window, count, sigma_of, kind) for s, path in zip(seeds, paths)]
    todo = [j for j in jobs if not j[0].exists()]
    if workers > 1 and len(todo) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        # fresh interpreters, as data._make_missing: a fork of a process whose torch thread pool has run hangs
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn")) as ex:
            list(tqdm(ex.map(_write_scene_alone, todo), total=len(todo), desc=f"preparing {kind}s", unit="scene"))
        return paths
    for job in tqdm(jobs, desc=f"preparing {kind}s", unit="scene"):
        if not job[0].exists():
            _write_scene(job)
    return paths


def load_scene_records(paths) -> list[dict[str, np.ndarray]]:
    """The windows of the cached scene files, one record each."""
    out = []
    for p in paths:
        with np.load(p) as z:
            out += [{k: z[f"{k}_{i}"] for k in ("points", "normals", "occ", "sigma")} for i in range(int(z["count"]))]
    return out
