"""Free space as evidence (npsr.scenes.freespace): rays carve caps, ring gaps stay, unseen surface goes,
the confidence is written; and an open single-view cloud is never returned as a box by default."""
import warnings

import numpy as np
import pytest
import trimesh

from npsr.common.knn import knn
from npsr.errors import NpsrError, OpenCloudWarning
from npsr.io import write_cloud_ply, write_mesh
from npsr.scenes.freespace import FALLBACK_TRIM, REACH, check_sensors, free_space_trim, sensor_conflict
from npsr.synthetic.sensors import NO_FAULTS, lidar_frame
from npsr.synthetic.worlds import World


def _sheet(x0, x1, y0, y1, z, up=True, step=1.0):
    """A horizontal grid of triangles at height z over [x0, x1] x [y0, y1] (voxel units), its normals
    up (or down)."""
    xs, ys = np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step)
    v = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    v = np.c_[v, np.full(len(v), float(z))]
    i = np.arange(len(xs) - 1)[:, None] * len(ys) + np.arange(len(ys) - 1)[None, :]
    i = i.ravel()
    f = np.concatenate([np.c_[i, i + len(ys), i + 1], np.c_[i + 1, i + len(ys), i + len(ys) + 1]])
    return v, (f if up else f[:, ::-1])


def _scene():
    """Ground points in rows a voxel apart at x 0..30 and 37..46 (a gap 7 voxels wide between), and a
    wall at x = 60, seen from a sensor 9 voxels up at x = -10; and a mesh: the ground (up), a cap 2.5
    voxels over it at x 8..18 that the rays to the rows behind it cross, a sheet 1.75 voxels under the
    ground (behind the hits) and one 8 under it (nothing bounds it)."""
    ys = np.arange(0.0, 40.0, 0.5)
    xs = np.r_[np.arange(0.0, 30.5, 1.0), np.arange(37.0, 46.5, 1.0)]
    rows = np.stack(np.meshgrid(xs, ys, [0.0], indexing="ij"), -1).reshape(-1, 3)
    wall = np.stack(np.meshgrid([60.0], ys, np.arange(0.0, 20.0, 0.5), indexing="ij"), -1).reshape(-1, 3)
    points = np.r_[rows, wall]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (len(rows), 1)), np.tile([-1.0, 0.0, 0.0], (len(wall), 1))]
    sensor = np.array([-10.0, 20.0, 9.0])
    parts = [_sheet(0, 46, 0, 39, 0.0), _sheet(8, 18, 10, 30, 2.5), _sheet(0, 46, 0, 39, -1.75, up=False),
             _sheet(0, 46, 0, 39, -8.0, up=False)]
    v, f, count = [], [], 0
    for pv, pf in parts:
        v.append(pv), f.append(pf + count)
        count += len(pv)
    return np.concatenate(v), np.concatenate(f), points, normals, sensor


def test_rays_carve_the_cap_and_free_space_keeps_the_ground_between_rows():
    v, f, points, normals, sensor = _scene()
    rows = points[points[:, 0] < 50]
    v2, f2, kept, conf, summary = free_space_trim(v, f, points, sensor, normals)
    c = v2[f2].mean(axis=1)
    assert summary.fitted and summary.carved > 0 and summary.behind > 0 and summary.unbounded > 0
    assert not ((c[:, 2] > 1.0)).any()                                    # the cap is gone ...
    assert not (c[:, 2] < -0.5).any()                                     # ... and both sheets under the ground
    inner = lambda c: (np.abs(c[:, 2]) < 1e-9) & (np.abs(c[:, 0] - 33.5) < 0.4) & (np.abs(c[:, 1] - 20.0) < 12.0)
    gap = inner(c)                                                        # the middle of the gap: 3.5 voxels from a row
    assert gap.sum() == inner(v[f].mean(axis=1)).sum() > 40               # all of it stays ...
    assert (knn(rows, c[gap])[0] > 3.0).all()                             # ... where a trim at 3 voxels drops it
    assert np.array_equal(v2, v[kept]) and conf.shape == (len(v2),) and conf.dtype == np.float32
    assert 0.0 <= conf.min() and conf.max() <= 1.0
    near = knn(rows, v2)[0] <= 1.0
    assert (conf[near] == 1.0).all() and conf[~near].max() <= 0.75


