"""``npsr.reconstruct_file``, the one function behind ``npsr reconstruct``: the same mesh bytes as the
command, every value checked before any work, outputs written atomically."""
import numpy as np
import pytest

import npsr
from npsr.cli import main
from npsr.errors import NpsrError
from npsr.io import write_cloud_ply
from npsr.pipeline import reconstruct_file

from conftest import sphere_cloud


@pytest.fixture(scope="module")
def cloud(tmp_path_factory):
    p, n = sphere_cloud(1500)
    path = tmp_path_factory.mktemp("in") / "sphere.ply"
    write_cloud_ply(p, n, path)
    return path


@pytest.fixture(scope="module")
def terrain(tmp_path_factory):
    """An open patch of gentle hills, 1.2 x 1.2, normals up: a small scene for windows."""
    g = np.stack(np.meshgrid(*[np.linspace(0.0, 1.2, 60)] * 2, indexing="ij"), -1).reshape(-1, 2)
    z = 0.05 * np.sin(4 * g[:, 0]) * np.cos(3 * g[:, 1])
    n = np.c_[-0.2 * np.cos(4 * g[:, 0]) * np.cos(3 * g[:, 1]), 0.15 * np.sin(4 * g[:, 0]) * np.sin(3 * g[:, 1]), np.ones(len(g))]
    path = tmp_path_factory.mktemp("in") / "terrain.ply"
    write_cloud_ply(np.c_[g, z], n / np.linalg.norm(n, axis=1, keepdims=True), path)
    return path


def test_npsr_exports_it():
    assert npsr.reconstruct_file is reconstruct_file and "reconstruct_file" in npsr.__all__


@pytest.mark.parametrize("source, flags, kwargs", [
    ("cloud", ["--resolution", "32"], dict(resolution=32)),
    ("cloud", ["--method", "dpsr", "--resolution", "24", "--trim", "2", "--no-refine"], dict(method="dpsr", resolution=24, trim=2.0, refine=False)),
    ("terrain", ["--method", "dpsr", "--voxel-size", "0.04", "--window", "24", "--overlap", "8", "--trim", "3"],
     dict(method="dpsr", voxel_size=0.04, window=24, overlap=8, trim=3.0)),
], ids=["npsr", "dpsr-trim", "windows"])
def test_the_api_writes_the_bytes_the_cli_writes(tmp_path, request, capsys, source, flags, kwargs):
    cloud = request.getfixturevalue(source)
    assert main(["reconstruct", str(cloud), "-o", str(tmp_path / "cli.ply"), *flags]) == 0
    printed = capsys.readouterr().out
    mesh = reconstruct_file(cloud, tmp_path / "api.ply", **kwargs)
    assert (tmp_path / "api.ply").read_bytes() == (tmp_path / "cli.ply").read_bytes()
    run = mesh.metadata["npsr"]
    assert f"{run['points']} points -> {len(mesh.vertices)} vertices, {len(mesh.faces)} faces" in printed
    assert run["grid"] in printed and run["out"] == str(tmp_path / "api.ply") and run["seconds"] >= run["reconstruction_seconds"] > 0


def test_without_out_it_writes_nothing(tmp_path, cloud):
    import trimesh
    before = sorted(cloud.parent.iterdir())
    mesh = reconstruct_file(cloud, method="dpsr", resolution=16)
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) and mesh.metadata["npsr"]["out"] is None
    assert sorted(cloud.parent.iterdir()) == before


