"""Virtual scanners that cast rays against a ``worlds.World``: a spinning LiDAR along a path and
a depth camera, with the effects of real sensors.

Each returns (M, 3) points and the (M, 3) position of the sensor that saw each point (metres), so
a scan can be oriented as a real one is (``--viewpoint``, or a sensor per point). Effects: range
noise (Gaussian, a floor plus a share of the range), dropouts that grow with range, density that
falls with range (rays spread out) and occlusion (only the first hit of a ray returns).
"""
from __future__ import annotations

import numpy as np

from npsr.synthetic.worlds import World


def _returns(world: World, origin: np.ndarray, dirs: np.ndarray, max_range: float, rng: np.random.Generator,
             noise: float, noise_share: float, dropout: float) -> np.ndarray:
    """(M, 3) points where the rays from ``origin`` come back: first hits within ``max_range`` and
    the world's bounds, less dropouts (``dropout`` near, up to three times that at full range), with range noise."""
    t, _ = world.cast(origin, dirs, max_range)
    hit = np.isfinite(t)
    hit[hit] = ((origin + t[hit, None] * dirs[hit] >= world.bounds[0]) & (origin + t[hit, None] * dirs[hit] <= world.bounds[1])).all(axis=1)
    t, d = t[hit], dirs[hit]
    keep = rng.random(len(t)) > dropout * (1 + 2 * (t / max_range) ** 2)
    t, d = t[keep], d[keep]
    t = t + rng.normal(size=len(t)) * (noise + noise_share * t)
    return origin + t[:, None] * d


def spin_lidar(world: World, path: np.ndarray, rng: np.random.Generator, beams: int = 32,
               elevation: tuple[float, float] = (-25.0, 12.0), azimuths: int = 900, max_range: float = 60.0,
               noise: float = 0.01, noise_share: float = 0.001, dropout: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """A spinning LiDAR with ``beams`` lasers spread over ``elevation`` (degrees) and ``azimuths``
    firings a turn, one turn at each (P, 3) position of ``path``; firing angles are jittered.
    Returns (points, sensor positions), both (M, 3)."""
    pts, sensors = [], []
    for o in np.asarray(path, dtype=np.float64):
        el = np.deg2rad(np.linspace(*elevation, beams))[:, None] + rng.normal(0, 1e-3, (beams, azimuths))
        az = (np.arange(azimuths) / azimuths * 2 * np.pi + rng.uniform(0, 2 * np.pi / azimuths))[None, :] + 0 * el
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        d = d.transpose(1, 0, 2).reshape(-1, 3)  # azimuth-major: a chunk of rays is a narrow wedge
        p = _returns(world, o, d, max_range, rng, noise, noise_share, dropout)
        pts.append(p), sensors.append(np.broadcast_to(o, p.shape))
    return np.concatenate(pts), np.concatenate(sensors).copy()


def depth_camera(world: World, position: np.ndarray, target: np.ndarray, rng: np.random.Generator,
                 width: int = 160, height: int = 120, fov: float = 70.0, max_range: float = 8.0,
                 noise: float = 0.002, noise_share: float = 0.004, dropout: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """A pinhole depth camera at ``position`` looking at ``target`` (horizontal field of view
    ``fov`` degrees, ``width`` x ``height`` pixels). Returns (points, sensor positions), (M, 3)."""
    o = np.asarray(position, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - o
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= max(np.linalg.norm(right), 1e-12)
    up = np.cross(right, fwd)
    f = 0.5 * width / np.tan(np.deg2rad(fov) / 2)
    u, v = np.meshgrid(np.arange(width) - width / 2 + 0.5, np.arange(height) - height / 2 + 0.5)
    d = fwd * f + u.reshape(-1, 1) * right - v.reshape(-1, 1) * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = _returns(world, o, d, max_range, rng, noise, noise_share, dropout)
    return p, np.broadcast_to(o, p.shape).copy()


def street_path(world: World, steps: int, height: float = 1.8) -> np.ndarray:
    """(steps, 3) sensor positions along the middle of a ``city_block``'s road (y = 0), ``height``
    metres above the ground."""
    lo, hi = world.bounds
    x = np.linspace(lo[0] + 2, hi[0] - 2, steps)
    xy = np.c_[x, np.zeros(steps)]
    return np.c_[xy, world.ground(xy) + height]
