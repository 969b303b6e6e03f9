"""Per-frame time of a scene: npsr against screened Poisson with 5 % density trimming, on the same
generated LiDAR frames, in one run.

    python bench/scene_speed.py --out runs/scene_speed                      # 3 frames of 64 beams, 0.2 m
    python bench/scene_speed.py --frames 5 --beams 64 32 --load --out runs/scene_speed

Each frame is a generated street (``worlds.city_block`` of 60 m, seeds from ``TEST_SCENE_SEED0``, never
trained on) scanned by one turn of a spinning LiDAR in the middle of its road (HDL-64E elevations for
64 beams, HDL-32E's for 32), 25-75k points. Two timings per frame and method, alternating:

- in-process, the same cloud and normals for both (estimated once, towards the sensor): npsr's
  ``reconstruct_scene`` as ``npsr reconstruct --voxel-size`` runs it (the scene model, its default
  windows, the sensor given, so free space trims it), with its stage times; Open3D's screened Poisson
  at the depth whose cells are at most the voxel size, then the 5 % density trim
  (``methods.ScreenedPoisson``, as ``npsr bench --scenes`` runs it);
- whole processes, as users run them, each timed from its start to its exit: ``npsr reconstruct
  FRAME.bin --estimate-normals --voxel-size``, and an Open3D script that reads the frame, estimates
  and orients normals with Open3D, runs the same Poisson and trim, and writes.

Medians over ``--repeats`` runs and over the frames, with the ratio npsr / screened Poisson per frame
(median of the ratios). ``--load`` repeats everything beside one CPU-bound process. Writes
OUT/scene_speed.md and OUT/scene_speed.csv. Timings on a machine shared with other jobs are noisy:
the report names the machine's load average at the start and the end.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np
from timing import busy_core

ELEVATIONS = {64: (-24.8, 2.0), 32: (-30.67, 10.67), 16: (-15.0, 15.0)}   # degrees: HDL-64E, HDL-32E, VLP-16
O3D_SCRIPT = """
import sys, numpy as np, open3d as o3d
p = np.fromfile(sys.argv[1], dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
pcd.orient_normals_towards_camera_location(np.zeros(3))
mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(sys.argv[3]), width=0, scale=1.1,
                                                                        linear_fit=False)
d = np.asarray(dens)
mesh.remove_vertices_by_mask(d < np.quantile(d, 0.05))
o3d.io.write_triangle_mesh(sys.argv[2], mesh)
"""


def make_frame(seed: int, beams: int) -> tuple[np.ndarray, np.ndarray]:
    """((M, 3) points in the sensor's frame, (3,) the sensor in the world) of one LiDAR turn mid-street."""
    from npsr.synthetic.scanner import spin_lidar, street_path
    from npsr.synthetic.worlds import city_block
    world = city_block(seed, 60.0)
    origin = street_path(world, 3)[1]
    p, _ = spin_lidar(world, origin[None], np.random.default_rng([seed, 5]), beams=beams, elevation=ELEVATIONS[beams],
                      azimuths=1000)
    return p - origin, origin


def _in_process(p, n, voxel, rec, spsr, repeats: int) -> dict:
    from npsr.common.timings import StageClock
    from npsr.methods.baselines import octree_depth
    from npsr.scenes.sliding import reconstruct_scene
    depth = octree_depth(float(np.ptp(p, axis=0).max()), voxel)
    t_npsr, t_spsr, stages = [], [], []
    for _ in range(repeats):
        clock = StageClock()
        t = time.perf_counter()
        mesh = reconstruct_scene(rec, p, n, voxel, sensors=np.zeros(3), progress=False, stage=clock)
        t_npsr.append(time.perf_counter() - t)
        clock.stop()
        stages.append({k: v for k, v in clock.times.items() if k != "start-up"}
                      | {f"{k} cpu": v for k, v in clock.cpu_times.items() if k != "start-up"})
        t = time.perf_counter()
        other = spsr.reconstruct(p, n, 2 ** depth)
        t_spsr.append(time.perf_counter() - t)
    keys = stages[0].keys()
    return {"npsr_s": statistics.median(t_npsr), "spsr_s": statistics.median(t_spsr), "depth": depth,
            "npsr_faces": len(mesh.faces), "spsr_faces": len(other.faces),
            "stages": {k: statistics.median(s.get(k, 0.0) for s in stages) for k in keys}}


def _processes(path: Path, voxel: float, depth: int, out: Path, repeats: int) -> dict:
    t_npsr, t_spsr = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "npsr", "reconstruct", str(path), "-o", str(out / "npsr_frame.ply"),
                        "--estimate-normals", "--voxel-size", str(voxel), "--progress", "never"],
                       capture_output=True, check=True)
        t_npsr.append(time.perf_counter() - t)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", O3D_SCRIPT, str(path), str(out / "spsr_frame.ply"), str(depth)],
                       capture_output=True, check=True)
        t_spsr.append(time.perf_counter() - t)
    return {"npsr_s": statistics.median(t_npsr), "spsr_s": statistics.median(t_spsr)}


