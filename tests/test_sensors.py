"""Virtual range sensors (npsr.synthetic.sensors): beam tables, ring geometry, faults and poses."""
import numpy as np
import pytest

from npsr.synthetic.scans import scan_street_frame
from npsr.synthetic.sensors import BEAMS, NO_FAULTS, SPINNING, Faults, depth_frame, lidar_frame, solid_state_frame
from npsr.synthetic.worlds import World


def _flat(size: float = 60.0, boxes=()) -> World:
    """Flat ground z = 0, with the given (lo, hi) boxes."""
    b = np.array(boxes, dtype=np.float64).reshape(-1, 2, 3)
    return World(b, np.zeros((0, 5)), np.zeros((0, 4)), np.zeros(2),
                 np.array([[-size / 2, -size / 2, -2.0], [size / 2, size / 2, 20.0]]))


def test_beam_tables_are_the_sensors_of_the_field_notes():
    assert {b: SPINNING[n].beams for b, n in BEAMS.items()} == {16: 16, 32: 32, 64: 64, 128: 128}
    ranges = {n: (min(s.elevations), max(s.elevations)) for n, s in SPINNING.items()}
    assert ranges["vlp16"] == pytest.approx((-15.0, 15.0))
    assert ranges["hdl32"] == pytest.approx((-30.67, 10.67))
    assert ranges["hdl64"] == pytest.approx((-24.8, 2.0))
    for s in SPINNING.values():
        assert list(s.elevations) == sorted(s.elevations) and len(set(s.elevations)) == s.beams


def test_rings_on_flat_ground_lie_where_the_beams_meet_it():
    """A level 16-beam sensor 1.8 m up hits flat ground in rings at h / tan(-elevation): 6.7 m for the
    lowest beam, and the rings spread out with range (d^2 dtheta / h)."""
    world = _flat()
    p, s = lidar_frame(world, np.array([0.0, 0.0, 1.8]), 16, np.random.default_rng(0), faults=NO_FAULTS)
    assert np.allclose(s, [0.0, 0.0, 1.8]) and np.abs(p[:, 2]).max() < 1e-6
    r = np.linalg.norm(p[:, :2], axis=1)
    down = [e for e in SPINNING["vlp16"].elevations if e < 0]
    expected = sorted(1.8 / np.tan(np.deg2rad(-e)) for e in down)
    expected = [d for d in expected if d < 29.0]             # inside the 60 m world's square
    found = np.array([np.median(r[np.abs(r - d) < 0.3]) for d in expected])
    assert np.allclose(found, expected, rtol=0.01)
    assert np.all(np.diff(expected) > 1.0) and np.diff(expected)[-1] > np.diff(expected)[0]


def test_tilt_moves_the_rings_off_centre():
    world = _flat()
    p, _ = lidar_frame(world, np.array([0.0, 0.0, 1.8]), 16, np.random.default_rng(0), tilt=(0.0, 3.0), faults=NO_FAULTS)
    axis = p[np.abs(p[:, 1]) < 0.5]
    ahead, behind = axis[axis[:, 0] > 0, 0].min(), -axis[axis[:, 0] < 0, 0].max()   # the nearest ring each way
    # pitched by +3 degrees, the beams ahead (+x) point 3 degrees lower: 1.8 / tan(18) ahead, 1.8 / tan(12) behind
    assert ahead == pytest.approx(1.8 / np.tan(np.deg2rad(18.0)), rel=0.02)
    assert behind == pytest.approx(1.8 / np.tan(np.deg2rad(12.0)), rel=0.02)


