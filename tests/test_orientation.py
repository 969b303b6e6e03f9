"""Inverted normals and bodies, mesh inputs, reader conventions: through the API and the CLI."""
import numpy as np
import pytest
import trimesh

from npsr.errors import OpenCloudWarning
from npsr.cli import main
from npsr.io import cloud_of, read_cloud, read_mesh
from npsr.evaluation.metrics import compare_meshes
from npsr.field.grid import to_unit_cube
from npsr.normals.orientation import fix_inverted, fix_inverted_bodies, inside_hull
from npsr.reconstruct import DPSR, Reconstructor


def _samples(mesh, n=3000, seed=0):
    p, fi = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    return p, mesh.face_normals[fi]


def _two_bodies():
    a = trimesh.creation.torus(0.3, 0.1)
    b = trimesh.creation.icosphere(2, radius=0.2)
    b.apply_translation((0.8, 0, 0))
    return a, b


def test_negated_cloud_is_flipped_back_exactly():
    p, n = _samples(trimesh.creation.torus(0.3, 0.1))
    fixed, flipped, total = fix_inverted(p, -n)
    assert (flipped, total) == (1, 1) and np.array_equal(fixed, n)
    assert fix_inverted(p, n)[1] == 0


def test_only_the_inverted_part_is_flipped():
    a, b = _two_bodies()
    (pa, na), (pb, nb) = _samples(a), _samples(b)
    fixed, flipped, total = fix_inverted(np.vstack([pa, pb]), np.vstack([na, -nb]))
    assert (flipped, total) == (1, 2) and np.array_equal(fixed, np.vstack([na, nb]))


def test_open_patch_is_left_alone():
    g = np.random.default_rng(0).uniform(-0.5, 0.5, (2000, 2))
    plane = np.c_[g, np.zeros(len(g))]
    down = np.tile([0.0, 0.0, -1.0], (len(g), 1))
    assert fix_inverted(plane, down)[1] == 0


def test_inverted_body_of_a_mesh_is_repaired():
    a, b = _two_bodies()
    b.invert()
    soup = trimesh.util.concatenate([a, b])
    fixed, flipped, total, mixed = fix_inverted_bodies(soup)
    assert (flipped, total, mixed) == (1, 2, 0) and fixed.volume == pytest.approx(a.volume - b.volume, rel=1e-6)


def test_inside_hull():
    p, _ = _samples(trimesh.creation.icosphere(3, radius=0.5))
    assert inside_hull(p, np.zeros(3)) and not inside_hull(p, np.array([2.0, 0, 0]))


@pytest.mark.parametrize("method", ["npsr", "dpsr"])
def test_negated_normals_give_the_same_mesh(method):
    p, n = _samples(trimesh.creation.torus(0.3, 0.1), 2000)
    rec = Reconstructor.load() if method == "npsr" else DPSR()
    good = rec.reconstruct(p, n, 32)
    with pytest.warns(UserWarning, match="pointed inwards"):
        bad = rec.reconstruct(p, -n, 32)
    assert np.array_equal(good.vertices, bad.vertices) and np.array_equal(good.faces, bad.faces)
    rec.fix_orientation = False
    with pytest.warns(OpenCloudWarning, match="normals point inwards"):  # a filled box is not left unsaid
        filled = rec.reconstruct(p, -n, 32)
    assert filled.volume > 5 * good.volume  # the box fills: what the check prevents


def _unit(mesh, like):
    v, c, s = to_unit_cube(like.vertices)
    a, b = mesh.copy(), like.copy()
    a.vertices, b.vertices = (mesh.vertices - c) * s, v
    return a, b


@pytest.mark.parametrize("name", ["box", "capsule", "icosphere", "cylinder"])
@pytest.mark.parametrize("ext", ["obj", "stl"])
def test_coarse_meshes_come_back(tmp_path, name, ext):
    shape = {"box": lambda: trimesh.creation.box((1, 1, 1)), "capsule": lambda: trimesh.creation.capsule(1.0, 0.3),
             "icosphere": lambda: trimesh.creation.icosphere(1), "cylinder": lambda: trimesh.creation.cylinder(0.3, 1.0)}
    path = tmp_path / f"{name}.{ext}"
    shape[name]().export(path)
    out = tmp_path / "out.ply"
    assert main(["reconstruct", str(path), "-o", str(out), "--samples", "20000"]) == 0
    score = compare_meshes(*_unit(trimesh.load(out), read_mesh(path)))
    assert score.chamfer_l1 < 0.005


