"""Open3D baselines (optional extra npsr[open3d]); skipped where Open3D is not installed."""
import numpy as np
import pytest

from conftest import sphere_cloud

pytest.importorskip("open3d")

from npsr.methods.baselines import BallPivoting, ScreenedPoisson  # noqa: E402


def test_screened_poisson_closes_a_sphere():
    p, n = sphere_cloud(3000, r=0.3)
    mesh = ScreenedPoisson(threads=1).reconstruct(p, n, 32)
    assert mesh.is_watertight
    assert abs(np.median(np.linalg.norm(mesh.vertices, axis=1)) - 0.3) < 0.01


def test_trimmed_poisson_and_ball_pivoting_give_surfaces():
    p, n = sphere_cloud(3000, r=0.3)
    assert len(ScreenedPoisson(trim=0.05, threads=1).reconstruct(p, n, 32).faces) > 100
    assert len(BallPivoting().reconstruct(p, n).faces) > 1000
