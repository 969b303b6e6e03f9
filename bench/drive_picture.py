"""A generated drive, as a user has one on disk, reconstructed as ``npsr reconstruct DRIVE`` does it;
a picture of the fused scan beside the mesh.

    python bench/drive_picture.py --out docs/scenes/drive.png [--frames 24] [--voxel-size 0.2]

The drive is a street never trained on (``worlds.city_block`` of 60 m, seed ``TEST_SCENE_SEED0`` + 20)
scanned by a 64-beam LiDAR (HDL-64E elevations) at ``--frames`` stops along its road
(``synthetic.drive``), written in the KITTI odometry layout (``velodyne/*.bin``, ``poses.txt`` of
camera poses, ``calib.txt`` with its Tr) to a temporary folder and read back through
``pipeline.reconstruct_file`` with the defaults (frames fused with each point's sensor, normals
estimated towards it, the scene model, free space trimming). Prints the counts, the stage times
and the scores against the true surface (as ``npsr bench --scenes`` scores them); the PNG is
palette-quantised to stay small.
"""
from __future__ import annotations

import argparse
import io
import tempfile
from pathlib import Path

import numpy as np


def surface_area(world) -> float:
    """Square metres of the world's solids and ground (an upper bound of their union's boundary): how many
    truth samples to draw."""
    e = world.boxes[:, 1] - world.boxes[:, 0]
    c, sp = world.cylinders, world.spheres
    return float(2 * (e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 0] * e[:, 2]).sum()
                 + (2 * np.pi * c[:, 2] * (c[:, 4] - c[:, 3])).sum() + (4 * np.pi * sp[:, 3] ** 2).sum()
                 + np.prod(world.bounds[1, :2] - world.bounds[0, :2]))


def main() -> None:
    from PIL import Image

    from npsr.common.timings import stage_table
    from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
    from npsr.evaluation.scenes import SceneKind, observed_surface, scene_scores
    from npsr.io import write_atomic
    from npsr.io.drives import write_kitti_drive
    from npsr.pipeline import reconstruct_file
    from npsr.synthetic.drive import KITTI_TR, generate_drive
    from npsr.synthetic.scans import TEST_SCENE_SEED0

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/scenes/drive.png")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--voxel-size", type=float, default=0.2)
    ap.add_argument("--size", type=int, default=560, help="pixels of each panel's edge")
    ap.add_argument("--mesh", help="also keep the mesh here (PLY)")
    a = ap.parse_args()
    seed = TEST_SCENE_SEED0 + 20
    world, frames, poses = generate_drive(seed, frames=a.frames)
    with tempfile.TemporaryDirectory() as tmp:
        write_kitti_drive(Path(tmp) / "drive", frames, poses, KITTI_TR)
        mesh = reconstruct_file(Path(tmp) / "drive", a.mesh or Path(tmp) / "drive.ply", voxel_size=a.voxel_size)
    run = mesh.metadata["npsr"]
    scan = np.concatenate([f @ m[:3, :3].T + m[:3, 3] for f, m in zip(frames, poses)])
    print(f"{a.frames} frames, {len(scan)} points read, {run['points']} fused -> {len(mesh.faces)} faces, {run['grid']}")
    print(stage_table(run["stages"], run["since_start"]))
    kind = SceneKind(voxel_size=a.voxel_size, tau=a.voxel_size, observed=0.5, density=100.0)   # samples 0.1 m apart
    near = world.crop(scan.min(axis=0) - 1.0, scan.max(axis=0) + 1.0)
    truth = near.surface(int(kind.density * surface_area(near)), np.random.default_rng([seed, 3]))[0]
    scores = scene_scores(mesh, truth, observed_surface(truth, scan, kind), kind)
    print("scores against the true surface (m): " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))
    view = z_up_view(-75.0, 50.0)
    lo, hi = np.percentile(scan, 1, axis=0), np.percentile(scan, 99, axis=0)   # a few far returns do not set the frame
    centre, scale = (lo + hi) / 2, 0.85 * a.size / float(np.linalg.norm((hi - lo)[:2]))
    png = strip_png([(f"{a.frames} frames fused: {run['points']} points", render_points(scan[::max(1, len(scan) // 60000)], centre,
                                                                                          scale, a.size, view)),
                     (f"npsr: {len(mesh.faces)} triangles", render_mesh(mesh, centre, scale, a.size, view))])
    img = Image.open(io.BytesIO(png)).convert("P", palette=Image.Palette.ADAPTIVE, colors=96)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    write_atomic(a.out, buf.getvalue())
    print(f"wrote {a.out} ({len(buf.getvalue()) // 1024} KB)")


if __name__ == "__main__":
    main()
