"""npsr bench on a tiny folder: rows, Tables 1 and 2, plots, and a resumed rerun."""
import csv

import numpy as np
import trimesh

from npsr.cli import main


def test_bench_writes_tables_plots_and_resumes(tmp_path, capsys):
    data = tmp_path / "shapes"
    data.mkdir()
    trimesh.creation.icosphere(subdivisions=2).export(data / "ball.obj")
    trimesh.creation.box(extents=(1.0, 0.6, 0.4)).export(data / "box.stl")
    vox = np.zeros((16, 16, 16), bool)
    vox[4:12, 3:13, 5:11] = True
    np.savez(data / "block.npz", vox)
    out = tmp_path / "bench"
    argv = ["bench", str(data), "--out", str(out), "--points", "300", "900", "--noise", "0", "0.01",
            "--resolution", "16", "24", "--method", "npsr", "dpsr"]
    assert main(argv) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 3 * 4 * 2 * 2  # shapes x conditions x methods x resolutions
    assert {r["condition"] for r in rows} == {"300_clean", "900_clean", "300_noise0.01", "900_noise0.01"}
    t2, t1 = (out / "table2.md").read_text(), (out / "table1.md").read_text()
    assert "### 24³" in t2 and "| npsr |" in t2 and "| dpsr |" in t2 and "900_noise0.01 CD-L1" in t2
    assert "### 300_clean" in t1 and "| dpsr | 16 | 3 |" in t1
    for png in ("points.png", "resolution.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert main(argv) == 0  # resumed: nothing left to do
    assert len(list(csv.DictReader(open(out / "results.csv")))) == len(rows)
    capsys.readouterr()
    assert main(["bench", str(data), "--points", "5"]) == 2


def test_inverted_bodies_are_loaded_with_outward_normals(tmp_path):
    from npsr.evaluate import load_watertight
    a = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    b = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    b.apply_translation([1.0, 0, 0])
    b.invert()                                            # one body wound inside out, as in some real files
    trimesh.util.concatenate([a, b]).export(tmp_path / "two.stl")
    m = load_watertight(tmp_path / "two.stl")
    assert all(body.volume > 0 for body in m.split(only_watertight=False))
