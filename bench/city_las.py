"""A generated city street as one big LAS scan, for the memory and time of large scenes.

    python bench/city_las.py --points 10000000 --out runs/city.las
    /usr/bin/time -v npsr reconstruct runs/city.las -o runs/city.ply --estimate-normals --voxel-size 0.1 --trim 3

``worlds.city_block`` (``--size`` metres, seed ``--seed``) scanned by ``scanner.spin_lidar`` from
as many positions along the street as it takes to reach ``--points`` returns; the LAS file carries
the sensor position of every point (``io.LAS_SENSOR``), so ``--estimate-normals`` orients towards it.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from npsr.io import write_las
from npsr.synthetic.scanner import spin_lidar, street_path
from npsr.synthetic.worlds import city_block


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--size", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=2_000_000)
    ap.add_argument("--out", default="runs/city.las")
    a = ap.parse_args()
    t = time.perf_counter()
    world = city_block(a.seed, a.size)
    rng = np.random.default_rng(a.seed)
    probe, _ = spin_lidar(world, street_path(world, 9)[4:5], rng)      # returns of one turn, mid-street
    steps = max(2, int(np.ceil(1.25 * a.points / max(len(probe), 1))))  # turns near the ends see less
    chunks, sensors, total = [], [], 0
    for pos in street_path(world, steps):
        p, s = spin_lidar(world, pos[None], rng)
        chunks.append(p.astype(np.float64)), sensors.append(s.astype(np.float32))
        total += len(p)
        if total >= a.points:
            break
    points, sensor = np.concatenate(chunks)[:a.points], np.concatenate(sensors)[:a.points]
    write_las(a.out, points, sensor)
    print(f"{len(points)} points from {len(chunks)} positions, {len(world.boxes)} boxes, "
          f"{time.perf_counter() - t:.1f} s -> {a.out}")


if __name__ == "__main__":
    main()
