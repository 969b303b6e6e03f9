"""Cut-away pictures of one mesh rebuilt from x y z: is the inside right, and not only the outside?

    python bench/cutaway.py ../shared/data/meshes/cad/box.STL --points 3000 --out runs/cutaway_box.png

The mesh is loaded into the unit box as ``npsr bench`` loads it and sampled as the bench samples
it (the same seed for the same name and condition). Each column is cut by the plane through the
centre across the longest axis, and the half in front is dropped so that cavities show:

- the truth;
- npsr with the true normals;
- npsr from x y z with the unseen-wall check turned off (``normals.UNSEEN = 0``: the views and
  the spread alone, as before the check);
- npsr from x y z as shipped (``npsr_unoriented``).

Each label gives the Chamfer-L1 and the share of the estimated normals that point the wrong way.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import npsr  # noqa: F401  (before torch: npsr sets torch's allocator options, as the CLI does)
import numpy as np
import trimesh
import npsr.normals.estimate as nm
from npsr.evaluation.evaluate import Condition, case_seed, load_shape, make_input
from npsr.io import write_atomic
from npsr.evaluation.metrics import compare_meshes
from npsr.normals.orientation import fix_inverted, oriented_normals
from npsr.reconstruct import Reconstructor
from npsr.evaluation.render import render_mesh, strip_png, z_up_view


def cut(mesh: trimesh.Trimesh, axis: int) -> trimesh.Trimesh:
    """The faces of ``mesh`` whose centres lie behind the plane through the origin across ``axis``
    (no cap: the inside shows)."""
    keep = mesh.triangles_center[:, axis] < 0
    return trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mesh")
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--name", help="the mesh's name under the bench folder, which seeds its samples "
                    "(default: its folder and file name, e.g. cad/box.STL)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    logging.getLogger("trimesh").setLevel(logging.ERROR)
    path = Path(a.mesh)
    gt = load_shape(path)
    if gt is None:
        raise SystemExit(f"{path} is not a watertight mesh")
    name = a.name or f"{path.parent.name}/{path.name}"
    cond = Condition(f"{a.points}_{'clean' if a.noise == 0 else f'noise{a.noise:g}'}", a.points, a.noise, 0.0)
    p, n = make_input(gt, cond, case_seed(name, cond))
    rec = Reconstructor.load(device="cpu")
    unseen = nm.UNSEEN
    nm.UNSEEN = 0.0
    before = fix_inverted(p, oriented_normals(p, 16))[0]
    nm.UNSEEN = unseen
    now = fix_inverted(p, oriented_normals(p, 16))[0]
    columns = [("truth", gt, None)]
    for label, normals in (("true normals", n), ("x y z, no unseen-wall check", before), ("x y z (shipped)", now)):
        wrong = float((np.einsum("ni,ni->n", normals, n) < 0).mean())
        columns.append((label, rec.reconstruct(p, normals, a.resolution), wrong))
    axis = int(np.argmax(gt.extents))
    view = z_up_view(azimuth=25.0 if axis == 0 else 115.0, elevation=25.0)  # looking into the cut
    panels = []
    for label, mesh, wrong in columns:
        img = render_mesh(cut(mesh, axis), np.zeros(3), 0.8 * a.size, a.size, view)
        text = label if wrong is None else \
            f"{label}\nCD-L1 {compare_meshes(mesh, gt).chamfer_l1:.4f}, {100 * wrong:.1f} % flipped"
        panels.append((text, img))
    write_atomic(a.out, strip_png(panels))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