def test_a_distance_trim_leaves_the_ring_gaps_open_and_free_space_fills_them():
    """A ground plane in a yard of walls 13 m away, scanned by a 16-beam sensor 1.8 m up: rings at 6.7,
    7.8, 9.3 and 11.4 m. A trim at 3 voxels (0.9 m) cuts the ground between the last two, 2.1 m apart;
    free space keeps it (the rays to the walls pass over it)."""
    from npsr.reconstruct import DPSR
    from npsr.scenes.sliding import reconstruct_scene
    walls = [((-14, -14, 0), (-13, 14, 4)), ((13, -14, 0), (14, 14, 4)), ((-13, -14, 0), (13, -13, 4)), ((-13, 13, 0), (13, 14, 4))]
    world = World(np.array(walls, dtype=np.float64), np.zeros((0, 5)), np.zeros((0, 4)), np.zeros(2),
                  np.array([[-14.0, -14.0, -2.0], [14.0, 14.0, 10.0]]))
    sensor = np.array([0.0, 0.0, 1.8])
    p, s = lidar_frame(world, sensor, 16, np.random.default_rng(0), faults=NO_FAULTS)
    p, s = p[::3], s[::3]
    n = np.zeros_like(p)                                                  # the true normals: up, or off the wall
    ground, across = p[:, 2] < 0.01, np.abs(p[:, 0]) > np.abs(p[:, 1])
    n[ground, 2] = 1.0
    n[~ground & across, 0] = -np.sign(p[~ground & across, 0])
    n[~ground & ~across, 1] = -np.sign(p[~ground & ~across, 1])
    voxel = 0.3
    kw = dict(window=32, overlap=8, progress=False)
    free = reconstruct_scene(DPSR(), p, n, voxel, sensors=sensor, **kw)
    cut = reconstruct_scene(DPSR(), p, n, voxel, trim=3.0, **kw)
    lo, hi = 10.15, 10.45                                                 # the middle of the gap

    def covered(m):   # the area of ground-like faces (facing up, within 2 voxels of z = 0) over the annulus's
        c = m.triangles_center
        r = np.linalg.norm(c[:, :2], axis=1)
        ground = (r > lo) & (r < hi) & (m.face_normals[:, 2] > 0.5) & (np.abs(c[:, 2]) < 2 * voxel)
        return m.area_faces[ground].sum() / (np.pi * (hi ** 2 - lo ** 2))

    assert covered(free) > 0.7 and covered(cut) < 0.35, (covered(free), covered(cut))
    assert (knn(p, free.triangles_center)[0] <= REACH * voxel + 1e-9).all()
    low = free.triangles_center[:, 2] < -2 * voxel                        # hardly anything under the ground
    closed = reconstruct_scene(DPSR(), p, n, voxel, **kw)
    assert free.area_faces[low].sum() < 0.01 * free.area < 0.1 * closed.area_faces[closed.triangles_center[:, 2] < -2 * voxel].sum()
    assert (free.triangles_center[:, 2] < 4.0 + 2 * voxel).all()          # nor over the walls
    conf = free.vertex_attributes["confidence"]
    assert conf.shape == (len(free.vertices),) and 0.0 <= conf.min() and conf.max() <= 1.0 and conf.min() < 0.6
    assert "confidence" not in cut.vertex_attributes


