"""Pictures of rooms without sensor positions: generated test rooms with their sensors thrown away
(``npsr bench --scenes room_nosensors``) and real indoor scans, cut open at a height and seen from above.

    python bench/room_gallery.py --rooms 1 3 --out docs/scenes                       # generated rooms
    python bench/room_gallery.py --rooms 1 --before /tmp/before --out docs/scenes    # with earlier meshes
    python bench/room_gallery.py --real ../shared/data/scans/pcl/room_scan1.pcd --out /tmp/rooms
    (--made DIR: the command's meshes DIR/SCAN.ply of the real scans, made already)

A generated room (seed ``TEST_SCENE_SEED0`` + N, never trained on): the scan, npsr as ``npsr
reconstruct ROOM --estimate-normals --voxel-size 0.05`` runs it on the points alone (normals oriented
towards the sensors it infers, the mesh cut by their free space), the same with DPSR in its place,
screened Poisson with 5 % density trimming on the same normals, and the true surface within 0.15 m of
the scan. ``--before DIR``: also DIR/room_SEED.ply, a mesh made earlier (another version of npsr),
beside them. A real scan (``--real``): the points and ``npsr reconstruct SCAN --estimate-normals
--voxel-size 0.05`` with its defaults (a PCD whose VIEWPOINT is PCL's default keeps the origin as its
sensor where the origin lies among the points), beside screened Poisson on the normals npsr estimated.
Only what lies below ``--cut`` metres above the floor (the lowest 2 % of the points) is drawn.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
from npsr.evaluation.scenes import SCENE_KINDS, make_test_scene, observed_surface, scene_runner
from npsr.io import write_atomic
from npsr.methods import make_method
from npsr.methods.baselines import octree_depth
from npsr.normals.orientation import oriented_normals
from npsr.synthetic.scans import TEST_SCENE_SEED0

SIZE = 330
VOXEL = 0.05


def _panels(points: np.ndarray, meshes: dict, truth: np.ndarray | None, cut: float, label: str) -> bytes:
    floor = float(np.quantile(points[:, 2], 0.02))
    low = lambda x: x[:, 2] <= floor + cut
    shown = points[low(points)]
    lo, hi = np.quantile(shown, 0.01, axis=0), np.quantile(shown, 0.99, axis=0)   # a few strays do not set the frame
    centre = (lo + hi) / 2
    scale, view = 0.8 * SIZE / float(np.linalg.norm((hi - lo)[:2])), z_up_view(25.0, 55.0)
    panels = [(label, render_points(shown[:: max(1, len(shown) // 40000)], centre, scale, SIZE, view))]
    for name, mesh in meshes.items():
        keep = np.flatnonzero(low(mesh.triangles_center))
        panels.append((name, render_mesh(mesh.submesh([keep], append=True), centre, scale, SIZE, view)))
    if truth is not None:
        t = truth[low(truth)]
        panels.append(("truth the scan sees", render_points(t[:: max(1, len(t) // 40000)], centre, scale, SIZE, view)))
    return strip_png(panels)


def generated(room: int, out: Path, before: Path | None, cut: float) -> None:
    k, seed = SCENE_KINDS["room_nosensors"], TEST_SCENE_SEED0 + room
    _, points, _, (truth, _) = make_test_scene("room_nosensors", seed)
    normals, inferred = oriented_normals(points, 16, scene=True, return_sensors=True)   # the sensors are not given
    extent = float(np.ptp(points, axis=0).max())
    meshes = {}
    if before is not None:
        meshes["npsr before"] = trimesh.load(before / f"room_{seed}.ply", process=False)
    meshes["npsr (defaults)"] = scene_runner(make_method("npsr", model="scene"), k.voxel_size, extent, inferred)(points, normals)
    meshes["dpsr, npsr's steps"] = scene_runner(make_method("dpsr_denoise", model="scene"), k.voxel_size, extent, inferred)(points, normals)
    meshes["screened Poisson, 5 % trim"] = scene_runner(make_method("spsr_trim0.05"), k.voxel_size, extent)(points, normals)
    seen = observed_surface(truth, points, k)
    write_atomic(out / f"room_nosensors_{seed}.png", _panels(points, meshes, seen, cut, f"room {seed}: {len(points)} points"))


def real(path: Path, out: Path, cut: float, made: Path | None) -> None:
    from npsr.io import read_cloud_file
    from npsr.pipeline import file_normals, reconstruct_file
    if made is not None:   # the command's mesh, made already
        mesh = trimesh.load(made / f"{path.stem}.ply", process=False)
    else:
        mesh = reconstruct_file(path, estimate_normals=True, voxel_size=VOXEL)
    cloud = read_cloud_file(path)
    points, normals = file_normals(cloud, scene=True)
    depth = octree_depth(float(np.ptp(points, axis=0).max()), VOXEL)
    spsr = make_method("spsr_trim0.05").reconstruct(points, normals, 2 ** depth)
    write_atomic(out / f"room_{path.stem}.png", _panels(points, {"npsr (defaults)": mesh, "screened Poisson, 5 % trim": spsr}, None,
                                                        cut, f"{path.name}: {len(points)} points"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rooms", type=int, nargs="*", default=[], help="test rooms, counted from TEST_SCENE_SEED0")
    ap.add_argument("--real", nargs="*", default=[], help="real indoor scans")
    ap.add_argument("--before", type=Path, help="a folder of earlier meshes, room_SEED.ply")
    ap.add_argument("--made", type=Path, help="a folder of the command's meshes of the real scans, SCAN.ply (default: made here)")
    ap.add_argument("--cut", type=float, default=1.8, help="metres above the floor drawn (default 1.8)")
    ap.add_argument("--out", type=Path, default=Path("docs/scenes"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    for r in a.rooms:
        generated(r, a.out, a.before, a.cut)
        print("room", r, flush=True)
    for p in a.real:
        real(Path(p), a.out, a.cut, a.made)
        print(p, flush=True)


if __name__ == "__main__":
    main()
