"""Scenes too large for one grid: sliding windows (paper 4.5).

The scene is cut into cubic blocks of ``stride = window - overlap`` voxels of a chosen
size (input units). Every block that has points within ``overlap / 2`` voxels of it gets
a window: the block plus ``overlap / 2`` voxels on each side, ``window`` voxels a side,
reconstructed by the model on its own grid. Occupancies are blended across overlaps
with weights that ramp linearly from 0 to 1 over the shared voxels (the ramps of two
neighbours sum to 1), and each block is meshed by marching cubes on the blended field,
one voxel past its far faces, so that neighbouring blocks meet on identical vertices
which are then merged: one seamless mesh. Windows are written to a temporary folder as
they are made, so memory is bounded by a window and a block, not by the scene; where their
fields fit in an eighth of the memory budget (and no torchrun shares them) they stay in memory.

Shapes: points and normals (N, 3) in input units; window fields (W, W, W) float32.
"""
from __future__ import annotations

import io
import itertools
import math
import tempfile
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import trimesh
from skimage import measure
from tqdm import tqdm

from npsr.common.checks import check_cloud, check_number, estimate_bytes, memory_budget
from npsr.common.defaults import OVERLAP, SCENE_OVERLAP, SCENE_WINDOW, WINDOW
from npsr.field.denoise import denoise
from npsr.errors import NpsrError
from npsr.meshing.extract import threshold
from npsr.field.grid import cell_centres
from npsr.common.knn import knn, tree
from npsr.methods import FieldMethod
from npsr.common.ranks import barrier, rank_and_world, share
from npsr.meshing.refine import face_weighted_normals, vertex_moves
from npsr.common.progress import quiet
from npsr.common.threads import limited_threads
from npsr.meshing.trim import compact, point_distance, trim_faces
from npsr.meshing.closed import refuse_closed_object
from npsr.scenes.windows import WINDOW_POINTS, WindowPlan, plan_windows, unique_cells
from npsr.scenes.freespace import FALLBACK_TRIM, REACH as FREE_REACH, check_sensors, free_space_trim


REACH = 2  # voxels
TRIM_MARGIN = 2  # voxels
WINDOW_BATCH = 4  # windows at most through the network at once (one pass of the model over a batch)
IN_MEMORY_SHARE = 0.125  # the share of the memory budget that the windows' fields may take in memory
PIECE_POINTS = 5  # a closed piece of the mesh that fewer points support is dropped (_drop_unsupported)
SKIP_MARGIN = 1e-6  # a block whose windows' fields all lie this far (relative) under the level is not blended: no surface
def _save_window(path: Path, field: np.ndarray, count: int) -> None:
    """One window's field into the temporary folder; a full disk is an NpsrError.

    The array is serialised in memory and written with a plain ``write``: numpy writes a real file
    through ``ndarray.tofile``, whose C code turns an exception raised by a signal handler during
    the write (the CLI's SIGTERM) into an unrelated TypeError."""
    buf = io.BytesIO()
    try:
        np.save(buf, field)
        path.write_bytes(buf.getbuffer())
    except OSError as e:
        raise NpsrError(f"cannot write the windows to the temporary folder {path.parent.parent} ({e.strerror or e}; "
                        f"{count} windows of {field.nbytes / 2**20:.1f} MiB): free some space there, or set TMPDIR "
                        "to a folder with more") from None


class _WindowFields:
    """The windows' fields by block: kept in memory where one process makes them all and they fit in
    ``IN_MEMORY_SHARE`` of the memory budget, else written to the temporary folder ``tmp`` (read back
    memory-mapped), where the ranks of a torchrun share them."""

    def __init__(self, tmp: str, count: int, window: int, budget: float | None, world: int):
        self.tmp, self.count = Path(tmp), count
        self.memory: dict | None = {} if world == 1 and count * window ** 3 * 4 <= IN_MEMORY_SHARE * memory_budget(budget)[0] else None

    def put(self, b: tuple[int, int, int], field: np.ndarray) -> None:
        if self.memory is not None:
            self.memory[b] = field
        else:
            _save_window(self.tmp / f"{b[0]}_{b[1]}_{b[2]}.npy", field, self.count)

    def get(self, b: tuple[int, int, int]) -> np.ndarray:
        if self.memory is not None:
            return self.memory[b]
        return np.load(self.tmp / f"{b[0]}_{b[1]}_{b[2]}.npy", mmap_mode="r")


