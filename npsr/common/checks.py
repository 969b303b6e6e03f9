"""Checks of user input, each failing with one clear NpsrError line."""
from __future__ import annotations

import json
import math
import os

import numpy as np

from npsr.errors import NpsrError

MIN_POINTS = 10


MAX_COORDINATE = 1e100  # |coordinate| at most this: squared distances stay finite in float64
MIN_EXTENT = 1e-100     # the cloud's longest bounding-box edge at least this: its inverse stays finite


def _float_array(values, name: str) -> np.ndarray:
    """Numbers as a float64 array: an array, a list, or a torch tensor on any device (detached from
    its graph: a mesh is not differentiable); anything else is an NpsrError naming ``name``."""
    if hasattr(values, "detach") and hasattr(values, "cpu"):  # a torch tensor (torch need not be loaded here)
        values = values.detach().cpu().double().numpy()
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise NpsrError(f"{name} must be an (N, 3) array of numbers ({str(e).splitlines()[0]})") from None


def check_points(points) -> np.ndarray:
    """Validate a cloud's positions alone; returns them as float64 (N, 3).

    ``points`` is an array, a list or a torch tensor of shape (N, 3) with N at least ``MIN_POINTS``;
    coordinates must be finite and at most ``MAX_COORDINATE``, the cloud at least ``MIN_EXTENT`` across.
    """
    p = _float_array(points, "points")
    if p.ndim != 2 or p.shape[1] != 3:
        raise NpsrError(f"points must have shape (N, 3), got {p.shape}")
    if len(p) < MIN_POINTS:
        raise NpsrError(f"too few points: {len(p)} (need at least {MIN_POINTS})")
    if not np.isfinite(p).all():
        raise NpsrError(f"points contain NaN or inf ({int((~np.isfinite(p)).any(axis=1).sum())} points)")
    big = float(np.abs(p).max())
    if big > MAX_COORDINATE:
        raise NpsrError(f"points reach {big:.3g} from the origin (at most {MAX_COORDINATE:g}): rescale the cloud")
    edge = float((p.max(axis=0) - p.min(axis=0)).max())
    if edge <= 0:
        raise NpsrError("all points are identical: nothing to reconstruct")
    if edge < MIN_EXTENT:
        raise NpsrError(f"the cloud is only {edge:.3g} across (at least {MIN_EXTENT:g}): rescale the cloud")
    return p


def check_cloud(points, normals) -> tuple[np.ndarray, np.ndarray]:
    """Validate an oriented cloud; returns float64 (N, 3) points and unit normals.

    ``points`` and ``normals`` are arrays, lists or torch tensors (detached, on any device); the
    points as ``check_points`` asks; normals of any non-zero finite length are normalised in float64
    without overflow.
    """
    p = _float_array(points, "points")
    n = _float_array(normals, "normals") if normals is not None else None
    if n is None:
        raise NpsrError("the point cloud has no normals: estimate them (`estimate_normals`; npsr.oriented_normals in Python) "
                        "or use a file with nx ny nz")
    if p.ndim != 2 or p.shape[1] != 3:
        raise NpsrError(f"points must have shape (N, 3), got {p.shape}")
    if n.ndim != 2 or n.shape[1] != 3:
        raise NpsrError(f"normals must have shape (N, 3), got {n.shape}")
    if len(p) != len(n):
        raise NpsrError(f"points and normals have different lengths ({len(p)} and {len(n)})")
    p = check_points(p)
    if not np.isfinite(n).all():
        raise NpsrError(f"normals contain NaN or inf ({int((~np.isfinite(n)).any(axis=1).sum())} points)")
    top = np.abs(n).max(axis=1)  # scaled first: the length of a normal of 1e300 would overflow
    if (top == 0).any():
        raise NpsrError(f"{int((top == 0).sum())} normals have zero length")
    n = n / top[:, None]
    return p, n / np.linalg.norm(n, axis=1)[:, None]


def check_count(name: str, value, low: int = 1, high: int | None = None) -> int:
    """An integer (not a bool) in [low, high], else an NpsrError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise NpsrError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f"at least {low}" if high is None else f"between {low} and {high}"
        raise NpsrError(f"{name} must be {bound}, got {value}")
    return int(value)


def check_number(name: str, value, low: float = 0.0, high: float = math.inf, low_open: bool = False,
                 high_open: bool = False) -> float:
    """A finite real number (not a bool) in the interval from ``low`` to ``high`` (open ends as asked)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise NpsrError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < low or v > high or (low_open and v == low) or (high_open and v == high):
        lo, hi = "(" if low_open else "[", ")" if high_open else "]"
        raise NpsrError(f"{name} must be a finite number in {lo}{low:g}, {high:g}{hi}, got {value!r}")
    return v


