"""Models of real range sensors for the virtual scans: spinning LiDARs by their beam tables (16, 32,
64 and 128 beams), solid-state patterns (a rosette and a raster) and depth cameras at range, with
the faults of real returns.

Every ``*_frame`` casts one frame from one pose against a ``worlds.World`` and returns (M, 3) points
and the (M, 3) position of the sensor that saw each (metres, z up), as ``scanner`` does. The rays
are laid out as an image (rows by columns: a beam's firings in turn, a pattern's scan lines, a
camera's pixels), so that neighbouring rays are neighbours in it. The faults (``Faults``) are:

- range noise: Gaussian, ``noise + noise_share * t + noise_quad * t**2`` (a stereo camera's error
  grows with the square of the depth);
- mixed pixels: where neighbouring rays' ranges jump by more than ``edge_jump`` (a depth edge), the
  nearer ray returns, with probability ``mixed``, a range drawn uniformly between the two (the beam
  covers both surfaces);
- dropouts: at random (``dropout``, up to three times that at full range), at grazing incidence
  (probability ``grazing * (1 - |cos|) ** 8``), and on dark or specular patches: cells of ``patch``
  metres, a ``dark`` share of them, lose 90 % of their returns;
- the pose: a sensor ``height`` above the ground and a ``tilt`` (roll, pitch in degrees) of its frame.

Beam tables (elevations in degrees, low to high): VLP-16, 16 beams at 2 degrees from -15 to +15;
HDL-32E, 32 beams from -30.67 to +10.67; HDL-64E, 64 beams from -24.8 to +2 in two blocks (32 a
third of a degree apart above -8.33, 32 half a degree apart below); a 128-beam sensor, 128 beams
from -25 to +15 (docs/scenes.md). Azimuth steps are those of the usual rotation rates.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from npsr.synthetic.worlds import World


@dataclass(frozen=True)
class Faults:
    """The faults of a sensor's returns (see the module docstring); metres and probabilities."""

    noise: float = 0.015
    noise_share: float = 0.0005
    noise_quad: float = 0.0
    dropout: float = 0.03
    grazing: float = 0.3
    dark: float = 0.05
    patch: float = 1.5
    mixed: float = 0.5
    edge_jump: float = 0.3


NO_FAULTS = Faults(noise=0.0, noise_share=0.0, noise_quad=0.0, dropout=0.0, grazing=0.0, dark=0.0, mixed=0.0)


@dataclass(frozen=True)
class Spinning:
    """A spinning LiDAR: beam elevations (degrees), firings a turn, the longest range (metres)."""

    name: str
    elevations: tuple[float, ...]
    azimuths: int
    max_range: float
    faults: Faults = field(default_factory=Faults)

    @property
    def beams(self) -> int:
        return len(self.elevations)


def _table(*blocks: tuple[float, float, int]) -> tuple[float, ...]:
    """Elevations of blocks of evenly spaced beams, (low, high, count) each, low to high."""
    return tuple(sorted(float(e) for lo, hi, n in blocks for e in np.linspace(lo, hi, n)))


SPINNING = {
    "vlp16": Spinning("VLP-16", _table((-15.0, 15.0, 16)), 1800, 100.0),
    "hdl32": Spinning("HDL-32E", _table((-30.67, 10.67, 32)), 1084, 80.0),
    "hdl64": Spinning("HDL-64E", _table((-24.8, -8.83, 32), (-8.33, 2.0, 32)), 2083, 120.0),
    "os128": Spinning("128-beam", _table((-25.0, 15.0, 128)), 1800, 150.0),
}
BEAMS = {16: "vlp16", 32: "hdl32", 64: "hdl64", 128: "os128"}


