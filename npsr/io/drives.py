"""Drives: the frames of a moving sensor with one pose a frame, in the layouts users have.

Parsing only; ``npsr.scenes.drive`` fuses the frames into one cloud. Two layouts are found in a folder:

- KITTI odometry: ``velodyne/*.bin`` (float32 x y z reflectance), an optional ``calib.txt`` whose
  ``Tr:`` line (12 numbers, 3x4 row-major) maps the Velodyne's frame into the camera's, and the poses
  in ``poses.txt`` in the folder or, as the benchmark ships them, ``../../poses/NN.txt`` for the
  sequence folder ``sequences/NN``;
- a folder of frames (``.bin``, ``.ply`` or ``.pcd``, in natural order of their names, as odometry
  tools such as KISS-ICP read them) with ``poses.txt`` beside them, or any poses file given.

A poses file holds one pose a line, in frame order: 12 numbers (a 3x4 row-major matrix, KITTI's
format), 16 (a 4x4 row-major matrix) or 8 (TUM: time x y z qx qy qz qw); blank lines and lines
starting with ``#`` are skipped. Each frame's points are in its sensor's frame, the sensor at the
origin, so a frame point p lies in the world at ``pose . Tr . p`` and its sensor at ``pose . Tr . 0``
(``Drive.sensor_to_world``; Tr is the identity without a calib file). Every count, line and matrix is
checked, and each error is one ``NpsrError`` line naming the file and the line.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npsr.common.atomic import write_atomic
from npsr.errors import NpsrError

FRAME_FORMATS = (".bin", ".ply", ".pcd")
POSES_NAME = "poses.txt"
CALIB_NAME = "calib.txt"
FRAMES_FOLDER = "velodyne"      # KITTI's folder of frames inside a sequence folder
POSE_WIDTHS = {12: "a 3x4 row-major matrix (KITTI)", 16: "a 4x4 row-major matrix", 8: "TUM: time x y z qx qy qz qw"}
ORTHONORMAL_TOLERANCE = 1e-3    # |R^T R - I| of a pose's rotation at most this (text files keep about 6 digits)
MAX_FRAMES = 10 ** 6


@dataclass(frozen=True)
class Drive:
    """A drive as found on disk: the frames in order, and for each the (4, 4) map from its sensor's
    frame to the world (``pose . Tr``), float64. ``layout`` names what was found, for messages."""

    frames: tuple[Path, ...]
    sensor_to_world: np.ndarray
    layout: str
    poses_path: Path
    calib_path: Path | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def sensors(self) -> np.ndarray:
        """(F, 3) sensor positions in the world."""
        return self.sensor_to_world[:, :3, 3].copy()


def _natural_key(path: Path) -> list:
    """Sort key of a file name with its runs of digits compared as numbers (frame_2 before frame_10)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name.lower())]


def _numbers(text: str, where: str) -> np.ndarray:
    """The whitespace- or comma-separated numbers of one line, as float64; an NpsrError names ``where``."""
    words = [w for w in re.split(r"[\s,]+", text.strip()) if w]
    try:
        values = np.array([float(w) for w in words], dtype=np.float64)
    except ValueError:
        bad = next(w for w in words if not _is_number(w))
        raise NpsrError(f"{where}: {bad[:40]!r} is not a number") from None
    if not np.isfinite(values).all():
        raise NpsrError(f"{where}: a value is not finite")
    return values


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _check_rotation(r: np.ndarray, where: str) -> None:
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > ORTHONORMAL_TOLERANCE:
        raise NpsrError(f"{where}: the rotation is not orthonormal (|R^T R - I| = {err:.3g}, at most "
                        f"{ORTHONORMAL_TOLERANCE:g}); is this a pose file?")
    if np.linalg.det(r) < 0:
        raise NpsrError(f"{where}: the rotation is a reflection (determinant -1)")


