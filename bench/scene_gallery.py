"""Pictures of generated test scenes: the scan, npsr's scene model, its classical twin
(``dpsr_denoise``: the same denoising, area weights and stray rule), screened Poisson and the
truth, one PNG per scene.

    python bench/scene_gallery.py --out docs/scenes [--scene-weights W] [--count 2]

The scenes are the first test streets and rooms of ``npsr.evaluation.scenes`` (seeds from
``scans.TEST_SCENE_SEED0``, never trained on), made with that bench's methods and settings
(windows of its voxel size, ``trim`` 3; screened Poisson with density trimming). Rooms are drawn
without their ceiling (what lies within 0.3 m of the highest point is left out) so that the
inside shows; streets from above at 50 degrees. The truth is the true surface sampled densely
near the scan (within the bench's observed radius).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from npsr.io import write_atomic
from npsr.methods import make_method
from npsr.normals.orientation import oriented_normals
from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
from npsr.evaluation.scenes import SCENE_KINDS, make_test_scene, observed_surface, scene_runner
from npsr.synthetic.scans import TEST_SCENE_SEED0

SIZE = 480


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/scenes")
    ap.add_argument("--count", type=int, default=1, help="scenes of each kind")
    ap.add_argument("--scene-weights", help="a candidate scene model's weights, drawn in place of the shipped one")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    # the scene bench's methods: dpsr_denoise has the scene model's denoising, area weights and stray rule
    methods = {name: make_method(name, a.scene_weights, model="scene") for name in ("npsr", "dpsr_denoise", "spsr_trim0.05")}
    for kind in ("street", "room"):   # the frames have bench/frame_gallery.py
        k = SCENE_KINDS[kind]
        for s in range(a.count):
            seed = TEST_SCENE_SEED0 + s
            _, points, sensors, (gt, _) = make_test_scene(kind, seed)
            normals = oriented_normals(points, 16, viewpoint=sensors, scene=True)
            extent = float(np.ptp(points, axis=0).max())
            meshes = {name: scene_runner(method, k.voxel_size, extent)(points, normals) for name, method in
                      (("npsr, scene model", methods["npsr"]), ("dpsr_denoise", methods["dpsr_denoise"]),
                       ("spsr, density trim 0.05", methods["spsr_trim0.05"]))}
            truth = observed_surface(gt, points, k)
            top = points[:, 2].max() - 0.3 if kind == "room" else np.inf
            view = z_up_view(30.0, 60.0 if kind == "room" else 50.0)
            lo, hi = points.min(axis=0), points.max(axis=0)
            centre, scale = (lo + hi) / 2, 0.9 * SIZE / float(np.linalg.norm(hi - lo))
            below = lambda q: q[q[:, 2] < top]
            panels = [(f"scan: {len(points)} points", render_points(below(points)[::max(1, len(points) // 80000)],
                                                                    centre, scale, SIZE, view))]
            for name, mesh in meshes.items():
                shown = mesh.copy()
                shown.update_faces(shown.triangles_center[:, 2] < top)
                panels.append((f"{name}: {len(mesh.faces)} faces", render_mesh(shown, centre, scale, SIZE, view)))
            panels.append(("truth (observed surface)", render_points(below(truth)[::max(1, len(truth) // 150000)],
                                                                     centre, scale, SIZE, view)))
            write_atomic(out / f"{kind}_{seed}.png", strip_png(panels))
            print(kind, seed, flush=True)


if __name__ == "__main__":
    main()
