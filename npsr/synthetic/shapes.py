"""A procedural shape generator: signed distance functions composed at random.

Everything it makes is the project's own and redistributable, so the default model
is trained on it. A shape is a union of 1-4 primitives (spheres, ellipsoids, rounded
boxes, cylinders, capsules, tori, thin plates and rods, smooth blobs), minus 0-2
cutters (through-holes, slots, pockets), each randomly rotated, scaled and placed.
Seeds from ``WALLED_SEED0`` on make thin-walled parts instead (``random_walled_shape``):
shells of boxes, cylinders and spheres, mostly opened on one side (trays, cups, tubes),
some with ribs, which the CSG shapes above hardly ever make.

SDFs take points (M, 3) and return (M,) distances: negative inside. Compositions are
not exact distances, but their sign is exact and their magnitude is close near the
surface, which is all the occupancy ramp and marching cubes need.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

SDF = Callable[[np.ndarray], np.ndarray]
WALLED_SEED0 = 20_000_000  # generated seeds from here on are thin-walled parts (random_walled_shape)


def sphere(r: float) -> SDF:
    return lambda p: np.linalg.norm(p, axis=1) - r


def ellipsoid(radii: np.ndarray) -> SDF:
    def f(p):
        k0 = np.linalg.norm(p / radii, axis=1)
        k1 = np.linalg.norm(p / radii ** 2, axis=1)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)
    return f


def box(half: np.ndarray, rounding: float = 0.0) -> SDF:
    def f(p):
        q = np.abs(p) - (half - rounding)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - rounding
    return f


def cylinder(r: float, half_h: float) -> SDF:
    def f(p):
        d = np.stack([np.linalg.norm(p[:, :2], axis=1) - r, np.abs(p[:, 2]) - half_h], axis=1)
        return np.minimum(d.max(axis=1), 0) + np.linalg.norm(np.maximum(d, 0), axis=1)
    return f


def capsule(half_h: float, r: float) -> SDF:
    def f(p):
        q = p.copy()
        q[:, 2] = p[:, 2] - np.clip(p[:, 2], -half_h, half_h)
        return np.linalg.norm(q, axis=1) - r
    return f


def torus(big_r: float, small_r: float) -> SDF:
    def f(p):
        q = np.stack([np.linalg.norm(p[:, :2], axis=1) - big_r, p[:, 2]], axis=1)
        return np.linalg.norm(q, axis=1) - small_r
    return f


def transformed(f: SDF, rotation: np.ndarray, offset: np.ndarray, scale: float = 1.0) -> SDF:
    """Shape f rotated by the (3, 3) matrix, scaled by ``scale`` and moved to ``offset``."""
    return lambda p: f(((p - offset) @ rotation) / scale) * scale


def union(*fs: SDF) -> SDF:
    return lambda p: np.min(np.stack([f(p) for f in fs]), axis=0)


def smooth_union(k: float, *fs: SDF) -> SDF:
    """Polynomial smooth minimum: blobs that flow into each other over a width k."""
    def f(p):
        d = fs[0](p)
        for g in fs[1:]:
            e = g(p)
            h = np.clip(0.5 + 0.5 * (e - d) / k, 0, 1)
            d = e * (1 - h) + d * h - k * h * (1 - h)
        return d
    return f


def difference(a: SDF, *cutters: SDF) -> SDF:
    return lambda p: np.max(np.stack([a(p)] + [-c(p) for c in cutters]), axis=0)


@dataclass
class ShapeSpec:
    """A generated shape: its SDF in the [-1, 1]^3 frame and a short description."""

    sdf: SDF
    description: str


def _primitive(rng: np.random.Generator) -> tuple[SDF, str]:
    kind = rng.choice(["sphere", "ellipsoid", "box", "cylinder", "capsule", "torus", "plate", "rod", "blob"],
                      p=[0.08, 0.12, 0.18, 0.14, 0.1, 0.1, 0.12, 0.08, 0.08])
    s = rng.uniform(0.25, 0.6)
    if kind == "sphere":
        f = sphere(s)
    elif kind == "ellipsoid":
        f = ellipsoid(s * rng.uniform(0.3, 1.0, 3))
    elif kind == "box":
        half = s * rng.uniform(0.3, 1.0, 3)
        f = box(half, rounding=rng.uniform(0, 0.5) * half.min())
    elif kind == "cylinder":
        f = cylinder(s * rng.uniform(0.2, 0.8), s * rng.uniform(0.3, 1.0))
    elif kind == "capsule":
        f = capsule(s * rng.uniform(0.2, 1.0), s * rng.uniform(0.15, 0.5))
    elif kind == "torus":
        big = s * rng.uniform(0.5, 0.9)
        f = torus(big, big * rng.uniform(0.15, 0.5))
    elif kind == "plate":  # thin plate: one half-extent 0.02-0.06
        half = np.array([s * rng.uniform(0.5, 1.0), s * rng.uniform(0.3, 1.0), rng.uniform(0.02, 0.06)])
        f = box(half, rounding=rng.uniform(0, 0.5) * half[2])
    elif kind == "rod":  # thin rod: radius 0.02-0.06
        f = capsule(s * rng.uniform(0.6, 1.2), rng.uniform(0.025, 0.06))
    else:  # blob: smooth union of a few spheres
        parts = [transformed(sphere(s * rng.uniform(0.25, 0.55)), np.eye(3), rng.uniform(-0.6, 0.6, 3) * s)
                 for _ in range(rng.integers(2, 6))]
        f = smooth_union(rng.uniform(0.05, 0.2), *parts)
    return f, str(kind)


def _cutter(rng: np.random.Generator, scale: float) -> tuple[SDF, str]:
    kind = rng.choice(["hole", "slot", "pocket", "sphere"])
    if kind == "hole":  # long cylinder: a through-hole or a handle
        f = cylinder(scale * rng.uniform(0.05, 0.25), 2.0)
    elif kind == "slot":
        f = box(np.array([scale * rng.uniform(0.05, 0.2), scale * rng.uniform(0.2, 0.6), 2.0]))
    elif kind == "pocket":
        f = box(scale * rng.uniform(0.1, 0.4, 3), rounding=0.01)
    else:
        f = sphere(scale * rng.uniform(0.1, 0.4))
    return f, str(kind)


def random_shape(rng: np.random.Generator) -> ShapeSpec:
    """One random shape inside roughly [-0.9, 0.9]^3."""
    parts, names = [], []
    for _ in range(int(rng.choice([1, 2, 3, 4], p=[0.3, 0.3, 0.25, 0.15]))):
        f, name = _primitive(rng)
        rot = Rotation.random(random_state=rng).as_matrix()
        parts.append(transformed(f, rot, rng.uniform(-0.3, 0.3, 3)))
        names.append(name)
    body = union(*parts) if len(parts) > 1 else parts[0]
    if rng.random() < 0.25 and len(parts) > 1:
        body = smooth_union(rng.uniform(0.03, 0.12), *parts)
        names.insert(0, "smooth")
    cuts = []
    for _ in range(int(rng.choice([0, 1, 2], p=[0.5, 0.35, 0.15]))):
        f, name = _cutter(rng, 0.6)
        rot = Rotation.random(random_state=rng).as_matrix()
        cuts.append(transformed(f, rot, rng.uniform(-0.3, 0.3, 3)))
        names.append("-" + name)
    if cuts:
        body = difference(body, *cuts)
    domain = box(np.full(3, 0.95))
    sdf = difference(body, lambda p: -domain(p))  # intersect with the domain, so every shape is closed
    return ShapeSpec(sdf=sdf, description="+".join(names))


def random_walled_shape(rng: np.random.Generator) -> ShapeSpec:
    """One random thin-walled part inside roughly [-0.9, 0.9]^3: the shell (wall 0.03-0.12 of
    this frame) of a rounded box, a cylinder or a sphere, opened by a half-space with
    probability 0.75, with up to two ribs across the inside."""
    kind = str(rng.choice(["box", "cylinder", "sphere"], p=[0.55, 0.3, 0.15]))
    s = rng.uniform(0.45, 0.75)
    if kind == "box":
        half = s * rng.uniform(0.35, 1.0, 3)
        outer = box(half, rounding=rng.uniform(0, 0.3) * half.min())
        extent = half
    elif kind == "cylinder":
        r, h = s * rng.uniform(0.35, 1.0), s * rng.uniform(0.3, 1.0)
        outer, extent = cylinder(r, h), np.array([r, r, h])
    else:
        outer, extent = sphere(s), np.full(3, s)
    t = rng.uniform(0.03, 0.12)
    t = min(t, 0.45 * float(extent.min()))

    def shell(p, outer=outer, t=t):
        d = outer(p)
        return np.maximum(d, -(d + t))

    parts, names = [shell], [f"{kind}-shell"]
    for _ in range(int(rng.choice([0, 1, 2], p=[0.6, 0.25, 0.15]))):  # ribs: plates across the inside
        axis = int(rng.integers(2))
        half = extent.copy()
        half[axis] = rng.uniform(0.5, 1.0) * t / 2
        offset = np.zeros(3)
        offset[axis] = rng.uniform(-0.6, 0.6) * extent[axis]
        rib = transformed(box(half), np.eye(3), offset)
        parts.append(lambda p, rib=rib, outer=outer: np.maximum(rib(p), outer(p)))
        names.append("rib")
    body = union(*parts) if len(parts) > 1 else shell
    if rng.random() < 0.75:  # open one side: cut away z above a height inside the top wall
        cut = extent[2] - t - rng.uniform(0, 0.5) * extent[2]
        body = (lambda p, body=body, cut=cut: np.maximum(body(p), p[:, 2] - cut))
        names.append("open")
    rot = Rotation.random(random_state=rng).as_matrix()
    body = transformed(body, rot, rng.uniform(-0.1, 0.1, 3))
    domain = box(np.full(3, 0.95))
    sdf = difference(body, lambda p: -domain(p))
    return ShapeSpec(sdf=sdf, description="+".join(names))


def random_spec(seed: int, rng: np.random.Generator) -> ShapeSpec:
    """The family a generated seed belongs to, drawn from ``rng``: thin-walled parts from ``WALLED_SEED0``,
    CSG shapes below."""
    return random_walled_shape(rng) if seed >= WALLED_SEED0 else random_shape(rng)
