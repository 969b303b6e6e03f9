import numpy as np
import trimesh

from npsr.evaluation.metrics import WORST_CHAMFER, compare_meshes, compare_points, volume_iou, winding_numbers


def test_concentric_spheres_known_distance():
    a = trimesh.creation.icosphere(subdivisions=5, radius=0.4)
    b = trimesh.creation.icosphere(subdivisions=5, radius=0.42)
    s = compare_meshes(a, b, samples=50_000, taus=(0.01, 0.03))
    assert abs(s.chamfer_l1 - 0.02) < 0.002
    assert s.fscore[0.01] < 0.01      # every sample is 0.02 away
    assert s.fscore[0.03] > 0.99
    assert s.normal_consistency > 0.99


def test_identical_meshes_score_best_and_empty_scores_worst():
    a = trimesh.creation.box(extents=(0.8, 0.5, 0.3))
    s = compare_meshes(a, a.copy(), samples=30_000)
    # two independent 30k samplings of area 1.58 are ~0.007 apart: the mean NN distance floor is ~0.0036
    assert s.chamfer_l1 < 0.0045 and s.fscore[0.01] > 0.99 and s.normal_consistency > 0.98
    e = compare_meshes(trimesh.Trimesh(), a)
    assert e.chamfer_l1 == WORST_CHAMFER and e.fscore[0.01] == 0 and e.normal_consistency == 0


def test_normal_consistency_is_orientation_agnostic():
    p = np.random.default_rng(0).random((100, 3))
    n = np.tile([0.0, 0.0, 1.0], (100, 1))
    assert compare_points(p, -n, p, n).normal_consistency == 1.0
    perp = np.tile([1.0, 0.0, 0.0], (100, 1))
    assert compare_points(p, perp, p, n).normal_consistency == 0.0


def test_volume_iou():
    a = np.zeros((4, 4, 4))
    a[:2] = 1
    b = np.zeros((4, 4, 4))
    b[1:3] = 1
    assert abs(volume_iou(a, b) - 1 / 3) < 1e-9


def test_winding_numbers_of_a_box_and_of_two_overlapping_boxes():
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    q = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.4], [0.8, 0.0, 0.0], [0.0, 2.0, 0.0]])
    np.testing.assert_allclose(winding_numbers(box, q), [1, 1, 0, 0], atol=1e-9)
    inverted = box.copy()
    inverted.invert()
    np.testing.assert_allclose(winding_numbers(inverted, q[:2]), [-1, -1], atol=1e-9)
    two = trimesh.util.concatenate([box, box.copy().apply_translation([0.5, 0.0, 0.0])])
    np.testing.assert_allclose(winding_numbers(two, [[0.25, 0, 0], [-0.4, 0, 0], [0.9, 0, 0]], chunk=7), [2, 1, 1],
                               atol=1e-9)