def test_mixed_pixels_fall_between_an_edge_and_what_is_behind_it():
    """A box 5 m away in front of a wall 15 m away: with mixed pixels some returns lie in the air
    between them, near the box's edges; without, none does."""
    world = _flat(boxes=[((4.0, -1.0, 0.0), (5.0, 1.0, 3.0)), ((15.0, -10.0, 0.0), (16.0, 10.0, 8.0))])
    o = np.array([0.0, 0.0, 1.5])
    clean = Faults(noise=0.0, noise_share=0.0, dropout=0.0, grazing=0.0, dark=0.0, mixed=0.0)
    mixed = Faults(noise=0.0, noise_share=0.0, dropout=0.0, grazing=0.0, dark=0.0, mixed=1.0)
    air = lambda p: ((p[:, 0] > 5.2) & (p[:, 0] < 14.8) & (p[:, 2] > 0.1)).sum()
    p0, _ = lidar_frame(world, o, 32, np.random.default_rng(1), faults=clean)
    p1, _ = lidar_frame(world, o, 32, np.random.default_rng(1), faults=mixed)
    assert air(p0) == 0 and air(p1) > 20
    between = p1[(p1[:, 0] > 5.2) & (p1[:, 0] < 14.8) & (p1[:, 2] > 0.1)]
    assert (np.abs(np.abs(between[:, 1] / between[:, 0]) - 1.0 / 4.5) < 0.1).mean() > 0.5   # along the box's sides


def test_dropouts_grow_at_grazing_incidence():
    world = _flat()
    o = np.array([0.0, 0.0, 1.8])
    p0, _ = lidar_frame(world, o, 32, np.random.default_rng(2), faults=NO_FAULTS)
    p1, _ = lidar_frame(world, o, 32, np.random.default_rng(2), faults=Faults(noise=0.0, noise_share=0.0, dropout=0.0,
                                                                                 grazing=0.8, dark=0.0, mixed=0.0))
    kept = lambda p, lo, hi: ((np.linalg.norm(p[:, :2], axis=1) > lo) & (np.linalg.norm(p[:, :2], axis=1) < hi)).sum()
    near, far = kept(p1, 3, 6) / kept(p0, 3, 6), kept(p1, 15, 28) / kept(p0, 15, 28)
    assert near > 0.85 and far < near - 0.15


def test_depth_camera_noise_grows_with_the_square_of_the_depth():
    world = _flat(boxes=[((3.0, -5.0, 0.0), (3.5, 5.0, 5.0)), ((12.0, -20.0, 0.0), (12.5, 20.0, 15.0))])
    faults = Faults(noise=0.0, noise_share=0.0, noise_quad=0.003, dropout=0.0, grazing=0.0, dark=0.0, mixed=0.0)
    o = np.array([0.0, 0.0, 1.5])
    near, _ = depth_frame(world, o, np.array([3.0, 0.0, 1.5]), np.random.default_rng(3), width=64, height=48, fov=40,
                          faults=faults)
    far, _ = depth_frame(world, o + [3.6, 0, 0], np.array([12.0, 0.0, 1.5]), np.random.default_rng(3), width=64,
                         height=48, fov=40, faults=faults)
    wall_near = near[near[:, 2] > 0.2][:, 0] - 3.0
    wall_far = far[far[:, 2] > 0.2][:, 0] - 12.0
    ratio = np.std(wall_far) / np.std(wall_near)
    assert 5.0 < ratio < 9.0          # (8.4 / 3)^2 = 7.8 at the centre, less towards the image's edges


@pytest.mark.parametrize("pattern", ["rosette", "raster"])
def test_solid_state_patterns_stay_in_their_field_of_view(pattern):
    world = _flat(boxes=[((10.0, -30.0, 0.0), (11.0, 30.0, 15.0))])
    o = np.array([0.0, 0.0, 1.5])
    p, s = solid_state_frame(world, o, np.array([1.0, 0.0, 0.0]), np.random.default_rng(4), pattern=pattern,
                             fov=(70.0, 30.0), lines=40, per_line=100, faults=NO_FAULTS)
    d = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    horizontal = np.degrees(np.abs(np.arctan2(d[:, 1], d[:, 0])))
    assert len(p) > 2000 and np.allclose(s, o)
    assert horizontal.max() < 36.0 and (horizontal > 20).mean() > 0.05


