"""A generated drive: a spinning LiDAR carried along a ``worlds.city_block`` street, one frame a stop.

Each frame is returned in its sensor's own frame (x forward along the heading, z up), with the
(4, 4) sensor-to-world map of its pose, as a drive on disk holds them (``npsr.io.drives``): a frame
point p lies in the world at ``sensor_to_world . p``. The heading swings gently about the street's
axis, so the poses turn as a real car's do. ``KITTI_TR`` is a Velodyne-to-camera map of the KITTI
kind (camera z forward, x right, y down), for writing the layout with a ``calib.txt``.
"""
from __future__ import annotations

import numpy as np

from npsr.synthetic.scanner import spin_lidar, street_path
from npsr.synthetic.worlds import World, city_block

HDL64_ELEVATION = (-24.8, 2.0)   # degrees: the Velodyne HDL-64E of the KITTI recordings
KITTI_TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]])


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def generate_drive(seed: int, frames: int = 20, size: float = 60.0, beams: int = 64,
                   elevation: tuple[float, float] = HDL64_ELEVATION, azimuths: int = 1000, max_range: float = 60.0,
                   world: World | None = None) -> tuple[World, list[np.ndarray], np.ndarray]:
    """(world, ``frames`` (M_i, 3) frames in their sensors' frames, (frames, 4, 4) sensor-to-world maps):
    street ``seed`` (``worlds.city_block`` of ``size`` metres, or ``world``) scanned at ``frames``
    evenly spaced stops along its road by a ``beams``-beam LiDAR (``scanner.spin_lidar``). Metres;
    deterministic in ``seed``."""
    world = city_block(seed, size) if world is None else world
    rng = np.random.default_rng([seed, 21])
    path = street_path(world, frames)
    heading = 0.08 * np.sin(np.linspace(0.0, 2 * np.pi, frames)) + rng.normal(0.0, 0.01, frames)
    out, poses = [], np.tile(np.eye(4), (frames, 1, 1))
    for i, o in enumerate(path):
        p, _ = spin_lidar(world, o[None], rng, beams=beams, elevation=elevation, azimuths=azimuths, max_range=max_range)
        r = _yaw(heading[i])
        poses[i, :3, :3], poses[i, :3, 3] = r, o
        out.append((p - o) @ r)                       # r^T (p - o), row by row
    return world, out, poses