BAD = [  # (keyword arguments, the argument the message names)
    (dict(resolution=12), "`resolution` must be a positive multiple of 8"),
    (dict(resolution="64"), "`resolution` must be an integer"),
    (dict(voxel_size=0.1, resolution=64), "`resolution` does not apply"),
    (dict(voxel_size=0.1, threshold="otsu"), "`threshold` does not apply"),
    (dict(window=32), "`window` does not apply without `voxel_size`"),
    (dict(voxel_size=0.1, overlap=3), "`overlap` must be even"),
    (dict(voxel_size=0.1, window=20), "`window` must be a positive multiple of 8"),
    (dict(voxel_size=-1.0), "`voxel_size` must be a finite number"),
    (dict(k=8), "`k` sets the neighbours of estimated normals: add `estimate_normals`"),
    (dict(orient="views"), "`orient` orients estimated normals"),
    (dict(viewpoint=(0, 0, 1)), "`viewpoint` orients estimated normals"),
    (dict(estimate_normals=True, viewpoint="1,2"), "`viewpoint` must be X,Y,Z"),
    (dict(estimate_normals=True, viewpoint=[1.0, np.nan, 0.0]), "`viewpoint` must be three finite numbers"),
    (dict(estimate_normals=True, k=2), "`k` must be between 3 and 1000"),
    (dict(samples=0), "`samples` must be between 1 and"),
    (dict(threads=0), "`threads` must be between 1 and 4096"),
    (dict(threads="many"), "`threads` must be an integer"),
    (dict(denoise=-1), "`denoise` must be 0 or more passes"),
    (dict(denoise=2.5), "`denoise` must be an integer"),
    (dict(max_memory=0.0), "`max_memory` must be a finite number"),
    (dict(trim=0.0), "`trim` must be a finite number"),
    (dict(method="spsr"), "`method` must be one of npsr, dpsr"),
    (dict(model="car"), "`model` must be one of object, scene"),
    (dict(method="dpsr", weights="w.safetensors"), "`weights` are npsr's: `method` dpsr has none"),
    (dict(method="dpsr", model="object"), "`model` chooses npsr's shipped weights: drop it with `method=dpsr`"),
    (dict(threshold="median"), "`threshold` must be one of"),
    (dict(estimate_normals=True, estimator="ml"), "`estimator` must be one of"),
    (dict(device="tpu"), "`device` must be cpu or cuda"),
    (dict(progress="sometimes"), "`progress` must be True, False, or one of"),
    (dict(estimate_normals="yes"), "`estimate_normals` must be True or False"),
    (dict(refine=1), "`refine` must be True or False"),
]


@pytest.mark.parametrize("kwargs, message", BAD, ids=[m.split(" ")[0].strip("`") + "-" + str(i) for i, (_, m) in enumerate(BAD)])
def test_every_value_is_checked_before_any_work(tmp_path, cloud, monkeypatch, kwargs, message):
    """Each bad value is one NpsrError naming its argument, raised before the file is read or a model loads."""
    import npsr.io
    import npsr.methods

    def no_work(*a, **k):
        raise AssertionError("work started before the checks were done")

    monkeypatch.setattr(npsr.io, "read_cloud_file", no_work)
    monkeypatch.setattr(npsr.methods, "make_method", no_work)
    with pytest.raises(NpsrError) as e:
        reconstruct_file(cloud, tmp_path / "out.ply", **kwargs)
    assert message in str(e.value) and "\n" not in str(e.value) and "--" not in str(e.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kwargs, flags", [
    (dict(voxel_size=0.1, resolution=64), ["--voxel-size", "0.1", "--resolution", "64"]),
    (dict(k=8), ["--k", "8"]),
    (dict(method="dpsr", model="object"), ["--method", "dpsr", "--model", "object"]),
    (dict(method="dpsr", weights="w.safetensors"), ["--method", "dpsr", "--weights", "w.safetensors"]),
    (dict(denoise=-1), ["--denoise", "-1"]),
])
def test_the_cli_says_the_same_with_its_flags(tmp_path, cloud, capsys, kwargs, flags):
    from npsr.cli import _flags
    with pytest.raises(NpsrError) as e:
        reconstruct_file(cloud, tmp_path / "o.ply", **kwargs)
    assert main(["reconstruct", str(cloud), "-o", str(tmp_path / "o.ply"), *flags]) == 2
    err = capsys.readouterr().err
    assert err == f"npsr: error: {_flags(str(e.value))}\n" and "`" not in err and "--" in err


