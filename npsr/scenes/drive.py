"""A drive fused into one cloud: every frame into the world by its pose, each point keeping its own sensor.

Frames are read one at a time (``npsr.io.drives``) and merged as they come, so memory holds the
merged cloud and one frame, not the drive. Points are merged per cell of ``voxel_size / CELLS``
(``npsr.field.merge.CELLS``: finer than the grid resolves) and per octant of the direction to
their sensor, so that the two sides of a thin wall, seen from opposite sides, stay apart: a merged
point is the mean of its cell's points, and its sensor is the one that saw the cell's nearest
point (the shortest ray, the one that crossed the least space). Repeated passes over the same
street thus add no points, and the merged count grows with the area driven past, not with the
number of frames. Over the memory budget (``checks.POINT_BYTES`` a merged point at the peak of the
reconstruction), the fusion stops with the count it has reached and what to change.

Shapes: points and sensors (N, 3) float64, world units (those of the poses).
"""
from __future__ import annotations

import numpy as np

from npsr.common.checks import POINT_BYTES, check_memory, check_number
from npsr.errors import NpsrError
from npsr.field.merge import CELLS
from npsr.io.base import CloudFile
from npsr.io.drives import Drive, read_frame

AXIS_BITS = 20                      # bits of a cell index per axis in the merge key (3 x 20 + 3 octant bits)
HALF_SPAN = 1 << (AXIS_BITS - 1)    # cells either side of the first sensor that a key holds
CONSOLIDATE_ROWS = 1 << 20          # rows waiting before they are merged into the cloud (at least)


def drive_input(path, poses=None, frames=None, voxel_size: float | None = None, viewpoint=None) -> Drive | None:
    """The drive that ``npsr reconstruct``'s input names, found and checked (``io.drives.find_drive``)
    before any work, or None for a file. A drive is a scene (it needs ``voxel_size``) whose sensors
    are its poses (no ``viewpoint``); ``poses`` and ``frames`` are for a drive folder only."""
    from pathlib import Path
    from npsr.io.drives import find_drive
    if not Path(path).is_dir():
        for name, value in (("poses", poses), ("frames", frames)):
            if value is not None:
                raise NpsrError(f"`{name}` is for a drive (a folder of frames), but the input {path} is not a folder")
        return None
    if voxel_size is None:
        raise NpsrError(f"the input {path} is a folder, read as a drive of frames: a drive is a scene, so add `voxel_size`")
    if viewpoint is not None and not (isinstance(viewpoint, str) and not viewpoint):
        raise NpsrError("`viewpoint` does not apply to a drive: each point's sensor is its frame's pose; drop `viewpoint`")
    return find_drive(path, poses, frames)


def _keys(q: np.ndarray, to_sensor: np.ndarray, origin: np.ndarray, cell: float, name: str) -> np.ndarray:
    """(M,) int64 merge keys: the cell of each (M, 3) point relative to ``origin`` and the octant of its
    direction to the sensor."""
    c = np.floor((q - origin) / cell).astype(np.int64)
    if len(c) and np.abs(c).max() >= HALF_SPAN:
        far = float(np.abs(q - origin).max())
        raise NpsrError(f"{name} has points {far:.4g} from the drive's first sensor, more than {HALF_SPAN} merge cells of "
                        f"{cell:g} (half the voxel size): use a larger `voxel_size`, or split the drive with `frames`")
    c += HALF_SPAN
    octant = (to_sensor > 0) @ np.array([1, 2, 4])
    return (((c[:, 0] << AXIS_BITS) | c[:, 1]) << AXIS_BITS | c[:, 2]) << 3 | octant


def _reduce(keys, sums, counts, ranges, frames):
    """Rows with equal keys merged: positions summed, counts added, the frame of the shortest range kept."""
    order = np.lexsort((ranges, keys))
    keys, sums, counts, ranges, frames = keys[order], sums[order], counts[order], ranges[order], frames[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.zeros(0, np.int64)
    return (keys[starts], np.add.reduceat(sums, starts, axis=0) if len(keys) else sums,
            np.add.reduceat(counts, starts) if len(keys) else counts, ranges[starts], frames[starts])


def fuse_drive(drive: Drive, voxel_size: float, max_memory: float | None = None, progress: bool = False
               ) -> tuple[CloudFile, dict]:
    """The frames of ``drive`` in the world, merged (module docstring), as a ``CloudFile`` whose
    ``viewpoint`` is the (N, 3) sensor of each point; and a summary: ``frames``, ``read`` (points
    read), ``points`` (after merging). ``max_memory``: GiB (``checks.memory_budget``)."""
    from tqdm import tqdm
    check_number("`voxel_size`", voxel_size, 0.0, low_open=True)
    cell = voxel_size / CELLS
    sensors = drive.sensors()
    origin = sensors[0]
    acc = None
    pending: list[tuple] = []
    waiting = read = 0
    way_out = "use a larger `voxel_size`, fewer frames (`frames` A:B:STEP), or a larger `max_memory` if the memory is there"

    def consolidate(acc, done: int):
        parts = ([acc] if acc is not None else []) + pending
        merged = _reduce(*(np.concatenate([p[i] for p in parts]) for i in range(5)))
        pending.clear()
        check_memory(POINT_BYTES * len(merged[0]), f"the first {done} of the drive's {len(drive)} frames merge to "
                     f"{len(merged[0])} points at `voxel_size` {voxel_size:g}, whose reconstruction", max_memory, way_out)
        return merged

    for i, path in enumerate(tqdm(drive.frames, desc="frames", unit="frame", disable=not progress)):
        p = read_frame(path, max_memory)
        read += len(p)
        m = drive.sensor_to_world[i]
        q = p @ m[:3, :3].T + m[:3, 3]
        d = sensors[i] - q
        rows = _reduce(_keys(q, d, origin, cell, str(path)), q, np.ones(len(q), np.int64),
                       np.sqrt((d * d).sum(axis=1)), np.full(len(q), i, np.int32))
        pending.append(rows)
        waiting += len(rows[0])
        if waiting > max(CONSOLIDATE_ROWS, 0 if acc is None else len(acc[0])):
            acc, waiting = consolidate(acc, i + 1), 0
    acc = consolidate(acc, len(drive))
    keys, sums, counts, _, frames = acc
    if not len(keys):
        raise NpsrError(f"the {len(drive)} frames of the drive hold no points")
    points = sums / counts[:, None]
    return CloudFile(points, None, sensors[frames]), {"frames": len(drive), "read": read, "points": len(points)}