def tilt_matrix(tilt: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(3, 3) rotation of a sensor frame: yaw about z, then pitch about y, then roll about x (degrees)."""
    r, p, y = np.deg2rad([tilt[0], tilt[1], yaw])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _returns(world: World, origin: np.ndarray, dirs: np.ndarray, max_range: float, faults: Faults,
             rng: np.random.Generator, seed: int) -> np.ndarray:
    """(M, 3) returns of the (R, C, 3) image of unit rays from one (3,) ``origin``: first hits
    within ``max_range`` and the world's bounds, with ``faults``; ``seed`` places the dark patches."""
    rows, cols = dirs.shape[:2]
    d = dirs.reshape(-1, 3)
    t, nrm = world.cast(origin, d, max_range)
    p = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    t = np.where(np.isfinite(t) & ((p >= world.bounds[0]) & (p <= world.bounds[1])).all(axis=1), t, np.inf)
    t = t.reshape(rows, cols)
    if faults.mixed > 0:   # depth edges between neighbours in the image, along both axes
        mix = t.copy()
        finite = np.where(np.isfinite(t), t, -1.0)
        for axis in (0, 1):
            if t.shape[axis] < 2:
                continue
            a, b = (finite[:-1], finite[1:]) if axis == 0 else (finite[:, :-1], finite[:, 1:])
            edge = (a >= 0) & (b >= 0) & (np.abs(a - b) > faults.edge_jump)
            near = np.minimum(a, b)
            u = rng.random(a.shape)
            new = near + rng.random(a.shape) * np.abs(a - b)
            pick = edge & (u < faults.mixed)
            target_a = pick & (a <= b)           # the nearer ray of the pair takes the mixed range
            target_b = pick & (b < a)
            if axis == 0:
                mix[:-1][target_a] = new[target_a]
                mix[1:][target_b] = new[target_b]
            else:
                mix[:, :-1][target_a] = new[target_a]
                mix[:, 1:][target_b] = new[target_b]
        t = mix
    t = t.ravel()
    hit = np.isfinite(t)
    t, d, nrm = t[hit], d[hit], nrm[hit]
    drop = rng.random(len(t)) < faults.dropout * (1 + 2 * (t / max_range) ** 2)
    drop |= rng.random(len(t)) < faults.grazing * (1 - np.abs((d * nrm).sum(axis=1))) ** 8
    if faults.dark > 0:
        cell = np.floor((origin + t[:, None] * d) / faults.patch).astype(np.int64)
        key = (cell * np.array([73856093, 19349663, 83492791])).sum(axis=1) ^ seed
        u = (np.abs(key * 2654435761) % 1000003) / 1000003.0   # a fixed uniform draw a cell
        drop |= (u < faults.dark) & (rng.random(len(t)) < 0.9)
    t, d = t[~drop], d[~drop]
    t = t + rng.normal(size=len(t)) * (faults.noise + faults.noise_share * t + faults.noise_quad * t * t)
    return origin + t[:, None] * d


def lidar_frame(world: World, position, sensor: Spinning | str | int, rng: np.random.Generator,
                tilt: tuple[float, float] = (0.0, 0.0), faults: Faults | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One turn of a spinning LiDAR (a ``Spinning``, a ``SPINNING`` name or a beam count) at the
    (3,) ``position``, its frame tilted by ``tilt`` (roll, pitch, degrees); firing angles are
    jittered. Returns (points, sensor positions), both (M, 3) metres."""
    s = sensor if isinstance(sensor, Spinning) else SPINNING[BEAMS[sensor] if isinstance(sensor, int) else sensor]
    o = np.asarray(position, dtype=np.float64)
    el = np.deg2rad(np.asarray(s.elevations))[None, :] + rng.normal(0, 1e-3, (s.azimuths, s.beams))
    az = (np.arange(s.azimuths) / s.azimuths * 2 * np.pi + rng.uniform(0, 2 * np.pi / s.azimuths))[:, None] + 0 * el
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1) @ tilt_matrix(tilt).T
    p = _returns(world, o, d, s.max_range, s.faults if faults is None else faults, rng, int(rng.integers(2 ** 31)))
    return p, np.broadcast_to(o, p.shape).copy()


def _look(forward) -> np.ndarray:
    """(3, 3) columns: forward, left, up of a sensor looking along ``forward`` (z up)."""
    f = np.asarray(forward, dtype=np.float64)
    f = f / np.linalg.norm(f)
    left = np.cross([0.0, 0.0, 1.0], f)
    left = left / max(np.linalg.norm(left), 1e-12) if np.linalg.norm(left) > 1e-9 else np.array([0.0, 1.0, 0.0])
    return np.stack([f, left, np.cross(f, left)], axis=1)


def solid_state_frame(world: World, position, forward, rng: np.random.Generator, pattern: str = "rosette",
                      fov: tuple[float, float] = (70.0, 70.0), lines: int = 120, per_line: int = 200,
                      max_range: float = 90.0, faults: Faults | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One frame of a solid-state LiDAR at (3,) ``position`` looking along ``forward``: a
    ``rosette`` (petals over a circular field of ``fov[0]`` degrees, as prism scanners draw it,
    ``lines`` petals of ``per_line`` firings) or a ``raster`` (``lines`` zig-zag scan lines over
    ``fov`` = (horizontal, vertical) degrees, ``per_line`` firings each). Returns (points, sensors)."""
    o = np.asarray(position, dtype=np.float64)
    if pattern == "rosette":
        k = np.arange(lines)[:, None]
        s = np.linspace(0, 1, per_line, endpoint=False)[None, :]
        rho = np.deg2rad(fov[0] / 2) * np.sin(np.pi * s) + 0 * k      # out along a petal and back
        phi = 2 * np.pi * (k * 0.381966 + 0.08 * (s - 0.5)) + rng.uniform(0, 2 * np.pi)
        h, v = rho * np.cos(phi), rho * np.sin(phi)
    elif pattern == "raster":
        v = np.deg2rad(np.linspace(-fov[1] / 2, fov[1] / 2, lines))[:, None] + 0 * np.arange(per_line)[None, :]
        h = np.deg2rad(np.linspace(-fov[0] / 2, fov[0] / 2, per_line))[None, :] * np.where(np.arange(lines) % 2, -1, 1)[:, None]
    else:
        raise ValueError(f"pattern must be rosette or raster, got {pattern!r}")
    h = h + rng.normal(0, 5e-4, h.shape)
    local = np.stack([np.cos(v) * np.cos(h), np.cos(v) * np.sin(h), np.sin(v)], axis=-1)
    d = local @ _look(forward).T
    p = _returns(world, o, d, max_range, Faults() if faults is None else faults, rng, int(rng.integers(2 ** 31)))
    return p, np.broadcast_to(o, p.shape).copy()


DEPTH_FAULTS = Faults(noise=0.002, noise_share=0.0, noise_quad=0.0025, dropout=0.02, grazing=0.5, dark=0.03,
                      patch=0.5, mixed=0.7, edge_jump=0.1)


def depth_frame(world: World, position, target, rng: np.random.Generator, width: int = 160, height: int = 120,
                fov: float = 70.0, max_range: float = 20.0, faults: Faults | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A pinhole depth camera at (3,) ``position`` looking at ``target``, ``width`` x ``height``
    pixels over a horizontal field of ``fov`` degrees, out to ``max_range``, with a stereo camera's
    faults by default (``DEPTH_FAULTS``: the error grows with the square of the depth, 2.5 cm at
    3 m, 1 m at 20 m). Returns (points, sensors), (M, 3)."""
    o = np.asarray(position, dtype=np.float64)
    frame = _look(np.asarray(target, dtype=np.float64) - o)
    f = 0.5 * width / np.tan(np.deg2rad(fov) / 2)
    u, v = np.meshgrid(np.arange(width) - width / 2 + 0.5, np.arange(height) - height / 2 + 0.5)
    d = np.stack([np.full_like(u, f), -u, -v], axis=-1) @ frame.T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    p = _returns(world, o, d, max_range, DEPTH_FAULTS if faults is None else faults, rng, int(rng.integers(2 ** 31)))
    return p, np.broadcast_to(o, p.shape).copy()
