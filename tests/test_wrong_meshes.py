"""Inputs that used to give a wrong mesh with exit 0 and no word (issue 52): each now gives the right
mesh with a warning that says why, or one line and exit 2. The meshes are checked against the truth:
their bounds, volume and number of bodies. Also the API's tensor checks (issue 52) and occupancy in
[0, 1] (issue 51)."""
import math

import numpy as np
import pytest
import torch
import trimesh

from npsr import DPSR, NpsrError, Reconstructor
from npsr.cli import main
from npsr.common.bounds import far_points
from npsr.io import read_cloud_file
from npsr.normals.estimate import plausible_viewpoint
from npsr.normals.orientation import oriented_normals
from npsr.meshing.closed import closed_object
from npsr.scenes.sliding import reconstruct_scene

from conftest import sphere_cloud

SPHERE = 4.0 / 3.0 * math.pi * 0.5 ** 3   # the volume of the sphere of radius 0.5


def bodies(mesh: trimesh.Trimesh) -> int:
    m = mesh.copy()
    m.merge_vertices()
    return len(m.split(only_watertight=False))


def check_sphere(mesh: trimesh.Trimesh, r: float = 0.5, centre=(0.0, 0.0, 0.0)):
    """A closed sphere of radius r: bounds within 2 % of r, volume within 3 %, one body."""
    assert mesh.is_watertight and bodies(mesh) == 1
    assert np.allclose(mesh.bounds, [np.subtract(centre, r), np.add(centre, r)], atol=0.02 * r)
    assert abs(mesh.volume / (4.0 / 3.0 * math.pi * r ** 3) - 1) < 0.03


def write_xyzn(path, points, normals):
    np.savetxt(path, np.hstack([points, normals]))
    return str(path)


def run(capsys, *args) -> tuple[int, str]:
    code = main(["reconstruct", *map(str, args)])
    return code, capsys.readouterr().err


def box_part(n=1500, seed=0, offset=(0.0, 0.0, 0.0)):
    """(N, 3) points and outward normals of a 1 x 0.6 x 0.4 box (a generated part), and the box."""
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    p, face = trimesh.sample.sample_surface_even(box, n, seed=seed)
    return p + offset, box.face_normals[face], box


def write_pcd(path, points, viewpoint: str | None):
    lines = ["# .PCD v0.7", "VERSION 0.7", "FIELDS x y z", "SIZE 4 4 4", "TYPE F F F", "COUNT 1 1 1",
             f"WIDTH {len(points)}", "HEIGHT 1"] + ([f"VIEWPOINT {viewpoint}"] if viewpoint else []) + \
            [f"POINTS {len(points)}", "DATA ascii"] + [" ".join(f"{v:.6f}" for v in q) for q in points]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


# --- the scene model on a closed object ---------------------------------------------------------

def test_voxel_size_on_a_closed_sphere_gives_the_object_models_sphere(tmp_path, capsys):
    """Before: the scene model bulged the sphere out to x = 0.73 and grew an inner body. Now the closed
    cloud goes to the object model on one grid of about the voxel size, with a warning that says why."""
    p, n = sphere_cloud(2000, r=0.5)
    out = tmp_path / "s.ply"
    code, err = run(capsys, write_xyzn(tmp_path / "s.xyzn", p, n), "-o", out, "--voxel-size", 0.02)
    assert code == 0
    check_sphere(trimesh.load(out, process=False))
    assert "closed object" in err and "object model" in err and "64^3" in err


def test_model_scene_on_a_closed_part_is_refused_with_the_reason(tmp_path, capsys):
    """Before: --model scene on a closed box part gave 96 bodies reaching 0.62 past a 0.5 face."""
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    box.export(tmp_path / "box.stl")
    for extra in ([], ["--voxel-size", 0.02]):
        out = tmp_path / "b.ply"
        code, err = run(capsys, tmp_path / "box.stl", "-o", out, "--samples", 3000, "--model", "scene", *extra)
        assert code == 2 and not out.exists()
        assert err.count("\n") == 1 and "--model scene" in err and "closed object" in err and "--model object" in err
    p, n, _ = box_part(3000)
    rec = Reconstructor.load(model="scene", device="cpu")
    with pytest.raises(NpsrError, match="`model` scene .* closed object"):
        rec.reconstruct(p, n, 64)
    with pytest.raises(NpsrError, match="`model` scene .* closed object"):
        reconstruct_scene(rec, p, n, 0.02, progress=False)


def test_closed_object_tells_closed_objects_from_scans():
    p, n = sphere_cloud(2000, r=0.5)
    assert closed_object(p, n) is not None
    assert closed_object(p * 1e3 + 5e3, n) is not None                 # any units, anywhere
    assert closed_object(np.r_[p, [[1e6, 0, 0]]], np.r_[n, [[1.0, 0, 0]]]) is not None   # a stray is looked past
    top = p[:, 2] > 0
    assert closed_object(p[top], n[top]) is None                      # one side of it: a scan
    assert closed_object(p, -n) is None                               # a room seen from inside: normals inwards
    xy = np.random.default_rng(0).uniform(-1, 1, (2000, 2))
    ground = np.c_[xy, 0.05 * np.sin(3 * xy[:, 0])]
    assert closed_object(ground, np.tile([0.0, 0.0, 1.0], (2000, 1))) is None   # terrain
    q, m, _ = box_part(3000)
    assert closed_object(q, m) is not None