def _quaternion_matrix(q: np.ndarray, where: str) -> np.ndarray:
    """(3, 3) rotation of the quaternion (qx, qy, qz, qw), normalised."""
    norm = float(np.linalg.norm(q))
    if norm < 1e-6:
        raise NpsrError(f"{where}: the quaternion qx qy qz qw is zero")
    x, y, z, w = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose(values: np.ndarray, where: str) -> np.ndarray:
    """(4, 4) rigid transform of one line's numbers (12, 16 or 8 of them, ``POSE_WIDTHS``)."""
    m = np.eye(4)
    if len(values) == 12:
        m[:3] = values.reshape(3, 4)
    elif len(values) == 16:
        m = values.reshape(4, 4).copy()
        if np.abs(m[3] - (0, 0, 0, 1)).max() > 1e-6:
            raise NpsrError(f"{where}: the last row of a 4x4 pose must be 0 0 0 1, got {' '.join(f'{v:g}' for v in m[3])}")
    else:  # TUM
        m[:3, :3] = _quaternion_matrix(values[4:8], where)
        m[:3, 3] = values[1:4]
    _check_rotation(m[:3, :3], where)
    return m


def read_poses(path: str | Path) -> np.ndarray:
    """(P, 4, 4) float64 poses of a poses file (module docstring), in line order."""
    path = Path(path)
    if not path.is_file():
        raise NpsrError(f"poses file not found: {path}" if not path.exists() else f"poses file is not a file: {path}")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise NpsrError(f"cannot read poses file {path}: not text (one pose a line)") from None
    except OSError as e:
        raise NpsrError(f"cannot read poses file {path}: {e.strerror or e}") from None
    poses, width = [], None
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"{path} line {number}"
        values = _numbers(line, where)
        if len(values) not in POSE_WIDTHS:
            raise NpsrError(f"{where}: {len(values)} numbers; a pose is 12 ({POSE_WIDTHS[12]}), 16 ({POSE_WIDTHS[16]}) "
                            f"or 8 ({POSE_WIDTHS[8]})")
        if width is not None and len(values) != width:
            raise NpsrError(f"{where}: {len(values)} numbers where the lines before have {width}; one format a file")
        width = len(values)
        poses.append(_pose(values, where))
        if len(poses) > MAX_FRAMES:
            raise NpsrError(f"{path} holds more than {MAX_FRAMES} poses")
    if not poses:
        raise NpsrError(f"poses file {path} holds no pose (one pose a line)")
    return np.stack(poses)


def read_calib(path: str | Path) -> np.ndarray:
    """(4, 4) Velodyne-to-camera map of a KITTI calib file's ``Tr:`` line (its other lines are skipped)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except (UnicodeDecodeError, OSError) as e:
        raise NpsrError(f"cannot read calib file {path}: {getattr(e, 'strerror', None) or 'not text'}") from None
    for number, line in enumerate(text.splitlines(), 1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            where = f"{path} line {number}"
            values = _numbers(rest, where)
            if len(values) != 12:
                raise NpsrError(f"{where}: Tr has {len(values)} numbers; it is 12 (a 3x4 row-major matrix)")
            return _pose(values, where)
    raise NpsrError(f"calib file {path} has no 'Tr:' line (the Velodyne-to-camera map, 12 numbers)")


def parse_frames(text: str | None) -> slice:
    """``--frames`` "A:B:STEP" (Python's slice of the frames in order; each part may be empty, STEP
    at least 1; a single number N is frame N alone) -> slice; None -> every frame."""
    if text is None:
        return slice(None)
    parts = str(text).split(":")
    if len(parts) > 3 or not all(re.fullmatch(r"\s*-?\d*\s*", p) for p in parts) or not str(text).strip():
        raise NpsrError(f"`frames` must be A:B:STEP (whole numbers, each part optional, e.g. 0:100:5), got {text!r}")
    if len(parts) == 1:
        i = int(parts[0])
        return slice(i, i + 1 if i != -1 else None)
    values = [int(p) if p.strip() else None for p in parts]
    if len(values) == 3 and values[2] is not None and values[2] < 1:
        raise NpsrError(f"`frames` STEP must be at least 1, got {values[2]} in {text!r}")
    return slice(*values)


def _frame_files(folder: Path) -> list[Path]:
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in FRAME_FORMATS and p.is_file()), key=_natural_key)
    kinds = sorted({p.suffix.lower() for p in files})
    if len(kinds) > 1:
        raise NpsrError(f"{folder} mixes frames of {' and '.join(kinds)}: one format a drive")
    return files


def find_drive(folder: str | Path, poses: str | Path | None = None, frames: str | slice | None = None) -> Drive:
    """The drive in ``folder`` (module docstring): its frames (``frames`` selects some, ``parse_frames``)
    and each one's sensor-to-world map. ``poses``: the poses file (default: found beside the frames)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NpsrError(f"drive folder not found: {folder}" if not folder.exists() else f"not a folder: {folder}")
    kitti = (folder / FRAMES_FOLDER).is_dir()
    frame_dir = folder / FRAMES_FOLDER if kitti else folder
    files = _frame_files(frame_dir)
    if not files:
        raise NpsrError(f"no frames ({', '.join(FRAME_FORMATS)}) in {frame_dir}" +
                        ("" if kitti else f", nor a {FRAMES_FOLDER}/ folder of them (KITTI's layout)"))
    if poses is None:
        looked = [folder / POSES_NAME, folder.parent.parent / "poses" / f"{folder.name}.txt"]
        found = next((p for p in looked if p.is_file()), None)
        if found is None:
            raise NpsrError(f"no poses for the {len(files)} frames of {folder} (looked for {', '.join(map(str, looked))}): "
                            f"give `poses`, a file of one pose a line in frame order (12 numbers, 3x4 row-major, as KITTI's)")
        poses = found
    matrices = read_poses(poses)
    if len(matrices) != len(files):
        raise NpsrError(f"{len(files)} frames in {frame_dir} but {len(matrices)} poses in {poses}: one pose a frame, "
                        "in the frames' order")
    calib = folder / CALIB_NAME if (folder / CALIB_NAME).is_file() else None
    tr = read_calib(calib) if calib is not None else np.eye(4)
    chosen = frames if isinstance(frames, slice) else parse_frames(frames)
    index = np.arange(len(files))[chosen]
    if not len(index):
        raise NpsrError(f"`frames` {frames!r} selects none of the {len(files)} frames of {folder}")
    layout = ("KITTI odometry layout" if kitti else f"folder of {files[0].suffix.lower()} frames") + \
             (f" with {calib.name}" if calib is not None else "")
    return Drive(tuple(files[i] for i in index), matrices[index] @ tr, layout, Path(poses), calib)


