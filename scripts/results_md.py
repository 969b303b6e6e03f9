"""Assemble docs/results.md from the outputs of ``npsr bench`` and ``npsr ablate``.

    python scripts/results_md.py --bench runs/bench_dev_clean runs/bench_dev_noisy --ablate runs/ablate \
        --out docs/results.md

Nothing is recomputed here: the tables are copied as the commands wrote them, under the commands
given with ``--commands``.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
from pathlib import Path

import numpy as np
import torch


def steps_table(specs: list[str]) -> str:
    """``label=method@folder,folder`` -> one row per label: mean CD-L1 / F@1% per condition, and watertight."""
    rows, conds = [], []
    for spec in specs:
        label, rest = spec.split("=", 1)
        method, folders = rest.split("@", 1)
        got = [r for f in folders.split(",") for r in csv.DictReader(open(Path(f) / "results.csv")) if r["method"] == method]
        for r in got:
            if r["condition"] not in conds:
                conds.append(r["condition"])
        rows.append((label, got))
    out = ["| step | " + " | ".join(f"{c} CD-L1 / F@1%" for c in conds) + " | watertight |",
           "|---|" + "---|" * (len(conds) + 1)]
    for label, got in rows:
        cells = []
        for c in conds:
            rs = [r for r in got if r["condition"] == c]
            cells.append(f"{np.mean([float(r['chamfer_l1']) for r in rs]):.5f} / {np.mean([float(r['fscore@0.01']) for r in rs]):.3f}"
                         f" ({len(rs)})" if rs else "")
        wt = sum(r["watertight"] == "True" for r in got)
        out.append(f"| {label} | " + " | ".join(cells) + f" | {wt}/{len(got)} |")
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bench", nargs="+", default=[])
    ap.add_argument("--ablate")
    ap.add_argument("--commands", nargs="*", default=[], help="the commands that made the folders, in order")
    ap.add_argument("--steps", nargs="*", default=[], help="label=method@folder,folder rows of the what-moved-the-numbers table")
    ap.add_argument("--steps-note", default="")
    ap.add_argument("--out", default="docs/results.md")
    a = ap.parse_args()
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    parts = ["# Results\n",
             f"Machine: {cpu}, {os.cpu_count()} cores (torch's default threads), no GPU; torch {torch.__version__}.\n",
             "Data: the first 40 meshes of the project's development folder (../shared/data/meshes: CAD and ABC parts, "
             "libigl/gpytoolbox test shapes) that load as watertight, in file order, none used in training; held-out "
             "generated shapes for the ablations. Metrics: npsr.evaluation.metrics (unit box, 100 000 samples per surface, raw "
             "Chamfer-L1, F-score at 1 %, normal consistency).\n",
             "Commands:\n", "```", *a.commands, "```\n"]
    if a.steps:
        parts += ["## What moved the numbers (dev meshes, 128³)\n", a.steps_note + "\n" if a.steps_note else "",
                  steps_table(a.steps)]
    for folder in map(Path, a.bench):
        parts += [f"## Table 2 ({folder.name}): method x condition\n", (folder / "table2.md").read_text(),
                  f"## Table 1 ({folder.name}): resolution sweep\n", (folder / "table1.md").read_text()]
    if a.ablate:
        parts += ["## Tables 5-8: ablations\n", (Path(a.ablate) / "ablations.md").read_text()]
    Path(a.out).write_text("\n".join(parts) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
