"""Pictures of every real scan: the points, npsr, DPSR and screened Poisson, one PNG per scan.

    python bench/scan_gallery.py ../shared/data/scans/pcl --out docs/scans

npsr's mesh is made by the command a user runs, with the defaults (``npsr reconstruct SCAN -o OUT
--estimate-normals --voxel-size S`` plus the scan's options: the scene model, cut by the free space of
the scan's sensor where it has one, else by its inferred sensors or the default trim); DPSR by the
same command with ``--method dpsr`` (the same normals, denoising and trim); screened Poisson (Open3D,
the octree depth whose cells are at most S, 5 % density trim) on npsr's estimated normals. The
stderr of each run (warnings) and its faces are printed. Each PNG shows the panels from one view:
z up (30 degrees round, 35 above the horizon), or the camera's own for the table scene. Scans
missing from the folder are skipped; without Open3D the screened Poisson panel is left out.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from npsr.io import read_cloud_file, write_atomic
from npsr.evaluation.render import render_mesh, render_points, strip_png, z_up_view
from npsr.methods.baselines import octree_depth

SCANS = [  # name, voxel size, extra options, view (None: z up)
    ("room_scan1", 0.05, ["--viewpoint", "0,0,0"], None),
    ("room_scan2", 0.05, ["--viewpoint", "0,0,0"], None),
    ("table_scene_mug_stereo_textured", 0.005, [], np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])),
    ("region_growing_tutorial", 20, [], None),
    ("lamppost", 0.02, [], None),
    ("samp11-utm", 1.0, [], None),
    ("samp21-utm", 1.0, [], None),
    ("CSite1_red2-utm", 2.0, [], None),
]
SIZE = 360
LABELS = {"npsr": "npsr (defaults)", "dpsr": "DPSR (same steps)"}


def run(src: Path, out: Path, voxel: float, extra: list[str], method: str) -> trimesh.Trimesh:
    """The mesh of ``npsr reconstruct`` with the user's defaults for this scan (``--method``), its warnings printed."""
    cmd = [sys.executable, "-m", "npsr", "reconstruct", str(src), "-o", str(out), "--estimate-normals",
           "--voxel-size", str(voxel), *extra, "--method", method, "--progress", "never"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr.strip()}")
    print(" ", method, "|", r.stderr.strip().replace("\n", " | ") or "(no warning)", flush=True)
    return trimesh.load(out, process=False)


def screened_poisson(src: Path, voxel: float, extra: list[str]) -> trimesh.Trimesh | None:
    """Open3D's screened Poisson with 5 % density trimming on npsr's estimated normals, None without Open3D."""
    try:
        from npsr.methods import make_method
        method = make_method("spsr_trim0.05")
    except Exception as e:  # Open3D missing or broken: the picture goes without it
        print("  screened Poisson skipped:", e)
        return None
    from npsr.pipeline import file_normals
    view = extra[extra.index("--viewpoint") + 1] if "--viewpoint" in extra else None
    p, n = file_normals(read_cloud_file(src), view, 16, scene=True)
    depth = octree_depth(float(np.ptp(p, axis=0).max()), voxel)
    return method.reconstruct(p, n, 2 ** depth)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder")
    ap.add_argument("--out", default="docs/scans")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, voxel, extra, view in SCANS:
        src = Path(a.folder) / f"{name}.pcd"
        if not src.exists():
            continue
        print(name, flush=True)
        points = read_cloud_file(src).points
        view = z_up_view() if view is None else view
        lo, hi = np.percentile(points, [0.5, 99.5], axis=0)   # framed on the scan, not on its few far strays
        centre, scale = (lo + hi) / 2, 0.85 * SIZE / float(np.linalg.norm(hi - lo))
        panels = [(f"{name}: {len(points)} points", render_points(points[:: max(1, len(points) // 60000)],
                                                                    centre, scale, SIZE, view))]
        meshes = {}
        with tempfile.TemporaryDirectory() as tmp:
            for method in ("npsr", "dpsr"):
                meshes[LABELS[method]] = run(src, Path(tmp) / f"{method}.ply", voxel, extra, method)
        poisson = screened_poisson(src, voxel, extra)
        if poisson is not None:
            meshes["screened Poisson, 5 % trim"] = poisson
        for label, mesh in meshes.items():
            print(f"  {label}: {len(mesh.faces)} faces", flush=True)
            panels.append((f"{label}: {len(mesh.faces)} faces", render_mesh(mesh, centre, scale, SIZE, view)))
        write_atomic(out / f"{name}.png", strip_png(panels, colors=64))


if __name__ == "__main__":
    main()
