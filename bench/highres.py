"""High-resolution objects: time and peak memory of one reconstruction per resolution.

    python bench/highres.py --resolution 128 256 512 --out runs/highres.md

Each resolution runs in a fresh process (peak RSS of that process, ru_maxrss), on a generated
shape (seed 7) sampled with 25 000 Poisson-disk points, and is scored against the true shape
with npsr.evaluation.metrics. The memory estimate that the guard checks is printed beside the measurement.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np, torch
from npsr import Reconstructor
from npsr.common.checks import estimate_bytes
from npsr.synthetic.generated import generated_mesh
from npsr.evaluation.metrics import compare_meshes
from npsr.field.grid import to_unit_cube
from npsr.synthetic.sampling import poisson_disk_sample
r = int(sys.argv[1])
gt, _, _ = generated_mesh(7)
p, n = poisson_disk_sample(gt, 25000, np.random.default_rng(0))
rec = Reconstructor.load(device="cpu")
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
mesh = rec.reconstruct(p, n, r)
dt = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
gv, c, s = to_unit_cube(gt.vertices)
g = gt.copy(); g.vertices = gv
m = mesh.copy(); m.vertices = (mesh.vertices - c) * s
sc = compare_meshes(m, g)
cfg = rec.cfg
print(json.dumps({"resolution": r, "seconds": dt, "peak_rss_mib": peak / 1024, "loaded_rss_mib": base / 1024,
                  "estimate_mib": estimate_bytes(r, cfg.width, cfg.proj_hidden, cfg.in_channels) / 2**20,
                  "faces": len(mesh.faces), "watertight": bool(mesh.is_watertight), "chamfer_l1": sc.chamfer_l1,
                  "fscore": sc.fscore[0.01], "threads": torch.get_num_threads()}))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, nargs="+", default=[128, 256, 512])
    ap.add_argument("--out", default="runs/highres.md")
    a = ap.parse_args()
    rows = []
    for r in a.resolution:
        res = subprocess.run([sys.executable, "-c", CHILD, str(r)], capture_output=True, text=True)
        if res.returncode:
            print(res.stderr[-2000:], file=sys.stderr)
            continue
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    lines = ["Generated shape #7, 25 000 Poisson-disk points, default model, float32, "
             f"{rows[0]['threads'] if rows else '?'} threads; one fresh process per row.\n",
             "| resolution | seconds | peak RSS (MiB) | RSS before the call (MiB) | guard's estimate (MiB) | faces | watertight | CD-L1 | F@1% |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['resolution']} | {r['seconds']:.1f} | {r['peak_rss_mib']:.0f} | {r['loaded_rss_mib']:.0f} | "
                     f"{r['estimate_mib']:.0f} | {r['faces']} | {r['watertight']} | {r['chamfer_l1']:.4f} | {r['fscore']:.3f} |")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