def test_the_confidence_round_trips_through_ply(tmp_path):
    v, f = _sheet(0, 6, 0, 6, 0.0)
    mesh = trimesh.Trimesh(v, f, process=False)
    conf = np.linspace(0.0, 1.0, len(v)).astype(np.float32)
    mesh.vertex_attributes["point_distance"] = np.ones(len(v), np.float32)
    mesh.vertex_attributes["confidence"] = conf
    write_mesh(mesh, tmp_path / "m.ply")
    back = trimesh.load(tmp_path / "m.ply", process=False)
    data = back.metadata["_ply_raw"]["vertex"]["data"]
    assert np.array_equal(data["confidence"], conf) and np.array_equal(back.vertices, v) and len(back.faces) == len(f)
    assert b"property float confidence" in (tmp_path / "m.ply").read_bytes()[:400]


def test_returns_of_the_sensors_own_vehicle_do_not_read_as_a_sensor_that_did_not_see():
    """A car's LiDAR returns points of the car round it, in cells every ray leaves through."""
    from npsr.scenes.freespace import PLATFORM
    _, _, points, normals, sensor = _scene()
    rng = np.random.default_rng(0)
    shell = rng.normal(size=(len(points), 3))
    shell = sensor + (0.3 + 0.6 * rng.random((len(points), 1))) * PLATFORM * shell / np.linalg.norm(shell, axis=1, keepdims=True)
    both = np.r_[points, shell]
    assert sensor_conflict(both, sensor, np.r_[normals, -normals]) < 0.05
    far = np.r_[points, sensor + 2.0 * (shell - sensor)]    # the same shell farther out than the vehicle: crossed
    assert sensor_conflict(far, sensor, np.r_[normals, -normals]) > 0.3


def test_a_sensor_that_did_not_see_the_points_falls_back_to_a_distance_trim():
    v, f, points, normals, sensor = _scene()
    rows = points[points[:, 0] < 50]
    assert sensor_conflict(points, sensor, normals) < 0.05
    behind = np.array([80.0, 20.0, 5.0])                                   # behind the wall: its rays cross it
    assert sensor_conflict(points, behind, normals) > 0.4   # every ray to the ground (half the points)
    v2, f2, _, conf, summary = free_space_trim(v, f, points, behind, normals)
    assert not summary.fitted and summary.carved == 0
    assert (knn(rows, v2[f2].mean(axis=1))[0] <= FALLBACK_TRIM).all() and (v2[f2].mean(axis=1)[:, 2] > 2.0).any()  # the cap stays


@pytest.mark.parametrize("bad, message", [(np.zeros(2), "one .x, y, z. or one per point"),
                                         (np.full(3, np.nan), "finite"), ("a,b,c", "numbers")])
def test_sensors_are_checked(bad, message):
    with pytest.raises(NpsrError, match=message):
        check_sensors(bad, np.zeros((5, 3)))


