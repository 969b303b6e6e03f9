"""npsr bench and npsr evaluate on a tiny folder: rows, Tables 1 and 2, plots, resumed reruns,
the refusal of Open3D methods without Open3D, the progress bar under --limit."""
import csv
import sys

import numpy as np
import pytest
import trimesh

from npsr.cli import main

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)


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
    from npsr.evaluation.evaluate import load_watertight
    a = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    b = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    b.apply_translation([1.0, 0, 0])
    b.invert()                                            # one body wound inside out, as in some real files
    trimesh.util.concatenate([a, b]).export(tmp_path / "two.stl")
    m = load_watertight(tmp_path / "two.stl")
    assert all(body.volume > 0 for body in m.split(only_watertight=False))


def _folder(path, open_mesh=False):
    path.mkdir()
    trimesh.creation.icosphere(subdivisions=2).export(path / "ball.obj")
    trimesh.creation.box(extents=(1.0, 0.6, 0.4)).export(path / "box.stl")
    if open_mesh:  # sorted first, and skipped: not watertight
        box = trimesh.creation.box()
        box.faces = box.faces[:-2]
        box.export(path / "a_open.ply")
    return path


@pytest.mark.parametrize("cmd", ["bench", "evaluate"])
@pytest.mark.parametrize("method", ["spsr", "o3d_recipe"])
def test_open3d_methods_refused_without_open3d(tmp_path, capsys, monkeypatch, cmd, method):
    data = _folder(tmp_path / "shapes")
    monkeypatch.setitem(sys.modules, "open3d", None)  # ``import open3d`` raises ImportError
    out = tmp_path / "out"
    assert main([cmd, str(data), "--out", str(out), "--resolution", "16", "--method", "dpsr", method]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("npsr: error: method ") and method in err
    assert "pip install 'npsr[open3d]'" in err
    assert not out.exists()


def test_resume_drops_a_torn_last_line(tmp_path, capsys):
    data = tmp_path / "shapes"
    data.mkdir()
    trimesh.creation.icosphere(subdivisions=2).export(data / "ball.obj")
    out = tmp_path / "bench"
    argv = ["bench", str(data), "--out", str(out), "--points", "200", "--resolution", "16", "32", "--method", "dpsr"]
    assert main(argv) == 0
    whole = (out / "results.csv").read_bytes()
    lines = whole.split(b"\r\n")
    assert len(lines) == 4 and lines[-1] == b""  # header, two rows, nothing after the last newline
    head = whole[:-len(lines[-2]) - 2]  # header and first row, each with its newline
    (out / "results.csv").write_bytes(head + lines[-2][:len(lines[-2]) // 2])  # a kill in the middle of the last row
    capsys.readouterr()
    assert main(argv) == 0
    assert "torn last line" in capsys.readouterr().err
    again = (out / "results.csv").read_bytes()
    assert again.startswith(head) and again.endswith(b"\r\n") and again.count(b"\r\n") == 3
    rows = list(csv.DictReader(open(out / "results.csv", newline="")))
    first = list(csv.DictReader(whole.decode().splitlines()))
    assert len(rows) == 2
    cut = lambda r: {k: v for k, v in r.items() if k != "seconds"}  # noqa: E731
    assert [cut(r) for r in rows] == [cut(r) for r in first]  # the torn row scored again, the same


@pytest.fixture(scope="module")
def limited_run(tmp_path_factory):
    """bench with --limit 2 over 3 candidates (the first not watertight): (output folder, the progress bars)."""
    import npsr.evaluation.evaluate
    from tqdm import tqdm
    bars = []

    class Recorder(tqdm):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.first_total = self.total
            bars.append(self)

    root = tmp_path_factory.mktemp("limit")
    data = _folder(root / "shapes", open_mesh=True)
    trimesh.creation.cylinder(radius=0.3, height=0.8).export(data / "c_cyl.stl")
    out = root / "bench"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(npsr.evaluation.evaluate, "tqdm", Recorder)
        assert main(["bench", str(data), "--out", str(out), "--points", "200", "400", "--resolution", "16", "32",
                     "--method", "dpsr", "--limit", "2"]) == 0
    return out, bars


def test_progress_total_follows_limit(limited_run):
    out, bars = limited_run
    assert len(bars) == 1
    bar = bars[0]
    assert bar.first_total == 2  # min(--limit, 4 candidates)
    assert bar.n == bar.total == 2  # two shapes scored; the skipped one did not advance the bar
    rows = list(csv.DictReader(open(out / "results.csv", newline="")))
    assert {r["shape"] for r in rows} == {"ball.obj", "box.stl"}
    assert (out / "skipped.txt").read_text() == "a_open.ply\n"


def test_summary_and_tables_agree(limited_run):
    out, _ = limited_run
    summary = {}
    for line in (out / "summary.md").read_text().splitlines()[2:]:
        c, m, res, n, cd, f, nc, wt, _ = (x.strip() for x in line.strip("|").split("|"))
        summary[(c, m, res)] = (n, cd, f, nc, wt)
    table1, cond = {}, None
    for line in (out / "table1.md").read_text().splitlines():
        if line.startswith("### "):
            cond = line[4:]
        elif line.startswith("| dpsr"):
            m, res, n, cd, f, nc, _, wt = (x.strip() for x in line.strip("|").split("|"))
            table1[(cond, m, res)] = (n, cd, f, nc, wt)
    assert len(summary) == 4 and summary == table1
    t2 = (out / "table2.md").read_text()
    for (c, m, res), (n, cd, f, nc, wt) in summary.items():
        assert f"### {res}³" in t2 and f"| {cd} | {f} | {nc} |" in t2


def test_bench_on_generated_scenes_scores_in_metres(tmp_path, capsys):
    """`npsr bench --scenes room` scans a test room, reconstructs it in windows and scores the mesh
    in metres against the true surface; a folder and --scenes together, or neither, are refused."""
    out = tmp_path / "scenes"
    assert main(["bench", "--scenes", "room", "--limit", "1", "--method", "dpsr", "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "scenes.csv")))
    assert [(r["kind"], r["method"]) for r in rows] == [("room", "dpsr")]
    assert 0.005 < float(rows[0]["cd_l1"]) < 0.2 and 0.3 < float(rows[0]["fscore"]) <= 1.0
    assert "| dpsr |" in (out / "scenes.md").read_text()
    capsys.readouterr()
    assert main(["bench", str(tmp_path), "--scenes", "room", "--out", str(out)]) == 2
    assert main(["bench", "--out", str(out)]) == 2
    assert main(["bench", "--scenes", "room", "--method", "npsr_unoriented", "--out", str(out)]) == 2
    assert "does not run on scenes" in capsys.readouterr().err


def test_make_input_returns_the_points_before_their_noise():
    from npsr.evaluation.evaluate import Condition, make_input
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    cond = Condition("500_noise0.01", 500, 0.01, 0.0)
    p, n = make_input(box, cond, 3)
    p2, n2, clean = make_input(box, cond, 3, with_clean=True)
    np.testing.assert_array_equal(p, p2)
    np.testing.assert_array_equal(n, n2)
    half = np.array([0.5, 0.3, 0.2])
    on_face = np.isclose(np.abs(clean), half, atol=1e-9).any(axis=1) & (np.abs(clean) <= half + 1e-9).all(axis=1)
    assert on_face.all()
    assert 0.007 < np.std(p - clean) < 0.013


def test_conditions_with_holes_and_uneven_density(tmp_path, capsys):
    """--views keeps the points seen from that many sensors and --density thins along a direction:
    the condition still has its point count, drawn from the surface, and a far side left empty."""
    from npsr.evaluation.bench import conditions
    from npsr.evaluation.evaluate import make_input
    names = [c.name for c in conditions([3000], [0.0, 0.005], [0.0], [0, 2], [1.0, 10.0])]
    assert names[:4] == ["3000_clean", "3000_density10", "3000_views2", "3000_views2_density10"]
    assert names[-1] == "3000_noise0.005_views2_density10"
    ball = trimesh.creation.icosphere(4)
    ball.vertices *= 0.5
    for cond in conditions([3000], [0.0], [0.0], [1], [1.0, 10.0]):
        p, n = make_input(ball, cond, 7)
        assert p.shape == n.shape == (3000, 3)
        assert np.allclose(np.linalg.norm(p, axis=1), 0.5, atol=2e-3)
        assert len(np.unique(p, axis=0)) == 3000
        if cond.density == 1:  # one sensor at distance 2 sees the cap facing it, p . v > r^2 / 2
            axis = p.mean(axis=0) / np.linalg.norm(p.mean(axis=0))
            assert (p @ axis > 0.25 / 2 - 0.04).all() and np.median(p @ axis) > 0.25
    data = tmp_path / "shapes"
    data.mkdir()
    trimesh.creation.icosphere(subdivisions=2).export(data / "ball.obj")
    out = tmp_path / "bench"
    assert main(["bench", str(data), "--out", str(out), "--points", "400", "--views", "3", "--density", "5",
                 "--resolution", "16", "--method", "dpsr"]) == 0
    assert {r["condition"] for r in csv.DictReader(open(out / "results.csv"))} == {"400_views3_density5"}
    for bad in (["--views", "-1"], ["--density", "0.5"], ["--density", "nan"]):
        capsys.readouterr()
        assert main(["bench", str(data), "--out", str(out), "--points", "400", *bad]) == 2
        assert bad[0] in capsys.readouterr().err


def test_truth_scores_the_floor_of_the_metrics(tmp_path, capsys):
    """The truth row is each shape's own mesh scored as a reconstruction: the same in every
    condition, the score of two samplings of one surface, and better than any method's."""
    from npsr.evaluation.evaluate import load_shape
    from npsr.evaluation.metrics import compare_meshes
    data = _folder(tmp_path / "shapes")
    out = tmp_path / "bench"
    assert main(["bench", str(data), "--out", str(out), "--points", "300", "--noise", "0", "0.01",
                 "--resolution", "16", "--method", "dpsr", "truth"]) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    truth = {(r["shape"], r["condition"]): r for r in rows if r["method"] == "truth"}
    assert len(truth) == 4
    for (shape, cond), r in truth.items():
        gt = load_shape(data / shape)
        floor = compare_meshes(gt, gt)
        assert float(r["chamfer_l1"]) == pytest.approx(floor.chamfer_l1, abs=1e-6) and floor.chamfer_l1 > 0
        assert float(r["normal_consistency"]) > 0.99 and r["watertight"] == "True"
        dpsr = next(x for x in rows if (x["shape"], x["condition"], x["method"]) == (shape, cond, "dpsr"))
        assert float(dpsr["chamfer_l1"]) > float(r["chamfer_l1"])
    assert "| truth |" in (out / "table2.md").read_text()
    from npsr.methods import make_method
    from npsr.errors import NpsrError
    with pytest.raises(NpsrError, match="only evaluate and bench"):
        make_method("truth").reconstruct(np.zeros((10, 3)), np.ones((10, 3)))
