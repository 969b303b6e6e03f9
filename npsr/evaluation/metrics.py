"""Reconstruction metrics, the ONet / ConvONet / SAP conventions (one implementation for all).

Meshes are compared in the same frame (the evaluator's unit box: bounding box of the
ground truth centred, longest edge 1). Each surface is sampled with ``samples`` points
(area-weighted) with their face normals; distances are plain Euclidean.

- Chamfer-L1 = 0.5 * (mean NN distance GT->pred + mean NN distance pred->GT) (raw, not x10);
- F-score at tau: harmonic mean of precision (pred samples within tau of GT) and recall;
- normal consistency: mean |cos| of the normals of nearest neighbours, both directions;
- volumetric IoU on a grid of occupancy values.

An empty prediction scores the worst values for a unit box: Chamfer sqrt(3), F 0, NC 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from npsr.common.knn import knn

WORST_CHAMFER = float(np.sqrt(3.0))


@dataclass
class SurfaceScores:
    chamfer_l1: float
    fscore: dict[float, float]
    normal_consistency: float

    def as_row(self) -> dict[str, float]:
        row = {"chamfer_l1": self.chamfer_l1, "normal_consistency": self.normal_consistency}
        row.update({f"fscore@{t:g}": v for t, v in self.fscore.items()})
        return row


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) area-weighted samples and their (count, 3) face normals."""
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[face])


def compare_points(pred_p: np.ndarray, pred_n: np.ndarray | None, gt_p: np.ndarray, gt_n: np.ndarray | None,
                   taus=(0.01, 0.015, 0.02)) -> SurfaceScores:
    """Scores between two oriented samples ((P, 3) and (G, 3))."""
    if len(pred_p) == 0:
        return SurfaceScores(WORST_CHAMFER, {t: 0.0 for t in taus}, 0.0)
    d_pg, i_pg = knn(gt_p, pred_p)  # accuracy (pred -> GT)
    d_gp, i_gp = knn(pred_p, gt_p)  # completeness (GT -> pred)
    chamfer = 0.5 * (d_pg.mean() + d_gp.mean())
    fs = {}
    for t in taus:
        prec, rec = (d_pg < t).mean(), (d_gp < t).mean()
        fs[t] = float(2 * prec * rec / (prec + rec)) if prec + rec > 0 else 0.0
    nc = float("nan")
    if pred_n is not None and gt_n is not None:
        c1 = np.abs((pred_n * gt_n[i_pg]).sum(-1)).mean()
        c2 = np.abs((gt_n * pred_n[i_gp]).sum(-1)).mean()
        nc = float(0.5 * (c1 + c2))
    return SurfaceScores(float(chamfer), fs, nc)


def compare_meshes(pred: trimesh.Trimesh | None, gt: trimesh.Trimesh, samples: int = 100_000, seed: int = 0,
                   taus=(0.01, 0.015, 0.02)) -> SurfaceScores:
    """Scores of a predicted mesh against a ground-truth mesh, both already in the evaluation frame."""
    if pred is None or len(pred.faces) == 0 or pred.area <= 0:
        return SurfaceScores(WORST_CHAMFER, {t: 0.0 for t in taus}, 0.0)
    pp, pn = sample_surface(pred, samples, seed)
    gp, gn = sample_surface(gt, samples, seed + 1)
    return compare_points(pp, pn, gp, gn, taus)


def volume_iou(pred_occ: np.ndarray, gt_occ: np.ndarray, threshold: float = 0.5) -> float:
    """IoU of two occupancy grids of the same shape (values > threshold are inside)."""
    a, b = np.asarray(pred_occ) > threshold, np.asarray(gt_occ) > threshold
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def winding_numbers(mesh: trimesh.Trimesh, queries: np.ndarray, chunk: int = 1 << 22) -> np.ndarray:
    """(Q,) generalised winding numbers of a mesh at (Q, 3) queries: the sum of the signed solid
    angles of its triangles over 4 pi (Van Oosterom and Strackee's formula), about 1 inside a
    closed outward-wound body, 0 outside, 2 where two bodies overlap. Exact, O(Q F): for evaluation."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)                  # (F, 3, 3)
    q = np.asarray(queries, dtype=np.float64)
    out = np.empty(len(q))
    step = max(1, chunk // max(len(tri), 1))                            # queries per pass: chunk (query, face) pairs
    for s in range(0, len(q), step):
        a, b, c = (tri[None, :, i] - q[s:s + step, None] for i in range(3))  # (M, F, 3) each
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("mfi,mfi->mf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("mfi,mfi->mf", a, b) * lc + np.einsum("mfi,mfi->mf", b, c) * la
               + np.einsum("mfi,mfi->mf", c, a) * lb)
        out[s:s + step] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return out
