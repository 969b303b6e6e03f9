import numpy as np
import pytest
import torch
import trimesh

from npsr import DPSR, NpsrError, OpenCloudWarning, Reconstructor
from npsr.models.fno import FNO3d, FNOConfig

from conftest import sphere_cloud


def tiny(dtype=torch.float32):
    """An untrained tiny model, its output (about -0.17 everywhere) lifted to about 0.5: inside [0, 1],
    where ``occupancy``'s clamp passes the gradient."""
    torch.manual_seed(0)
    model = FNO3d(FNOConfig(width=3, modes=2, proj_hidden=3, dropout=0.0))
    with torch.no_grad():
        model.proj2.bias += 0.67
    return Reconstructor(model.to(dtype))


def test_occupancy_gradcheck_points_and_normals():
    rec = tiny(torch.float64)
    p, n = sphere_cloud(20, seed=3)
    p = torch.tensor(p, requires_grad=True)
    n = torch.tensor(n + 0.1, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: rec.occupancy(a, b, 8), (p, n), eps=1e-6, atol=1e-5, fast_mode=True)


def test_dpsr_occupancy_is_differentiable_too():
    p, n = sphere_cloud(200)
    p = torch.tensor(p, dtype=torch.float32, requires_grad=True)
    n = torch.tensor(n, dtype=torch.float32, requires_grad=True)
    DPSR().occupancy(p, n, 16).square().sum().backward()
    assert p.grad.abs().sum() > 0 and n.grad.abs().sum() > 0


def test_reconstruct_returns_mesh_in_input_coordinates():
    p, n = sphere_cloud(3000, r=0.3)
    p = p * 5.0 + np.array([10.0, -3.0, 2.0])  # any units, anywhere
    mesh = DPSR().reconstruct(p, n, 32)
    assert isinstance(mesh, trimesh.Trimesh) and mesh.is_watertight
    assert np.allclose(mesh.bounds.mean(axis=0), [10, -3, 2], atol=0.1)
    r = np.linalg.norm(mesh.vertices - [10, -3, 2], axis=1)
    assert abs(np.median(r) - 1.5) < 0.08


