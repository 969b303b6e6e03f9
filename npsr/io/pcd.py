"""PCD point clouds (the Point Cloud Library's format): the header, the ascii, binary and
binary_compressed bodies, and the LZF decompression the last one needs. Gives a ``CloudFile``:
(N, 3) float64 points (rows with NaN, missing pixels of organised clouds, dropped), normals where
the fields have them, and the VIEWPOINT translation as the (3,) sensor position. PCL writes its
default ``0 0 0 1 0 0 0`` into every file, so that line (or none) says only that a scan kept in its
sensor's frame was taken at the origin: it is the sensor where the origin lies among the points
(inside their bounding box: a room, a LiDAR frame), and no sensor elsewhere (an object exported
away from the origin), whose viewpoint is None (``--viewpoint 0,0,0`` says it is one).
"""
from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npsr.errors import NpsrError
from npsr.io.base import CloudFile


def _lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf's format, used by PCD binary_compressed) -> exactly ``size`` bytes."""
    out = bytearray(size)
    i = o = 0
    n = len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:                      # a literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n or o + length > size:
                raise ValueError("literal run past the end")
            out[o:o + length] = src[i:i + length]
            i += length
        else:                              # a back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("truncated back reference")
                length += src[i]
                i += 1
            length += 2
            if i >= n:
                raise ValueError("truncated back reference")
            ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
            i += 1
            if ref < 0 or o + length > size:
                raise ValueError("back reference out of range")
            if ref + length <= o:
                out[o:o + length] = out[ref:ref + length]
            else:                          # overlapping: repeat the period
                period = bytes(out[ref:o])
                out[o:o + length] = (period * (length // len(period) + 1))[:length]
        o += length
    if o != size:
        raise ValueError(f"decompressed {o} bytes, header says {size}")
    return bytes(out)


_PCD_KINDS = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
HEADER_BYTES = 1 << 16   # a PCD header is read from the file's first bytes, and must end in them
LZF_MAX_RATIO = 88       # an LZF back reference of 3 bytes makes at most 264 bytes
ASCII_NUMBER_BYTES = 64  # the most bytes of ascii data a number may take, with its separator
SLACK_BYTES = 4096       # trailing bytes tolerated after the data (line ends, padding)


@dataclass(frozen=True)
class PcdHeader:
    """A PCD header, checked against the file's size: ``names`` of the fields with their numpy
    dtypes ``dts`` and ``counts``, ``count`` points (WIDTH x HEIGHT), the DATA ``mode``, the (3,)
    VIEWPOINT translation ``view``, the byte offset ``pos`` of the data, ``row`` bytes a point."""

    names: list[str]
    dts: list[np.dtype]
    counts: list[int]
    count: int
    mode: str
    view: np.ndarray | None
    pos: int
    row: int


def _header_lines(head: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = head.find(b"\n", pos)
        if end < 0 or len(header) > 16:
            raise NpsrError(f"cannot read {path}: a PCD header ending in a DATA line was not found"
                            + (f" in its first {HEADER_BYTES} bytes" if len(head) >= HEADER_BYTES else ""))
        line = head[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            if key.upper() in header:
                raise NpsrError(f"cannot read {path}: its PCD header has two {key.upper()} lines")
            header[key.upper()] = vals
    return header, pos


def pcd_header(path: Path) -> PcdHeader:
    """The header of a PCD file, read from its first ``HEADER_BYTES`` and checked before any data is
    read: fields named once (``_``, PCL's padding, excepted), WIDTH x HEIGHT equal to POINTS, and the
    data's size that of POINTS points (binary: exactly; binary_compressed: its sizes and trailing bytes;
    ascii: between 2 and ``ASCII_NUMBER_BYTES`` bytes a number, no NUL bytes). NpsrError otherwise."""
    from npsr.io.base import check_no_nul
    with open(path, "rb") as f:
        head = f.read(HEADER_BYTES)
        h, pos = _header_lines(head, path)
        size = f.seek(0, 2)
    try:
        names = h["FIELDS"]
        sizes = [int(v) for v in h["SIZE"]]
        types = [v.upper() for v in h["TYPE"]]
        counts = [int(v) for v in h.get("COUNT", ["1"] * len(names))]
        width = int(h["WIDTH"][0]) if "WIDTH" in h else None
        height = int(h["HEIGHT"][0]) if "HEIGHT" in h else 1
        points = int(h["POINTS"][0]) if "POINTS" in h else None
        mode = h["DATA"][0].lower()
        view = np.array([float(v) for v in h.get("VIEWPOINT", ["0"] * 7)])
    except (KeyError, ValueError, IndexError) as e:
        raise NpsrError(f"cannot read {path}: bad PCD header ({type(e).__name__}: {e})") from None
    if width is None and points is None:
        raise NpsrError(f"cannot read {path}: its PCD header has neither WIDTH nor POINTS")
    if min(height, points if points is not None else 0, width if width is not None else 0) < 0:
        raise NpsrError(f"cannot read {path}: its PCD WIDTH, HEIGHT and POINTS must not be negative")
    if width is not None and points is not None and width * height != points:
        raise NpsrError(f"cannot read {path}: its PCD header says WIDTH {width} x HEIGHT {height} = {width * height} "
                        f"points but POINTS {points}")
    count = points if points is not None else width * height
    if view.shape != (7,) or not np.isfinite(view).all():
        raise NpsrError(f"cannot read {path}: a PCD VIEWPOINT is 7 finite numbers (tx ty tz qw qx qy qz), "
                        f"got {' '.join(h['VIEWPOINT'])!r}")
    if not (len(names) == len(sizes) == len(types) == len(counts)) or min(counts, default=0) < 1:
        raise NpsrError(f"cannot read {path}: PCD FIELDS, SIZE, TYPE and COUNT disagree")
    twice = next((k for i, k in enumerate(names) if k != "_" and k in names[:i]), None)
    if twice is not None:
        raise NpsrError(f"cannot read {path}: its PCD FIELDS name {twice!r} twice ({' '.join(names)})")
    if any((t, z) not in _PCD_KINDS for t, z in zip(types, sizes)):
        raise NpsrError(f"cannot read {path}: unsupported PCD TYPE/SIZE {list(zip(types, sizes))}")
    if not all(k in names for k in "xyz"):
        raise NpsrError(f"{path} has no x y z fields (found {' '.join(names)})")
    row = sum(z * c for z, c in zip(sizes, counts))
    body = size - pos
    if mode == "binary":
        if body < count * row or body - count * row >= row:  # a whole point more than POINTS is a lie too
            raise NpsrError(f"cannot read {path}: its PCD header claims {count} points of {row} bytes ({count * row} bytes), "
                            f"but {body} bytes of binary data follow the header" + (f" (room for {body // row})" if row else ""))
    elif mode == "binary_compressed":
        if body < 8:
            raise NpsrError(f"cannot read {path}: truncated PCD data")
        with open(path, "rb") as f:
            f.seek(pos)
            csize, usize = struct.unpack("<II", f.read(8))
        if csize > body - 8:
            raise NpsrError(f"cannot read {path}: truncated (compressed size {csize}, {body - 8} bytes left)")
        if usize != count * row:
            raise NpsrError(f"cannot read {path}: {usize} uncompressed bytes, but {count} points x {row} bytes")
        if usize > LZF_MAX_RATIO * csize + 32:
            raise NpsrError(f"cannot read {path}: its PCD header claims {count} points ({usize} bytes), which {csize} bytes "
                            "of LZF data cannot hold (corrupt compressed PCD data)")
        if body - 8 - csize > SLACK_BYTES:
            raise NpsrError(f"cannot read {path}: {body - 8 - csize} bytes follow its {csize} bytes of compressed PCD data")
    elif mode == "ascii":
        numbers = count * sum(counts)
        if body < 2 * numbers - 1 or body > ASCII_NUMBER_BYTES * numbers + SLACK_BYTES:
            raise NpsrError(f"cannot read {path}: its PCD header claims {count} points of {sum(counts)} numbers, "
                            f"but {body} bytes of ascii data follow the header")
        check_no_nul(path, pos, "PCD ascii data")
    else:
        raise NpsrError(f"cannot read {path}: unknown PCD DATA mode {mode!r}")
    return PcdHeader(names, [np.dtype(_PCD_KINDS[t, z]) for t, z in zip(types, sizes)], counts, count, mode,
                     None if _default_view(view) else view[:3], pos, row)


def _origin_among(points: np.ndarray) -> np.ndarray | None:
    """The origin as the sensor of a PCD with the default VIEWPOINT: where it lies inside the (N, 3)
    points' bounding box, else None."""
    if len(points) and (points.min(axis=0) <= 0).all() and (points.max(axis=0) >= 0).all():
        return np.zeros(3)
    return None


def _default_view(view: np.ndarray) -> bool:
    """Whether a (7,) VIEWPOINT is PCL's default (origin, identity) or absent (all zeros): no sensor."""
    return not view[:3].any() and (not view[3:].any() or (view[3:] == [1, 0, 0, 0]).all())


def read_pcd(path: Path, claim=lambda count: None) -> CloudFile:
    """A PCD file; its header is checked (``pcd_header``) and its point count (``claim``) before the
    data is read; only the data the header describes is read."""
    h = pcd_header(path)
    claim(h.count)
    names, count = h.names, h.count
    cols: dict[str, np.ndarray] = {}
    with open(path, "rb") as f:
        f.seek(h.pos)
        if h.mode == "ascii":
            try:
                with warnings.catch_warnings():  # an empty body is reported below, as a count mismatch
                    warnings.simplefilter("ignore", UserWarning)
                    a = np.loadtxt(f, dtype=np.float64, ndmin=2, encoding="ascii")
            except (ValueError, UnicodeDecodeError) as e:
                raise NpsrError(f"cannot read {path}: bad ascii PCD data ({str(e).splitlines()[0]})") from None
            if a.shape != (count, sum(h.counts)) and not (count == 0 and a.size == 0):
                raise NpsrError(f"{path}: the header says {count} points of {sum(h.counts)} numbers, the data has {a.shape}")
            off = np.cumsum([0] + h.counts)
            cols = {k: a[:, off[i]] for i, k in enumerate(names)}
        elif h.mode == "binary":   # point by point
            rec = np.dtype([(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(h.dts, h.counts))])
            a = np.fromfile(f, dtype=rec, count=count)
            cols = {k: a[f"f{i}"][:, 0].astype(np.float64) for i, k in enumerate(names)}
        else:                      # binary_compressed, field by field
            csize, usize = struct.unpack("<II", f.read(8))
            try:
                raw = _lzf_decompress(f.read(csize), usize)
            except ValueError as e:
                raise NpsrError(f"cannot read {path}: corrupt compressed PCD data ({e})") from None
            off = 0
            for k, dt, c in zip(names, h.dts, h.counts):
                cols[k] = np.frombuffer(raw, dtype=dt, count=count * c, offset=off).reshape(count, c)[:, 0].astype(np.float64)
                off += count * c * dt.itemsize
    p = np.stack([cols[k] for k in "xyz"], axis=1)
    n = np.stack([cols[f"normal_{k}"] for k in "xyz"], axis=1) if all(f"normal_{k}" in cols for k in "xyz") else None
    ok = np.isfinite(p).all(axis=1)     # organised clouds mark missing pixels with NaN
    return CloudFile(p[ok], None if n is None else n[ok], h.view if h.view is not None else _origin_among(p[ok]))