def read_frame(path: Path, max_memory: float | None = None) -> np.ndarray:
    """(M, 3) float64 points of one frame, in its sensor's frame (non-finite points dropped)."""
    from npsr.io.clouds import read_cloud_file
    p = read_cloud_file(path, fix_orientation=False, max_memory=max_memory).points
    return p[np.isfinite(p).all(axis=1)]


def _format_pose(m: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in m[:3].ravel())


def write_kitti_drive(folder: str | Path, frames: list[np.ndarray], sensor_to_world: np.ndarray,
                      tr: np.ndarray | None = None, reflectance: list[np.ndarray] | None = None) -> Path:
    """Write a drive in the KITTI odometry layout: ``folder/velodyne/%06d.bin`` (float32 x y z
    reflectance) for each (M_i, 3) frame in its sensor's frame, ``folder/poses.txt`` (the camera
    poses, ``sensor_to_world . Tr^-1``, 12 numbers a line) and, when ``tr`` (4, 4) is given,
    ``folder/calib.txt`` with its ``Tr:`` line. Each file is written atomically. Returns the folder."""
    folder = Path(folder)
    sensor_to_world = np.asarray(sensor_to_world, dtype=np.float64)
    if sensor_to_world.shape != (len(frames), 4, 4):
        raise NpsrError(f"one (4, 4) pose a frame: {len(frames)} frames, poses of shape {sensor_to_world.shape}")
    (folder / FRAMES_FOLDER).mkdir(parents=True, exist_ok=True)
    for i, p in enumerate(frames):
        r = np.zeros(len(p)) if reflectance is None else reflectance[i]
        write_atomic(folder / FRAMES_FOLDER / f"{i:06d}.bin", np.c_[p, r].astype("<f4").tobytes())
    t = np.eye(4) if tr is None else np.asarray(tr, dtype=np.float64)
    camera = sensor_to_world @ np.linalg.inv(t)
    write_atomic(folder / POSES_NAME, ("\n".join(_format_pose(m) for m in camera) + "\n").encode())
    if tr is not None:
        write_atomic(folder / CALIB_NAME, f"Tr: {_format_pose(t)}\n".encode())
    return folder
