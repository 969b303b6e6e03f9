"""Clouds as text: one point a line, as Open3D, CloudCompare, Leica and most scripts write them.

``read_text_cloud`` gives a ``CloudFile`` of (N, 3) float64 points, (N, 3) normals or None, and
(N, 3) uint8 colours or None. The rules (docs/cli.md, "Text clouds"):

- the separator is the first data line's: a comma, a semicolon, or else white space;
- lines starting with ``#`` are comments, and so are lines starting with ``//`` unless one of
  them names the columns (CloudCompare writes ``//X,Y,Z,Nx,Ny,Nz``);
- a first line of one whole number is a point count (Leica PTS) and must match the rows;
- a line of names (``x y z nx ny nz red green blue``, any case, quoted or not; ``normal_x ..``,
  ``r g b``) says which column is which; an empty name between commas is an unnamed column
  (pandas' index);
- without names, the first three columns are x y z. Of six columns, the last three are the
  normals (of any length) unless they are colours: values in [0, 1] or [0, 255] that are not
  unit vectors. Of more, the normals are the three consecutive columns after x y z that hold
  unit vectors, and the colours are the last three other columns where they hold such values;
  a warning says where neither is found. So ``x y z nx ny nz``, ``x y z r g b`` and ``x y z i r g b``
  (Leica PTS) all read as they were meant;
- but Open3D's ``.xyzn`` and ``.xyzrgb`` say what their six columns are: x y z and normals, or x y z
  and colours (in [0, 1] or [0, 255]), whatever the values; another count of columns is refused;
- a column named twice is refused.

Before anything is parsed the file is scanned (``scan_lines``, in chunks): a NUL byte (binary data,
a sparse file) or a line over ``LINE_BYTES`` is refused, and the count of lines is checked against
the memory budget as it grows.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from npsr.errors import NpsrError
from npsr.io.base import CloudFile, check_not_utf16

TEXT_FORMATS = (".xyz", ".xyzn", ".xyzrgb", ".pts", ".txt", ".csv", ".asc")
LINE_BYTES = 1 << 16     # the longest line of a text cloud
SCAN_CHUNK = 1 << 24     # bytes scanned at a time
FIXED_COLUMNS = {".xyzn": ("normals", "nx ny nz"), ".xyzrgb": ("colors", "r g b")}  # Open3D's: x y z and these
COLUMN_NAMES = {
    "points": (("x", "y", "z"),),
    "normals": (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"), ("normalx", "normaly", "normalz")),
    "colors": (("r", "g", "b"), ("red", "green", "blue")),
}


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _tokens(line: str) -> list[str]:
    """The fields of a line, whichever of comma, semicolon or white space separates them."""
    return line.replace(",", " ").replace(";", " ").split()


def _names(line: str) -> list[str]:
    """The column names of a header line, lower case, without quotes. Where commas or semicolons
    separate them an empty name is a column too: pandas' ``to_csv`` writes ``,x,y,z`` (its index
    column) and R's ``write.csv`` a ``"x","y","z"`` header."""
    sep = "," if "," in line else ";" if ";" in line else None
    return [t.strip().strip("\"'").lower() for t in (line.split(sep) if sep else line.split())]


def _layout(path: Path) -> tuple[str | None, int, list[str] | None, int | None]:
    """(separator, lines to skip, column names or None, the point count line's value or None)."""
    try:
        with open(path, encoding="utf-8-sig") as f:  # -sig: a byte-order mark (spreadsheet CSV) is dropped
            return _sniff(path, f)
    except UnicodeDecodeError:
        raise NpsrError(f"cannot read {path}: it is not a text file of numbers") from None


def _sniff(path: Path, lines) -> tuple[str | None, int, list[str] | None, int | None]:
    """``_layout`` of the open text ``lines``: read up to the first line of data, past any comments."""
    names, count, skip, data = None, None, 0, None
    for i, raw in enumerate(lines):
        line = raw.strip()
        if not line:
            continue
        if line.startswith(("#", "//")):  # a comment, unless it names the columns (CloudCompare)
            tokens = _names(line.lstrip("/#"))
            if names is None and not any(_is_number(t) for t in tokens) and {"x", "y", "z"} <= set(tokens):
                names, skip = tokens, i + 1
            continue
        tokens = _tokens(line)
        if names is None and count is None:  # the first line that is not a comment: names, a count, or data
            if not all(_is_number(t) for t in tokens):
                names, skip = _names(line), i + 1
                continue
            if len(tokens) == 1 and tokens[0].isdigit():
                count, skip = int(tokens[0]), i + 1
                continue
        data = line
        break
    if data is None:
        raise NpsrError(f"{path} holds no points")
    sep = "," if "," in data else ";" if ";" in data else None
    return sep, skip, names, count


def _unit(block: np.ndarray) -> float:
    """How far (N, 3) columns are from unit vectors: the median of |length - 1|, inf if they cannot be."""
    length = np.linalg.norm(block, axis=1)
    off = np.abs(length - 1)
    if not np.isfinite(length).all() or np.mean(off < 0.1) < 0.9:
        return np.inf
    if not (block < 0).any() and np.mean(off < 0.01) < 0.99:  # non-negative and only roughly unit: colours
        return np.inf
    return float(np.median(off))


def _as_colors(block: np.ndarray) -> np.ndarray | None:
    if not np.isfinite(block).all() or block.min() < 0 or block.max() > 255:
        return None
    scale = 255.0 if block.max() <= 1 else 1.0
    return np.clip(np.round(block * scale), 0, 255).astype(np.uint8)


