"""Pictures of single LiDAR frames of the generated test streets: the scan, npsr's scene model cut by
free space (the default of a scan with sensors) and trimmed at 3 voxels (the earlier default),
screened Poisson with 5 % density trimming, and the truth the frame sees; one PNG per kind.

    python bench/frame_gallery.py --kinds street32 street64 --out docs/scenes
    python bench/frame_gallery.py --kinds --real FRAME.bin [...] --out docs/scenes   # real frames


The frames are the first test street of ``npsr bench --scenes streetNN`` (seed
``scans.TEST_SCENE_SEED0``, never trained on), made with that bench's settings (0.2 m voxels), seen
from above at 55 degrees over a square of 36 m about the sensor. The truth is the bench's observed
surface: in the sensor's line of sight and field of view, within 1 m of a scan point.

A real frame (``--real``, any scan whose file holds its sensor, such as a KITTI ``.bin`` with the
sensor at the origin) is reconstructed as ``npsr reconstruct FRAME --estimate-normals --voxel-size
0.2`` runs it, and screened Poisson with the density trim runs on the normals npsr estimated; both
are timed (npsr's time includes its normals), and the share of each mesh's area over 1 m from every
point is printed.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
from npsr.evaluation.scenes import SCENE_KINDS, make_test_scene, observed_surface, scene_runner
from npsr.io import write_atomic
from npsr.methods import make_method
from npsr.methods.baselines import octree_depth
from npsr.normals.orientation import oriented_normals
from npsr.synthetic.scans import TEST_SCENE_SEED0

SIZE = 330
SPAN = 36.0  # metres shown about the sensor


def _top_view(label: str, points: np.ndarray, meshes: dict, centre: np.ndarray) -> list:
    """The panels (label, image) of the points and each mesh over ``SPAN`` metres about ``centre``, from above."""
    scale, view = 0.95 * SIZE / SPAN, z_up_view(25.0, 55.0)
    near = lambda x: (np.abs(x[:, :2] - centre[:2]) < SPAN / 2).all(axis=1)
    panels = [(label, render_points(points[near(points)], centre, scale, SIZE, view))]
    for name, mesh in meshes.items():
        keep = near(mesh.triangles_center)
        panels.append((name, render_mesh(mesh.submesh([np.flatnonzero(keep)], append=True), centre, scale, SIZE, view)))
    return panels


def real_frame(path: Path, out: Path, voxel: float = 0.2) -> None:
    """The picture of a real frame, ``out``/frame_STEM.png, and a line of its numbers."""
    from npsr.common.knn import knn
    from npsr.io import read_cloud_file
    from npsr.pipeline import file_normals, file_sensors, reconstruct_file
    t = time.perf_counter()
    mesh = reconstruct_file(path, estimate_normals=True, voxel_size=voxel)
    t_npsr = time.perf_counter() - t
    cloud = read_cloud_file(path)
    points, normals = file_normals(cloud, scene=True)
    sensor = file_sensors(cloud)
    depth = octree_depth(float(np.ptp(points, axis=0).max()), voxel)
    t = time.perf_counter()
    spsr = make_method("spsr_trim0.05").reconstruct(points, normals, 2 ** depth)
    t_spsr = time.perf_counter() - t
    meshes = {"npsr (defaults)": mesh, "screened Poisson, 5 % density trim": spsr}
    for name, m in meshes.items():
        far = knn(points, m.triangles_center)[0] > 1.0
        print(f"{path.name}: {name}: {len(m.faces)} faces, {m.area_faces[far].sum() / m.area:.3f} of the area over 1 m "
              f"from the points", flush=True)
    print(f"{path.name}: {len(points)} points, npsr {t_npsr:.1f} s (with its normals), screened Poisson {t_spsr:.1f} s", flush=True)
    centre = np.zeros(3) if sensor is None else np.asarray(sensor, dtype=float).reshape(-1, 3)[0].copy()
    around = np.linalg.norm(points[:, :2] - centre[:2], axis=1) < 30.0
    centre[:2] = np.median(points[around, :2], axis=0) if around.any() else centre[:2]   # a frame cropped to a camera's view
    close = np.linalg.norm(points[:, :2] - centre[:2], axis=1) < 10.0
    centre[2] = float(np.quantile(points[close, 2], 0.05)) + 1.0 if close.any() else centre[2]
    write_atomic(out / f"frame_{path.name.split('.')[0]}.png", strip_png(_top_view(f"{path.name}: {len(points)} points", points, meshes, centre)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kinds", nargs="*", default=["street32"], choices=[k for k in SCENE_KINDS if SCENE_KINDS[k].beams])
    ap.add_argument("--real", nargs="*", default=[], type=Path, help="real frames whose files hold their sensor")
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
        panels = _top_view(f"{kind}: {len(points)} points", points, meshes, centre)
        near = lambda x: (np.abs(x[:, :2] - centre[:2]) < SPAN / 2).all(axis=1)
        seen = observed_surface(truth, points, k, world, seed)
        panels.append(("truth the frame sees", render_points(seen[near(seen)][::2], centre, 0.95 * SIZE / SPAN, SIZE,
                                                             z_up_view(25.0, 55.0))))
        write_atomic(out / f"frame_{kind}.png", strip_png(panels))
        print(kind, flush=True)
    for path in a.real:
        real_frame(path, out)


if __name__ == "__main__":
    main()