# --- windows too small for the model ------------------------------------------------------------

def test_windows_under_24_voxels_are_refused_and_24_meshes_right(tmp_path, capsys):
    """Before: --window 16 gave a hollow sphere (two bodies, 0.29 of 0.52), --window 8 one in 34 pieces."""
    p, n = sphere_cloud(2000, r=0.5)
    cloud = write_xyzn(tmp_path / "s.xyzn", p, n)
    for window, overlap in ((8, 4), (16, 8)):
        out = tmp_path / "w.ply"
        code, err = run(capsys, cloud, "-o", out, "--voxel-size", 0.02, "--method", "dpsr", "--window", window,
                        "--overlap", overlap)
        assert code == 2 and not out.exists() and f"--window {window} is too small" in err and "24" in err
    with pytest.raises(NpsrError, match="`window` 16 is too small"):
        reconstruct_scene(DPSR(), p, n, 0.02, 16, 8, progress=False)
    out = tmp_path / "w.ply"
    code, err = run(capsys, cloud, "-o", out, "--voxel-size", 0.02, "--method", "dpsr", "--window", 24, "--overlap", 12)
    assert code == 0
    check_sphere(trimesh.load(out, process=False))


# --- a PCD's default VIEWPOINT is not a sensor --------------------------------------------------

def test_a_pcd_default_viewpoint_away_from_the_points_is_no_sensor(tmp_path, capsys):
    """Before: PCL's default VIEWPOINT (and a file without one) was a sensor at the origin, and a closed
    box beside it came out in several bodies with a negative volume. It is a sensor only where the
    origin lies among the points."""
    p, _, box = box_part(1500, offset=(2.0, 0.5, 0.3))
    out = tmp_path / "b.ply"
    code, err = run(capsys, write_pcd(tmp_path / "box.pcd", p, "0 0 0 1 0 0 0"), "-o", out, "--estimate-normals",
                    "--resolution", 64)
    assert code == 0
    mesh = trimesh.load(out, process=False)
    assert mesh.is_watertight and bodies(mesh) == 1
    assert np.allclose(mesh.bounds, box.bounds + [2.0, 0.5, 0.3], atol=0.03)
    assert abs(mesh.volume / box.volume - 1) < 0.05
    for view in ("0 0 0 1 0 0 0", None):
        path = write_pcd(tmp_path / "box.pcd", p, view)
        assert read_cloud_file(path).viewpoint is None
    assert np.array_equal(read_cloud_file(write_pcd(tmp_path / "cam.pcd", p, "0 0 0 0 1 0 0")).viewpoint, [0, 0, 0])
    room = p - p.mean(axis=0)   # a scan kept in its sensor's frame (a room, a LiDAR frame): the origin is among its points
    assert np.array_equal(read_cloud_file(write_pcd(tmp_path / "room.pcd", room, "0 0 0 1 0 0 0")).viewpoint, [0, 0, 0])
    assert np.array_equal(read_cloud_file(write_pcd(tmp_path / "v.pcd", p, "1 2 3 1 0 0 0")).viewpoint, [1, 2, 3])


# --- implausible sensors ------------------------------------------------------------------------

def test_implausible_viewpoints_are_refused(tmp_path, capsys):
    p, n = sphere_cloud(500, r=0.5)
    cloud = tmp_path / "s.xyz"
    np.savetxt(cloud, p)
    for view, why in (("1e308,1e308,1e308", "beyond the cloud's box"), ("5e4,0,0", "over 1000 times its size")):
        out = tmp_path / "v.ply"
        code, err = run(capsys, cloud, "-o", out, "--voxel-size", 0.05, "--estimate-normals", "--viewpoint", view)
        assert code == 2 and not out.exists() and err.count("\n") == 1 and "--viewpoint" in err and why in err
    with pytest.raises(NpsrError, match="`viewpoint`: 500 of 500 sensor positions lie on their points"):
        oriented_normals(p, 16, viewpoint=p.copy(), scene=True)
    with pytest.raises(NpsrError, match="`viewpoint` holds NaN"):
        oriented_normals(p, 16, viewpoint=np.array([np.nan, 0, 0]), scene=True)
    sensors = p * 3.0
    assert oriented_normals(p, 16, viewpoint=sensors, scene=True).shape == p.shape   # real sensors still orient
    assert plausible_viewpoint(p, sensors) and not plausible_viewpoint(p, p.copy())  # a file's sensors on its points: none


# --- a few stray points far away ----------------------------------------------------------------