def test_paths_are_checked_before_any_work(tmp_path, cloud):
    with pytest.raises(NpsrError, match="input file not found"):
        reconstruct_file(tmp_path / "missing.ply", tmp_path / "o.ply")
    with pytest.raises(NpsrError, match="unknown output format"):
        reconstruct_file(cloud, tmp_path / "o.xyz")
    with pytest.raises(NpsrError, match="`out` must be a path"):
        reconstruct_file(cloud, 5)
    before = cloud.read_bytes()
    with pytest.raises(NpsrError, match="is the input file"):
        reconstruct_file(cloud, cloud, method="dpsr", resolution=16)
    assert cloud.read_bytes() == before
    assert list(tmp_path.iterdir()) == []


def test_a_run_that_fails_after_the_checks_leaves_the_old_output_whole(tmp_path, cloud):
    """The write is atomic: a run refused late (no surface within the trim) leaves an existing output
    byte for byte, and no temporary file beside it."""
    out = tmp_path / "mesh.ply"
    out.write_bytes(b"the user's old mesh")
    with pytest.raises(NpsrError, match="no surface within"):
        reconstruct_file(cloud, out, method="dpsr", resolution=16, trim=1e-6)
    assert out.read_bytes() == b"the user's old mesh" and list(tmp_path.iterdir()) == [out]
    reconstruct_file(cloud, out, method="dpsr", resolution=16)
    assert out.read_bytes().startswith(b"ply") and list(tmp_path.iterdir()) == [out]


def test_estimated_normals_run_through_the_same_function(tmp_path, cloud, capsys):
    """x y z only: --estimate-normals with a viewpoint inside the sphere gives the CLI's bytes too."""
    p, _ = sphere_cloud(1500)
    xyz = tmp_path / "sphere.xyz"
    np.savetxt(xyz, p)
    args = dict(method="dpsr", resolution=24, estimate_normals=True, estimator="pca", k=12, viewpoint="0,0,0")
    assert main(["reconstruct", str(xyz), "-o", str(tmp_path / "cli.ply"), "--method", "dpsr", "--resolution", "24",
                 "--estimate-normals", "--estimator", "pca", "--k", "12", "--viewpoint", "0,0,0"]) == 0
    capsys.readouterr()
    mesh = reconstruct_file(xyz, tmp_path / "api.ply", **args)
    assert (tmp_path / "api.ply").read_bytes() == (tmp_path / "cli.ply").read_bytes()
    # a viewpoint inside the sphere orients every normal inwards; the body is flipped back outwards
    assert mesh.is_watertight and mesh.volume > 0


def test_an_open_scene_without_sensors_is_trimmed_not_capped_in_slabs(terrain):
    """Before: a scene with no sensor known or inferred (a facade, a lamppost at --voxel-size) came out
    closed, its windows' caps a box a window. Now it keeps the surface within ``AUTO_TRIM`` voxels of
    the points; ``closed`` keeps the closed mesh, and a closed object stays closed."""
    from npsr.common.defaults import AUTO_TRIM
    common = dict(voxel_size=0.04, method="dpsr", window=32, overlap=8, threads=1)
    mesh = reconstruct_file(terrain, **common)
    faces_far = mesh.vertex_attributes["point_distance"][mesh.faces].mean(axis=1)
    assert not mesh.is_watertight and len(mesh.faces) and faces_far.max() <= AUTO_TRIM + 0.5
    capped = reconstruct_file(terrain, closed=True, **common)
    assert capped.is_watertight and capped.vertex_attributes["point_distance"].max() > 3 * AUTO_TRIM
    p, n = sphere_cloud(3000, r=0.5)
    path = terrain.parent / "ball.ply"
    write_cloud_ply(p, n, path)
    assert reconstruct_file(path, **dict(common, voxel_size=0.025)).is_watertight
