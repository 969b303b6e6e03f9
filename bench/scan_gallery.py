"""Pictures of the scans: the points, then the mesh of each set of weights, one PNG per scan.

    python bench/scan_gallery.py ../shared/data/scans/pcl --out docs/scans [--weights object scene dpsr W ...]

Every mesh is made by the command a user runs (``npsr reconstruct SCAN -o OUT --estimate-normals
--voxel-size S --trim 3``, plus the scan's options and ``--weights W``), the same settings as
``bench/scans.sh``; ``object`` and ``scene`` name the shipped models (``--model``), ``dpsr`` the
classical solver, anything else a weights file. Each PNG
shows the points and one mesh per entry, from one view: z up (30 degrees round, 35 above the
horizon), or the camera's own for the table scene. Scans missing from the folder are skipped.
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
SIZE = 420


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--out", default="docs/scans")
    ap.add_argument("--weights", nargs="+", default=["object", "scene"], help="object, scene, dpsr, or weights files")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, voxel, extra, view in SCANS:
        src = Path(a.folder) / f"{name}.pcd"
        if not src.exists():
            continue
        points = read_cloud_file(src).points
        view = z_up_view() if view is None else view
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre, scale = (lo + hi) / 2, 0.85 * SIZE / float(np.linalg.norm(hi - lo))
        panels = [(f"{name}: {len(points)} points", render_points(points[:: max(1, len(points) // 60000)],
                                                                    centre, scale, SIZE, view))]
        with tempfile.TemporaryDirectory() as tmp:
            for w in a.weights:
                mesh_path = Path(tmp) / f"{len(panels)}.ply"
                cmd = [sys.executable, "-m", "npsr", "reconstruct", str(src), "-o", str(mesh_path), "--estimate-normals",
                       "--voxel-size", str(voxel), "--trim", "3", *extra, "--progress", "never"]
                cmd += (["--method", "dpsr"] if w == "dpsr" else ["--model", w] if w in ("object", "scene")
                        else ["--weights", w])
                subprocess.run(cmd, check=True, capture_output=True)
                mesh = trimesh.load(mesh_path, process=False)
                label = {"object": "npsr, object model (before)", "scene": "npsr, scene model (after)",
                         "dpsr": "DPSR"}.get(w, Path(w).parent.name or w)
                panels.append((f"{label}: {len(mesh.faces)} faces", render_mesh(mesh, centre, scale, SIZE, view)))
        write_atomic(out / f"{name}.png", strip_png(panels))
        print(name, flush=True)


if __name__ == "__main__":
    main()