def test_a_far_stray_is_dropped_with_a_warning_that_counts_it(tmp_path, capsys):
    """Before: one point 1e6 away made the sphere a blob 1.2e6 wide."""
    p, n = sphere_cloud(2000, r=0.5)
    out = tmp_path / "o.ply"
    q, m = np.r_[p, [[1e6, 0, 0]]], np.r_[n, [[1.0, 0, 0]]]
    code, err = run(capsys, write_xyzn(tmp_path / "o.xyzn", q, m), "-o", out, "--resolution", 64)
    assert code == 0
    check_sphere(trimesh.load(out, process=False))
    assert "1 of 2001 points lie far from the rest" in err
    with pytest.warns(UserWarning, match="5 of 2005 points"):   # a little cluster of strays, with the API
        mesh = DPSR().reconstruct(np.r_[p, 1e5 + np.eye(5, 3)], np.r_[n, np.ones((5, 3))], 64)
    check_sphere(mesh)


def test_far_parts_of_a_cloud_are_not_strays():
    p, _ = sphere_cloud(2000, r=0.5)
    assert not far_points(p).any()
    twin = np.r_[p, p[:200] * 0.1 + [5.0, 0, 0]]            # a small body far away, sampled as densely: a part
    assert not far_points(twin).any()
    assert not far_points(np.r_[p, p[:100] + [50.0, 0, 0]]).any()   # 5 % of the points: a part, not strays
    sparse = np.r_[p, [[0.0, 0.0, 3.0]], p + [0.0, 0.0, 6.0]]       # a lone point between two bodies keeps the box
    assert not far_points(sparse).any()
    assert far_points(np.r_[p, [[0.0, 0.0, 1e3]]]).sum() == 1


# --- the API's tensors --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rec():
    return Reconstructor.load(device="cpu")


def _cloud(n=300):
    p, q = sphere_cloud(n)
    return torch.tensor(p, dtype=torch.float32), torch.tensor(q, dtype=torch.float32)


@pytest.mark.parametrize("case,arg", [
    ("identical", "points"), ("zero normals", "normals"), ("integer normals", "normals"), ("nan points", "points"),
    ("nan normals", "normals"), ("empty", "points"), ("meta", "points"), ("bool", "points"), ("complex", "points"),
    ("batch with an empty cloud", "points"),
])
def test_occupancy_checks_its_tensors_as_reconstruct_checks_arrays(rec, case, arg):
    p, n = _cloud()
    bad = {"identical": lambda: (torch.ones(100, 3), n[:100]),
           "zero normals": lambda: (p, torch.zeros_like(n)),
           "integer normals": lambda: (p, (n * 0.9).long()),        # rounded unit normals: mostly zero rows
           "nan points": lambda: (torch.cat([p[:-1], torch.tensor([[math.nan, 0, 0]])]), n),
           "nan normals": lambda: (p, n * math.nan),
           "empty": lambda: (torch.zeros(0, 3), torch.zeros(0, 3)),
           "meta": lambda: (p.to("meta"), n.to("meta")),
           "bool": lambda: (p > 0, n),
           "complex": lambda: (p.to(torch.complex64), n),
           "batch with an empty cloud": lambda: ([p, torch.zeros(0, 3)], [n, torch.zeros(0, 3)])}[case]()
    for method in (rec, DPSR()):
        with pytest.raises(NpsrError, match=arg):
            method.occupancy(*bad, 16)
        if case in ("identical", "zero normals", "nan points"):
            with pytest.raises(NpsrError, match=arg):   # the same refusal as the mesh's
                method.reconstruct(bad[0].numpy(), bad[1].numpy(), 16)


@pytest.mark.parametrize("device", ["meta", "mps", "gpu", 3, "cuda:7"])
def test_devices_npsr_cannot_use_are_refused_naming_device(device):
    with pytest.raises(NpsrError, match="device"):
        Reconstructor.load(device=device)
    with pytest.raises(NpsrError, match="device"):
        DPSR(device=device)


@pytest.mark.parametrize("kwargs,arg", [
    (dict(k="16"), "`k`"), (dict(k=16.0), "`k`"), (dict(k=2), "`k`"), (dict(k=10 ** 6), "`k`"),
    (dict(scene="yes"), "`scene`"), (dict(points="nan"), "points"), (dict(points="meta"), "`points`"),
    (dict(points="short"), "points"),
])
def test_oriented_normals_checks_its_arguments(kwargs, arg):
    p, _ = sphere_cloud(300)
    points = {"nan": np.r_[p[:-1], [[np.nan, 0, 0]]], "meta": torch.tensor(p).to("meta"), "short": p[:5]}.get(
        kwargs.pop("points", None), p)
    with pytest.raises(NpsrError, match=arg):
        oriented_normals(points, **{"k": 16, **kwargs})


def test_occupancy_lies_in_0_1_with_gradients_inside(rec):
    p, n = _cloud(1000)
    p.requires_grad_(True)
    occ = rec.occupancy(p, n, 32)
    assert occ.min() == 0 and occ.max() == 1   # clamped: the network's own output overshoots both ends
    inside = ((occ > 0) & (occ < 1)).float()
    assert inside.mean() > 0.01
    (occ * inside).sum().backward()
    assert p.grad.abs().sum() > 0
    assert DPSR().occupancy(p.detach(), n, 16).min() < 0    # DPSR's is its indicator, as documented
