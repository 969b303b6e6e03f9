"""Merging dense clouds (npsr.field.merge) against a slow per-cell reference."""
import numpy as np

from npsr.field import merge


def _slow(points, normals, n):
    m = merge.CELLS * n
    groups = {}
    for p, q in zip(points, normals):
        c = tuple(np.clip(np.floor((p + 0.5) * m), 0, m - 1).astype(int)) + (int((q > 0) @ [1, 2, 4]),)
        groups.setdefault(c, []).append((p, q))
    out_p, out_n = [], []
    for key in sorted(groups, key=lambda c: ((c[0] * m + c[1]) * m + c[2]) * 8 + c[3]):
        ps, qs = zip(*groups[key])
        s = np.sum(qs, axis=0)
        out_p.append(np.mean(ps, axis=0)), out_n.append(s / np.linalg.norm(s))
    return np.array(out_p), np.array(out_n)


def test_merge_matches_the_slow_reference_and_keeps_the_sides_of_a_wall_apart():
    rng = np.random.default_rng(0)
    n = 4
    p = rng.uniform(-0.3, 0.5, (merge.MERGE_ABOVE * n * n + 50, 3))
    q = rng.normal(size=p.shape)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:10] = [0, 0, 1]
    q[10:20] = [0, 0, -1]
    p[:20] = [-0.49, -0.49, -0.49]       # one cell of its own, both sides of a wall
    mp, mq = merge.merge_dense(p, q, n)
    rp, rq = _slow(p, q, n)
    assert len(mp) < len(p) and np.allclose(mp, rp) and np.allclose(mq, rq)
    assert np.allclose(np.linalg.norm(mq, axis=1), 1)
    assert ((np.abs(mq - [0, 0, 1]).sum(1) < 1e-9).sum() == 1) and ((np.abs(mq - [0, 0, -1]).sum(1) < 1e-9).sum() == 1)


def test_clouds_the_grid_can_use_pass_unchanged():
    p = np.random.default_rng(1).uniform(-0.4, 0.4, (1000, 3))
    q = np.tile([0.0, 0.0, 1.0], (1000, 1))
    mp, mq = merge.merge_dense(p, q, 64)
    assert mp is p and mq is q