def scan_lines(path: Path, claim=lambda lines: None) -> int:
    """The lines of a text file, counted ``SCAN_CHUNK`` bytes at a time (holding no more): a NUL byte,
    or a line over ``LINE_BYTES``, is an NpsrError; ``claim(lines so far)`` is called after each chunk."""
    lines = run = offset = 0  # run: bytes since the last line end
    with open(path, "rb") as f:
        check_not_utf16(path, f.read(2))
        f.seek(0)
        while chunk := f.read(SCAN_CHUNK):
            nul = chunk.find(b"\0")
            if nul >= 0:
                raise NpsrError(f"cannot read {path}: a NUL byte at offset {offset + nul} (binary data or a sparse file, "
                                "not a text cloud)")
            ends = np.flatnonzero(np.frombuffer(chunk, np.uint8) == 10)
            if len(ends):
                longest = max(run + int(ends[0]), int(np.diff(ends).max()) - 1 if len(ends) > 1 else 0)
                run = len(chunk) - int(ends[-1]) - 1
            else:
                longest, run = 0, run + len(chunk)
            if max(longest, run) > LINE_BYTES:
                raise NpsrError(f"cannot read {path}: a line after line {lines + 1} is over {LINE_BYTES} bytes long "
                                "(a text cloud has one point a line)")
            lines += len(ends)
            offset += len(chunk)
            claim(lines)
    return lines + (run > 0)


def _by_names(path: Path, a: np.ndarray, names: list[str]) -> CloudFile:
    if len(names) != a.shape[1]:
        raise NpsrError(f"{path} names {len(names)} columns but its rows have {a.shape[1]}")
    twice = next((k for i, k in enumerate(names) if k and k in names[:i]), None)
    if twice is not None:
        raise NpsrError(f"{path}: its header line names the column {twice!r} twice ({' '.join(names)})")

    def find(kind):
        for keys in COLUMN_NAMES[kind]:
            if all(k in names for k in keys):
                return [names.index(k) for k in keys]
        return None

    xyz = find("points")
    if xyz is None:
        raise NpsrError(f"{path}: its header line names no x y z columns ({' '.join(names)})")
    n, rgb = find("normals"), find("colors")
    return CloudFile(a[:, xyz], None if n is None else a[:, n], colors=None if rgb is None else _as_colors(a[:, rgb]))


def _by_position(path: Path, a: np.ndarray) -> CloudFile:
    """Columns by their values (the module's rules), judged on the rows of finite numbers: a NaN row
    is then reported where it lies (points or normals), not taken for a sign of colours."""
    cols = a.shape[1]
    finite = a[np.isfinite(a).all(axis=1)]
    finite = finite if len(finite) else a
    if cols == 6:  # x y z and normals of any length, unless the three are colours
        colors = _as_colors(a[:, 3:]) if _unit(finite[:, 3:]) == np.inf else None
        return CloudFile(a[:, :3], None if colors is not None else a[:, 3:], colors=colors)
    fits = {s: _unit(finite[:, s:s + 3]) for s in range(3, cols - 2)}
    normal_at = min(fits, key=fits.get) if fits and min(fits.values()) < np.inf else None
    rest = [c for c in range(3, cols) if normal_at is None or not normal_at <= c < normal_at + 3]
    colors = _as_colors(a[:, rest[-3:]]) if len(rest) >= 3 else None
    if normal_at is None and colors is None and cols > 6:
        warnings.warn(f"no three columns of {path.name} after x y z hold unit vectors or colours, so it is read without "
                      f"normals (name the columns in a first line such as 'x y z nx ny nz')", stacklevel=3)
    return CloudFile(a[:, :3], None if normal_at is None else a[:, normal_at:normal_at + 3], colors=colors)


def _by_extension(path: Path, a: np.ndarray, ext: str) -> CloudFile:
    """x y z and the three columns that ``FIXED_COLUMNS`` says an ``.xyzn`` or ``.xyzrgb`` file holds."""
    kind, names = FIXED_COLUMNS[ext]
    if a.shape[1] != 6:
        raise NpsrError(f"{path}: a {ext} file holds 6 numbers a line (x y z {names}), this one {a.shape[1]}; "
                        "name the columns in a first line (such as 'x y z nx ny nz'), or rename it .txt")
    if kind == "normals":
        return CloudFile(a[:, :3], a[:, 3:])
    colors = _as_colors(a[:, 3:])
    if colors is None:
        raise NpsrError(f"{path}: the r g b columns of a {ext} file hold colours in [0, 1] or [0, 255], these hold "
                        f"{a[:, 3:].min():g} to {a[:, 3:].max():g}; for normals rename it .xyzn")
    return CloudFile(a[:, :3], colors=colors)


def read_text_cloud(path: str | Path, claim=lambda lines: None) -> CloudFile:
    """Read a text cloud by the rules of this module's docstring; ``claim(lines)`` may refuse the
    count of lines (a bound on the points) before they are parsed."""
    path = Path(path)
    scan_lines(path, claim)
    sep, skip, names, count = _layout(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            a = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=("#", "//"), delimiter=sep, skiprows=skip,
                           encoding="utf-8-sig")
    except (ValueError, UnicodeDecodeError) as e:
        raise NpsrError(f"cannot read {path}: expected the same count of numbers on every line "
                        f"({str(e).splitlines()[0]})") from None
    if a.size == 0:
        raise NpsrError(f"{path} holds no points")
    if count is not None and count != len(a):
        raise NpsrError(f"{path} starts with the point count {count} but holds {len(a)} points")
    if a.shape[1] < 3:
        raise NpsrError(f"{path} has {a.shape[1]} columns: need x y z (and nx ny nz for normals)")
    if names is not None:
        return _by_names(path, a, names)
    ext = path.suffix.lower()
    return _by_extension(path, a, ext) if ext in FIXED_COLUMNS else _by_position(path, a)
