"""PCD point clouds (the Point Cloud Library's format): the header, the ascii, binary and
binary_compressed bodies, and the LZF decompression the last one needs. Gives a ``CloudFile``:
(N, 3) float64 points (rows with NaN, missing pixels of organised clouds, dropped), normals where
the fields have them, and the VIEWPOINT translation as the (3,) sensor position.
"""
from __future__ import annotations

import warnings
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


def _pcd_header(data: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = data.find(b"\n", pos)
        if end < 0 or len(header) > 16:
            raise NpsrError(f"cannot read {path}: a PCD header ending in a DATA line was not found")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            header[key.upper()] = vals
    return header, pos


LZF_MAX_RATIO = 88  # an LZF back reference of 3 bytes makes at most 264 bytes


def read_pcd(path: Path, claim=lambda count: None) -> CloudFile:
    """A PCD file; the point count of its header is checked (``claim``) before the data is decoded."""
    import struct
    data = path.read_bytes()
    h, pos = _pcd_header(data, path)
    try:
        names = h["FIELDS"]
        sizes = [int(v) for v in h["SIZE"]]
        types = [v.upper() for v in h["TYPE"]]
        counts = [int(v) for v in h.get("COUNT", ["1"] * len(names))]
        count = int(h["POINTS"][0]) if "POINTS" in h else int(h["WIDTH"][0]) * int(h.get("HEIGHT", ["1"])[0])
        mode = h["DATA"][0].lower()
        view = np.array([float(v) for v in h.get("VIEWPOINT", ["0"] * 7)])
    except (KeyError, ValueError, IndexError) as e:
        raise NpsrError(f"cannot read {path}: bad PCD header ({type(e).__name__}: {e})") from None
    if view.shape != (7,) or not np.isfinite(view).all():
        raise NpsrError(f"cannot read {path}: a PCD VIEWPOINT is 7 finite numbers (tx ty tz qw qx qy qz), "
                        f"got {' '.join(h['VIEWPOINT'])!r}")
    view = view[:3]
    if not (len(names) == len(sizes) == len(types) == len(counts)) or count < 0 or min(counts, default=0) < 1:
        raise NpsrError(f"cannot read {path}: PCD FIELDS, SIZE, TYPE and COUNT disagree")
    if any((t, z) not in _PCD_KINDS for t, z in zip(types, sizes)):
        raise NpsrError(f"cannot read {path}: unsupported PCD TYPE/SIZE {list(zip(types, sizes))}")
    if not all(k in names for k in "xyz"):
        raise NpsrError(f"{path} has no x y z fields (found {' '.join(names)})")
    dts = [np.dtype(_PCD_KINDS[t, z]) for t, z in zip(types, sizes)]
    row = sum(z * c for z, c in zip(sizes, counts))
    claim(count)
    body = data[pos:]
    cols: dict[str, np.ndarray] = {}
    if mode == "ascii":
        try:
            with warnings.catch_warnings():  # an empty body is reported below, as a count mismatch
                warnings.simplefilter("ignore", UserWarning)
                a = np.loadtxt(body.decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        except (ValueError, UnicodeDecodeError) as e:
            raise NpsrError(f"cannot read {path}: bad ascii PCD data ({str(e).splitlines()[0]})") from None
        if a.shape != (count, sum(counts)) and not (count == 0 and a.size == 0):
            raise NpsrError(f"{path}: the header says {count} points of {sum(counts)} numbers, the data has {a.shape}")
        off = np.cumsum([0] + counts)
        cols = {k: a[:, off[i]] for i, k in enumerate(names)}
    elif mode in ("binary", "binary_compressed"):
        if mode == "binary":
            raw = body
        else:
            if len(body) < 8:
                raise NpsrError(f"cannot read {path}: truncated PCD data")
            csize, usize = struct.unpack("<II", body[:8])
            if csize > len(body) - 8:
                raise NpsrError(f"cannot read {path}: truncated (compressed size {csize}, {len(body) - 8} bytes left)")
            if usize != count * row:
                raise NpsrError(f"cannot read {path}: {usize} uncompressed bytes, but {count} points x {row} bytes")
            if usize > LZF_MAX_RATIO * csize + 32:
                raise NpsrError(f"cannot read {path}: {csize} bytes of LZF data cannot hold {usize} bytes "
                                "(corrupt compressed PCD data)")
            try:
                raw = _lzf_decompress(body[8:8 + csize], usize)
            except ValueError as e:
                raise NpsrError(f"cannot read {path}: corrupt compressed PCD data ({e})") from None
        if len(raw) < count * row:
            raise NpsrError(f"cannot read {path}: truncated ({len(raw)} bytes for {count} points x {row} bytes)")
        if mode == "binary":   # point by point
            rec = np.dtype([(f"f{i}", dt, (c,)) for i, (dt, c) in enumerate(zip(dts, counts))])
            a = np.frombuffer(raw, dtype=rec, count=count)
            cols = {k: a[f"f{i}"][:, 0].astype(np.float64) for i, k in enumerate(names)}
        else:                  # field by field
            off = 0
            for k, dt, c in zip(names, dts, counts):
                cols[k] = np.frombuffer(raw, dtype=dt, count=count * c, offset=off).reshape(count, c)[:, 0].astype(np.float64)
                off += count * c * dt.itemsize
    else:
        raise NpsrError(f"cannot read {path}: unknown PCD DATA mode {mode!r}")
    p = np.stack([cols[k] for k in "xyz"], axis=1)
    n = np.stack([cols[f"normal_{k}"] for k in "xyz"], axis=1) if all(f"normal_{k}" in cols for k in "xyz") else None
    ok = np.isfinite(p).all(axis=1)     # organised clouds mark missing pixels with NaN
    return CloudFile(p[ok], None if n is None else n[ok], view)
