"""What a file's header claims, checked against the file's size before anything else is read.

``preflight(path)`` reads at most a header's bytes (and a few blocks of a text file, ``check_no_nul``)
and refuses, with one NpsrError line, a header whose counts the file cannot hold or holds more than:
PLY elements and properties (a property named twice too), OFF vertex and face counts, a binary STL's
triangle count, a GLB's length, LAS / LAZ point and VLR counts, an .npy shape, a PCD
(``pcd.pcd_header``). It returns a ``Claim``: the points the header says the file holds and the bytes
the reader holds while reading, for the memory budget (``clouds.read_cloud_file``). The text of a
text cloud is scanned by its reader (``text.scan_lines``). ``off_normals`` reads a NOFF's vertex normals.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npsr.errors import NpsrError
from npsr.io.base import bin_layout, check_no_nul, extension_of, text_tokens

HEADER_BYTES = 1 << 20     # a PLY or OFF header must end within the file's first bytes
NUMBER_BYTES = 64          # the most bytes of ascii data a number may take, with its separator
SLACK_BYTES = 1 << 16      # bytes tolerated after ascii data (comments, line ends)
TRIMESH_TEXT = 20          # bytes trimesh holds a byte of a text mesh (OBJ, OFF, ascii PLY / STL), measured: 7-18
TRIMESH_BINARY = 5         # ... and of a binary one (PLY, STL, GLB), measured: 3-4
LAZ_POINTS_A_BYTE = 256    # the most points a byte of LAZ data holds (identical points compress to ~150 a byte)
LAS_VLR_BYTES = 54         # a LAS variable length record's header
LAS_EVLR_BYTES = 60        # ... and an extended one's


@dataclass(frozen=True)
class Claim:
    """What reading a file will take: ``points`` its header says it holds (0 where it does not say,
    or where they are the vertices of a mesh), and ``held`` bytes the reader holds besides them."""

    points: int = 0
    held: int = 0


def preflight(path: Path) -> Claim:
    """Check the header of ``path`` against its size (see the module docstring); NpsrError for a lie."""
    from npsr.io.text import TEXT_FORMATS
    ext = extension_of(path)
    size = path.stat().st_size
    if ext == ".pcd":
        from npsr.io.pcd import pcd_header
        h = pcd_header(path)
        return Claim(h.count, h.count * h.row if h.mode != "ascii" else size)
    if ext == ".ply":
        return _ply(path, size)
    if ext == ".off":
        return _off(path, size)
    if ext == ".stl":
        return _stl(path, size)
    if ext == ".glb":
        return _glb(path, size)
    if ext in (".obj", ".gltf"):
        check_no_nul(path, 0, f"{ext[1:].upper()} text")
        return Claim(0, TRIMESH_TEXT * size)
    if ext in (".las", ".laz"):
        return Claim(_las(path, size), 0)
    if ext == ".npy":
        return _npy(path, size)
    if ext == ".npz":
        import zipfile
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as f:
                npy = f.read(6) == b"\x93NUMPY"
            raise NpsrError(f"{path} is an .npy array, not an npz archive with 'points' and 'normals'" if npy
                            else f"cannot read {path}: not an npz (zip) archive")
        return Claim()  # its members' headers are checked by the reader
    if ext == ".bin":
        floats, layout = bin_layout(path)
        if size % (4 * floats):
            raise NpsrError(f"cannot read {path}: {layout}, but the file has {size} bytes")
        return Claim(size // (4 * floats), size)
    if ext in TEXT_FORMATS:
        check_no_nul(path, 0, "text")
        return Claim(0, size)
    return Claim()


def _room(path: Path, what: str, need: int, have: int, at_least: bool = False, where: str = "follow the header") -> None:
    raise NpsrError(f"cannot read {path}: its header claims {what}, {'at least ' if at_least else ''}{need} bytes, "
                    f"but {have} bytes {where}")


PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
             "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
PLY_LIST_MAX = {1: 255, 2: 65535}  # the most items a list whose count is of this size can hold (larger: no bound)


def ply_header(path: Path) -> tuple[str, list[tuple[str, int, list[tuple[str, str | None, str]]]], int]:
    """(format, elements, data offset) of a PLY: each element (name, count, properties), each property
    (name, count type or None for a scalar, value type). NpsrError for a malformed header or a
    property named twice in an element."""
    with open(path, "rb") as f:
        head = f.read(HEADER_BYTES)
    end = re.search(rb"(^|\n)end_header[ \t\r]*(\n|$)", head)
    if head.startswith(b"ply\r") and b"\n" not in head[:64]:
        raise NpsrError(f"cannot read {path}: its PLY header's lines end in CR alone (old Mac OS); convert them to LF")
    if not head.startswith(b"ply") or end is None:
        raise NpsrError(f"cannot read {path}: not a PLY file (no 'ply' ... 'end_header' in its first "
                        f"{min(len(head), HEADER_BYTES)} bytes)")
    fmt, elements = None, []
    for line in head[:end.start()].decode("ascii", errors="replace").splitlines()[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) >= 2:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) == 5 and w[1] == "list" and w[2] in PLY_SIZES and w[3] in PLY_SIZES:
            elements[-1][2].append((w[4], w[2], w[3]))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in PLY_SIZES:
            elements[-1][2].append((w[2], None, w[1]))
        else:
            raise NpsrError(f"cannot read {path}: bad PLY header line {line.strip()[:80]!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise NpsrError(f"cannot read {path}: unknown PLY format {fmt!r}")
    for name, _, props in elements:  # trimesh reads a list where a coordinate belongs as no coordinate at all
        listed = [k for k, c, _ in props if c and name == "vertex" and k in ("x", "y", "z", "nx", "ny", "nz")]
        if listed:
            raise NpsrError(f"cannot read {path}: its PLY vertex property {listed[0]!r} is a list; a coordinate is one number")
    kinds = [e[0] for e in elements]
    twice = next((k for i, k in enumerate(kinds) if k in kinds[:i]), None)
    if twice is not None:
        raise NpsrError(f"cannot read {path}: its PLY header has the element {twice!r} twice")
    for name, _, props in elements:
        names = [p[0] for p in props]
        twice = next((k for i, k in enumerate(names) if k in names[:i]), None)
        if twice is not None:
            raise NpsrError(f"cannot read {path}: its PLY element {name!r} has the property {twice!r} twice")
    return fmt, elements, end.end()


def _ply(path: Path, size: int) -> Claim:
    """A PLY's element counts against its size: binary exactly (at least and at most, with lists), ascii
    at least two bytes a value and, without lists, at most ``NUMBER_BYTES``; no NUL bytes in ascii data."""
    fmt, elements, pos = ply_header(path)
    body = size - pos
    low = high = 0
    for _, count, props in elements:
        if fmt == "ascii":
            low += count * 2 * len(props)
            per = sum(1 + PLY_LIST_MAX.get(PLY_SIZES[c], np.inf) if c else 1 for _, c, _ in props)
            high += count * per * NUMBER_BYTES if per else 0
        else:
            fixed = sum(PLY_SIZES[c] if c else PLY_SIZES[t] for _, c, t in props)
            most = sum(PLY_SIZES[c] + PLY_LIST_MAX.get(PLY_SIZES[c], np.inf) * PLY_SIZES[t] if c else PLY_SIZES[t]
                       for _, c, t in props)
            low, high = low + count * fixed, high + count * most
    counts = {name: count for name, count, _ in elements}
    cloud = not counts.get("face")  # the vertices of a mesh are not its points: its samples are claimed
    noun = {"vertex": "points" if cloud else "vertices", "face": "faces"}
    what = " and ".join(f"{count} {noun.get(name, name + ' elements')}" for name, count, _ in elements) or "no elements"
    if body < low - (fmt == "ascii"):
        _room(path, what, low, body, at_least=True)
    if body > high + (SLACK_BYTES if fmt == "ascii" else 0):
        raise NpsrError(f"cannot read {path}: {body} bytes follow its PLY header, more than its {what} can take "
                        f"({high:.0f} bytes at most)")
    if fmt == "ascii":
        check_no_nul(path, pos, "PLY ascii data")
        words = text_tokens(path, pos)  # trimesh reads ascii PLY as a stream of numbers, and would drop the rest
        least = sum(count * len(props) for _, count, props in elements)  # a list holds its count, then its items
        lists = any(c for _, _, props in elements for _, c, _ in props)
        if words < least or (not lists and words != least):
            raise NpsrError(f"cannot read {path}: its PLY header claims {what}, {'at least ' if lists else ''}{least} "
                            f"numbers, but {words} numbers follow the header")
    return Claim(counts.get("vertex", 0) if cloud else 0, (TRIMESH_TEXT if fmt == "ascii" else TRIMESH_BINARY) * size)


OFF_KEYWORD = re.compile(r"^(ST)?C?N?4?n?OFF$")  # Geomview's OFF, NOFF, COFF, CNOFF, STOFF, 4OFF, nOFF ...


def off_header(path: Path) -> tuple[str, int, int, int]:
    """(keyword, vertices, faces, index of the first vertex line) of an OFF file; NpsrError if malformed."""
    with open(path, "rb") as f:
        head = f.read(HEADER_BYTES).decode("ascii", errors="replace")
    words: list[str] = []
    keyword = None
    for i, line in enumerate(head.splitlines()):
        w = line.split("#")[0].split()
        if not w:
            continue
        if keyword is None:
            glued = re.match(r"^([A-Za-z0-9]*OFF)(\d+)$", w[0])  # "OFF8 6 12": trimesh reads the count glued on
            keyword, w = (glued.group(1), [glued.group(2), *w[1:]]) if glued and not OFF_KEYWORD.match(w[0]) else (w[0], w[1:])
            if not OFF_KEYWORD.match(keyword):
                raise NpsrError(f"cannot read {path}: an OFF file starts with OFF (or NOFF, COFF, ...), this one with {keyword[:20]!r}")
            if "BINARY" in (t.upper() for t in w):
                raise NpsrError(f"cannot read {path}: binary OFF is not read; write it as ascii OFF, or as PLY")
        words += w
        if len(words) >= 2:
            if not all(t.isdigit() for t in words[:3]):
                raise NpsrError(f"cannot read {path}: an OFF header's counts are whole numbers, got {' '.join(words[:3])!r}")
            return keyword, int(words[0]), int(words[1]), i + 1
        if len(line) > HEADER_BYTES // 2:
            break
    raise NpsrError(f"cannot read {path}: an OFF header with vertex and face counts was not found")


def _off(path: Path, size: int) -> Claim:
    keyword, nv, nf, first = off_header(path)
    need = nv * 3 * 2 + nf * 4 * 2   # "x y z" and "3 a b c", a byte and a separator a number
    if need > size:
        _room(path, f"{nv} vertices and {nf} faces", need, size, at_least=True, where="are in the file")
    check_no_nul(path, 0, "OFF text")
    words = _off_words(path, first)  # OFF is a stream of numbers (some files give a face index a line): at least these
    if words < 3 * nv + 4 * nf:
        raise NpsrError(f"cannot read {path}: its {keyword} header claims {nv} vertices and {nf} faces, at least "
                        f"{3 * nv + 4 * nf} numbers, but {words} numbers follow the header")
    return Claim(0 if nf else nv, TRIMESH_TEXT * size)


def _off_words(path: Path, first: int) -> int:
    """The numbers of an OFF after its header (line ``first`` on), comments left out."""
    with open(path, "rb") as f:
        for _ in range(first):
            f.readline(HEADER_BYTES)
        start = f.tell()
        f.seek(0)
        hashes = b"#" in f.read()  # comments are rare: only then is the file read a line at a time
    return text_tokens(path, start, comments=hashes)


def off_normals(path: Path) -> np.ndarray | None:
    """The (N, 3) vertex normals of a NOFF (OFF with nx ny nz after each vertex's x y z), or None for
    another OFF. NpsrError for vertex lines without them."""
    keyword, nv, _, first = off_header(path)
    if "N" not in keyword.replace("OFF", "").replace("n", ""):
        return None
    with open(path, "rb") as f:
        lines = f.read().decode("ascii", errors="replace").splitlines()[first:]
    rows = (line.split("#")[0] for line in lines)
    try:
        a = np.loadtxt((r for r in rows if r.strip()), dtype=np.float64, usecols=range(6), max_rows=nv, ndmin=2)
    except ValueError as e:
        raise NpsrError(f"cannot read {path}: a {keyword} vertex line holds x y z nx ny nz ({str(e).splitlines()[0]})") from None
    if a.shape != (nv, 6):
        raise NpsrError(f"cannot read {path}: its {keyword} header claims {nv} vertices, it holds {len(a)}")
    return a[:, 3:]


def _stl(path: Path, size: int) -> Claim:
    """A binary STL (80 bytes, a uint32 count, 50 bytes a triangle) must be exactly that long; an ascii
    one (``solid``, not that long) holds no NUL bytes."""
    with open(path, "rb") as f:
        head = f.read(84)
    count = struct.unpack("<I", head[80:84])[0] if len(head) == 84 else -1
    if size == 84 + 50 * count:
        return Claim(0, TRIMESH_BINARY * size)
    if head.lstrip().startswith(b"solid"):
        check_no_nul(path, 0, "ascii STL")
        return Claim(0, TRIMESH_TEXT * size)
    if count < 0:
        raise NpsrError(f"cannot read {path}: an STL file of {size} bytes is neither binary (84 bytes of header) nor ascii")
    _room(path, f"{count} triangles of 50 bytes", 50 * count, size - 84)


def _glb(path: Path, size: int) -> Claim:
    with open(path, "rb") as f:
        head = f.read(12)
    if len(head) < 12 or head[:4] != b"glTF":
        raise NpsrError(f"cannot read {path}: not a GLB file (no glTF magic)")
    length = struct.unpack("<I", head[8:12])[0]
    if length != size:
        raise NpsrError(f"cannot read {path}: its GLB header says {length} bytes, the file has {size}")
    at = 12
    with open(path, "rb") as f:
        while at < size:  # chunks of (length, type, data): each must end within the file
            f.seek(at)
            chunk = f.read(8)
            step = struct.unpack("<I", chunk[:4])[0] if len(chunk) == 8 else -1
            if step < 0 or at + 8 + step > size:
                raise NpsrError(f"cannot read {path}: a GLB chunk at byte {at} claims {step} bytes, "
                                f"{max(size - at - 8, 0)} are left")
            at += 8 + step
    return Claim(0, TRIMESH_BINARY * size)


def _las(path: Path, size: int) -> int:
    """The point count of a LAS / LAZ header, after its offsets and counts are checked against the size:
    the VLRs fit before the points, uncompressed points fill the data exactly, LAZ holds at most
    ``LAZ_POINTS_A_BYTE`` points a byte of data, the EVLRs fit after them."""
    with open(path, "rb") as f:
        h = f.read(375)
    if len(h) < 227 or h[:4] != b"LASF":
        raise NpsrError(f"cannot read {path}: not a LAS file (no LASF signature" + (")" if h[:4] != b"LASF" else ", header truncated)"))
    minor = h[25]
    header_size, offset, vlrs = struct.unpack_from("<HII", h, 94)
    fmt, record = h[104], struct.unpack_from("<H", h, 105)[0]
    count = struct.unpack_from("<I", h, 107)[0]
    evlr_start = evlrs = 0
    if minor >= 4:  # laspy reads the extended count (LAS 1.4 keeps the legacy one for old readers)
        if header_size < 375 or len(h) < 375:
            raise NpsrError(f"cannot read {path}: a LAS 1.{minor} header holds at least 375 bytes, this one {min(header_size, len(h))}")
        evlr_start, evlrs, count = struct.unpack_from("<QIQ", h, 235)
    if not 227 <= header_size <= offset <= size:
        raise NpsrError(f"cannot read {path}: its LAS header size {header_size} and offset to the points {offset} "
                        f"do not fit a file of {size} bytes")
    if vlrs * LAS_VLR_BYTES > offset - header_size:
        _room(path, f"{vlrs} variable length records of at least {LAS_VLR_BYTES} bytes", vlrs * LAS_VLR_BYTES,
              offset - header_size, at_least=True, where="lie between the header and the points")
    end = evlr_start if evlrs and evlr_start >= offset else size
    if evlrs and (evlr_start < offset or evlrs * LAS_EVLR_BYTES > size - evlr_start):
        raise NpsrError(f"cannot read {path}: its LAS header claims {evlrs} extended records at byte {evlr_start} "
                        f"of a file of {size} bytes")
    data = end - offset
    compressed = bool(fmt & 0xC0) or extension_of(path) == ".laz"
    if compressed:
        if count > LAZ_POINTS_A_BYTE * data + 1024:
            raise NpsrError(f"cannot read {path}: its LAS header claims {count} points, more than {data} bytes of LAZ "
                            f"data can hold (at most {LAZ_POINTS_A_BYTE} a byte)")
    elif record == 0 or data < count * record or data - count * record >= record:
        raise NpsrError(f"cannot read {path}: its LAS header claims {count} points of {record} bytes ({count * record} "
                        f"bytes), but {data} bytes of points follow the header"
                        + (f" (room for {data // record})" if record else ""))
    return count


def npy_header(f) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) from the header of an open .npy stream, reading nothing else; ValueError if malformed."""
    fmt = np.lib.format
    version = fmt.read_magic(f)
    read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(version)
    if read is None:
        raise ValueError(f"unsupported .npy version {version}")
    shape, _, dtype = read(f)
    return shape, dtype


def _npy(path: Path, size: int) -> Claim:
    """An .npy's shape x itemsize must be the bytes after its header."""
    import zipfile
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic != b"\x93NUMPY":
        raise NpsrError(f"{path} is an npz archive, not an .npy array; rename it to .npz" if zipfile.is_zipfile(path)
                        else f"cannot read {path}: not an .npy file (it does not start with \\x93NUMPY)")
    try:
        with open(path, "rb") as f:
            shape, dtype = npy_header(f)
            pos = f.tell()
    except (ValueError, OSError, EOFError):
        return Claim()  # np.load says what is wrong
    if dtype.hasobject:
        return Claim()  # refused by np.load (allow_pickle=False)
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    rows = int(shape[0]) if shape else 0
    if need != size - pos:
        _room(path, f"{rows} points" if len(shape) == 2 else f"an array of shape {shape}", need, size - pos)
    return Claim(rows, 0)
