"""The two figures of the user docs: the pipeline (docs/img/pipeline.png) and the README's results picture
(docs/img/results.png).

    python bench/docs_figures.py                       # both, into docs/img
    python bench/docs_figures.py --gallery G.png --columns 0 2 3 4

The pipeline figure is drawn here with matplotlib (the ``npsr[plots]`` extra). The results picture is cut
from a gallery of ``bench/gallery.py`` (one tile per method and shape, the truth last): the kept
columns get labels in plain words and each row the name of its shape. By default the gallery is the
one of 1 000 clean points that the tangent discs shipped with (``git show d2ae104:docs/gallery_discs/sparse.png``,
made by ``python bench/gallery.py --clean 1000 25000 --meshes ...``; columns npsr, npsr before the discs,
dpsr_denoise, spsr, truth), of which columns 0, 2, 3 and 4 are kept.
"""
from __future__ import annotations

import argparse
import io
import subprocess
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

from npsr.common.atomic import write_atomic

GALLERY_REV = "d2ae104:docs/gallery_discs/sparse.png"
LABELS = ("npsr", "classical Poisson solver,\nsame steps (DPSR)", "screened Poisson\n(Open3D, depth 7)", "true shape")
ROWS = ("a box", "a cube", "a thin tube", "a CAD part")
STAGES = [  # (title, detail) of each box, in order
    ("read", "PLY, OBJ, text, NPY/NPZ,\nPCD, LAS/LAZ, KITTI;\na mesh is sampled"),
    ("normals", "given: signs checked\nand repaired; else\nestimated and oriented"),
    ("denoise", "points moved along\ntheir normals"),
    ("splat", "each point a small disc\nof its tangent plane,\nweighted by its area"),
    ("field", "divergence on an n³ grid;\nFourier neural operator\n(or the classical solve)"),
    ("mesh", "level through the points,\nmarching cubes, vertices\nonto the tangent planes"),
]


def _font(size: int) -> ImageFont.FreeTypeFont:
    from matplotlib import font_manager
    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)


def results_picture(gallery: Image.Image, columns: list[int], rows: int) -> Image.Image:
    """Keep ``columns`` of a ``rows``-row gallery of square tiles, blank each tile's own label, add a header
    of column labels and a shape name in each row's first tile."""
    tile = gallery.height // rows
    head, font, small = 44, _font(15), _font(13)
    out = Image.new("RGB", (tile * len(columns), head + tile * rows), "white")
    draw = ImageDraw.Draw(out)
    for j, c in enumerate(columns):
        for i in range(rows):
            t = gallery.crop((c * tile, i * tile, (c + 1) * tile, (i + 1) * tile))
            ImageDraw.Draw(t).rectangle((0, 0, tile, 24), fill="white")  # the gallery's own label
            out.paste(t, (j * tile, head + i * tile))
        draw.multiline_text((j * tile + tile // 2, 4), LABELS[j], fill="black", font=font, anchor="ma", align="center")
    for i, name in enumerate(ROWS[:rows]):
        draw.text((6, head + i * tile + 6), name, fill=(90, 90, 90), font=small)
    return out


def pipeline_figure() -> bytes:
    """The stages of ``npsr reconstruct`` as a row of boxes, with the scene windows and the gradient path below."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    fig = plt.figure(figsize=(11, 2.9), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 11)
    ax.set_ylim(0, 2.9)
    ax.axis("off")
    w, gap, y0, h = 1.6, 0.24, 1.05, 1.45
    for k, (title, detail) in enumerate(STAGES):
        x = 0.08 + k * (w + gap)
        color = "#dbe8f6" if title == "field" else "#f2f2f2"
        ax.add_patch(FancyBboxPatch((x, y0), w, h, boxstyle="round,pad=0.02,rounding_size=0.08", fc=color, ec="#555555"))
        ax.text(x + w / 2, y0 + h - 0.2, title, ha="center", va="center", fontsize=11, weight="bold")
        ax.text(x + w / 2, y0 + 0.55, detail, ha="center", va="center", fontsize=8, linespacing=1.3)
        if k:
            ax.annotate("", (x - 0.02, y0 + h / 2), (x - gap + 0.02, y0 + h / 2), arrowprops=dict(arrowstyle="->", lw=1.3))
    ax.text(0.1, 2.75, "cloud or mesh in", fontsize=8.5, va="center")
    ax.text(10.9, 2.75, "watertight mesh out (--trim: only what the points support)", fontsize=8.5, va="center", ha="right")
    ax.text(0.1, 0.62, "Large scenes (--voxel-size): the splat and field stages run window by window (overlapping cubes of "
            "--window voxels, the scene model), and the fields are blended before meshing.", fontsize=8.2, va="center")
    ax.text(0.1, 0.25, "Differentiable: occupancy() returns the field grid with gradients back to the points and normals "
            "(the blue box and the stages before it).", fontsize=8.2, va="center")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/img", help="folder for pipeline.png and results.png (default docs/img)")
    ap.add_argument("--gallery", help=f"a bench/gallery.py PNG (default: git show {GALLERY_REV})")
    ap.add_argument("--columns", type=int, nargs=4, default=[0, 2, 3, 4], metavar="C",
                    help="the gallery's columns of npsr, the classical solver, screened Poisson and the truth")
    ap.add_argument("--rows", type=int, default=4, help="rows of the gallery (default 4)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data = (Path(a.gallery).read_bytes() if a.gallery else
            subprocess.run(["git", "show", GALLERY_REV], capture_output=True, check=True).stdout)
    pic = results_picture(Image.open(io.BytesIO(data)).convert("RGB"), a.columns, a.rows)
    buf = io.BytesIO()
    pic.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
    write_atomic(out / "results.png", buf.getvalue())
    write_atomic(out / "pipeline.png", pipeline_figure())
    print(f"wrote {out / 'results.png'} and {out / 'pipeline.png'}")


if __name__ == "__main__":
    main()