def test_street_frames_share_their_pose_across_sensors():
    w16, p16, s16 = scan_street_frame(1_000_000, 16)
    _, p64, s64 = scan_street_frame(1_000_000, 64)
    _, again, _ = scan_street_frame(1_000_000, 16)
    assert np.allclose(s16[0], s64[0]) and np.array_equal(p16, again)
    assert 2.0 * len(p16) < len(p64)
    h = s16[0, 2] - w16.ground(s16[:1, :2])[0]
    assert 1.7 <= h <= 2.0
    with pytest.raises(ValueError):
        scan_street_frame(1_000_000, 24)


def test_a_frame_sees_the_ground_between_its_rings_but_not_under_its_sensor():
    """The observed surface of a 16-beam frame (``npsr bench --scenes street16``): the ground between two
    rings counts (so a mesh of ribbons scores low on completeness), the ground under the sensor, below
    its lowest beam, does not."""
    from npsr.evaluation.scenes import SCENE_KINDS, observed_surface
    from npsr.synthetic.scans import street_frame_pose
    from npsr.synthetic.worlds import city_block
    seed, kind = 1_000_000, SCENE_KINDS["street16"]
    world = city_block(seed, 40.0)
    o, _ = street_frame_pose(world, seed)
    _, points, sensors = scan_street_frame(seed, 16)
    g = np.stack(np.meshgrid(np.arange(-12.0, 12.0, 0.1), [-0.5, 0.0, 0.5], indexing="ij"), -1).reshape(-1, 2) + o[:2]
    ground = np.c_[g, world.ground(g)]                                    # a strip of road through the sensor
    seen = observed_surface(ground, points, kind, world, seed)
    r = np.linalg.norm(seen[:, :2] - o[:2], axis=1)
    assert r.min() > 1.8 / np.tan(np.deg2rad(16.5)) - 0.5                 # nothing under the lowest beam (-15 deg)
    ring = lambda e: (o[2] - world.ground(o[None, :2])[0]) / np.tan(np.deg2rad(-e))
    between = (r > ring(-11.0) + 0.3) & (r < ring(-9.0) - 0.3)            # between the rings of -11 and -9 degrees
    assert between.sum() > 30 and (np.abs(r - 0.5 * (ring(-11.0) + ring(-9.0))) < 0.3).any()
    assert len(observed_surface(ground, points, kind)) > len(seen)        # without the world: every point near the scan


def test_scene_scores_count_the_area_far_from_the_scan():
    import trimesh

    from npsr.evaluation.scenes import SCENE_KINDS, scene_scores
    kind = SCENE_KINDS["street32"]
    g = np.stack(np.meshgrid(np.arange(0.0, 4.0, 0.05), np.arange(0.0, 4.0, 0.05), indexing="ij"), -1).reshape(-1, 2)
    points = np.c_[g, np.zeros(len(g))]                                   # a 4 x 4 m patch of ground
    near = [[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0]]
    far = [[10, 0, 0], [14, 0, 0], [14, 4, 0], [10, 4, 0]]                # as large, 6 m away
    mesh = trimesh.Trimesh(np.array(near + far, float), [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], process=False)
    s = scene_scores(mesh, points, points, kind, points)
    assert s["far"] == pytest.approx(0.5, abs=0.03) and s["complete"] == 1.0
    assert np.isnan(scene_scores(mesh, points, points, kind)["far"])


def test_the_octree_depth_has_cells_no_larger_than_the_voxel():
    from npsr.methods.baselines import octree_depth
    for extent, voxel in ((60.0, 0.2), (4.0, 0.05), (1.0, 1.0 / 128), (200.0, 0.2)):
        d = octree_depth(extent, voxel)
        assert 1.1 * extent / 2 ** d <= voxel < 1.1 * extent / 2 ** (d - 1)
    assert octree_depth(60.0, 0.2) == 9   # a street frame at 0.2 m, as bench/scene_speed.py reports it