def test_mesh_input_is_sampled_by_area(tmp_path):
    path = tmp_path / "capsule.obj"
    cap = trimesh.creation.capsule(1.0, 0.3)  # all of its vertices lie on the caps
    cap.export(path)
    p, n = read_cloud(path, samples=5000)
    assert p.shape == n.shape == (5000, 3)
    assert np.abs(p[:, 2]).min() < 0.05  # the side is sampled too
    assert (np.einsum("ni,ni->n", n, p - [0, 0, 0]) > 0).mean() > 0.99


def test_inverted_stl_is_repaired_with_a_warning_and_the_flag_keeps_it(tmp_path, capsys):
    tor = trimesh.creation.torus(0.3, 0.1)
    tor.invert()
    path = tmp_path / "inv.stl"
    tor.export(path)
    assert main(["reconstruct", str(path), "-o", str(tmp_path / "a.ply"), "--resolution", "32"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("npsr: warning:") and "inside-out" in err[0]
    assert trimesh.load(tmp_path / "a.ply").volume == pytest.approx(-tor.volume, rel=0.15)
    assert main(["reconstruct", str(path), "-o", str(tmp_path / "b.ply"), "--resolution", "32", "--keep-orientation",
                 "--closed"]) == 0  # --closed: the inward normals' capped box, not trimmed as an open cloud
    assert trimesh.load(tmp_path / "b.ply").volume > 5 * -tor.volume


def _mixed_winding(mesh, share=0.3):
    """``mesh`` with a random ``share`` of its faces turned over."""
    f = mesh.faces.copy()
    turn = np.random.default_rng(0).random(len(f)) < share
    f[turn] = f[turn][:, ::-1]
    return trimesh.Trimesh(mesh.vertices, f, process=False)


def test_inconsistent_winding_is_made_consistent():
    a, b = _two_bodies()
    soup = trimesh.util.concatenate([_mixed_winding(a), b])
    fixed, flipped, total, mixed = fix_inverted_bodies(soup)
    assert mixed == 1 and total == 2 and fixed.is_winding_consistent
    assert fixed.volume == pytest.approx(a.volume + b.volume, rel=1e-6)


def test_inconsistently_wound_stl_is_repaired_with_a_warning(tmp_path, capsys):
    sphere = trimesh.creation.icosphere(3, radius=0.5)
    path = tmp_path / "mixed.stl"
    _mixed_winding(sphere).export(path)
    assert main(["reconstruct", str(path), "-o", str(tmp_path / "a.ply"), "--resolution", "32"]) == 0
    err = capsys.readouterr().err
    assert "wound inconsistently" in err
    out = trimesh.load(tmp_path / "a.ply")
    assert len(out.split(only_watertight=False)) == 1 and out.volume == pytest.approx(sphere.volume, rel=0.15)


def test_bad_sample_count_is_refused(tmp_path, capsys):
    path = tmp_path / "c.obj"
    trimesh.creation.box().export(path)
    assert main(["reconstruct", str(path), "-o", str(tmp_path / "o.ply"), "--samples", "0"]) == 2
    assert "--samples" in capsys.readouterr().err and not (tmp_path / "o.ply").exists()


def _sphere(n=2000):
    v = np.random.default_rng(0).standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_ply_normal_x_names(tmp_path):
    p = _sphere()
    v = np.empty(len(p), dtype=[(k, "<f4") for k in ("x", "y", "z", "normal_x", "normal_y", "normal_z")])
    for i, k in enumerate("xyz"):
        v[k], v["normal_" + k] = p[:, i], p[:, i]
    hdr = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(p)}\n" + "".join(
        f"property float {k}\n" for k in v.dtype.names) + "end_header\n"
    (tmp_path / "c.ply").write_bytes(hdr.encode() + v.tobytes())
    q, m = read_cloud(tmp_path / "c.ply")
    assert np.allclose(q, p, atol=1e-6) and np.allclose(m, p, atol=1e-6)


