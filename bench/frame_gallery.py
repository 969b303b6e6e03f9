"""Pictures of single LiDAR frames of the generated test streets: the scan, npsr's scene model cut by
free space (the default of a scan with sensors) and trimmed at 3 voxels (the earlier default),
screened Poisson with 5 % density trimming, and the truth the frame sees; one PNG per kind.

    python bench/frame_gallery.py --kinds street32 street64 --out docs/scenes

The frames are the first test street of ``npsr bench --scenes streetNN`` (seed
``scans.TEST_SCENE_SEED0``, never trained on), made with that bench's settings (0.2 m voxels), seen
from above at 55 degrees over a square of 36 m about the sensor. The truth is the bench's observed
surface: in the sensor's line of sight and field of view, within 1 m of a scan point.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
from npsr.evaluation.scenes import SCENE_KINDS, make_test_scene, observed_surface, scene_runner
from npsr.io import write_atomic
from npsr.methods import make_method
from npsr.normals.orientation import oriented_normals
from npsr.synthetic.scans import TEST_SCENE_SEED0

SIZE = 330
SPAN = 36.0  # metres shown about the sensor


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kinds", nargs="+", default=["street32"], choices=[k for k in SCENE_KINDS if SCENE_KINDS[k].beams])
    ap.add_argument("--out", default="docs/scenes")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rec, poisson = make_method("npsr", model="scene"), make_method("spsr_trim0.05")
    for kind in a.kinds:
        k, seed = SCENE_KINDS[kind], TEST_SCENE_SEED0
        world, points, sensors, (truth, _) = make_test_scene(kind, seed)
        normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
        extent = float(np.ptp(points, axis=0).max())
        meshes = {"npsr, free space (default)": scene_runner(rec, k.voxel_size, extent, sensors)(points, normals),
                  "npsr, --trim 3": scene_runner(rec, k.voxel_size, extent, None, 3.0)(points, normals),
                  "screened Poisson, 5 % density trim": scene_runner(poisson, k.voxel_size, extent)(points, normals)}
        centre = sensors[0].copy()
        centre[2] = world.ground(centre[None, :2])[0] + 1.0
        scale, view = 0.95 * SIZE / SPAN, z_up_view(25.0, 55.0)
        near = lambda x: (np.abs(x[:, :2] - centre[:2]) < SPAN / 2).all(axis=1)
        panels = [(f"{kind}: {len(points)} points", render_points(points[near(points)], centre, scale, SIZE, view))]
        for label, mesh in meshes.items():
            keep = near(mesh.triangles_center)
            panels.append((label, render_mesh(mesh.submesh([np.flatnonzero(keep)], append=True), centre, scale, SIZE, view)))
        seen = observed_surface(truth, points, k, world, seed)
        panels.append(("truth the frame sees", render_points(seen[near(seen)][::2], centre, scale, SIZE, view)))
        write_atomic(out / f"frame_{kind}.png", strip_png(panels))
        print(kind, flush=True)


if __name__ == "__main__":
    main()
