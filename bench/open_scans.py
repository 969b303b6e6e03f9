"""Single-view and open scans with their defaults: pictures and the distance of every face to the points.

    python bench/open_scans.py ../shared/data/scans/pcl --out docs/scenes

For each scan (the PCL lamppost and table scene), the mesh of ``npsr reconstruct SCAN -o OUT
--estimate-normals`` as a user runs it (defaults: one grid of 128^3, the object model, an open cloud
trimmed at 3 voxels), the same with ``--closed`` (the closed mesh, as the default was before), a
windowed run with the scan's sensor (cut by free space; the table only, whose PCD VIEWPOINT is its
camera), and screened Poisson with 5 % density trimming (Open3D, depth 7, on npsr's estimated normals)
where Open3D imports. Prints, for each mesh, its faces and the largest distance of a face's centroid
to the points in voxels of its grid; writes one PNG per scan (``open_<name>.png``).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from npsr.common.knn import knn
from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
from npsr.io import read_cloud_file, write_atomic

SCANS = [  # name, view (None: z up), voxel size of a windowed run with the file's sensor (None: none)
    ("lamppost", None, None),
    ("table_scene_mug_stereo_textured", np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]), 0.01),
]
SIZE = 360


def run(src: Path, out: Path, *extra: str) -> trimesh.Trimesh:
    cmd = [sys.executable, "-m", "npsr", "reconstruct", str(src), "-o", str(out), "--estimate-normals", "--progress", "never",
           *extra]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr.strip()}")
    print(" ", " ".join(cmd[3:]), "|", r.stderr.strip().replace("\n", " | ") or "(no warning)", flush=True)
    return trimesh.load(out, process=False)


def spsr(src: Path) -> trimesh.Trimesh | None:
    try:
        from npsr.methods import make_method
        method = make_method("spsr_trim0.05")
    except Exception as e:  # Open3D missing or broken: the picture goes without it
        print("  screened Poisson skipped:", e)
        return None
    from npsr.pipeline import file_normals
    p, n = file_normals(read_cloud_file(src), None, 16, scene=False)
    return method.reconstruct(p, n, 128)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--out", default="docs/scenes")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, view, voxel_size in SCANS:
        src = Path(a.folder) / f"{name}.pcd"
        if not src.exists():
            continue
        print(name, flush=True)
        points = read_cloud_file(src).points
        points = points[np.isfinite(points).all(axis=1)]
        grid_voxel = float(np.ptp(points, axis=0).max()) / (0.8 * 128)   # the object grid: the cloud spans 0.8 of 128
        view = z_up_view() if view is None else view
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre, scale = (lo + hi) / 2, 0.85 * SIZE / float(np.linalg.norm(hi - lo))
        panels = [(f"{name}: {len(points)} points", render_points(points[:: max(1, len(points) // 60000)], centre, scale, SIZE, view))]
        with tempfile.TemporaryDirectory() as tmp:
            meshes = [("npsr, defaults", run(src, Path(tmp) / "a.ply"), grid_voxel),
                      ("npsr --closed (the default before)", run(src, Path(tmp) / "b.ply", "--closed"), grid_voxel)]
            if voxel_size is not None:
                meshes.append((f"npsr --voxel-size {voxel_size:g}, free space", run(src, Path(tmp) / "c.ply", "--voxel-size",
                                                                                   str(voxel_size)), voxel_size))
        poisson = spsr(src)
        if poisson is not None:
            meshes.append(("screened Poisson, 5 % density trim", poisson, grid_voxel))
        for label, mesh, voxel in meshes:
            d = knn(points, mesh.triangles_center)[0] / voxel
            print(f"  {label}: {len(mesh.faces)} faces, farthest face {d.max():.2f} voxels, "
                  f"{(d > 3).mean():.1%} of the faces over 3 voxels", flush=True)
            panels.append((f"{label}: {len(mesh.faces)} faces", render_mesh(mesh, centre, scale, SIZE, view)))
        write_atomic(out / f"open_{name}.png", strip_png(panels))


if __name__ == "__main__":
    main()