def test_obj_vn_lines(tmp_path, capsys):
    p = _sphere()
    (tmp_path / "c.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in p) + "".join(f"vn {a} {b} {c}\n" for a, b, c in p))
    q, m = read_cloud(tmp_path / "c.obj")
    assert np.allclose(q, p) and np.allclose(m, p)
    assert main(["reconstruct", str(tmp_path / "c.obj"), "-o", str(tmp_path / "o.ply"), "--resolution", "32"]) == 0


def test_obj_with_tabs_after_its_keywords(tmp_path):
    p = _sphere(200)
    (tmp_path / "t.obj").write_text("".join(f"v\t{a} {b} {c}\nvn\t{a} {b} {c}\n" for a, b, c in p))
    q, m = read_cloud(tmp_path / "t.obj")
    assert np.allclose(q, p) and np.allclose(m, p)


def test_obj_with_too_few_vn_lines_says_so(tmp_path):
    p = _sphere(200)
    (tmp_path / "f.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in p) +
                                    "".join(f"vn {a} {b} {c}\n" for a, b, c in p[:50]))
    with pytest.warns(UserWarning, match="50 vn lines for 200 vertices"):
        q, m = read_cloud(tmp_path / "f.obj")
    assert len(q) == 200 and m is None


def test_api_takes_trimesh_and_open3d_objects():
    mesh = trimesh.creation.icosphere(2, radius=0.4)
    p, n = cloud_of(mesh, samples=3000)
    assert p.shape == (3000, 3)
    rec = DPSR()
    a = rec.reconstruct(mesh, resolution=32)
    assert a.is_watertight and abs(a.volume - mesh.volume) < 0.1 * mesh.volume
    pc = trimesh.PointCloud(p)
    assert np.array_equal(cloud_of(pc, n)[1], n)
    o3d = pytest.importorskip("open3d")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    cloud.normals = o3d.utility.Vector3dVector(n)
    b = rec.reconstruct(cloud, resolution=32)
    assert np.allclose(b.vertices, rec.reconstruct(p, n, 32).vertices)


def test_viewpoint_inside_an_object_falls_back_to_orient(tmp_path, capsys):
    p = _sphere() * 0.4
    np.savetxt(tmp_path / "c.xyz", p)
    out = tmp_path / "o.ply"
    assert main(["reconstruct", str(tmp_path / "c.xyz"), "-o", str(out), "--estimate-normals", "--viewpoint", "0,0,0",
                 "--method", "dpsr", "--resolution", "32"]) == 0
    assert "inside the cloud's convex hull" in capsys.readouterr().err
    assert trimesh.load(out).volume == pytest.approx(4 / 3 * np.pi * 0.4 ** 3, rel=0.2)


def test_thin_plate_is_repaired_by_the_border_check():
    plate = trimesh.creation.box((0.8, 0.8, 0.02))
    p, n = _samples(plate, 3000)
    from npsr.normals.orientation import outward_scores, parts
    assert abs(outward_scores(p, -n, parts(p))[0]) < 0.2  # too thin for the flux to decide
    fixed, flipped, _ = fix_inverted(p, -n)
    assert flipped == 1 and np.array_equal(fixed, n)
    assert np.array_equal(fix_inverted(p, n)[0], n)


def test_an_open_terrain_sheet_is_not_flipped_by_the_border_check():
    from npsr.normals.orientation import border_reads_inside
    g = np.random.default_rng(0).uniform(-0.5, 0.5, (4000, 2))
    z = 0.05 * np.sin(6 * g[:, 0]) * np.cos(5 * g[:, 1])
    sheet = np.c_[g, z]
    up = np.tile([0.0, 0.0, 1.0], (len(g), 1))
    assert not border_reads_inside(sheet, up) and not border_reads_inside(sheet, -up)
    assert np.array_equal(fix_inverted(sheet, up)[0], up) and np.array_equal(fix_inverted(sheet, -up)[0], -up)


def _tray():
    """An open box with walls 0.03 thick (marching cubes of its SDF): the case that defeats
    propagation, since both sides of a wall share neighbourhoods."""
    from npsr.field.grid import centers
    from npsr.synthetic.occupancy import mesh_from_field
    from npsr.synthetic.shapes import box, difference, transformed
    inner = transformed(box(np.array([0.37, 0.27, 0.3])), np.eye(3), np.array([0.0, 0.0, 0.13]))
    tray = difference(box(np.array([0.4, 0.3, 0.2])), inner)
    r = 96
    return mesh_from_field(-tray(centers(r)).reshape(r, r, r), 0.0)


def _wrong_share(p, n, orient):
    from npsr.normals.orientation import oriented_normals
    est = fix_inverted(p, oriented_normals(p, 16, orient=orient))[0]
    return float((np.einsum("ni,ni->n", est, n) < 0).mean())


def test_views_orient_a_thin_walled_tray():
    tray = _tray()
    assert tray.is_watertight and tray.volume > 0
    p, n = _samples(tray, 4000)
    assert _wrong_share(p, n, "views") < 0.02
    assert _wrong_share(trimesh.creation.icosphere(3).vertices, trimesh.creation.icosphere(3).vertex_normals,
                        "views") == 0.0


@pytest.mark.parametrize("copies", ["exact", "jittered"])
def test_views_orient_a_cloud_saved_twice(copies):
    """Twins made the point spacing 0 (normals left unsigned) or tiny (an image too big to allocate)."""
    from npsr.normals.orientation import oriented_normals
    p, n = _samples(trimesh.creation.icosphere(3, radius=0.5), 2000)
    twin = p if copies == "exact" else p + 1e-9
    o = oriented_normals(np.r_[p, twin], 16)
    assert (np.einsum("ni,ni->n", o, np.r_[n, n]) < 0).mean() < 0.01


def test_point_spacing_passes_over_twins():
    from npsr.common.knn import neighbours
    from npsr.normals.estimate import point_spacing
    p, _ = _samples(trimesh.creation.icosphere(3, radius=0.5), 2000)
    alone = point_spacing(p, neighbours(p, 16))
    assert alone > 0
    twins = np.r_[p, p + 1e-9]
    assert point_spacing(twins, neighbours(twins, 16)) == pytest.approx(alone, rel=0.2)


@pytest.mark.slow
def test_views_of_a_dense_cluster_beside_a_far_point():
    from npsr.normals.estimate import orient_by_views
    p, n = _samples(trimesh.creation.icosphere(3, radius=0.5), 2000)
    far = np.r_[p * 1e-4, [[1.0, 1.0, 1.0]]]
    assert orient_by_views(far, np.r_[n, [[1.0, 0.0, 0.0]]], 16).shape == (2001, 3)


def test_view_votes_do_not_depend_on_the_order_of_the_points():
    """view_votes sorts the points into cells for speed; every point gets its own votes back."""
    from npsr.normals.estimate import estimate_normals, view_votes
    p, _ = _samples(_tray(), 3000, seed=2)
    n = estimate_normals(p, 16)
    perm = np.random.default_rng(0).permutation(len(p))
    votes = view_votes(p, n, 0.02)
    assert np.abs(votes).max() > 1.0
    assert np.array_equal(view_votes(p[perm], n[perm], 0.02), votes[perm])


def test_views_against_a_slow_reference_of_the_hidden_test():
    """view_votes against a plain loop over points and views on a small cloud."""
    from npsr.normals.estimate import HIDE_OFFSET, HIDE_RADIUS, MIN_COS, estimate_normals, view_directions, view_votes
    p, _ = _samples(_tray(), 400, seed=1)
    n = estimate_normals(p, 16)
    h = 0.05
    fast = view_votes(p, n, h, views=8)
    slow = np.zeros(len(p))
    for d in view_directions(8):
        a = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        uv = np.c_[p @ a, p @ b]
        cell = np.floor(uv / h).astype(int)
        front = {}
        for i in range(len(p)):  # the nearest point to the viewer in each pixel
            key = tuple(cell[i])
            if key not in front or p[i] @ d < p[front[key]] @ d:
                front[key] = i
        for i in range(len(p)):
            c = n[i] @ d
            facing = -np.sign(c) * n[i]
            hidden = False
            for du in (-1, 0, 1):
                for dv in (-1, 0, 1):
                    f = front.get((cell[i, 0] + du, cell[i, 1] + dv))
                    if f is not None and np.sum((uv[f] - uv[i]) ** 2) <= (HIDE_RADIUS * h) ** 2 \
                            and (p[f] - p[i]) @ facing > HIDE_OFFSET * h:
                        hidden = True
            if not hidden and abs(c) > MIN_COS:
                slow[i] -= c
    assert np.allclose(fast, slow)


def _hollow_box(wall=0.016):
    """A closed box of plates ``wall`` thick around a closed cavity: no view sees the inner walls."""
    ext = np.array([1.0, 0.62, 0.52])
    inner = trimesh.creation.box(ext - 2 * wall)
    inner.invert()
    return trimesh.util.concatenate([trimesh.creation.box(ext), inner])


def test_unseen_cavity_walls_are_signed_by_their_winding(monkeypatch):
    """At 3 000 points the plates are under a point spacing thick: views glimpse the inner walls
    through the gaps of the outer sheet and vote both ways, and the spread points them all out
    (a cavity of winding number 2). The unseen-wall check turns them into the cavity."""
    import npsr.normals.estimate as nm
    from npsr.synthetic.sampling import poisson_disk_sample
    p, n = poisson_disk_sample(_hollow_box(), 3000, np.random.default_rng(0), smooth_normals=False)
    idx = nm.knn_neighbours(p, 16)
    pca = nm.estimate_normals(p, 16, neighbours=idx)

    def wrong() -> float:
        return float((np.einsum("ni,ni->n", nm.orient_by_views(p, pca, 16, neighbours=idx), n) < 0).mean())
    assert wrong() < 0.08
    monkeypatch.setattr(nm, "UNSEEN", 0.0)  # no patch counts as unseen: the views and the spread alone
    assert wrong() > 0.3


def test_tree_signs_against_a_slow_walk():
    """_tree_signs' pointer doubling against a plain breadth-first walk that multiplies the signs."""
    from collections import deque
    from scipy.sparse import coo_matrix
    from npsr.normals.estimate import _tree_signs
    rng = np.random.default_rng(3)
    m = 300
    truth = rng.choice([-1.0, 1.0], m)
    rows = rng.integers(0, m, 400)
    cols = rng.integers(0, m, 400)
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    g = coo_matrix((truth[rows] * truth[cols], (rows, cols)), shape=(m, m)).tocsr()
    g = g.maximum(g.T) + g.minimum(g.T)  # symmetric: each edge +-1 both ways
    label, sign = _tree_signs(g)
    slow = np.zeros(m)
    adj = [[] for _ in range(m)]
    for r, c, v in zip(*g.nonzero(), np.asarray(g[g.nonzero()]).ravel()):
        adj[r].append((c, v))
    for root in range(m):
        if slow[root]:
            continue
        slow[root] = 1.0
        todo = deque([root])
        while todo:
            u = todo.popleft()
            for v, s in adj[u]:
                if not slow[v]:
                    slow[v] = slow[u] * s
                    todo.append(v)
    assert np.array_equal(sign, slow)
    for c in np.unique(label):  # a consistent graph: each component is the truth up to one sign
        part = label == c
        assert abs((sign[part] * truth[part]).sum()) == part.sum()


def test_orient_flag(tmp_path, capsys):
    p, _ = _samples(_tray(), 3000)
    np.savetxt(tmp_path / "t.xyz", p)
    for orient in ("views", "propagation"):
        out = tmp_path / f"{orient}.ply"
        assert main(["reconstruct", str(tmp_path / "t.xyz"), "-o", str(out), "--estimate-normals", "--orient", orient,
                     "--method", "dpsr", "--resolution", "32"]) == 0
    assert main(["reconstruct", str(tmp_path / "t.xyz"), "-o", str(tmp_path / "x.ply"), "--estimate-normals",
                 "--orient", "sideways"]) == 2
    assert "--orient" in capsys.readouterr().err and not (tmp_path / "x.ply").exists()


def _face_angles(normals, truth):
    return np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", normals, truth), -1.0, 1.0)))


def test_sharpened_normals_keep_a_box_edges_and_leave_a_sphere_alone():
    """Next to an edge a PCA plane straddles two faces; sharpening takes a neighbour's plane inside
    one face (70 % of a box's points within 5 degrees of their face before, 95 % after), with the
    signs of the oriented normals given, and changes nothing on a smooth sphere."""
    from npsr.normals.estimate import estimate_normals, sharpen_normals
    from npsr.synthetic.sampling import poisson_disk_sample
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    p, truth = poisson_disk_sample(box, 3000, np.random.default_rng(0), smooth_normals=False)
    pca = estimate_normals(p, 16)
    pca *= np.sign(np.einsum("ni,ni->n", pca, truth))[:, None]
    sharp = sharpen_normals(p, pca, 16)
    assert (_face_angles(pca, truth) < 5).mean() < 0.75
    assert (_face_angles(sharp, truth) < 5).mean() > 0.93
    assert (np.einsum("ni,ni->n", sharp, pca) >= 0).all()
    from npsr.normals.orientation import oriented_normals
    assert (_face_angles(oriented_normals(p, 16), truth) < 5).mean() > 0.93  # x y z alone: signed and sharp
    sphere = trimesh.creation.icosphere(4, 0.5)
    q, qn = poisson_disk_sample(sphere, 3000, np.random.default_rng(1), smooth_normals=False)
    own = estimate_normals(q, 16)
    own *= np.sign(np.einsum("ni,ni->n", own, qn))[:, None]
    assert np.array_equal(sharpen_normals(q, own, 16), own)
