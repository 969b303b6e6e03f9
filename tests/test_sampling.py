"""The scan corruptions of npsr.synthetic.sampling: hidden point removal against the exact visible cap of a
sphere, occlusion from several sensors, and thinning whose density falls by a given ratio."""
import numpy as np
import trimesh

from npsr.synthetic.sampling import occlude, random_viewpoints, uneven_keep, uniform_sample, visible_from


def _sphere(count=20000, seed=0):
    return uniform_sample(trimesh.creation.icosphere(5), count, np.random.default_rng(seed))


def test_visible_points_of_a_sphere_are_its_cap():
    """From distance d, a unit sphere shows the cap x . v / d > 1 / d (the tangent cone's reach);
    hidden point removal must agree but for points close to the rim."""
    p, _ = _sphere()
    for v in (np.array([3.0, 0.0, 0.0]), np.array([0.0, -2.0, 2.0]), np.array([1.2, 1.2, 1.2])):
        d = np.linalg.norm(v)
        cap = p @ (v / d) > 1 / d
        seen = visible_from(p, v)
        rim = np.abs(p @ (v / d) - 1 / d) < 0.05
        assert (seen != cap)[~rim].mean() < 0.003, v
        assert abs(seen.mean() - cap.mean()) < 0.03


def test_occlusion_is_the_union_of_the_sensors_views():
    p, _ = _sphere(5000)
    views = random_viewpoints(3, np.zeros(3), 2.0, np.random.default_rng(1))
    assert np.allclose(np.linalg.norm(views, axis=1), 2.0)
    union = np.zeros(len(p), dtype=bool)
    for v in views:
        union |= visible_from(p, v)
    np.testing.assert_array_equal(occlude(p, views), union)
    assert 0.3 < union.mean() < 0.95


def test_uneven_density_falls_by_the_ratio():
    """The kept share is 1 at one end of the cloud along the drawn direction and 1 / ratio at the other."""
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.5, 0.5, (200000, 3))
    keep = uneven_keep(p, 10.0, np.random.default_rng(5))
    d = np.random.default_rng(5).standard_normal(3)  # the direction uneven_keep draws first
    t = p @ (d / np.linalg.norm(d))
    t = (t - t.min()) / np.ptp(t)
    lo, hi = keep[t < 0.1].mean(), keep[t > 0.9].mean()
    assert 0.8 < lo <= 1.0 and 0.09 < hi < 0.15
    assert uneven_keep(p, 1.0, rng).all()
