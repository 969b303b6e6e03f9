"""What the format modules share: ``extension_of``, the lower-case extension that picks a path's format,
``bin_layout``, the values a point of a LiDAR ``.bin`` frame (KITTI or nuScenes),
``CloudFile``, what every cloud reader returns ((N, 3) float64 points, with normals, a sensor
position and RGB colours where the file has them), and ``check_no_nul``, which refuses a text file
holding NUL bytes (a sparse or binary file under a text format's name) before it is read.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npsr.errors import NpsrError


def extension_of(path: Path) -> str:
    return path.suffix.lower()


def bin_layout(path: Path) -> tuple[int, str]:
    """(float32 values a point, the layout's name) of a LiDAR ``.bin`` frame, by its name: nuScenes'
    ``*.pcd.bin`` holds x y z intensity ring (5), KITTI's every other ``.bin`` x y z reflectance (4)."""
    if path.name.lower().endswith(".pcd.bin"):
        return 5, "a nuScenes .pcd.bin holds float32 x y z intensity ring (20 bytes a point)"
    return 4, "a KITTI .bin holds float32 x y z intensity (16 bytes a point)"


@dataclass
class CloudFile:
    """What a cloud file holds: (N, 3) float64 points, (N, 3) normals or None, and the
    sensor position ((3,) for the file or (N, 3) per point) where the format records one."""

    points: np.ndarray
    normals: np.ndarray | None = None
    viewpoint: np.ndarray | None = None
    colors: np.ndarray | None = None  # (N, 3) uint8 RGB, from a PLY's red green blue


NUL_SAMPLES = 16        # blocks of a text file looked at for NUL bytes
NUL_BLOCK = 4096        # bytes a block


UTF16_MARKS = (b"\xff\xfe", b"\xfe\xff")  # byte-order marks of UTF-16 text, whose every other byte is NUL


def check_not_utf16(path: Path, head: bytes) -> None:
    """Refuse text in UTF-16 (``head``: the file's first bytes), which a spreadsheet may save: its NUL bytes are not binary data."""
    if head.startswith(UTF16_MARKS):
        raise NpsrError(f"cannot read {path}: it is UTF-16 text; save it as UTF-8 or ASCII")


def check_no_nul(path: Path, start: int = 0, what: str = "text") -> None:
    """Refuse a file whose text, from byte ``start`` on, holds a NUL byte in the first, the last or one
    of ``NUL_SAMPLES`` evenly spaced blocks: a sparse file (holes read as NULs) or binary data under a
    text format's name, refused before it is parsed whole. Reads at most 18 blocks of ``NUL_BLOCK`` bytes."""
    with open(path, "rb") as f:
        check_not_utf16(path, f.read(2))
        size = f.seek(0, 2)
        span = max(size - start - NUL_BLOCK, 0)
        for at in sorted({start + span * i // NUL_SAMPLES for i in range(NUL_SAMPLES + 1)} | {start}):
            f.seek(at)
            block = f.read(NUL_BLOCK)
            nul = block.find(b"\0")
            if nul >= 0:
                raise NpsrError(f"cannot read {path}: a NUL byte at offset {at + nul} in its {what} "
                                "(binary data or a sparse file, not text)")


TOKENS_CHUNK = 1 << 22   # bytes counted at a time by ``text_tokens``


def text_tokens(path: Path, start: int, comments: bool = False) -> int:
    """Words (runs of other than white space) from byte ``start`` to the end, counted ``TOKENS_CHUNK``
    bytes at a time: the numbers of an ascii PLY's or OFF's data, to hold against its header. With
    ``comments``, what follows a ``#`` on a line is not counted (then the file is read a line at a time)."""
    if comments:
        with open(path, "rb") as f:
            f.seek(start)
            return sum(len(line.split(b"#")[0].split()) for line in f)
    words, inside = 0, False  # inside: the previous chunk ended inside a word
    with open(path, "rb") as f:
        f.seek(start)
        while chunk := f.read(TOKENS_CHUNK):
            a = np.frombuffer(chunk, np.uint8)
            word = (a != 32) & (a != 9) & (a != 10) & (a != 13) & (a != 11) & (a != 12)
            words += int(np.count_nonzero(word[1:] & ~word[:-1])) + int(bool(word[0]) and not inside)
            inside = bool(word[-1])
    return words