def main() -> None:
    from npsr.evaluation.evaluate import write_report
    from npsr.methods import make_method
    from npsr.methods.baselines import ScreenedPoisson
    from npsr.normals.orientation import oriented_normals
    from npsr.synthetic.scans import TEST_SCENE_SEED0

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=3, help="generated frames per beam count")
    ap.add_argument("--beams", type=int, nargs="+", default=[64], choices=sorted(ELEVATIONS))
    ap.add_argument("--voxel-size", type=float, default=0.2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-processes", action="store_true", help="only the in-process timings")
    ap.add_argument("--load", action="store_true", help="also time everything beside one CPU-bound process")
    ap.add_argument("--out", default="runs/scene_speed")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = make_method("npsr", None, model="scene")
    spsr = ScreenedPoisson(trim=0.05)
    load_start = os.getloadavg()
    rows = []
    frames = [(beams, TEST_SCENE_SEED0 + i) for beams in a.beams for i in range(a.frames)]
    for loaded in ([False, True] if a.load else [False]):
        with busy_core(loaded):
            for beams, seed in frames:
                p, _ = make_frame(seed, beams)
                path = out / f"frame_{beams}_{seed}.bin"
                path.write_bytes(np.c_[p, np.zeros(len(p))].astype("<f4").tobytes())
                p = np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)  # as the file gives them
                n = oriented_normals(p, 16, viewpoint=np.zeros(3), scene=True)
                row = {"beams": beams, "seed": seed, "points": len(p), "loaded": loaded}
                row.update(_in_process(p, n, a.voxel_size, rec, spsr, a.repeats))
                if not a.no_processes:
                    proc = _processes(path, a.voxel_size, row["depth"], out, a.repeats)
                    row.update(process_npsr_s=proc["npsr_s"], process_spsr_s=proc["spsr_s"])
                rows.append(row)
                print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items() if k != "stages"}, flush=True)
    load_end = os.getloadavg()
    write_report(out, "scene_speed.csv", _csv(rows))
    report = _markdown(rows, a, load_start, load_end)
    write_report(out, "scene_speed.md", report)
    print(report)


def _csv(rows: list[dict]) -> str:
    keys = [k for k in rows[0] if k != "stages"]
    stage_keys = list(dict.fromkeys(k for r in rows for k in r["stages"]))
    lines = [",".join(keys + [f"stage_{k}" for k in stage_keys])]
    lines += [",".join([str(r[k]) for k in keys] + [f"{r['stages'].get(k, 0.0):.3f}" for k in stage_keys]) for r in rows]
    return "\n".join(lines) + "\n"


def _markdown(rows: list[dict], a, load_start, load_end) -> str:
    med = statistics.median
    lines = [f"Generated {', '.join(map(str, a.beams))}-beam frames ({a.frames} each, seeds from TEST_SCENE_SEED0), "
             f"voxel size {a.voxel_size:g} m, median of {a.repeats} run(s) each; {os.cpu_count()} CPUs, load average "
             f"{load_start[0]:.1f} at the start and {load_end[0]:.1f} at the end. Seconds.", "",
             "| frames | points | npsr (in-process) | screened Poisson + trim | ratio | npsr (process) | Open3D script (process) | ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for loaded in sorted({r["loaded"] for r in rows}):
        for beams in sorted({r["beams"] for r in rows}):
            rs = [r for r in rows if r["beams"] == beams and r["loaded"] == loaded]
            ratio = med(r["npsr_s"] / r["spsr_s"] for r in rs)
            cells = [f"{len(rs)} x {beams} beams" + (", beside a busy process" if loaded else ""),
                     f"{med(r['points'] for r in rs):.0f}", f"{med(r['npsr_s'] for r in rs):.2f}",
                     f"{med(r['spsr_s'] for r in rs):.2f}", f"{ratio:.2f}"]
            if "process_npsr_s" in rs[0]:
                cells += [f"{med(r['process_npsr_s'] for r in rs):.2f}", f"{med(r['process_spsr_s'] for r in rs):.2f}",
                          f"{med(r['process_npsr_s'] / r['process_spsr_s'] for r in rs):.2f}"]
            else:
                cells += ["", "", ""]
            lines.append("| " + " | ".join(cells) + " |")
    stage_keys = list(dict.fromkeys(k for r in rows for k in r["stages"]))
    lines += ["", "npsr's stages, in-process (medians over all frames, seconds):", "",
              "| " + " | ".join(stage_keys) + " |", "|" + "---|" * len(stage_keys),
              "| " + " | ".join(f"{med(r['stages'].get(k, 0.0) for r in rows):.2f}" for k in stage_keys) + " |"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