def available_memory() -> int:
    """Bytes of memory available now (MemAvailable), or the physical memory where that is unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


BUDGET_ENV = "NPSR_MEMORY_BUDGET"  # GiB; the default budget is the memory available now
MAX_BUDGET = 2 ** 20  # GiB (1 PiB): a larger budget is a typo, and its bytes would overflow float32 sums


def memory_budget(budget: float | None = None) -> tuple[int, str]:
    """(bytes, where the number came from): ``budget`` GiB, else $NPSR_MEMORY_BUDGET GiB, else MemAvailable.
    A given budget must be a finite number of GiB above 0 and at most ``MAX_BUDGET``."""
    if budget is not None:
        src = "`max_memory`"
    elif os.environ.get(BUDGET_ENV, "").strip():
        try:
            budget = float(os.environ[BUDGET_ENV])
        except ValueError:
            raise NpsrError(f"{BUDGET_ENV} must be a number of GiB, got {os.environ[BUDGET_ENV]!r}") from None
        src = BUDGET_ENV
    else:
        return available_memory(), "available memory"
    if isinstance(budget, bool) or not isinstance(budget, (int, float, np.integer, np.floating)):
        raise NpsrError(f"the memory budget ({src}) must be a number of GiB, got {budget!r}")
    if not (0 < budget <= MAX_BUDGET):  # NaN fails too
        raise NpsrError(f"the memory budget ({src}) must be a finite number of GiB above 0 and at most {MAX_BUDGET} "
                        f"(1 PiB), got {budget:g}")
    return int(budget * 2 ** 30), src


POINT_BYTES = 1600   # bytes a point at the peak of a command: the file's array, float64 copies, and the
                     # 16 neighbours' indices, offsets and weights of normal estimation and denoising
MAX_RESOLUTION = 4096


def estimate_bytes(resolution: int, width: int, proj_hidden: int, in_channels: int, autograd: bool = False,
                   blocks: int = 4, batch: int = 1, points: int = 0, parameters: int = 0) -> int:
    """Peak bytes of one float32 reconstruction (or training step) at resolution^3 with ``points``
    input points and a model of ``parameters`` parameters, beyond the loaded process.

    Inference keeps the input grid, one (width,) feature buffer and a few one-channel
    grids (rasteriser spectra, the output, marching cubes): 4 (in + width + 12) bytes a
    voxel, a bound on the peak measured by bench/highres.py. With autograd every block's
    activations are kept, and each parameter has a gradient and two Adam moments.
    Each point costs ``POINT_BYTES``.
    """
    per_voxel = in_channels + width + 12
    if autograd:
        per_voxel += blocks * 4 * width + 2 * proj_hidden
    return int(batch * resolution ** 3 * 4 * per_voxel + 64 * 2 ** 20 + POINT_BYTES * points
               + 4 * parameters * (4 if autograd else 1))


def check_memory(need: int, what: str, budget: float | None = None, way_out: str = "") -> None:
    """Refuse ``need`` bytes over the budget (``memory_budget``): "<what> needs about X GiB but ..."."""
    have, src = memory_budget(budget)
    if need > have:
        raise NpsrError(f"{what} needs about {need / 2**30:.1f} GiB but the budget is {have / 2**30:.1f} GiB ({src})"
                        + (f"; {way_out}" if way_out else ""))


def check_resolution(resolution, width: int, proj_hidden: int, in_channels: int,
                     budget: float | None = None, autograd: bool = False, batch: int = 1, points: int = 0,
                     parameters: int = 0, name: str = "`resolution`", suggest_windows: bool = True) -> int:
    """A positive multiple of 8 (at most ``MAX_RESOLUTION``) whose grid, with ``points`` points and a model
    of ``parameters`` parameters and the given sizes (``width``, ``proj_hidden``, ``in_channels``; zeros for
    no network), fits in the memory budget (GiB; see ``memory_budget``). ``models.fno.check_model_grid``
    fills in the shipped architecture's sizes. Over the budget, the error names the largest ``name`` that
    fits, and with ``suggest_windows`` (one grid of inference) ``voxel_size`` too."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise NpsrError(f"{name} must be an integer, got {resolution!r}")
    r = int(resolution)
    if r <= 0 or r % 8:
        raise NpsrError(f"{name} must be a positive multiple of 8, got {r}")
    if r > MAX_RESOLUTION:
        raise NpsrError(f"{name} {r} is over the largest grid, {MAX_RESOLUTION}: use `voxel_size` to reconstruct in windows")
    have, src = memory_budget(budget)
    est = lambda q: estimate_bytes(q, width, proj_hidden, in_channels, autograd, batch=batch, points=points,
                                   parameters=parameters)
    need = est(r)
    if need > have:
        fixed = est(0)
        q = 8 * int(((max(have - fixed, 0) / max(est(8) - fixed, 1) * 512) ** (1 / 3)) // 8) if have > fixed else 0
        q = min(q + 16, r - 8)  # the cube root is exact up to round-off: step down to the largest that fits
        while q >= 8 and est(q) > have:
            q -= 8
        share = POINT_BYTES * points / need  # the points' part of the need: the cause named first where it is the larger
        lower = f"use {name} {q} or lower" if q >= 8 else ""
        crowded = bool(points) and (share >= 0.5 or (not lower and est(0) > have))
        way_out = "use fewer points" + (f", or {lower[4:]}" if lower else "") if crowded else lower or "free some memory"
        what = f"{name} {r}" + (f" with {points} points" if points else "")
        part = f" ({POINT_BYTES * points / 2**30:.1f} GiB of it for the points)" if points else ""
        raise NpsrError(f"{what} needs about {need / 2**30:.1f} GiB{part} but the budget is {have / 2**30:.1f} GiB "
                        f"({src}); {way_out}" + (", or `voxel_size` to reconstruct in windows" if suggest_windows and not crowded else ""))
    return r


def check_fields(obj, spec: dict[str, tuple], prefix: str = "") -> None:
    """Check (and coerce in place: ints to floats) the fields of a config dataclass ``obj``.

    ``spec`` maps a field to ("int", low, high), ("float", low, high[, low_open]), ("bool",) or
    ("str", allowed values or None); errors name the field as ``prefix + name``.
    """
    for name, (kind, *args) in spec.items():
        value, label = getattr(obj, name), prefix + name
        if kind == "int":
            check_count(label, value, *args)
        elif kind == "float":
            lo, hi, *open_ = args
            setattr(obj, name, check_number(label, value, lo, hi, low_open=bool(open_ and open_[0])))
        elif kind == "bool":
            if not isinstance(value, bool):
                raise NpsrError(f"{label} must be true or false, got {value!r}")
        elif not isinstance(value, str) or (args[0] is not None and value not in args[0]):
            allowed = f"one of {', '.join(args[0])}" if args[0] is not None else "a string"
            raise NpsrError(f"{label} must be {allowed}, got {value!r}")


RETIRED_LOG = "experiments/2026-12-25-retired.md"


def drop_retired(d: dict, retired: dict, prefix: str = "") -> dict:
    """``d`` (a config's fields) without those of ``retired``, switches that did not ship (``RETIRED_LOG``),
    each accepted at the one value in ``retired`` that turns it off (an int for a float's 0 included); any
    other value is an NpsrError naming the field as ``prefix + name``."""
    for k in sorted(set(d) & set(retired)):
        off, v = retired[k], d[k]
        same_type = type(v) is type(off) or (type(off) is float and type(v) is int)
        if not same_type or v != off:
            raise NpsrError(f"{prefix}{k} = {json.dumps(v, default=repr)} is a retired switch ({RETIRED_LOG}); "
                            f"this version runs only {prefix}{k} = {json.dumps(off)}")
    return {k: v for k, v in d.items() if k not in retired}


def check_regular_file(path, what: str) -> None:
    """Refuse a ``path`` that is missing ("<what> not found") or not a regular file (a folder, or a device,
    FIFO or socket, such as a link to /dev/zero), each said as it is."""
    from pathlib import Path
    path = Path(path)
    if not path.exists():
        raise NpsrError(f"{what} not found: {path}" + (" (a broken symbolic link)" if path.is_symlink() else ""))
    if not path.is_file():
        kind = "a folder" if path.is_dir() else "a device, FIFO or socket"
        raise NpsrError(f"{what} {path} is not a regular file ({kind}{', through a symbolic link' if path.is_symlink() else ''})")
