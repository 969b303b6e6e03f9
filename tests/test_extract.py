"""Levels and meshes (npsr.meshing.extract) against direct computations on analytic fields."""
import numpy as np
import pytest
from skimage.filters import threshold_otsu

from npsr.meshing.extract import extract_mesh, threshold
from npsr.field.grid import centers


def _ball(n=48, r=0.3, width=2.0):
    """A soft ball: occupancy ramp clip(0.5 - (|x| - r) n / width, 0, 1) on the n^3 grid."""
    d = np.linalg.norm(centers(n), axis=1).reshape(n, n, n) - r
    return np.clip(0.5 - d * n / width, 0, 1).astype(np.float32)


def test_simple_levels_are_what_they_say():
    occ = _ball()
    assert threshold(occ, "iso") == 0.5
    assert np.isclose(threshold(occ, "mean"), occ.mean())
    t = threshold(occ, "otsu")
    assert 0.0 < t < 1.0 and abs(t - threshold_otsu(occ.ravel())) < 0.1
    with pytest.raises(ValueError, match="unknown threshold"):
        threshold(occ, "nope")
    with pytest.raises(ValueError, match="needs the input points"):
        threshold(occ, "points")


def test_the_points_level_passes_through_the_points():
    """On a sphere of radius r, the field read at points on the sphere is 0.5; the level from the
    points is that, and the mesh cut there has radius r within a tenth of a voxel."""
    n, r = 48, 0.3
    occ = _ball(n, r)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    level = threshold(occ, "points", r * u, u)
    assert abs(level - 0.5) < 0.02, level
    mesh = extract_mesh(occ, method="points", points=r * u, normals=u)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert mesh.is_watertight and abs(np.median(radius) - r) < 0.1 / n
    assert mesh.volume > 0                                          # faces point out


def test_constant_and_non_finite_fields_are_refused():
    with pytest.raises(ValueError, match="constant"):
        extract_mesh(np.ones((8, 8, 8)))
    bad = _ball(16)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        extract_mesh(bad)


@pytest.mark.parametrize("voxels", [4.0, 2.0, 0.7])
def test_the_band_test_is_a_radius_query_over_the_band_voxels(voxels):
    """``_near_band`` (lookups around each point) against the slow reference: a KD-tree of every band
    voxel centre, on a thin shell, with points on it, off it, far out and outside the grid."""
    from npsr.meshing.extract import _near_band
    from npsr.field.grid import index_to_box
    from npsr.common.knn import within
    rng = np.random.default_rng(3)
    n = 32
    r = np.linalg.norm(centers(n), axis=-1).reshape(n, n, n)
    occ = np.clip(0.5 - (r - 0.3) * n, 0.0, 1.0).astype(np.float32)        # a one-voxel ramp at radius 0.3
    d = rng.normal(size=(4000, 3))
    shell = 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([shell, shell * rng.uniform(0.5, 1.5, (4000, 1)), rng.uniform(-0.7, 0.7, (2000, 3))])
    for lo, hi in ((0.0, 1.0), (0.2, 0.4)):
        slow = within(index_to_box(np.argwhere((occ > lo) & (occ < hi)), n), pts, voxels / n)
        assert 0.05 < slow.mean() < 0.95                                      # both answers occur
        assert np.array_equal(_near_band(occ, lo, hi, pts, voxels), slow)
    assert not _near_band(occ, 2.0, 3.0, pts, voxels).any()                  # no band at all