@contextmanager
def _scratch(rank: int) -> Iterator[str]:
    """The temporary folder of the windows: made (and removed) by rank 0, named to the other ranks,
    which must share its file system (one machine, or TMPDIR on a shared disk)."""
    if rank > 0:
        yield str(share(None))
        return
    with tempfile.TemporaryDirectory(prefix="npsr_scene_") as tmp:
        yield str(share(tmp))


def _ramp(u: np.ndarray, window: int, half: int) -> np.ndarray:
    """Blend weight along one axis at window-local voxel index u (0 outside the window)."""
    w = np.minimum(u + 0.5, window - u - 0.5) / (2 * half)
    return np.clip(w, 0.0, 1.0) * ((u >= 0) & (u < window))


def scene_voxels(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """The scene's voxel frame: ((3,) origin, (N, 3) points in global voxel units). Global voxel g
    has its centre at origin + (g + 0.5) S, with a margin of 2 voxels below the lowest point."""
    origin = points.min(axis=0) - 2 * voxel_size
    return origin, (points - origin) / voxel_size


def window_points(g: np.ndarray, lo: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """The (N, 3) global-voxel points ``g`` in the box units of the window of ``window`` voxels whose
    first global voxel is ``lo`` (its centre at 0, its edge 1), and the (N,) mask of those inside it."""
    box = (g - lo) / window - 0.5
    return box, (np.abs(box) < 0.5).all(axis=1)


def window_batch(method: FieldMethod, window: int) -> int:
    """Windows that go through the network at once: on a GPU up to ``WINDOW_BATCH``, as many as a
    quarter of the memory budget holds (``checks.estimate_bytes`` of one window); on the CPU one,
    which is as fast (the work is per voxel) and keeps the field the same to the bit (a batch's
    transforms round otherwise, by about 1e-7)."""
    if method.device.type != "cuda":
        return 1
    cfg = getattr(method, "cfg", None)
    sizes = (cfg.width, cfg.proj_hidden, cfg.in_channels) if cfg is not None else (0, 0, 1)
    one = estimate_bytes(window, *sizes)
    return int(max(1, min(WINDOW_BATCH, memory_budget(method.max_memory)[0] // (4 * one))))


def _fields(method: FieldMethod, clouds: list, window: int, sigma: float, stage: Callable[[str], None]) -> torch.Tensor:
    """(B, W, W, W) fields of B windows' (points, normals): in one pass where the method batches them."""
    if hasattr(method, "fields"):
        return method.fields(clouds, window, sigma, stage)
    stage("network")
    return torch.cat([method.field(p, nt, window, sigma) for p, nt in clouds])


def reconstruct_scene(method: FieldMethod, points, normals, voxel_size: float, window: int | None = None, overlap: int | None = None,
                      sigma_voxels: float | None = None, level: float | None = None,
                      trim: float | None = None, progress: bool = True, plan: WindowPlan | None = None,
                      stage: Callable[[str], None] | None = None, neighbours: np.ndarray | None = None,
                      sensors=None) -> trimesh.Trimesh | None:
    """Mesh of a large oriented cloud from overlapping windows of one model.

    Under ``torchrun`` the ranks share the windows (each makes every world-th one, on its own
    ``LOCAL_RANK`` GPU where there are GPUs), and rank 0 meshes them: the mesh is the same, byte
    for byte, as one process's. Rank 0 returns it and the other ranks return None.

    Args:
        method: a ``methods.FieldMethod`` (npsr's ``Reconstructor``, or ``DPSR``).
        points, normals: (N, 3) arrays, input units.
        voxel_size: edge of a voxel, input units.
        window: voxels per window edge (a multiple of 8); default ``window_defaults(method)``.
        overlap: voxels shared by neighbouring windows (even, 2 .. window / 2); default as ``window``.
        sigma_voxels: rasteriser smoothing in voxels (default: the model's rule, on the whole cloud).
        level: occupancy level of the surface (default: Otsu over all windows).
        trim: if given, drop the faces farther than this many voxels from every input point (the
            caps that close the mesh where the data ends, e.g. behind the walls of a room).
        plan: ``windows.plan_windows`` of these same points and settings, if already made (its
            checks are then not run again).
        stage: called with each stage's name as it starts ("denoise", "windows", "network",
            "extract", "refine", "trim"; ``timings.StageClock`` times them).
        neighbours: the points' (N, >= 16) ``knn.neighbours``, if already found (by the normals'
            estimation), for the denoising.
        sensors: the sensor position of each point, (N, 3), or one (3,) for all, input units: then,
            unless ``trim`` is given, the mesh is cut by the free space of the rays from the sensors
            to the points (``freespace.free_space_trim``) and carries the vertex attribute
            ``confidence`` in [0, 1].
    Returns:
        A trimesh.Trimesh in input coordinates: closed (watertight) unless ``trim`` or ``sensors``
        is given; None on the ranks other than 0 under torchrun.

    Every stage runs with ``method.threads`` threads (``threads.limited_threads``).
    """
    window = window_defaults(method)[0] if window is None else window
    overlap = window_defaults(method)[1] if overlap is None else overlap
    with limited_threads(method.threads):
        return _reconstruct_scene(**locals())


def window_defaults(method: FieldMethod) -> tuple[int, int]:
    """(window, overlap) voxels for ``method``: the shipped scene model's training windows (``SCENE_WINDOW``,
    ``SCENE_OVERLAP``: nearer and better than larger ones, docs/design.md), else ``WINDOW``, ``OVERLAP``."""
    return (SCENE_WINDOW, SCENE_OVERLAP) if getattr(method, "shipped", None) == "scene" else (WINDOW, OVERLAP)


def _reconstruct_scene(method, points, normals, voxel_size, window, overlap, sigma_voxels, level, trim, progress, plan,
                       stage, neighbours, sensors):
    stage = quiet if stage is None else stage
    raw, n = check_cloud(points, normals)
    if plan is None:  # the CLI has made it before loading the model
        plan_windows(raw, voxel_size, window, overlap, budget=method.max_memory)
    if trim is not None:
        check_number("`trim`", trim, 0.0, low_open=True)
    sensors = check_sensors(sensors, raw) if trim is None else None   # an explicit trim wins
    half, stride = overlap // 2, window - overlap
    method.check_grid(window, points=len(raw), name="`window`")
    if getattr(method, "shipped", None) == "scene":  # a closed object is the object model's (npsr.meshing.closed)
        refuse_closed_object(raw, n)
    # the denoising is scale-free, so it runs in input units on the whole cloud; trimming keeps to the raw points
    stage("denoise")
    p = denoise(torch.as_tensor(raw), torch.as_tensor(n), method.denoise, neighbours=neighbours).numpy()
    origin, g = scene_voxels(p, voxel_size)
    del p  # the windows read g
    # a block is meshed when a point lies within REACH voxels of it: the surface stays that close;
    # trimmed, farther (TRIM_MARGIN voxels past the trim), so that the caps where the meshed blocks
    # end lie beyond the trim and go with it
    cut = trim if sensors is None else FREE_REACH                # faces farther than this from every point go
    reach = min(REACH if cut is None else max(REACH, math.ceil(cut) + TRIM_MARGIN), half)
    # (the reach and the stride are whole voxels, so the occupied voxels decide it: floor((g + r) / s)
    # = floor((floor(g) + r) / s) for integers r and s > 0)
    cells = unique_cells(np.floor(g).astype(np.int64))
    active: set[tuple[int, int, int]] = set()
    for d in itertools.product((-1, 0, 1), repeat=3):
        active.update(map(tuple, unique_cells((cells + np.array(d) * reach) // stride)))
    # windows only for blocks that hold points: a window with points only in its margin would guess
    # at the scene beyond them; the other meshed blocks take their field from neighbours' margins
    windows = set(map(tuple, unique_cells(cells // stride)))
    del cells
    window_list = sorted(windows)
    # one smoothing for every window (seams need the same field on both sides): the model's rule
    # applied to the whole cloud, in window box units
    sig = method.cloud_sigma(g / window, window) if sigma_voxels is None else sigma_voxels / window
    rank, world = rank_and_world()
    mine = window_list[rank::world]  # under torchrun each rank makes every world-th window; rank 0 then meshes them all
    batch = window_batch(method, window)
    with _scratch(rank) as tmp:
        store = _WindowFields(tmp, len(window_list), window, method.max_memory, world)
        with tqdm(total=len(mine), desc="windows", unit="window", disable=not progress or rank > 0) as bar:
            for start in range(0, len(mine), batch):   # up to ``batch`` windows through the network at once
                stage("windows")
                clouds, made = [], []
                for b in mine[start:start + batch]:
                    lo = np.array(b) * stride - half           # the window's first global voxel
                    box, inside = window_points(g, lo, window)
                    if inside.sum() < WINDOW_POINTS:           # too few points to say anything: no network, empty
                        store.put(b, np.zeros((window,) * 3, np.float32))
                        continue
                    clouds.append((torch.as_tensor(box[inside], dtype=torch.float32, device=method.device),
                                   torch.as_tensor(n[inside], dtype=torch.float32, device=method.device)))
                    made.append(b)
                if clouds:
                    with torch.inference_mode():
                        fields = _fields(method, clouds, window, sig, stage).float().cpu().numpy()
                    stage("windows")
                    for b, field in zip(made, fields):
                        store.put(b, field)
                bar.update(len(mine[start:start + batch]))
        barrier()
        if rank > 0:
            return None
        stage("extract")
        if level is None:
            pooled = np.concatenate([store.get(b)[half:-half:4, half:-half:4, half:-half:4].ravel() for b in window_list])
            level = method.level(pooled, "otsu")
            level = threshold(pooled) if level is None else level
        # One global field: blended in meshed blocks, "outside" in every other block. Meshing the
        # meshed blocks and their neighbours with it tiles space, so the mesh is closed everywhere.
        low = level - 1.0
        below = level - SKIP_MARGIN * max(1.0, abs(level))   # under this, a weighted mean of float32 fields is under the level
        todo = sorted({tuple(np.add(b, d)) for b in active for d in itertools.product((-1, 0, 1), repeat=3)})
        verts, faces, count = [], [], 0
        for b in tqdm(todo, desc="meshing", unit="block", disable=not progress):
            start = np.array(b) * stride
            parts = []   # (the neighbour's field in this block, where in the block, its three ramps there)
            for nb in sorted(itertools.product(*[(c - 1, c, c + 1) for c in b])):
                if nb not in windows:
                    continue
                u0 = start - (np.array(nb) * stride - half)   # block start in the neighbour's window
                axes = [_ramp(u0[a] + np.arange(stride + 1), window, half) for a in range(3)]
                if not all(ax.any() for ax in axes):
                    continue
                sl = [slice(max(0, u0[a]), min(window, u0[a] + stride + 1)) for a in range(3)]
                dst = [slice(s.start - u0[a], s.stop - u0[a]) for a, s in enumerate(sl)]
                parts.append((store.get(nb)[tuple(sl)], tuple(dst), [ax[d] for ax, d in zip(axes, dst)]))
            # the blend is a weighted mean of these fields (the weights > 0 inside a window) and ``low`` elsewhere: where
            # all of them lie below the level, so does the blend, and the block holds no surface (most blocks, in air)
            if all(part.max() < below for part, _, _ in parts):
                continue
            field = _blend(parts, stride + 1, low)
            # the last sample along an axis belongs to the next block: outside where that block is not meshed
            for corner in itertools.product((0, 1), repeat=3):
                if tuple(np.add(b, corner)) not in active:
                    sl = tuple(slice(stride, None) if c else slice(0, stride) for c in corner)
                    field[sl] = low
            field = field.astype(np.float32)
            if not field.min() < level < field.max():
                continue
            v, fc, _, _ = measure.marching_cubes(field, level=level, method="lewiner")
            verts.append(v.astype(np.float64) + start)
            faces.append(fc[:, ::-1] + count)
            count += len(v)
    if not verts:
        raise NpsrError("no surface found in any window")
    v, f = np.concatenate(verts), np.concatenate(faces)
    v, f = _merge_block_faces(v, f, stride)
    g -= 0.5                                                   # the denoised points in vertex units
    v, f = _drop_unsupported(v, f, g)
    if getattr(method, "refine", False):                       # onto the points' tangent planes (npsr.meshing.refine)
        stage("refine")
        v = v + vertex_moves(v, face_weighted_normals(v, f), g, n, 1.0)
    del g
    stage("trim")
    support = tree((raw - origin) / voxel_size - 0.5)          # the raw points, in global voxel units
    confidence = None
    if trim is not None:
        v, f, _ = trim_faces(v, f, support, 1.0, trim)
    elif sensors is not None:
        v, f, _, confidence, free = free_space_trim(v, f, support.data, (sensors - origin) / voxel_size - 0.5, n,
                                                    support=support)
        if not free.fitted:
            warnings.warn(f"the sensor positions do not fit the points ({free.conflict:.0%} of the rays pass through other "
                          f"points before their hit): trimmed at {FALLBACK_TRIM:g} voxels from the points instead of by free space",
                          stacklevel=3)
    if not len(f):
        raise NpsrError("no surface found near the points")
    mesh = trimesh.Trimesh(vertices=cell_centres(v, origin, voxel_size), faces=f, process=False)
    mesh.vertex_attributes["point_distance"] = point_distance(v, support, 1.0).astype(np.float32)
    if confidence is not None:
        mesh.vertex_attributes["confidence"] = confidence
    return mesh


def _blend(parts: list, size: int, low: float) -> np.ndarray:
    """(size, size, size) float64 blend of a block: each part (a window's float32 field there, the slices of
    the block it covers, its three ramps there) weighs by the product of its ramps; ``low`` where none reaches."""
    acc = np.zeros((size,) * 3, np.float64)
    wsum = np.zeros_like(acc)
    for part, dst, (wx, wy, wz) in parts:
        w = wx[:, None, None] * wy[None, :, None] * wz[None, None, :]
        acc[dst] += w * part
        wsum[dst] += w
    # where no window reaches (beyond the neighbours' margins) the scene is empty: outside
    return np.where(wsum > 0, acc / np.maximum(wsum, 1e-12), low)


def _drop_unsupported(v: np.ndarray, f: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop the closed pieces that fewer than ``PIECE_POINTS`` input points support (a point supports the piece
    of its nearest vertex within REACH + 1 voxels).

    A window whose points sit in one corner can answer with a blob where it has no data, and a stray
    point (dust, a bird, a mixed pixel) with a blob round itself: such a blob is a piece of its own,
    which no point or only a few stray ones come near. (Voxel units: vertex i sits at v[i].)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    count, label = connected_components(coo_matrix((np.ones(len(e), dtype=np.int8), (e[:, 0], e[:, 1])),
                                                   shape=(len(v), len(v))), directed=False)
    dist, nearest = knn(v, pts, max_distance=REACH + 1.0)
    support = np.bincount(label[nearest[np.isfinite(dist)]], minlength=count)
    keep_label = support >= PIECE_POINTS
    return compact(v, f[keep_label[label[f[:, 0]]]])[:2]


def _merge_block_faces(v: np.ndarray, f: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Merge the vertices that neighbouring blocks both made on their shared faces (exactly equal)."""
    on_face = (np.mod(v, stride) == 0).any(axis=1)
    idx = np.flatnonzero(on_face)
    _, first, inverse = np.unique(v[idx], axis=0, return_index=True, return_inverse=True)
    remap = np.arange(len(v), dtype=f.dtype if len(v) < 2 ** 31 else np.int64)
    remap[idx] = idx[first][inverse.ravel()]
    f = remap[f]
    return compact(v, f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])])[:2]
