"""Pictures and a smoothness figure: npsr beside DPSR (same denoising), screened Poisson and the truth.

    python bench/gallery.py --out runs/gallery [--meshes A.stl B.obj ...] [--weights W] [--resolution 128]

Rows: a sphere, a torus and a box (made here), then each mesh given with ``--meshes``; each at
25 000 clean points (or the counts given with ``--clean``), at 3 000 points with noise 0.005 (unit-box units, Poisson-disk samples
with face normals, as ``npsr bench`` makes them) and, with ``--views K`` and ``--density R``, at 3 000
points seen from K sensors and 3 000 points whose density falls R times across the shape; ``--noise S``
puts rows of 3 000 points with noise S (each S given) in place of the noise-0.005 row.
Columns: npsr, dpsr_denoise, spsr (or the ``--methods`` given), the truth; with ``--unrefined`` also npsr and dpsr_denoise with
their vertices where marching cubes put them (``refine`` off, ``npsr.meshing.refine``).
The renderer is the project's flat-shaded one (``npsr.evaluation.render``), so terraces and ripples show.

``smoothness.md`` gives the median angle (degrees) between each output face's normal and the
true normal at the nearest point of the true surface, for every row and method.
"""
from __future__ import annotations

import argparse
import io
import logging
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, ImageDraw
from scipy.spatial import cKDTree

from npsr.evaluation.evaluate import Condition, case_seed, load_shape, make_input
from npsr.io import write_atomic
from npsr.methods import METHODS, make_method
from npsr.field.grid import to_unit_cube
from npsr.evaluation.render import render_mesh

COLUMNS = ("npsr", "dpsr_denoise", "spsr")


def made_shapes(meshes: list[str] = ()) -> dict[str, trimesh.Trimesh]:
    """The three analytic test shapes, in the unit box, then each of the watertight mesh files
    ``meshes`` by its file stem (a file that is not one ends the run with a message)."""
    shapes = {"sphere": trimesh.creation.icosphere(6, radius=0.5), "torus": trimesh.creation.torus(0.35, 0.15, 128, 64),
              "box": trimesh.creation.box((1.0, 0.7, 0.5))}
    for m in shapes.values():
        m.vertices, _, _ = to_unit_cube(m.vertices)
    for m in meshes:
        gt = load_shape(Path(m))
        if gt is None:
            raise SystemExit(f"{m} is not a watertight mesh")
        shapes[Path(m).stem] = gt
    return shapes


def face_angles(mesh: trimesh.Trimesh, truth: trimesh.Trimesh, samples: int = 400_000) -> float:
    """Median angle (degrees) between ``mesh``'s face normals and the truth's normal nearest each face centre."""
    p, fi = trimesh.sample.sample_surface_even(truth, samples, seed=0) if len(truth.faces) < samples else (
        truth.triangles_center, np.arange(len(truth.faces)))
    tn = truth.face_normals[fi]
    _, j = cKDTree(p).query(mesh.triangles_center, workers=-1)
    cos = np.abs(np.einsum("ni,ni->n", mesh.face_normals, tn[j]))
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))


def _tile(mesh, label: str, size: int, zoom: float = 1.0) -> Image.Image:
    img = (render_mesh(mesh, np.zeros(3), zoom * 0.85 * size / np.sqrt(3), size) if mesh is not None
           else Image.new("RGB", (size, size), "white"))
    ImageDraw.Draw(img).text((6, 6), label, fill="black")
    return img