def test_tiny_model_occupancy_is_differentiable_in_points_and_normals():
    p, n = sphere_cloud(1000)
    pt = torch.tensor(p, dtype=torch.float32, requires_grad=True)
    nt = torch.tensor(n, dtype=torch.float32, requires_grad=True)
    occ = tiny().occupancy(pt, nt, 16)
    assert occ.shape == (16, 16, 16) and torch.isfinite(occ).all()
    occ.square().mean().backward()
    for g in (pt.grad, nt.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_batched_occupancy_is_the_stack_of_single_clouds():
    """(B, N, 3) tensors and lists of clouds of different sizes give (B, r, r, r), each as alone."""
    rec = tiny()
    clouds = [sphere_cloud(300, r=0.3, seed=1), sphere_cloud(300, r=0.2, seed=2)]
    p = torch.tensor(np.stack([c[0] for c in clouds]), dtype=torch.float32, requires_grad=True)
    n = torch.tensor(np.stack([c[1] for c in clouds]), dtype=torch.float32)
    occ = rec.occupancy(p, n, 16)
    assert occ.shape == (2, 16, 16, 16)
    for i in range(2):
        assert torch.allclose(occ[i], rec.occupancy(p[i], n[i], 16), atol=1e-6)
    occ[1].sum().backward()
    assert p.grad[0].abs().sum() == 0 and p.grad[1].abs().sum() > 0
    ragged = rec.occupancy([p[0].detach(), p[1].detach()[:200]], [n[0], n[1][:200]], 16)
    assert ragged.shape == (2, 16, 16, 16) and torch.allclose(ragged[0], occ[0].detach(), atol=1e-6)
    with pytest.raises(NpsrError, match="as many clouds"):
        rec.occupancy([p[0]], [n[0], n[1]], 16)
    with pytest.raises(NpsrError, match=r"\(B, N, 3\)"):
        rec.occupancy(p, n[:, :100], 16)


@pytest.mark.parametrize("bad,msg", [
    (dict(points=np.zeros((5, 3)), normals=np.ones((5, 3))), "too few"),
    (dict(points=np.random.rand(50, 3), normals=np.ones((49, 3))), "different lengths"),
    (dict(points=np.ones((50, 3)), normals=np.ones((50, 3))), "identical"),
    (dict(points=np.random.rand(50, 3), normals=np.zeros((50, 3))), "zero length"),
    (dict(points=np.full((50, 3), np.nan), normals=np.ones((50, 3))), "NaN"),
    (dict(points=np.random.rand(50, 2), normals=np.ones((50, 2))), "shape"),
])
def test_bad_clouds_raise_clear_errors(bad, msg):
    with pytest.raises(NpsrError, match=msg):
        DPSR().reconstruct(bad["points"], bad["normals"], 16)


@pytest.mark.parametrize("res", [0, 12, -8, 3.5])
def test_bad_resolutions(res):
    p, n = sphere_cloud(100)
    with pytest.raises(NpsrError, match="resolution"):
        DPSR().reconstruct(p, n, res)


def test_resolution_beyond_memory_is_refused_before_allocating():
    p, n = sphere_cloud(100)
    with pytest.raises(NpsrError, match="GiB"):
        tiny().reconstruct(p, n, 4096)


def test_every_registered_method_is_a_method():
    """The registry's objects meet the Method protocol; the grid methods are FieldMethods."""
    from npsr.methods import GRID_METHODS, METHODS, OPEN3D_METHODS, FieldMethod, Method, make_method
    for name in METHODS:
        if name in OPEN3D_METHODS:
            continue  # built only where Open3D is installed (tests/test_baselines.py)
        m = make_method(name)
        assert isinstance(m, Method) and m.name == name, name
        assert isinstance(m, FieldMethod) == (name in GRID_METHODS or name in ("dpsr_denoise", "dpsr_twin")), name


def test_dpsr_twin_reads_the_field_of_the_weights_it_is_given(tmp_path):
    """dpsr_twin takes the smoothing rule and extent of the npsr weights named, and npsr's denoising:
    its mesh is DPSR's at that smoothing, and other weights give another smoothing."""
    from npsr.field.denoise import DENOISE_ITERATIONS
    from npsr.methods import make_method
    from npsr.models.weights import save_model
    w = tmp_path / "w.safetensors"
    save_model(FNO3d(FNOConfig(width=4, modes=2, proj_hidden=4, sigma=0.01, sigma_voxels=0.5)), w)
    twin = make_method("dpsr_twin", weights=w)
    assert twin.denoise == DENOISE_ITERATIONS
    p, n = sphere_cloud(1500)
    assert twin.cloud_sigma(p, 32) == 0.5 / 32 and twin.cloud_sigma(p, 128) == 0.01
    got = twin.reconstruct(p, n, 32)
    want = DPSR(sigma=0.01, sigma_voxels=0.5, denoise=DENOISE_ITERATIONS).reconstruct(p, n, 32)
    assert np.array_equal(got.vertices, want.vertices) and np.array_equal(got.faces, want.faces)
    shipped = make_method("dpsr_twin")  # the shipped weights' rule differs from this one
    assert shipped.cloud_sigma(p, 128) != 0.01


def test_library_errors_name_parameters_and_the_cli_names_flags():
    """The API's message names the parameter (`voxel_size`); the CLI maps it to its flag."""
    import numpy as np
    import pytest

    from npsr.cli import _flags
    from npsr.errors import NpsrError
    from npsr.scenes.windows import plan_windows
    p = np.random.default_rng(0).uniform(0, 300.0, (2000, 3))
    with pytest.raises(NpsrError, match="`voxel_size` 0.01 is too small") as e:
        plan_windows(p, 0.01, 96, 32)
    assert "--" not in str(e.value)
    assert _flags(str(e.value)).startswith("--voxel-size 0.01 is too small") and "use --voxel-size" in _flags(str(e.value))
    assert _flags("(`fix_orientation=False` keeps them)") == "(--keep-orientation keeps them)"


def test_reconstruct_takes_tensors_that_require_grad():
    """A mesh is not differentiable: tensors with autograd (float32 or float64) are read detached,
    and give the mesh of the same numbers as arrays."""
    p, n = sphere_cloud(1500)
    want = DPSR().reconstruct(p, n, 16)
    for dtype in (torch.float32, torch.float64):
        pt = torch.tensor(p, dtype=dtype, requires_grad=True)
        nt = torch.tensor(n, dtype=dtype, requires_grad=True)
        got = DPSR().reconstruct(pt, nt, 16)
        assert got.is_watertight and np.allclose(got.bounds, want.bounds, atol=1e-3)


def test_occupancy_takes_float64_tensors_into_float32_weights():
    """float64 tensors (torch.tensor of a numpy array) and mixed dtypes are computed in the model's
    dtype, and the gradient reaches the float64 leaves."""
    rec = tiny()
    p, n = sphere_cloud(300)
    want = rec.occupancy(torch.tensor(p, dtype=torch.float32), torch.tensor(n, dtype=torch.float32), 16)
    pt = torch.tensor(p, requires_grad=True)
    occ = rec.occupancy(pt, torch.tensor(n, dtype=torch.float32), 16)
    assert occ.dtype == torch.float32 and torch.allclose(occ, want, atol=1e-5)
    occ.sum().backward()
    assert pt.grad.dtype == torch.float64 and pt.grad.abs().sum() > 0
    mixed = DPSR().occupancy(torch.tensor(p, dtype=torch.float32), torch.tensor(n), 16)
    assert mixed.shape == (16, 16, 16)


def test_api_refuses_a_bad_threshold_and_non_numbers_with_one_line():
    p, n = sphere_cloud(100)
    for method in (DPSR(), tiny()):  # DPSR cuts at 0 whatever the threshold: a typo must not pass
        with pytest.raises(NpsrError, match="threshold must be one of points, otsu, iso, mean, got 'otsu '"):
            method.reconstruct(p, n, 16, threshold="otsu ")
    with pytest.raises(NpsrError, match=r"points must be an \(N, 3\) array of numbers"):
        DPSR().reconstruct([["a", "b", "c"]] * 20, n[:20], 16)
    with pytest.raises(NpsrError, match="points must be an"):
        DPSR().reconstruct([[0.0, 1.0, 2.0], [1.0, 2.0]] * 10, n[:20], 16)


def test_reconstruct_takes_a_trimesh_scene_and_an_open3d_mesh(sphere_mesh):
    """trimesh.load of a GLB gives a Scene, Open3D's readers a TriangleMesh: each is sampled as a mesh."""
    scene = trimesh.Scene()
    scene.add_geometry(sphere_mesh, transform=trimesh.transformations.translation_matrix([1.0, 0, 0]))
    mesh = DPSR().reconstruct(scene, resolution=16)
    assert mesh.is_watertight and np.allclose(mesh.bounds.mean(axis=0), [1, 0, 0], atol=0.05)
    with pytest.raises(NpsrError, match="the scene holds no points"):
        DPSR().reconstruct(trimesh.Scene(), resolution=16)
    o3d = pytest.importorskip("open3d")
    o3d_mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(sphere_mesh.vertices),
                                         o3d.utility.Vector3iVector(sphere_mesh.faces))
    mesh = DPSR().reconstruct(o3d_mesh, resolution=16)
    assert mesh.is_watertight and np.allclose(mesh.bounds.mean(axis=0), 0, atol=0.05)


