"""Text clouds as other tools write them (npsr.io.text): separators, headers, count lines, colours."""
import numpy as np
import pytest

from npsr import NpsrError
from npsr.cli import main
from npsr.io import read_cloud_file

from conftest import sphere_cloud


@pytest.fixture
def cloud():
    p, n = sphere_cloud(300)
    rgb = np.random.default_rng(3).integers(0, 256, (300, 3))
    inten = np.random.default_rng(4).integers(-2048, 2048, (300, 1))
    return np.round(p, 6), np.round(n, 6), rgb, inten


def _write(path, rows, header=None, count=False, sep=" "):
    lines = ([header] if header else []) + ([str(len(rows))] if count else [])
    lines += [sep.join(f"{v:.6f}" for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


CASES = {  # name: (file name, columns, header, count line, separator, has normals, has colours)
    "xyz nx ny nz": ("a.xyz", "pn", None, False, " ", True, False),
    "Open3D .xyzn": ("a.xyzn", "pn", None, False, " ", True, False),
    "comma-separated": ("a.txt", "pn", None, False, ",", True, False),
    "semicolons": ("a.txt", "pn", None, False, ";", True, False),
    "CSV with names": ("a.csv", "pn", "x,y,z,nx,ny,nz", False, ",", True, False),
    "CloudCompare ASCII": ("a.asc", "pcn", "//X,Y,Z,R,G,B,Nx,Ny,Nz", False, ",", True, True),
    "names in another order": ("a.txt", "cnp", "red green blue normal_x normal_y normal_z x y z", False, " ", True, True),
    "xyz r g b (0-255)": ("a.xyz", "pc", None, False, " ", False, True),
    "Open3D .xyzrgb (0-1)": ("a.xyzrgb", "pc1", None, False, " ", False, True),
    "Leica PTS x y z i r g b": ("a.pts", "pic", None, True, " ", False, True),
    "x y z i": ("a.pts", "pi", None, True, " ", False, False),
    "x y z nx ny nz r g b": ("a.txt", "pnc", None, False, " ", True, True),
    "x y z i nx ny nz": ("a.txt", "pin", None, False, " ", True, False),
}


@pytest.mark.parametrize("name", CASES)
def test_text_conventions(tmp_path, cloud, name):
    p, n, rgb, inten = cloud
    file, cols, header, count, sep, has_n, has_c = CASES[name]
    blocks = {"p": p, "n": n, "c": rgb, "i": inten}
    rows = np.hstack([rgb / 255 if k == "c" and cols.endswith("1") else blocks[k] for k in cols.rstrip("1")])
    c = read_cloud_file(_write(tmp_path / file, rows, header, count, sep))
    assert np.allclose(c.points, p, atol=1e-6)
    assert (c.normals is not None) == has_n and (not has_n or np.allclose(c.normals, n, atol=1e-6))
    assert (c.colors is not None) == has_c and (not has_c or np.abs(c.colors.astype(int) - rgb).max() <= 1)


@pytest.mark.parametrize("header", [
    ",x,y,z,nx,ny,nz",                    # pandas' to_csv: its index column has an empty name
    '"x","y","z","nx","ny","nz"',         # R's write.csv(row.names = FALSE) quotes the names
    "'x';'y';'z';'nx';'ny';'nz'",
])
def test_spreadsheet_and_dataframe_headers(tmp_path, cloud, header):
    p, n, _, _ = cloud
    index = header.startswith(",")
    rows = np.hstack(([np.arange(len(p))[:, None]] if index else []) + [p, n])
    c = read_cloud_file(_write(tmp_path / "a.csv", rows, header, sep=";" if ";" in header else ","))
    assert np.allclose(c.points, p, atol=1e-6) and np.allclose(c.normals, n, atol=1e-6)


@pytest.mark.parametrize("header", ["x,y,z,nx,ny,nz", None])
def test_a_byte_order_mark_is_dropped(tmp_path, cloud, header):
    """Spreadsheets write CSV with a UTF-8 byte-order mark before the first line."""
    p, n, _, _ = cloud
    path = _write(tmp_path / "a.csv", np.hstack([p, n]), header, sep=",")
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    c = read_cloud_file(path)
    assert np.allclose(c.points, p, atol=1e-6) and np.allclose(c.normals, n, atol=1e-6)


def test_six_columns_of_long_normals_are_normals(tmp_path, cloud):
    """Six columns with negative values are normals of any length, as they always were."""
    p, n, _, _ = cloud
    c = read_cloud_file(_write(tmp_path / "a.xyz", np.hstack([p, 3 * n])))
    assert c.colors is None and np.allclose(c.normals, 3 * n, atol=1e-5)


def test_columns_that_are_neither_warn(tmp_path, cloud):
    p, n, _, inten = cloud
    with pytest.warns(UserWarning, match="unit vectors or colours"):
        c = read_cloud_file(_write(tmp_path / "a.txt", np.hstack([p, inten, 3 * n])))
    assert c.normals is None and c.colors is None


@pytest.mark.parametrize("text, message", [
    ("5\n0 0 0\n1 0 0\n", "point count 5 but holds 2"),
    ("a,b,c\n0,0,0\n", "names no x y z"),
    ("x y z nx\n0 0 0\n", "names 4 columns but its rows have 3"),
    ("x y z\n", "holds no points"),
    ("0 0 0 1 0 0\n1 2\n", "same count of numbers"),
])
def test_bad_text_is_one_error(tmp_path, text, message):
    (tmp_path / "bad.xyz").write_text(text)
    with pytest.raises(NpsrError, match=message):
        read_cloud_file(tmp_path / "bad.xyz")


def test_cli_reads_a_leica_pts_with_colours(tmp_path, cloud, capsys):
    """x y z i r g b: no normals (so they are estimated), and the mesh takes the colours."""
    import trimesh
    p, n, rgb, inten = cloud
    src = _write(tmp_path / "scan.pts", np.hstack([p, inten, rgb]), count=True)
    out = tmp_path / "m.ply"
    assert main(["reconstruct", str(src), "-o", str(out), "--resolution", "32"]) == 2
    assert "no normals" in capsys.readouterr().err and not out.exists()
    assert main(["reconstruct", str(src), "-o", str(out), "--resolution", "32", "--estimate-normals"]) == 0
    mesh = trimesh.load(out)
    assert mesh.is_watertight and mesh.visual.kind == "vertex"
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - 0.3).mean() < 0.01
