"""Assemble docs/results.md from the outputs of ``npsr bench`` and ``npsr ablate``.

    python scripts/results_md.py --bench runs/bench_dev_clean runs/bench_dev_noisy --ablate runs/ablate \
        --out docs/results.md

Nothing is recomputed here: the tables are copied as the commands wrote them, under the commands
given with ``--commands``.
"""
from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bench", nargs="+", default=[])
    ap.add_argument("--ablate")
    ap.add_argument("--commands", nargs="*", default=[], help="the commands that made the folders, in order")
    ap.add_argument("--out", default="docs/results.md")
    a = ap.parse_args()
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    parts = ["# Results\n",
             f"Machine: {cpu}, {os.cpu_count()} cores (torch's default threads), no GPU; torch {torch.__version__}.\n",
             "Data: the first 40 meshes of the project's development folder (../shared/data/meshes: CAD and ABC parts, "
             "libigl/gpytoolbox test shapes) that load as watertight, in file order, none used in training; held-out "
             "generated shapes for the ablations. Metrics: npsr.metrics (unit box, 100 000 samples per surface, raw "
             "Chamfer-L1, F-score at 1 %, normal consistency).\n",
             "Commands:\n", "```", *a.commands, "```\n"]
    for folder in map(Path, a.bench):
        parts += [f"## Table 2 ({folder.name}): method x condition\n", (folder / "table2.md").read_text(),
                  f"## Table 1 ({folder.name}): resolution sweep\n", (folder / "table1.md").read_text()]
    if a.ablate:
        parts += ["## Tables 5-8: ablations\n", (Path(a.ablate) / "ablations.md").read_text()]
    Path(a.out).write_text("\n".join(parts) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
