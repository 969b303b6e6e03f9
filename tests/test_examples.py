"""The examples run, and do what they say."""
import contextlib
import importlib.util
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.slow  # CI runs these with -m slow (pyproject.toml)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def fitted():
    """A short fit that starts far from the origin (the cloud's place is free: occupancy reads it in its
    own box), with its progress bar captured."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        result = _load("fit_occupancy").fit(points=500, resolution=32, steps=15, lr=0.02, centre=(3.0, -2.0, 1.0), progress=True)
    return result, err.getvalue()


def test_fitting_through_the_differentiable_occupancy_approaches_the_target(fitted):
    (_, p, n, losses, start, end), _ = fitted
    assert losses[-1] < 0.5 * losses[0]
    assert end > start + 0.15


def test_the_fitted_mesh_lies_on_the_target_in_its_coordinates(fitted):
    """The points come back in the target's frame wherever the fit started, so the mesh's bounds are the
    target's to within a few voxels of the fitted grid (32^3, a voxel is 0.025 here)."""
    from npsr.synthetic.generated import generated_mesh
    (rec, p, n, *_), _ = fitted
    mesh = rec.reconstruct(p.numpy().astype(np.float64), n.numpy().astype(np.float64), 32)
    target = generated_mesh(3, extent=rec.extent)[0]
    assert np.abs(mesh.bounds - target.bounds).max() < 0.1, (mesh.bounds, target.bounds)


def test_the_fit_shows_its_progress(fitted):
    _, err = fitted
    assert "fit" in err and "15/15" in err and "loss=" in err


def test_the_script_writes_the_mesh_in_the_targets_frame(tmp_path):
    out = tmp_path / "fitted.ply"
    r = subprocess.run([sys.executable, str(EXAMPLES / "fit_occupancy.py"), "--steps", "2", "--points", "300", "--resolution", "16",
                        "--mesh-resolution", "32", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "2/2" in r.stderr and "wrote" in r.stdout and "the target's" in r.stdout
    mesh = trimesh.load(out)
    assert np.abs(mesh.bounds).max() < 0.45  # the box frame: centred, longest edge 0.8