def _half_sphere(count=3000):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(count, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p[:, 2] = np.abs(p[:, 2])
    return p, p.copy()


def test_a_single_view_cloud_gives_its_surface_by_default_never_a_box(tmp_path, capsys):
    """One side of an object, through the command as a user runs it: the default keeps only the
    surface within 3 voxels of the points, and says so; --closed gives the capped, closed mesh."""
    from npsr.cli import main
    p, n = _half_sphere()
    write_cloud_ply(p, n, tmp_path / "half.ply")
    assert main(["reconstruct", str(tmp_path / "half.ply"), "-o", str(tmp_path / "open.ply"), "--method", "dpsr",
                 "--resolution", "32"]) == 0
    err = capsys.readouterr().err
    assert err.count("looks open") == 1 and "--closed keeps the closed mesh" in err
    mesh = trimesh.load(tmp_path / "open.ply", process=False)
    voxel = 2.0 / (0.8 * 32)                                             # the longest edge spans 0.8 of the 32 voxels
    assert not mesh.is_watertight and (knn(p, mesh.triangles_center)[0] <= 3 * voxel + 1e-9).all()
    assert main(["reconstruct", str(tmp_path / "half.ply"), "-o", str(tmp_path / "closed.ply"), "--method", "dpsr",
                 "--resolution", "32", "--closed"]) == 0
    assert "the closed mesh caps it" in capsys.readouterr().err
    closed = trimesh.load(tmp_path / "closed.ply", process=False)
    assert closed.is_watertight and closed.area > 1.25 * mesh.area
    assert (knn(p, closed.triangles_center)[0] > 3 * voxel).mean() > 0.1        # the cap over the open side
    assert main(["reconstruct", str(tmp_path / "half.ply"), "-o", str(tmp_path / "x.ply"), "--closed", "--trim", "3"]) == 2
    assert "--closed keeps the closed mesh and --trim opens it" in capsys.readouterr().err


def test_the_api_trims_an_open_cloud_only_when_asked():
    from npsr.reconstruct import DPSR
    p, n = _half_sphere()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        auto = DPSR().reconstruct(p, n, 32, trim="auto")
        closed = DPSR().reconstruct(p, n, 32)
        whole = DPSR().reconstruct(np.r_[p, p * [1, 1, -1]], np.r_[n, n * [1, 1, -1]], 32, trim="auto")
    said = [str(w.message) for w in caught if issubclass(w.category, OpenCloudWarning)]
    assert len(said) == 2 and "kept only the surface within 3 voxels" in said[0] and "caps it" in said[1]
    assert closed.is_watertight and whole.is_watertight and not auto.is_watertight
    with pytest.raises(NpsrError, match="trim"):
        DPSR().reconstruct(p, n, 32, trim="some")


def test_sensors_at_several_positions_only_carve_within_three_voxels():
    """A scan from several positions covers its own gaps: only the rays' carving applies there, within
    3 voxels of the points; nothing is dropped as behind the hits, nothing farther stays."""
    v, f, points, normals, sensor = _scene()
    sensors = np.where((np.arange(len(points)) % 2)[:, None] == 0, sensor, sensor + [0.0, 4.0, 1.0])
    v2, f2, _, _, summary = free_space_trim(v, f, points, sensors, normals)
    c = v2[f2].mean(axis=1)
    d = knn(points, c)[0]
    assert summary.fitted and summary.carved > 0 and summary.behind == 0
    assert d.max() <= 3.0 and not (c[:, 2] > 1.0).any()                  # the cap is carved
    assert (np.abs(c[:, 2] + 1.75) < 1e-9).any()                          # the sheet 1.75 under the ground stays
    single = free_space_trim(v, f, points, sensor, normals)[4]
    assert single.behind > 0


def _slow_free_counts(cells, lo, hi, sensors, points, normals, planes):
    """The reference of ``free_counts``: each ray sampled from where it enters the box lo .. hi (or
    from its sensor in it) to ALONG before its hit, one sample at a time, every sample's cell looked up."""
    from npsr.scenes.freespace import ACROSS, ALONG, LONGEST, STEP
    index = {tuple(c): i for i, c in enumerate(cells)}
    free, crossed = np.zeros(len(cells), bool), np.zeros(len(cells), np.int64)
    origin = np.broadcast_to(sensors, points.shape)
    ray = points - origin
    length = np.linalg.norm(ray, axis=1)
    d = ray / length[:, None]
    strict = length - np.clip(ACROSS / np.maximum(np.abs((d * normals).sum(axis=1)), 1e-6), ALONG, LONGEST)
    for o, di, end, limit in zip(origin, d, length - ALONG, strict):
        with np.errstate(divide="ignore"):
            a, b = (lo - o) / di, (hi - o) / di
        start = max(np.minimum(a, b).max(), 0.0)
        if min(np.maximum(a, b).min(), end) <= start:                    # it misses the box
            continue
        t = np.minimum(start + (np.arange(int(np.ceil((end - start) / STEP))) + 0.5) * STEP, end)
        x = o + t[:, None] * di
        ok = t <= limit
        seen = set()
        for k, c in enumerate(np.rint(x).astype(np.int64)):
            i = index.get(tuple(c), -1)
            if i < 0:
                continue
            free[i] = True
            if not ok[k]:
                continue
            pl = planes[i]
            if np.isnan(pl[0]):
                seen.add(i)                                               # no plane: any strict visit
                continue
            height = lambda y: np.einsum("ij,ij->i", y[None], pl[None, :3])[0] + pl[3]
            if any(0 <= j < len(t) and ok[j] and (height(x[j]) > 0) != (height(x[k]) > 0) for j in (k - 1, k + 1)):
                seen.add(i)
        crossed[list(seen)] += 1
    return free, crossed


@pytest.mark.parametrize("dense", [True, False])
@pytest.mark.parametrize("where", ["one", "several", "outside"])
def test_free_counts_match_a_slow_walk_of_every_sample(dense, where, monkeypatch):
    """The walk clipped to the cells' box, rays of similar lengths together, and only the samples in
    the cells and their neighbours read past the lookup: the same cells free and the same crossings as
    every sample of every ray looked up one by one; a table of the box or a search of its keys."""
    import npsr.scenes.freespace as fs
    if not dense:
        monkeypatch.setattr(fs, "DENSE_CELLS", 0)
        monkeypatch.setattr(fs, "DENSE_PER_CELL", 0)
    rng = np.random.default_rng(3)
    ground = np.c_[rng.uniform(-14, 14, (300, 2)), rng.normal(0.0, 0.2, 300)]
    wall = np.c_[np.full(100, 12.0) + rng.normal(0, 0.2, 100), rng.uniform(-10, 10, 100), rng.uniform(0, 6, 100)]
    points = np.r_[ground, wall]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (300, 1)), np.tile([-1.0, 0.0, 0.0], (100, 1))] + rng.normal(0, 0.1, (400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    sensor = np.array([0.3, 0.2, 5.1])
    sensors = {"one": sensor, "several": np.where((np.arange(400) % 2)[:, None] == 0, sensor, [-3.1, 4.2, 3.3]),
               "outside": np.array([-40.0, 3.0, 9.0])}[where]
    cells = np.unique(np.rint(rng.uniform([-12, -12, -1], [12, 12, 6], (6000, 3))).astype(np.int64), axis=0)
    normal = rng.normal(size=(len(cells), 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    planes = np.c_[normal, -np.einsum("ij,ij->i", normal, cells + rng.uniform(-0.3, 0.3, cells.shape))]
    planes[rng.random(len(cells)) < 0.3] = np.nan
    index = fs.CellIndex(np.r_[cells, cells[:50]][rng.permutation(len(cells) + 50)])   # any order, repeats allowed
    assert (index.table is not None) == dense and len(index) == len(cells)
    i = index.of(cells)
    assert sorted(i) == list(range(len(cells)))
    free, crossed = fs.free_counts(index, sensors, points, normals, planes[np.argsort(i)])
    box = index.lo - 0.5, index.lo + index.span - 0.5                  # the cells' box, 2 cells wider each way
    want_free, want_crossed = _slow_free_counts(cells, *box, sensors, points, normals, planes)
    assert want_free.sum() > 300 and (want_crossed > 0).sum() > 100 and want_crossed.max() >= 3
    assert np.array_equal(free[i], want_free) and np.array_equal(crossed[i], want_crossed)
    assert (index.of(np.array([[100, 0, 0], [0, 0, 50]])) == -1).all()


def test_distances_within_a_radius_are_the_nearest_points_distances():
    from npsr.common.knn import tree
    from npsr.scenes.freespace import distance_within
    rng = np.random.default_rng(4)
    points = rng.uniform(-30, 30, (2000, 3)) * [1, 1, 0.1]
    queries = rng.uniform(-40, 40, (5000, 3)) * [1, 1, 0.3]
    exact = knn(points, queries)[0]
    for radius in (0.5, 3.0, 8.0, np.inf):
        d = distance_within(tree(points), queries, radius)
        close = exact <= radius
        assert 0 < close.sum() and np.array_equal(d[close], exact[close]) and (d[~close] > radius).all()


def _slow_trim(v, f, points, sensor, normals, near, reach, behind_hits):
    """The reference of ``free_space_trim``'s kept faces: every face measured and probed, every cell's
    plane of all its faces, the rays walked one sample at a time (``_slow_free_counts``)."""
    from npsr.scenes.freespace import BACK, BEHIND_K, HIT_RATIO, MIN_FREE, PROBES, cell_planes
    tri = v[f]
    centre = tri.mean(axis=1)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    dist, nearest = knn(points, centre, k=BEHIND_K)
    height = np.einsum("fkj,fkj->fk", centre[:, None, :] - points[nearest], normals[nearest])
    behind = behind_hits & (height < -BACK).all(axis=1) & (dist[:, 0] <= near)
    dist = dist[:, 0]
    probe = np.rint(centre[:, None, :] + np.asarray(PROBES)[None, :, None] * fn[:, None, :]).astype(np.int64)
    cells, inverse = np.unique(np.r_[np.rint(centre).astype(np.int64), probe.reshape(-1, 3)], axis=0, return_inverse=True)
    own, probe_i = inverse[:len(f)], inverse[len(f):].reshape(len(f), -1)
    planes = cell_planes(own, len(cells), centre, fn)
    free, crossed = _slow_free_counts(cells, np.full(3, -1e6), np.full(3, 1e6), sensor, points, normals, planes)
    index = {tuple(c): i for i, c in enumerate(cells)}
    hits = np.bincount([index[tuple(c)] for c in np.rint(points).astype(np.int64) if tuple(c) in index], minlength=len(cells))
    carved = (crossed[own] >= MIN_FREE) & (crossed[own] >= HIT_RATIO * hits[own])
    unbounded = (dist > near) & ((free[probe_i].mean(axis=1) == 0) | (dist > reach))
    return ~carved & ~unbounded & ~behind


@pytest.mark.parametrize("near, reach, behind_hits", [(2.0, 8.0, True), (3.0, 3.0, False)])
def test_free_space_trim_keeps_the_faces_of_a_slow_reference(near, reach, behind_hits):
    """Faces past the reach dropped before the walk, the rays walked only in the box of the others,
    a cell's plane still that of all its faces: the faces of the plain rules, applied to every face."""
    rng = np.random.default_rng(5)
    ground = np.c_[rng.uniform(-14, 14, (300, 2)), rng.normal(0.0, 0.2, 300)]
    wall = np.c_[np.full(100, 12.0) + rng.normal(0, 0.2, 100), rng.uniform(-10, 10, 100), rng.uniform(0, 6, 100)]
    points = np.r_[ground, wall]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (300, 1)), np.tile([-1.0, 0.0, 0.0], (100, 1))]
    sensor = np.array([0.3, 0.2, 5.1])
    # a rough vertical sheet at x = 6 that the rays to the wall cross, several faces a cell, some of
    # them within the reach of the ground's points and some past it
    screen_v, screen_f = _sheet(0, 7, -9, 9, 0.0, step=0.35)
    screen_v = np.c_[np.full(len(screen_v), 6.0), screen_v[:, 1], screen_v[:, 0] - 0.6] + rng.normal(0, 0.15, screen_v.shape)
    parts = [_sheet(-14, 14, -14, 14, 0.1, step=0.7), _sheet(-4, 4, -4, 4, 2.5), _sheet(-14, 14, -14, 14, -1.75, up=False),
             _sheet(-14, 14, -14, 14, -8.6, up=False, step=0.9), (screen_v, screen_f)]
    v, f, count = [], [], 0
    for pv, pf in parts:
        v.append(pv + rng.normal(0, 0.05, pv.shape)), f.append(pf + count)
        count += len(pv)
    v, f = np.concatenate(v), np.concatenate(f)
    v2, f2, kept, _, summary = free_space_trim(v, f, points, sensor, normals, near=near, reach=reach, behind_hits=behind_hits)
    want = _slow_trim(v, f, points, sensor, normals, near, reach, behind_hits)
    assert summary.carved > 20 and 0.2 < want.mean() < 0.8
    assert np.array_equal(kept[f2], f[want])
