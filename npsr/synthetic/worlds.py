"""Procedural scenes to scan: streets with buildings, cars, poles and trees, and furnished rooms.

A ``World`` is a ground plane ``z = slope . (x, y)`` and solids whose ray hits and insides have
closed forms: axis-aligned boxes, vertical cylinders and spheres, in metres with z up. Walls with
doors and windows are boxes around the openings, furniture is boxes, a tree is a trunk and a crown
of spheres. Rays are cast against the solids exactly (``World.cast``), so the virtual scanners of
``npsr.synthetic.scanner`` need no mesh; the occupancy of the solids and the ground (``World.inside``) is the
ground truth, and ``World.surface`` samples the boundary of their union.

``city_block(seed)`` and ``room(seed)`` are deterministic in their seed. Everything here is the
project's own, so scans of these worlds can train shipped weights.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX_CHUNK = 2048  # rays a slab test takes at once against all the boxes in range

@dataclass
class World:
    """Solids on a ground plane. Shapes: boxes (B, 2, 3) min and max corners; cylinders (C, 5)
    x, y, radius, z0, z1; spheres (S, 4) x, y, z, radius; slope (2,) dz/dx, dz/dy of the ground;
    bounds (2, 3), the region that holds the scene."""

    boxes: np.ndarray
    cylinders: np.ndarray
    spheres: np.ndarray
    slope: np.ndarray
    bounds: np.ndarray

    def ground(self, xy: np.ndarray) -> np.ndarray:
        """(M,) ground height under (M, 2) positions."""
        return xy @ self.slope

    def inside(self, p: np.ndarray) -> np.ndarray:
        """(M,) whether (M, 3) points lie below the ground or inside a solid."""
        p = np.asarray(p, dtype=np.float64)
        occ = p[:, 2] < self.ground(p[:, :2])
        for lo, hi in self.boxes:
            occ |= ((p > lo) & (p < hi)).all(axis=1)
        for x, y, r, z0, z1 in self.cylinders:
            occ |= ((p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2 < r * r) & (p[:, 2] > z0) & (p[:, 2] < z1)
        for x, y, z, r in self.spheres:
            occ |= ((p - (x, y, z)) ** 2).sum(axis=1) < r * r
        return occ

    def crop(self, lo: np.ndarray, hi: np.ndarray) -> "World":
        """The same world with only the solids that reach into the box ``lo``..``hi`` (3,) each:
        ``inside`` is unchanged there, and far cheaper for a small box."""
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        b = self.boxes[((self.boxes[:, 1] > lo) & (self.boxes[:, 0] < hi)).all(axis=1)]
        c = self.cylinders
        c = c[(c[:, 0] + c[:, 2] > lo[0]) & (c[:, 0] - c[:, 2] < hi[0]) & (c[:, 1] + c[:, 2] > lo[1])
              & (c[:, 1] - c[:, 2] < hi[1]) & (c[:, 4] > lo[2]) & (c[:, 3] < hi[2])]
        sp = self.spheres
        sp = sp[np.linalg.norm(np.maximum(0, np.maximum(lo - sp[:, :3], sp[:, :3] - hi)), axis=1) < sp[:, 3]]
        return World(b, c, sp, self.slope, self.bounds)

    def cast(self, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
        """Ray hits from one (3,) origin along (R, 3) unit directions: (R,) distances (inf where
        nothing lies within ``max_range``) and (R, 3) unit normals of the surfaces hit."""
        o = np.asarray(origin, dtype=np.float64)
        d = np.asarray(dirs, dtype=np.float64)
        t = np.full(len(d), np.inf)
        nrm = np.zeros_like(d)
        up = np.array([-self.slope[0], -self.slope[1], 1.0])
        up /= np.linalg.norm(up)
        along = d @ up
        tg = np.where(along < 0, -(o @ up) / np.where(along < 0, along, -1.0), np.inf)  # the ground: up . p = 0
        _take(t, nrm, tg, np.broadcast_to(up, d.shape))
        near = lambda lo, hi: np.linalg.norm(np.maximum(0, np.maximum(lo - o, o - hi))) <= max_range
        gap = np.maximum(0, np.maximum(self.boxes[:, 0] - o, o - self.boxes[:, 1]))
        boxes = self.boxes[np.linalg.norm(gap, axis=1) <= max_range]
        if len(boxes):
            xs, ys = boxes[:, :, 0] - o[0], boxes[:, :, 1] - o[1]                 # (B, 2) each
            corner_angle = np.arctan2(ys[:, [0, 1, 0, 1]], xs[:, [0, 0, 1, 1]])    # (B, 4)
            around = (xs[:, 0] <= 0) & (xs[:, 1] >= 0) & (ys[:, 0] <= 0) & (ys[:, 1] >= 0)
            for c in range(0, len(d), BOX_CHUNK):                                  # slabs, (rays, boxes) at once
                dc = d[c:c + BOX_CHUNK]
                sel = _facing(dc, corner_angle, around)
                if not sel.any():
                    continue
                lo, hi = boxes[None, sel, 0] - o, boxes[None, sel, 1] - o         # (1, B, 3)
                inv = 1.0 / np.where(dc == 0, 1e-300, dc)[:, None, :]
                t1, t2 = lo * inv, hi * inv
                t_in = np.minimum(t1, t2).max(axis=2)
                t_out = np.maximum(t1, t2).min(axis=2)
                t_in = np.where((t_out >= t_in) & (t_in > 0), t_in, np.inf)       # (R, B)
                best = t_in.argmin(axis=1)
                rows = np.arange(len(best))
                tb = t_in[rows, best]
                entry = np.minimum(t1[rows, best], t2[rows, best])                 # (R, 3)
                axis = entry.argmax(axis=1)
                n = np.zeros((len(best), 3))
                n[rows, axis] = -np.sign(d[c:c + BOX_CHUNK][rows, axis])
                _take(t[c:c + BOX_CHUNK], nrm[c:c + BOX_CHUNK], tb, n)
        for x, y, r, z0, z1 in self.cylinders:
            if not near(np.array([x - r, y - r, z0]), np.array([x + r, y + r, z1])):
                continue
            q = o[:2] - (x, y)
            a = (d[:, :2] ** 2).sum(axis=1)
            b = d[:, :2] @ q
            disc = b * b - a * (q @ q - r * r)
            ts = (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(a, 1e-300)
            z = o[2] + ts * d[:, 2]
            hit = (disc > 0) & (a > 0) & (ts > 0) & (z > z0) & (z < z1)
            side = np.c_[o[:2] + ts[:, None] * d[:, :2] - (x, y), np.zeros(len(d))] / r
            _take(t, nrm, np.where(hit, ts, np.inf), side)
            down = d[:, 2] < -1e-9
            tc = np.where(down, (z1 - o[2]) / np.where(down, d[:, 2], -1.0), -1.0)   # the top cap, from above
            cap = o[:2] + np.maximum(tc, 0)[:, None] * d[:, :2] - (x, y)
            hit = down & (tc > 0) & ((cap ** 2).sum(axis=1) < r * r)
            _take(t, nrm, np.where(hit, tc, np.inf), np.broadcast_to([0.0, 0.0, 1.0], d.shape))
        for x, y, z, r in self.spheres:
            c = np.array([x, y, z])
            if np.linalg.norm(o - c) - r > max_range:
                continue
            q = o - c
            b = d @ q
            disc = b * b - (q @ q - r * r)
            ts = -b - np.sqrt(np.maximum(disc, 0))
            hit = (disc > 0) & (ts > 0)
            _take(t, nrm, np.where(hit, ts, np.inf), (o + ts[:, None] * d - c) / r)
        t[t > max_range] = np.inf
        return t, nrm

    def surface(self, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """About ``count`` points (M, 3) and outward normals (M, 3) spread by area over the boundary
        of the union of the solids and the ground within ``bounds``: samples of each solid's faces
        and of the ground, less those inside another solid."""
        parts = []
        lo, hi = self.bounds
        span = hi[:2] - lo[:2]
        for lo_b, hi_b in self.boxes:
            e = hi_b - lo_b
            for axis in range(3):
                u, v = [a for a in range(3) if a != axis]
                for side in (0, 1):
                    parts.append(("box", e[u] * e[v], (lo_b, hi_b, axis, u, v, side)))
        for cyl in self.cylinders:
            parts.append(("side", 2 * np.pi * cyl[2] * (cyl[4] - cyl[3]), cyl))
            parts.append(("cap", np.pi * cyl[2] ** 2, cyl))
        for sph in self.spheres:
            parts.append(("sphere", 4 * np.pi * sph[3] ** 2, sph))
        parts.append(("ground", float(span.prod()), None))
        area = np.array([a for _, a, _ in parts])
        counts = rng.multinomial(count, area / area.sum())
        pts, nrms = [], []
        for (kind, _, g), m in zip(parts, counts):
            if m == 0:
                continue
            s = rng.random((m, 2))
            if kind == "box":
                lo_b, hi_b, axis, u, v, side = g
                p = np.empty((m, 3))
                p[:, u] = lo_b[u] + s[:, 0] * (hi_b[u] - lo_b[u])
                p[:, v] = lo_b[v] + s[:, 1] * (hi_b[v] - lo_b[v])
                p[:, axis] = hi_b[axis] if side else lo_b[axis]
                n = np.zeros((m, 3))
                n[:, axis] = 1.0 if side else -1.0
            elif kind == "side":
                x, y, r, z0, z1 = g
                a = 2 * np.pi * s[:, 0]
                n = np.c_[np.cos(a), np.sin(a), np.zeros(m)]
                p = np.c_[x + r * n[:, 0], y + r * n[:, 1], z0 + s[:, 1] * (z1 - z0)]
            elif kind == "cap":
                x, y, r, z0, z1 = g
                a, rad = 2 * np.pi * s[:, 0], r * np.sqrt(s[:, 1])
                p = np.c_[x + rad * np.cos(a), y + rad * np.sin(a), np.full(m, z1)]
                n = np.tile([0.0, 0.0, 1.0], (m, 1))
            elif kind == "sphere":
                n = rng.normal(size=(m, 3))
                n /= np.linalg.norm(n, axis=1, keepdims=True)
                p = g[:3] + g[3] * n
            else:
                xy = lo[:2] + s * span
                p = np.c_[xy, self.ground(xy)]
                n = np.tile(np.array([-self.slope[0], -self.slope[1], 1.0]), (m, 1))
                n /= np.linalg.norm(n, axis=1, keepdims=True)
            pts.append(p), nrms.append(n)
        p, n = np.concatenate(pts), np.concatenate(nrms)
        keep = ~self.inside(p + 1e-4 * n) & self.inside(p - 1e-4 * n)  # air in front, solid behind
        keep &= (p >= lo).all(axis=1) & (p <= hi).all(axis=1)
        return p[keep], n[keep]


def _facing(dirs: np.ndarray, corner_angle: np.ndarray, around: np.ndarray) -> np.ndarray:
    """(B,) which boxes a chunk of rays can reach, by azimuth: the boxes whose corners, seen from
    the origin (``corner_angle``, (B, 4) radians), span azimuths that meet the rays' own, and those
    ``around`` the origin. A chunk whose rays span half a turn or more, or point up or down, keeps all."""
    if (np.abs(dirs[:, :2]).sum(axis=1) < 1e-6).any():
        return np.ones(len(corner_angle), dtype=bool)
    mid = np.arctan2(dirs[:, 1].mean(), dirs[:, 0].mean())
    wrap = lambda a: (a - mid + np.pi) % (2 * np.pi) - np.pi
    rays = wrap(np.arctan2(dirs[:, 1], dirs[:, 0]))
    r0, r1 = rays.min(), rays.max()
    if r1 - r0 > np.pi:
        return np.ones(len(corner_angle), dtype=bool)
    box = wrap(corner_angle)
    b0, b1 = box.min(axis=1), box.max(axis=1)
    return around | (b1 - b0 > np.pi) | ((b1 >= r0) & (b0 <= r1))


def _take(t: np.ndarray, nrm: np.ndarray, cand: np.ndarray, n: np.ndarray) -> None:
    """Keep the nearer of the current hits and the candidates, in place."""
    better = cand < t
    t[better] = cand[better]
    nrm[better] = n[better]


def _box(lo, hi) -> np.ndarray:
    return np.array([lo, hi], dtype=np.float64)


def _wall(boxes: list, start: np.ndarray, axis: int, length: float, thick: float, z0: float, height: float,
          openings: list[tuple[float, float, float, float]]) -> None:
    """A wall along ``axis`` (0: x, 1: y) from ``start`` (its corner at the lowest coordinates),
    with rectangular ``openings`` (offset along the wall, width, sill height, opening height):
    the boxes that surround them."""
    other = 1 - axis
    cuts = sorted(openings)
    edges = [0.0]
    for off, w, _, _ in cuts:
        edges += [off, off + w]
    edges.append(length)

    def piece(a0, a1, h0, h1):
        if a1 - a0 <= 1e-6 or h1 - h0 <= 1e-6:
            return
        lo, hi = np.array(start, dtype=np.float64), np.array(start, dtype=np.float64)
        lo[axis] += a0
        hi[axis] += a1
        hi[other] += thick
        lo[2], hi[2] = z0 + h0, z0 + h1
        boxes.append(_box(lo, hi))

    for i in range(0, len(edges), 2):  # solid stretches between openings
        piece(edges[i], edges[i + 1], 0.0, height)
    for off, w, sill, h in cuts:  # below and above each opening
        piece(off, off + w, 0.0, sill)
        piece(off, off + w, sill + h, height)


def _openings(rng: np.random.Generator, length: float, floors: int, floor_h: float, door: bool):
    """Windows on every floor (and a door on the ground floor if ``door``), spaced along a wall."""
    out = []
    slots = max(1, int(length // 3.0))
    for f in range(floors):
        for s in range(slots):
            if rng.random() < 0.65:
                w = rng.uniform(0.8, 1.6)
                off = (s + 0.5) * length / slots - w / 2
                if off > 0.3 and off + w < length - 0.3:
                    out.append((off, w, f * floor_h + 0.9, min(1.4, floor_h - 1.2)))
    if door:
        off = rng.uniform(0.5, max(0.6, length - 1.6))
        out = [o for o in out if o[2] > floor_h * 0.9 or o[0] + o[1] < off - 0.2 or o[0] > off + 1.2]
        out.append((off, 1.0, 0.0, 2.1))
    return out


def _building(boxes: list, rng: np.random.Generator, x0: float, y0: float, w: float, d: float, base: float) -> None:
    """A box building with walls 0.3 m thick, windows, a door, a floor and a roof slab."""
    floors = int(rng.integers(1, 5))
    floor_h = rng.uniform(2.8, 3.4)
    h = floors * floor_h
    t = 0.3
    for axis, start, length, door in ((0, (x0, y0, 0), w, True), (0, (x0, y0 + d - t, 0), w, False),
                                      (1, (x0, y0 + t, 0), d - 2 * t, False), (1, (x0 + w - t, y0 + t, 0), d - 2 * t, False)):
        s = np.array(start, dtype=np.float64)
        s[2] = base
        _wall(boxes, s, axis, length, t, base - 0.5, h + 0.5, [(o, ww, sill + 0.5, hh) for o, ww, sill, hh in
                                                          _openings(rng, length, floors, floor_h, door)])
    boxes.append(_box((x0, y0, base - 0.5), (x0 + w, y0 + d, base + 0.1)))        # floor
    boxes.append(_box((x0, y0, base + h), (x0 + w, y0 + d, base + h + 0.3)))      # roof
    for _ in range(int(rng.integers(0, 3))):                                         # furniture inside
        fx, fy = x0 + rng.uniform(1, w - 2), y0 + rng.uniform(1, d - 2)
        boxes.append(_box((fx, fy, base + 0.1), (fx + rng.uniform(0.5, 1.5), fy + rng.uniform(0.5, 1.0),
                                                base + 0.1 + rng.uniform(0.5, 1.8))))


def _car(boxes: list, rng: np.random.Generator, x: float, y: float, base: float, along_x: bool) -> None:
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
    ex, ey = (length, width) if along_x else (width, length)
    boxes.append(_box((x - ex / 2, y - ey / 2, base + 0.3), (x + ex / 2, y + ey / 2, base + 1.0)))
    cx, cy = (ex * 0.5, ey * 0.9) if along_x else (ex * 0.9, ey * 0.5)
    boxes.append(_box((x - cx / 2, y - cy / 2, base + 1.0), (x + cx / 2, y + cy / 2, base + rng.uniform(1.4, 1.6))))
    for sx in (-1, 1):
        for sy in (-1, 1):
            wx, wy = x + sx * (ex / 2 - 0.6 if along_x else ex / 2 - 0.15), y + sy * (ey / 2 - 0.15 if along_x else ey / 2 - 0.6)
            boxes.append(_box((wx - 0.3, wy - 0.12, base - 0.1), (wx + 0.3, wy + 0.12, base + 0.62)))


def city_block(seed: int, size: float = 60.0) -> World:
    """A street through a ``size`` x ``size`` m block: a road along x with kerbs and pavements,
    buildings on both sides, cars on the road, poles on the pavements and trees, on gently
    sloping ground. Deterministic in ``seed``."""
    rng = np.random.default_rng([seed, 7])
    slope = rng.uniform(-0.03, 0.03, 2)
    boxes: list[np.ndarray] = []
    cylinders, spheres = [], []
    h = lambda x, y: float(np.array([x, y]) @ slope)
    road = rng.uniform(7.0, 10.0)
    pave = rng.uniform(2.0, 4.0)
    for side in (-1, 1):                              # pavements: 0.15 m kerbs
        y0 = road / 2 if side > 0 else -road / 2 - pave
        boxes.append(_box((-size / 2, y0, h(0, y0) - 1.0 - abs(slope[0]) * size),
                          (size / 2, y0 + pave, h(0, y0) + 0.15 + abs(slope[0]) * size / 2)))
        x = -size / 2 + rng.uniform(0, 4)
        while x < size / 2 - 6:                       # buildings behind the pavement
            w, d = rng.uniform(6, 16), rng.uniform(6, 12)
            w = min(w, size / 2 - x)
            yb = road / 2 + pave + rng.uniform(0.5, 3) if side > 0 else -road / 2 - pave - rng.uniform(0.5, 3) - d
            if w > 4:
                _building(boxes, rng, x, yb, w, d, h(x + w / 2, yb + d / 2))
            x += w + rng.uniform(1, 6)
        for _ in range(int(rng.integers(2, 6))):      # poles and trees on the pavement
            px, py = rng.uniform(-size / 2 + 1, size / 2 - 1), side * (road / 2 + rng.uniform(0.4, pave - 0.4))
            base = h(px, py)
            if rng.random() < 0.5:
                top = base + rng.uniform(4, 8)
                cylinders.append((px, py, rng.uniform(0.08, 0.15), base - 0.5, top))
                boxes.append(_box((px - 0.3, py - 0.2, top - 0.3), (px + 0.3, py + 0.2, top)))
            else:
                trunk = base + rng.uniform(1.8, 3.0)
                cylinders.append((px, py, rng.uniform(0.12, 0.25), base - 0.5, trunk + 0.3))
                for _ in range(int(rng.integers(3, 7))):
                    spheres.append((px + rng.normal(0, 0.6), py + rng.normal(0, 0.6), trunk + rng.uniform(0.5, 1.8),
                                    rng.uniform(0.8, 1.6)))
    for _ in range(int(rng.integers(2, 8))):          # cars in two lanes
        lane = rng.choice([-1, 1]) * road / 4
        cx = rng.uniform(-size / 2 + 3, size / 2 - 3)
        _car(boxes, rng, cx, lane, h(cx, lane), True)
    bounds = np.array([[-size / 2, -size / 2, -2.0], [size / 2, size / 2, 20.0]])
    return World(np.array(boxes).reshape(-1, 2, 3), np.array(cylinders, dtype=np.float64).reshape(-1, 5),
                 np.array(spheres, dtype=np.float64).reshape(-1, 4), slope, bounds)


def room(seed: int) -> World:
    """A furnished room with a door and windows, walls 0.2 m thick and a ceiling, on flat ground,
    its floor centred on the origin. Deterministic in ``seed``."""
    rng = np.random.default_rng([seed, 11])
    w, d, h, t = rng.uniform(4, 8), rng.uniform(3, 6), rng.uniform(2.5, 3.2), 0.2
    boxes: list[np.ndarray] = []
    x0, y0 = -w / 2, -d / 2
    for axis, start, length, door in ((0, (x0 - t, y0 - t, 0), w + 2 * t, True), (0, (x0 - t, y0 + d, 0), w + 2 * t, False),
                                      (1, (x0 - t, y0, 0), d, False), (1, (x0 + w, y0, 0), d, False)):
        _wall(boxes, np.array(start, dtype=np.float64), axis, length, t, -0.2, h + 0.2,
              [(o, ww, sill + 0.2, hh) for o, ww, sill, hh in _openings(rng, length, 1, h, door)])
    boxes.append(_box((x0 - t, y0 - t, h), (x0 + w + t, y0 + d + t, h + t)))           # ceiling
    for _ in range(int(rng.integers(2, 6))):                                              # furniture
        kind = rng.choice(["table", "cabinet", "sofa"])
        fx, fy = rng.uniform(x0 + 0.3, x0 + w - 1.8), rng.uniform(y0 + 0.3, y0 + d - 1.3)
        if kind == "table":
            tw, td, th = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.8)
            boxes.append(_box((fx, fy, th - 0.04), (fx + tw, fy + td, th)))
            for lx in (fx + 0.03, fx + tw - 0.08):
                for ly in (fy + 0.03, fy + td - 0.08):
                    boxes.append(_box((lx, ly, 0.0), (lx + 0.05, ly + 0.05, th - 0.04)))
        elif kind == "cabinet":
            boxes.append(_box((fx, fy, 0.0), (fx + rng.uniform(0.4, 1.2), fy + rng.uniform(0.3, 0.6),
                                             rng.uniform(0.8, 2.0))))
        else:
            sw, sd = rng.uniform(1.4, 2.0), rng.uniform(0.7, 0.9)
            boxes.append(_box((fx, fy, 0.0), (fx + sw, fy + sd, 0.45)))
            boxes.append(_box((fx, fy + sd - 0.2, 0.45), (fx + sw, fy + sd, 0.85)))
    bounds = np.array([[x0 - 1, y0 - 1, -0.5], [x0 + w + 1, y0 + d + 1, h + 0.5]])
    return World(np.array(boxes).reshape(-1, 2, 3), np.zeros((0, 5)), np.zeros((0, 4)), np.zeros(2), bounds)
