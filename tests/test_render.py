"""The headless renderer: views and pictures."""
import numpy as np
import trimesh

from npsr.evaluation.render import render_mesh, render_points, side_by_side, strip_png, z_up_view


def test_z_up_view_is_a_rotation_with_z_up_on_screen():
    v = z_up_view(30, 35)
    assert np.allclose(v @ v.T, np.eye(3)) and np.isclose(np.linalg.det(v), 1)
    assert v[1, 2] > 0.5 and abs(v[0, 2]) < 1e-12      # z goes up the screen, never sideways
    assert v[2, 2] > 0                                  # seen from above the horizon


def test_a_view_changes_what_is_drawn_and_the_top_of_a_tower_is_at_the_top():
    tower = trimesh.creation.box((1, 1, 6))
    tower.apply_translation((0, 0, 3))
    centre, scale = np.array([0, 0, 3.0]), 40.0
    img = np.asarray(render_mesh(tower, centre, scale, 400, z_up_view()))
    rows = np.where((img < 250).any(axis=(1, 2)))[0]
    assert rows.max() - rows.min() > 200                # tall on screen: z is up
    top = render_points(np.array([[0, 0, 6.0]]), centre, scale, 400, z_up_view())
    ys = np.where((np.asarray(top) < 250).any(axis=(1, 2)))[0]
    assert ys.mean() < 200                              # the top of the tower is drawn in the upper half
    assert not np.array_equal(img, np.asarray(render_mesh(tower, centre, scale, 400)))
    assert side_by_side(tower.vertices, tower)[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_strip_with_a_palette_is_smaller_and_keeps_the_picture():
    import io

    from PIL import Image
    mesh = trimesh.creation.icosphere(subdivisions=3)
    view = z_up_view()
    panels = [("points", render_points(mesh.vertices, np.zeros(3), 120.0, 256, view)),
              ("mesh", render_mesh(mesh, np.zeros(3), 120.0, 256, view))]
    full, small = strip_png(panels), strip_png(panels, colors=64)
    a = np.asarray(Image.open(io.BytesIO(full)).convert("RGB"), dtype=np.int16)
    b = Image.open(io.BytesIO(small))
    assert b.mode == "P" and b.size == (512, 256) and len(small) < len(full)
    assert np.abs(a - np.asarray(b.convert("RGB"), dtype=np.int16)).mean() < 3.0