def draw_grid(shapes: dict[str, trimesh.Trimesh], conditions, methods: dict, resolution: int,
              size: int, zoom: float = 1.0) -> tuple[bytes, list[str]]:
    """One row of tiles per shape and condition (each method's mesh, then the truth) as PNG bytes, and
    the markdown table of their median face-normal angles (``face_angles``), printed row by row."""
    rows, table = [], ["| shape | condition | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for name, gt in shapes.items():
        for cond in conditions:
            p, n = make_input(gt, cond, case_seed(name, cond))
            tiles, cells = [], []
            for col, method in methods.items():
                mesh = method.reconstruct(p, n, resolution)
                cells.append(f"{face_angles(mesh, gt):.2f}")
                tiles.append(_tile(mesh, f"{col}  {name} {cond.name}", size, zoom))
            tiles.append(_tile(gt, f"truth  {name}", size, zoom))
            row = Image.new("RGB", (size * len(tiles), size), "white")
            for i, t in enumerate(tiles):
                row.paste(t, (i * size, 0))
            rows.append(row)
            table.append(f"| {name} | {cond.name} | " + " | ".join(cells) + " |")
            print(table[-1], flush=True)
    grid = Image.new("RGB", (rows[0].width, size * len(rows)), "white")
    for i, r in enumerate(rows):
        grid.paste(r, (0, i * size))
    buf = io.BytesIO()
    grid.save(buf, format="PNG", optimize=True)
    return buf.getvalue(), table


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/gallery")
    ap.add_argument("--meshes", nargs="*", default=[])
    ap.add_argument("--weights")
    ap.add_argument("--methods", nargs="+", choices=sorted(METHODS), default=list(COLUMNS), metavar="NAME",
                    help=f"the columns before the truth (default: {' '.join(COLUMNS)}; e.g. npsr_unoriented "
                         "npsr_unoriented_pca dpsr_unoriented o3d_recipe npsr for x y z input)")
    ap.add_argument("--compare", metavar="W", help="also show npsr with these weights, as a column 'npsr NAME' "
                    "(NAME: the run folder of a model.safetensors, else the file stem)")
    ap.add_argument("--unrefined", action="store_true",
                    help="also npsr and dpsr_denoise with their vertices where marching cubes put them (refine off)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--zoom", type=float, default=1.0, help="magnify each tile about the box centre (a close look)")
    ap.add_argument("--clean", type=int, nargs="+", metavar="N", default=[25000],
                    help="point counts of the clean rows (default 25000); the noisy rows stay 3000 points (see --noise)")
    ap.add_argument("--noise", type=float, nargs="+", metavar="S", default=[0.005],
                    help="noise (unit-box units) of the 3000-point noisy rows (default 0.005)")
    ap.add_argument("--views", type=int, nargs="+", metavar="K", default=[],
                    help="also rows of 3000 clean points seen from K random sensors (holes, as npsr bench --views)")
    ap.add_argument("--density", type=float, nargs="+", metavar="R", default=[],
                    help="also rows of 3000 clean points whose density falls R times across the shape (npsr bench --density)")
    a = ap.parse_args()
    if any(not 0 < s < 0.5 for s in a.noise):
        ap.error(f"--noise must lie in (0, 0.5), got {a.noise}")
    conditions = ([Condition(f"{c}_clean", c, 0.0, 0.0) for c in a.clean]
                  + [Condition(f"3000_noise{s:g}", 3000, s, 0.0) for s in a.noise]
                  + [Condition(f"3000_views{k}", 3000, 0.0, 0.0, k) for k in a.views]
                  + [Condition(f"3000_density{r:g}", 3000, 0.0, 0.0, 0, r) for r in a.density])
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    shapes = made_shapes(a.meshes)
    methods = {name: make_method(name, a.weights) for name in a.methods}
    if (a.compare or a.unrefined) and a.methods != list(COLUMNS):
        ap.error("--compare and --unrefined add to the default columns: drop --methods")
    if a.compare:
        w = Path(a.compare)  # a run's model.safetensors is named by its run folder, any other file by its stem
        label = f"npsr {w.parent.name if w.stem == 'model' else w.stem}"
        methods = {"npsr": methods.pop("npsr"), label: make_method("npsr", a.compare), **methods}
    if a.unrefined:
        for name in ("npsr", "dpsr_denoise"):
            methods[f"{name}, no refine"] = make_method(name, a.weights)
            methods[f"{name}, no refine"].refine = False
        order = ["npsr", "npsr, no refine", "dpsr_denoise", "dpsr_denoise, no refine"]
        methods = {k: methods[k] for k in order + [k for k in methods if k not in order]}
    png, table = draw_grid(shapes, conditions, methods, a.resolution, a.size, a.zoom)
    write_atomic(out / "gallery.png", png)
    text = (f"Median angle (degrees) between output face normals and the true normals, {a.resolution}³ "
            f"(`python bench/gallery.py --out {a.out}" + (f" --meshes {' '.join(a.meshes)}" if a.meshes else "")
            + (f" --weights {a.weights}" if a.weights else "")
            + (f" --methods {' '.join(a.methods)}" if a.methods != list(COLUMNS) else "") + (f" --compare {a.compare}" if a.compare else "")
            + (" --unrefined" if a.unrefined else "") + (f" --resolution {a.resolution}" if a.resolution != 128 else "")
            + (f" --size {a.size}" if a.size != 256 else "") + (f" --zoom {a.zoom:g}" if a.zoom != 1 else "")
            + (f" --clean {' '.join(map(str, a.clean))}" if a.clean != [25000] else "")
            + (f" --noise {' '.join(f'{s:g}' for s in a.noise)}" if a.noise != [0.005] else "")
            + (f" --views {' '.join(map(str, a.views))}" if a.views else "")
            + (f" --density {' '.join(f'{r:g}' for r in a.density)}" if a.density else "")
            + "`).\n\n" + "\n".join(table) + "\n")
    write_atomic(out / "smoothness.md", text.encode())
    print(f"wrote {out / 'gallery.png'} and {out / 'smoothness.md'}")


if __name__ == "__main__":
    main()
