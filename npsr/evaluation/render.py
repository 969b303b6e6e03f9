"""Headless pictures: the input points beside the mesh, drawn with Pillow (no display, no GPU)."""
from __future__ import annotations

import io

import numpy as np
import trimesh
from PIL import Image, ImageDraw

_VIEW = np.array([[0.7071, 0.0, -0.7071], [-0.4082, 0.8165, -0.4082], [0.5774, 0.4082 * 1.414, 0.5774]])


def z_up_view(azimuth: float = 30.0, elevation: float = 35.0) -> np.ndarray:
    """(3, 3) rows screen x, screen y, depth for data with z up, seen from ``azimuth`` degrees
    round the z axis and ``elevation`` degrees above the horizon."""
    a, e = np.deg2rad(azimuth), np.deg2rad(elevation)
    towards = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])  # to the viewer
    right = np.cross([0.0, 0.0, 1.0], towards)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(towards, right), towards])


def _view(view: np.ndarray | None = None) -> np.ndarray:
    # rows: screen x, screen y, depth (towards the viewer); an orthonormal basis
    q, _ = np.linalg.qr((_VIEW if view is None else np.asarray(view, dtype=np.float64)).T)
    r = q.T
    return r if np.linalg.det(r) > 0 else r * np.array([[1], [1], [-1]])


def _project(v: np.ndarray, center: np.ndarray, scale: float, size: int, view: np.ndarray | None = None) -> np.ndarray:
    p = (v - center) @ _view(view).T
    out = np.empty_like(p)
    out[:, 0] = size / 2 + p[:, 0] * scale
    out[:, 1] = size / 2 - p[:, 1] * scale
    out[:, 2] = p[:, 2]
    return out


def render_points(points: np.ndarray, center, scale, size: int, view: np.ndarray | None = None) -> Image.Image:
    """The points as dots shaded by depth; ``view``: (3, 3) rows screen x, screen y, depth (default: a fixed
    oblique view with y up)."""
    img = Image.new("RGB", (size, size), "white")
    d = ImageDraw.Draw(img)
    p = _project(points, center, scale, size, view)
    order = np.argsort(p[:, 2])
    z = (p[:, 2] - p[:, 2].min()) / max(np.ptp(p[:, 2]), 1e-9)
    for i in order:
        c = int(40 + 140 * (1 - z[i]))
        d.ellipse([p[i, 0] - 1.2, p[i, 1] - 1.2, p[i, 0] + 1.2, p[i, 1] + 1.2], fill=(c, c, 255))
    return img


def render_mesh(mesh: trimesh.Trimesh, center, scale, size: int, view: np.ndarray | None = None) -> Image.Image:
    """The mesh flat-shaded, painter's order; ``view`` as for ``render_points``."""
    img = Image.new("RGB", (size, size), "white")
    d = ImageDraw.Draw(img)
    v = _project(mesh.vertices, center, scale, size, view)
    tri = v[mesh.faces]
    normals = mesh.face_normals @ _view(view).T
    light = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    shade = np.clip(np.abs(normals @ light), 0, 1)
    for i in np.argsort(tri[:, :, 2].mean(axis=1)):
        c = int(60 + 180 * shade[i])
        d.polygon([tuple(tri[i, 0, :2]), tuple(tri[i, 1, :2]), tuple(tri[i, 2, :2])], fill=(c, int(c * 0.9), int(c * 0.75)))
    return img


def strip_png(panels: list[tuple[str, Image.Image]], colors: int | None = None) -> bytes:
    """PNG bytes of equal square panels side by side, each labelled at its top left; ``colors``: a
    palette of that many colours (no dithering: about a third of the bytes of a shaded render)."""
    size = panels[0][1].size[1]
    img = Image.new("RGB", (size * len(panels), size), "white")
    for i, (text, panel) in enumerate(panels):
        img.paste(panel, (i * size, 0))
        ImageDraw.Draw(img).text((i * size + 6, 6), text, fill="black")
    if colors is not None:
        img = img.quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=colors is not None)
    return buf.getvalue()


def side_by_side(points: np.ndarray, mesh: trimesh.Trimesh, size: int = 512) -> bytes:
    """PNG bytes: the points (left) and the mesh (right), same view and scale."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    center = (lo + hi) / 2
    scale = 0.8 * size / max(float(np.linalg.norm(hi - lo)), 1e-9)
    return strip_png([(f"input: {len(points)} points", render_points(points, center, scale, size)),
                      (f"npsr mesh: {len(mesh.faces)} triangles", render_mesh(mesh, center, scale, size))])
