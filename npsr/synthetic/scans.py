"""Generated scenes, scanned: streets along their road by a spinning LiDAR, rooms from inside.

Seeds: training scenes from ``TRAIN_SCENE_SEED0``, held-back ones from ``VAL_SCENE_SEED0``, and the
test scenes of ``npsr bench --scenes`` from ``TEST_SCENE_SEED0``, which nothing trains on.
"""
from __future__ import annotations

import numpy as np

TRAIN_SCENE_SEED0 = 0
VAL_SCENE_SEED0 = 500_000
TEST_SCENE_SEED0 = 1_000_000
SCENE_SIZE = 40.0        # metres, the edge of a block
SCAN_POSITIONS = 10      # scanner positions along the street
KINDS = ("street", "room")


def scan_room(seed: int):
    """(world, (M, 3) points, (M, 3) sensor positions) of room ``seed`` scanned from inside, metres.

    A tripod LiDAR (96 beams from 60 degrees down to 75 up) stands in the room with probability
    0.7, and 2 to 6 depth-camera views look from head height at random points of the room; every
    sensor stands in the air of the room, away from the walls.
    """
    from npsr.synthetic.scanner import depth_camera, spin_lidar
    from npsr.synthetic.worlds import room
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
    from npsr.synthetic.scanner import spin_lidar, street_path
    from npsr.synthetic.worlds import city_block
    world = city_block(seed, size)
    rng = np.random.default_rng([seed, 1])
    points, sensors = spin_lidar(world, street_path(world, positions), rng)
    return world, points, sensors


def scan_street_frame(seed: int, beams: int = 32, size: float = SCENE_SIZE):
    """(world, (M, 3) points, (M, 3) sensor positions) of street ``seed`` seen in one turn of a
    spinning LiDAR of ``beams`` beams (16, 32, 64 or 128: ``sensors.SPINNING``), metres; the
    same pose for every sensor.

    The sensor stands on the road, within 6 m of the block's middle along it and 1.5 m across,
    1.7 to 2.0 m above the ground, its frame tilted by up to about 1.5 degrees (roll and pitch,
    Gaussian, 0.7 degrees)."""
    from npsr.synthetic.sensors import BEAMS, lidar_frame
    from npsr.synthetic.worlds import city_block
    if beams not in BEAMS:
        raise ValueError(f"beams must be one of {sorted(BEAMS)}, got {beams}")
    world = city_block(seed, size)
    position, tilt = street_frame_pose(world, seed)
    points, sensors = lidar_frame(world, position, beams, np.random.default_rng([seed, 12, beams]), tilt=tilt)
    return world, points, sensors


def street_frame_pose(world, seed: int) -> tuple[np.ndarray, tuple[float, float]]:
    """The (3,) position and (roll, pitch) tilt in degrees of the sensor of ``scan_street_frame(seed)``
    in its ``world``: the same for every sensor."""
    pose = np.random.default_rng([seed, 11])
    xy = np.array([pose.uniform(-6.0, 6.0), pose.uniform(-1.5, 1.5)])
    position = np.r_[xy, world.ground(xy[None])[0] + pose.uniform(1.7, 2.0)]
    tilt = tuple(float(t) for t in np.clip(pose.normal(0.0, 0.7, 2), -1.5, 1.5))
    return position, tilt
