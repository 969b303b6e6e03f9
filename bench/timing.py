"""Time ``Reconstructor.reconstruct`` in-process (after loading) and report peak memory.

    python bench/timing.py --points 25000 --resolution 64 128 --repeats 5

Each resolution runs in a fresh subprocess so that its peak resident memory (ru_maxrss)
is its own. Prints a Markdown table; medians of ``--repeats`` runs after one warm-up.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, statistics, sys, time
import numpy as np, torch
from npsr import DPSR, Reconstructor
from npsr.data import generated_mesh
from npsr.sampling import poisson_disk_sample
res, points, repeats, method = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
mesh, _, _ = generated_mesh(7)
p, n = poisson_disk_sample(mesh, points, np.random.default_rng(0))
rec = Reconstructor.load() if method == "npsr" else DPSR()
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
rec.reconstruct(p, n, res)
times = []
for _ in range(repeats):
    t = time.perf_counter(); rec.reconstruct(p, n, res); times.append(time.perf_counter() - t)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"method": method, "resolution": res, "median_s": statistics.median(times), "min_s": min(times),
                  "peak_rss_mib": peak / 1024, "rss_before_mib": base / 1024, "threads": torch.get_num_threads()}))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=25000)
    ap.add_argument("--resolution", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--method", nargs="+", default=["npsr", "dpsr"])
    a = ap.parse_args()
    rows = []
    for m in a.method:
        for r in a.resolution:
            out = subprocess.run([sys.executable, "-c", CHILD, str(r), str(a.points), str(a.repeats), m],
                                 capture_output=True, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
    print(f"| method | resolution | points | median s ({a.repeats} runs) | min s | peak RSS MiB | threads |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['resolution']} | {a.points} | {r['median_s']:.3f} | {r['min_s']:.3f} | "
              f"{r['peak_rss_mib']:.0f} | {r['threads']} |")


if __name__ == "__main__":
    main()