def test_fix_orientation_is_an_argument_of_reconstruct(sphere_mesh):
    """The warning's `fix_orientation=False` works as written: a call's argument overrides the
    method's attribute, for a mesh wound inside-out and for inward normals alike."""
    import warnings
    inside_out = sphere_mesh.copy()
    inside_out.invert()
    p, n = sphere_cloud(500)
    dpsr = DPSR()
    for given in ((inside_out,), (p, -n)):
        with pytest.warns(UserWarning, match="fix_orientation=False"):
            fixed = dpsr.reconstruct(*given, resolution=16)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            kept = dpsr.reconstruct(*given, resolution=16, fix_orientation=False)
        # kept inwards, the normals make a surface round the outside too (the box, or a second sheet),
        # which the open-cloud warning names; no repair is reported
        assert [w.category for w in caught] == [OpenCloudWarning], [str(w.message) for w in caught]
        assert fixed.area == pytest.approx(4 * np.pi * np.linalg.norm(given[0] if len(given) == 2 else
                                                                     given[0].vertices, axis=1).mean() ** 2, rel=0.1)
        assert kept.area > 1.5 * fixed.area
    dpsr.fix_orientation = False
    with pytest.warns(UserWarning, match="fix_orientation=False"):
        dpsr.reconstruct(p, -n, resolution=16, fix_orientation=True)
    with pytest.raises(NpsrError, match="fix_orientation must be True, False or None"):
        dpsr.reconstruct(p, n, resolution=16, fix_orientation="no")
