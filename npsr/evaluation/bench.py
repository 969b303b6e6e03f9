"""``npsr bench``: the paper's Tables 1 and 2 on any folder of meshes or voxel files.

Every shape is normalised to the unit box, sampled at each point count (Poisson-disk, face
normals) with each corruption (Gaussian noise in box units, a share of outliers, holes from
occlusion, uneven density), and
reconstructed by each method at each resolution; ``npsr.evaluation.evaluate`` does the work, keeps
``results.csv`` resumable and aggregates the rows (``evaluate.aggregate``, the means that
``summary.md`` shows too). This module turns the means into (each file written atomically):

- ``table2.md``: method x condition (CD-L1, F@1%, NC, seconds), one table per resolution;
- ``table1.md``: the resolution sweep, method x resolution, one table per condition;
- ``points.png``: each metric against the point count, one line per method (largest resolution);
- ``resolution.png``: each metric against the resolution, one line per method (first condition).
"""
from __future__ import annotations

import itertools
from io import BytesIO
from pathlib import Path

from npsr.evaluation.evaluate import Condition, aggregate, read_results, run_evaluation, write_report

METRICS = (("chamfer_l1", "CD-L1", "{:.4f}"), ("fscore@0.01", "F@1%", "{:.3f}"),
           ("normal_consistency", "NC", "{:.3f}"), ("seconds", "s", "{:.2f}"))


def conditions(points, noise=(0.0,), outliers=(0.0,), views=(0,), density=(1.0,)) -> list[Condition]:
    """Every combination of point count, noise, outlier share, sensor count (0: no occlusion) and
    density ratio (1: even), named like ``3000_noise0.005`` or ``3000_views3_density10``."""
    out = []
    for p, nz, ol, v, d in itertools.product(points, noise, outliers, views, density):
        name = (f"{p}" + (f"_noise{nz:g}" if nz else "") + (f"_outliers{ol:g}" if ol else "")
                + (f"_views{v}" if v else "") + (f"_density{d:g}" if d > 1 else ""))
        out.append(Condition(name if name != f"{p}" else f"{p}_clean", int(p), float(nz), float(ol), int(v), float(d)))
    return out


def tables(rows, conds: list[Condition], methods, resolutions) -> tuple[str, str]:
    """(Table 2, Table 1) as Markdown, from results rows (``evaluate.read_results``)."""
    mean = aggregate(rows)
    names = [c.name for c in conds]
    t2 = []
    for res in resolutions:
        t2 += [f"### {res}³\n", "| method | " + " | ".join(f"{c} {label}" for c in names for _, label, _ in METRICS) + " | watertight |",
               "|---|" + "---|" * (len(names) * len(METRICS) + 1)]
        for m in methods:
            cells, wt, n = [], 0, 0
            for c in names:
                g = mean.get((c, m, res))
                cells += [fmt.format(g[k]) if g else "-" for k, _, fmt in METRICS]
                wt, n = wt + (g["watertight"] if g else 0), n + (g["n"] if g else 0)
            t2.append(f"| {m} | " + " | ".join(cells) + f" | {wt}/{n} |")
        t2.append("")
    t1 = []
    for c in names:
        t1 += [f"### {c}\n", "| method | resolution | shapes | " + " | ".join(label for _, label, _ in METRICS) + " | watertight |",
               "|---|---|---|" + "---|" * (len(METRICS) + 1)]
        for m in methods:
            for res in resolutions:
                g = mean.get((c, m, res))
                if g:
                    t1.append(f"| {m} | {res} | {g['n']} | " + " | ".join(fmt.format(g[k]) for k, _, fmt in METRICS)
                              + f" | {g['watertight']}/{g['n']} |")
        t1.append("")
    return "\n".join(t2), "\n".join(t1)


def _png(fig) -> bytes:
    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def plots(rows, conds: list[Condition], methods, resolutions, out: Path) -> None:
    """``points.png`` and ``resolution.png`` in ``out`` (needs npsr[plots]), from results rows."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    mean = aggregate(rows)
    base = conds[0]
    same = [c for c in conds if (c.noise, c.outliers, c.views, c.density) == (base.noise, base.outliers, base.views, base.density)]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (k, label, _) in zip(axes, METRICS):
        for m in methods:
            pts = [(c.points, mean[(c.name, m, max(resolutions))][k]) for c in same if (c.name, m, max(resolutions)) in mean]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=m)
        ax.set_xscale("log"), ax.set_xlabel("points"), ax.set_ylabel(label), ax.grid(True, alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{max(resolutions)}³, noise {base.noise:g}, outliers {base.outliers:g}")
    fig.tight_layout(), write_report(out, "points.png", _png(fig)), plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (k, label, _) in zip(axes, METRICS):
        for m in methods:
            pts = [(r, mean[(base.name, m, r)][k]) for r in resolutions if (base.name, m, r) in mean]
            if pts:
                ax.plot(*zip(*pts), marker="o", label=m)
        ax.set_xscale("log", base=2), ax.set_xlabel("resolution"), ax.set_ylabel(label), ax.grid(True, alpha=0.3)
    axes[0].legend()
    fig.suptitle(base.name)
    fig.tight_layout(), write_report(out, "resolution.png", _png(fig)), plt.close(fig)


def run_bench(folder, out, points=(1000, 3000, 10000), noise=(0.0,), outliers=(0.0,), resolutions=(64, 128),
              methods=("npsr", "dpsr"), weights=None, limit: int | None = None, views=(0,), density=(1.0,)) -> Path:
    """Score, then write the tables and plots; returns the output folder."""
    out = Path(out)
    conds = conditions(points, noise, outliers, views, density)
    csv_path = run_evaluation(folder, out, resolutions, weights, limit, methods, conds, voxels=True)
    rows = [r for r in read_results(csv_path) if r["condition"] in {c.name for c in conds}
            and r["method"] in methods and int(r["resolution"]) in resolutions]
    t2, t1 = tables(rows, conds, methods, list(resolutions))
    write_report(out, "table2.md", t2)
    write_report(out, "table1.md", t1)
    try:
        import matplotlib  # noqa: F401  (the optional extra npsr[plots])
        plots(rows, conds, methods, list(resolutions), out)
    except ImportError:
        print("npsr: note: no plots without matplotlib: pip install 'npsr[plots]'")
    print(t2)
    print(t1)
    return out
