"""The user-facing API: oriented points in, watertight mesh out.

>>> rec = Reconstructor.load()                     # the shipped model, CPU or CUDA
>>> mesh = rec.reconstruct(points, normals, 128)   # trimesh.Trimesh in the input's coordinates
>>> occ = rec.occupancy(points_t, normals_t, 64)   # differentiable torch tensor (64, 64, 64)
"""
from __future__ import annotations

import math
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import trimesh

from npsr.common.bounds import drop_strays, far_points, stray_note
from npsr.common.checks import check_cloud, check_number, check_resolution
from npsr.common.defaults import RESOLUTION, THRESHOLDS
from npsr.field.denoise import DENOISE_ITERATIONS, denoise
from npsr.errors import NpsrError, OpenCloudWarning
from npsr.meshing.extract import extract_mesh
from npsr.field.discs import disc_radius
from npsr.models.features import AREA_STRAY, make_inputs, shared_neighbours, smoothing, splatted
from npsr.models.fno import FNO3d
from npsr.field.grid import UnitBox, normalize_torch
from npsr.field.merge import merge_dense
from npsr.io import cloud_of
from npsr.normals.orientation import PART_K, fix_inverted
from npsr.field.poisson import dpsr
from npsr.common.progress import quiet
from npsr.meshing.refine import REACH_FLOOR, refine_vertices
from npsr.common.threads import limited_threads
from npsr.common.defaults import AUTO_TRIM
from npsr.meshing.trim import OPEN_SHARE, open_mesh, trim_faces, unsupported_share
from npsr.meshing.closed import refuse_closed_object
from npsr.models.weights import load_model


def _device(device) -> torch.device:
    """``device``: None (CUDA if present, else the CPU), "cpu", "cuda", "cuda:N" or such a
    ``torch.device``; anything else (meta, mps, a typo) is an NpsrError naming ``device``."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not isinstance(device, (str, torch.device)):
        raise NpsrError(f"`device` must be cpu or cuda (or cuda:N), got {device!r}")
    try:
        d = torch.device(device)
    except (RuntimeError, ValueError):
        raise NpsrError(f"`device` must be cpu or cuda (or cuda:N), got {device!r}") from None
    if d.type not in ("cpu", "cuda"):
        raise NpsrError(f"`device` must be cpu or cuda (or cuda:N), got {device!r}: npsr runs on the CPU or on CUDA")
    if d.type == "cuda" and not torch.cuda.is_available():
        raise NpsrError("device cuda was asked for, but no CUDA device is available")
    if d.type == "cuda" and d.index is not None and d.index >= torch.cuda.device_count():
        raise NpsrError(f"`device` {device!r}: there are only {torch.cuda.device_count()} CUDA devices")
    return d


def _point_count(points) -> int:
    """How many points an array, tensor or list holds (0 where that is not known before reading it)."""
    if isinstance(points, (np.ndarray, torch.Tensor)) and points.ndim >= 1:
        return int(points.shape[0])
    return len(points) if isinstance(points, (list, tuple)) else 0


class GridMethod:
    """A method with a field on the grid (npsr and DPSR; ``methods.FieldMethod``): validation,
    normalisation, the orientation check, denoising and meshing in input coordinates."""

    name = "method"
    device = torch.device("cpu")
    extent = 0.8
    max_memory: float | None = None  # GiB; None: $NPSR_MEMORY_BUDGET, else the memory available now
    shipped: str | None = None  # the shipped model these are ("object", "scene"; ``Reconstructor.load``), None for others
    denoise: int = 0  # passes of ``denoise.denoise`` on the normalised cloud before the field
    fix_orientation: bool = True  # negate (with a warning) the normals of parts that point inwards
    threads: int | str | None = "auto"  # torch threads for reconstruct ("auto": threads.free_cores; None: untouched)
    area_k: int = 0  # > 0: normals weighted by their points' areas from this many neighbours (features.point_areas)
    refine: bool = True  # move the mesh's vertices onto the points' tangent planes (refine.refine_vertices)
    disc: float = 0.0  # > 0: the field and the refinement read tangent discs of this x each point's spacing (npsr.field.discs)

    def field(self, p: torch.Tensor, n: torch.Tensor, resolution: int, sigma: float | None = None,
              neighbours: np.ndarray | None = None) -> torch.Tensor:
        """The (1, r, r, r) field of (N, 3) box-unit points and unit normals as they are (no orientation
        check, no denoising), smoothed by ``sigma`` box units (default: ``cloud_sigma`` of these points).
        ``neighbours``: the points' (N, >= 2 area_k + 1) ``knn.neighbours``, for the area weights."""
        raise NotImplementedError

    def fields(self, clouds: list[tuple[torch.Tensor, torch.Tensor]], resolution: int, sigma: float,
               stage: Callable[[str], None] = quiet) -> torch.Tensor:
        """(B, r, r, r) fields of B clouds of (N_i, 3) box-unit points and unit normals, each as ``field``
        with the smoothing ``sigma``, in one pass where the method can (a scene's windows, batched);
        ``stage`` is told "windows" while the inputs are made and "network" while the fields are solved."""
        stage("network")
        return torch.cat([self.field(p, n, resolution, sigma) for p, n in clouds])

    def cloud_sigma(self, p, resolution: int) -> float:
        """This method's rasteriser smoothing, box units, for (N, 3) box-unit points at grid size ``resolution``."""
        return smoothing(p, resolution, self.sigma, self.sigma_voxels, self.sigma_noise)

    def level(self, field: np.ndarray, threshold: str) -> float | None:
        """The level to cut ``field`` at, or None to let ``extract.threshold`` choose by ``threshold``."""
        return None

    def _check_resolution(self, resolution, autograd: bool = False, points: int = 0, name: str = "resolution") -> int:
        return check_resolution(resolution, width=0, proj_hidden=0, in_channels=1, budget=self.max_memory, points=points,
                                name=name)

    def check_grid(self, resolution: int, points: int = 0, name: str = "resolution") -> int:
        """Refuse (NpsrError naming ``name``) a resolution that is not a positive multiple of 8, or whose
        grid with ``points`` points would not fit in the memory budget (``max_memory``), before any work."""
        return self._check_resolution(resolution, points=points, name=name)

    def _solve(self, p: torch.Tensor, n: torch.Tensor, resolution: int, progress: Callable[[str], None],
               neighbours: np.ndarray | None = None) -> torch.Tensor:
        """``field`` with the stages named to ``progress``."""
        progress("field")
        return self.field(p, n, resolution, neighbours=neighbours)

    def _prepare(self, points, normals, resolution: int, progress: Callable[[str], None] = quiet,
                 fix_orientation: bool | None = None) -> tuple[UnitBox, torch.Tensor, torch.Tensor, np.ndarray | None]:
        """A cloud (``io.cloud_of``) -> (the box map, (N, 3) float32 box-unit points, (N, 3) unit normals)
        on the device, and the (N, K) ``knn.neighbours`` of the points before denoising (None when no
        stage needs them); a cloud denser than the ``resolution`` grid can use is merged (``merge``).
        ``fix_orientation``: None for the method's own setting. A few stray points far from the rest
        are dropped with a warning (``bounds.far_points``), and the shipped scene model refuses a
        closed object (``closed.closed_object``), before any of it."""
        fix = self.fix_orientation if fix_orientation is None else fix_orientation
        p64, n64 = check_cloud(*cloud_of(points, normals, fix_orientation=fix))
        p64, n64 = drop_strays(p64, n64)
        if self.shipped == "scene":
            refuse_closed_object(p64, n64)
        box = UnitBox.fit(p64, self.extent)
        pb, n64 = merge_dense(box.forward(p64), n64, resolution)
        if len(pb) < len(p64):
            p64 = box.inverse(pb)
        p = torch.as_tensor(pb, dtype=torch.float32, device=self.device)
        # one neighbour query for the orientation check, the denoising, the area weights and the cloud channels
        idx = (shared_neighbours(p.cpu().double().numpy(), self.area_k, at_least=PART_K + 1)
               if fix or self.denoise > 0 or self.area_k else None)
        if fix:
            n64, flipped, total = fix_inverted(p64, n64, neighbours=idx)
            if flipped:
                warnings.warn(f"the normals of {flipped} of {total} connected parts pointed inwards and were "
                              "flipped (`fix_orientation=False` keeps them)", stacklevel=3)
        n = torch.as_tensor(n64, dtype=torch.float32, device=self.device)
        progress("denoise")
        return box, denoise(p, n, self.denoise, neighbours=idx), n, idx

    def occupancy(self, points, normals, resolution: int = 64) -> torch.Tensor:
        """The (resolution,)*3 field over the cloud's padded bounding box: for npsr the occupancy,
        1 inside and 0 outside, clamped to [0, 1] (the network's own output overshoots by a few
        hundredths near the surface; meshing reads it unclamped); for DPSR the indicator,
        positive inside, 0 at the points, unit RMS.

        Tensors keep their autograd graph: the result is differentiable with respect to
        both ``points`` (N, 3) and ``normals`` (N, 3), with zero gradient where the clamp holds
        the occupancy at 0 or 1. Arrays are accepted too. A batch, as (B, N, 3) tensors or as
        lists of B (N_i, 3) tensors, gives (B, resolution, resolution, resolution), each cloud in
        its own box. Every cloud is checked as ``reconstruct`` checks it (NpsrError naming
        ``points`` or ``normals``), and a few stray points far from the rest are dropped with a
        warning (``bounds.far_points``).
        """
        r = self._check_resolution(resolution, autograd=torch.is_grad_enabled())
        batched = isinstance(points, (list, tuple)) and isinstance(normals, (list, tuple))
        if isinstance(points, torch.Tensor) and isinstance(normals, torch.Tensor) and points.dim() == 3:
            if points.shape != normals.shape or len(points) == 0:
                raise NpsrError(f"points and normals must both be (B, N, 3), got {tuple(points.shape)} and {tuple(normals.shape)}")
            batched = True
        if batched:
            if len(points) != len(normals) or len(points) == 0:
                raise NpsrError(f"a batch needs as many clouds of normals as of points, at least one; got {len(points)} and {len(normals)}")
            return torch.stack([self.occupancy(p, n, r) for p, n in zip(points, normals)])
        if isinstance(points, torch.Tensor) and isinstance(normals, torch.Tensor):
            if points.shape != normals.shape or points.dim() != 2 or points.shape[1] != 3:
                raise NpsrError(f"points and normals must both be (N, 3), got {tuple(points.shape)} and {tuple(normals.shape)}")
            points, normals = self._checked_tensors(points, normals)
            dtype = self._field_dtype(points, normals)
            n = normals.to(self.device, dtype)
            n = torch.nn.functional.normalize(n / n.abs().amax(dim=1, keepdim=True), dim=1)  # scaled first: no overflow
            p, idx = denoise(normalize_torch(points.to(self.device, dtype), self.extent), n, self.denoise), None
        else:
            _, p, n, idx = self._prepare(points, normals, r)
        return self._as_occupancy(self.field(p, n, r, neighbours=idx)[0])

    def _as_occupancy(self, field: torch.Tensor) -> torch.Tensor:
        """What ``occupancy`` returns of this method's raw ``field``: the field itself (DPSR's indicator)."""
        return field

    def _checked_tensors(self, points: torch.Tensor, normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3) tensors checked as ``reconstruct`` checks a cloud (``checks.check_cloud`` on their
        values), without their stray points (``bounds.far_points``, with a warning); the graph is kept."""
        for name, t in (("points", points), ("normals", normals)):
            if t.device.type == "meta":
                raise NpsrError(f"`{name}` is a meta tensor, which holds no values: make it on the cpu or cuda")
            if t.dtype == torch.bool or t.dtype.is_complex:
                raise NpsrError(f"`{name}` must hold real numbers, got a tensor of {t.dtype}")
        p64, n64 = check_cloud(points, normals)
        far = far_points(p64)
        if far.any():
            warnings.warn(stray_note(int(far.sum()), len(p64)), stacklevel=4)
            keep = torch.as_tensor(~far, device=points.device)
            points, normals, p64, n64 = points[keep], normals[keep.to(normals.device)], p64[~far], n64[~far]
        if self.shipped == "scene":
            refuse_closed_object(p64, n64)
        return points, normals

    def _field_dtype(self, points: torch.Tensor, normals: torch.Tensor) -> torch.dtype:
        """The dtype ``occupancy`` computes tensors in: their common one, float32 unless both are float64."""
        common = torch.promote_types(points.dtype, normals.dtype)
        return common if common == torch.float64 else torch.float32

    def reconstruct(self, points, normals=None, resolution: int = RESOLUTION, threshold: str = THRESHOLDS[0],
                    progress: Callable[[str], None] | None = None, trim: float | str | None = None,
                    fix_orientation: bool | None = None) -> trimesh.Trimesh:
        """Watertight mesh of an oriented cloud, in the input's coordinates.

        ``points`` is an (N, 3) array with (N, 3) ``normals``, or a ``trimesh.Trimesh`` (sampled by
        area), a ``trimesh.PointCloud`` or an Open3D ``PointCloud`` with normals (``io.cloud_of``).
        Parts whose normals point inwards, and mesh bodies wound inside-out, are flipped with a
        warning unless ``fix_orientation`` is False (default None: the method's own
        ``fix_orientation`` attribute, True unless set).

        ``threshold``: where to cut the field (``extract.threshold``): "points" (default: through the
        input points), "otsu" (the paper), "iso" or "mean".

        ``progress``: called with each stage's name as it starts ("normals", "denoise", "field",
        "network", "mesh"; ``progress.Stages`` draws them).

        ``trim``: drop the faces farther than this many voxels from every point, for an open surface
        (``npsr.meshing.trim``); the mesh then carries the vertex attribute ``point_distance`` (voxels).
        "auto": the same at ``AUTO_TRIM`` voxels where the cloud looks open (over ``trim.OPEN_SHARE`` of
        the closed mesh's area far from every point: a single scan, a patch), with a warning that says so;
        a closed cloud's mesh stays closed. None (the default): closed, with a warning where it looks open.
        """
        progress = quiet if progress is None else progress
        r = self._check_resolution(resolution, points=_point_count(points))
        if trim is not None and not (isinstance(trim, str) and trim == "auto"):
            check_number("trim", trim, 0.0, low_open=True)
        if threshold not in THRESHOLDS:
            raise NpsrError(f"threshold must be one of {', '.join(THRESHOLDS)}, got {threshold!r}")
        if fix_orientation is not None and not isinstance(fix_orientation, bool):
            raise NpsrError(f"fix_orientation must be True, False or None, got {fix_orientation!r}")
        with limited_threads(self.threads):
            return self._reconstruct(points, normals, r, threshold, progress, trim, fix_orientation)

    def _reconstruct(self, points, normals, r: int, threshold: str, progress: Callable[[str], None],
                     trim: float | None = None, fix_orientation: bool | None = None) -> trimesh.Trimesh:
        progress("normals")
        box, p, n, idx = self._prepare(points, normals, r, progress, fix_orientation)
        with torch.inference_mode():
            field = self._solve(p, n, r, progress, idx)[0].float().cpu().numpy()
        progress("mesh")
        p32, n32 = p.cpu().numpy(), n.cpu().numpy()  # one host copy for the level, the refinement and the trim
        try:
            mesh = extract_mesh(field, level=self.level(field, threshold), method=threshold, points=p32, normals=n32)
        except ValueError as e:
            raise NpsrError(f"no surface found: {e}") from None
        p64 = p32.astype(np.float64)
        if self.refine:
            # with discs, the vertex's distance to a point is to its disc: between sparse points, planes within reach
            radius = disc_radius(torch.as_tensor(p64), self.disc, idx, self.cloud_sigma(p, r)).numpy() if self.disc else None
            mesh = refine_vertices(mesh, p64, n32.astype(np.float64), max(1.0 / r, REACH_FLOOR), neighbours=idx,
                                   radius=radius)
        auto = isinstance(trim, str)
        if trim is not None and not auto:
            mesh = open_mesh(mesh, p64, 1.0 / r, trim)
            if not len(mesh.faces):
                raise NpsrError(f"no surface within trim = {trim:g} voxels of the points")
        elif (share := unsupported_share(mesh.vertices, mesh.faces, p64, 1.0 / r)) > OPEN_SHARE and auto:
            # within AUTO_TRIM voxels of the points as given (before the denoising moved them) and as denoised
            given, _ = cloud_of(points, normals, fix_orientation=False)
            if isinstance(given, (np.ndarray, torch.Tensor)):
                v, f, _ = trim_faces(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                                     box.forward(np.asarray(given, dtype=np.float64)), 1.0 / r, AUTO_TRIM)
                mesh = trimesh.Trimesh(v, f, process=False)
            mesh = open_mesh(mesh, p64, 1.0 / r, AUTO_TRIM)
            warnings.warn(f"the cloud looks open ({share:.0%} of its closed mesh lay far from every point): kept only the "
                          f"surface within {AUTO_TRIM:g} voxels of the points; `closed` keeps the closed mesh",
                          OpenCloudWarning, stacklevel=3)
        elif share > OPEN_SHARE:
            warnings.warn(f"{share:.0%} of the mesh's area lies far from every point: the cloud looks open "
                          "(a single scan, a patch or a cut), or its normals point inwards; the closed mesh caps it, "
                          "and `trim=3` keeps only the surfaces the points support", OpenCloudWarning, stacklevel=3)
        mesh.vertices = box.inverse(mesh.vertices)
        return mesh


class Reconstructor(GridMethod):
    """Neural Poisson Surface Reconstruction with a trained FNO."""

    name = "npsr"

    def __init__(self, model: FNO3d, device: torch.device | str = "cpu", denoise: int = DENOISE_ITERATIONS):
        if not isinstance(model, FNO3d):
            raise NpsrError(f"`model` must be an npsr FNO3d (Reconstructor.load reads one from weights), got {type(model).__name__}")
        self.device = _device(device)
        self.model = model.to(self.device).eval()
        self.cfg = model.cfg
        self.extent = model.cfg.extent
        self.sigma, self.sigma_voxels, self.sigma_noise = model.cfg.sigma, model.cfg.sigma_voxels, model.cfg.sigma_noise
        self.denoise = denoise
        self.area_k = model.cfg.area_k

    @property
    def disc(self) -> float:
        """The tangent discs' scale of the field this model reads (``cfg.disc``), for the refinement too."""
        return self.cfg.disc

    @classmethod
    def load(cls, weights: str | Path | None = None, device: str | torch.device | None = None,
             denoise: int = DENOISE_ITERATIONS, model: str = "object") -> "Reconstructor":
        """Load weights (default: the shipped ``model``, "object" or "scene", the latter for
        ``scene.reconstruct_scene``) onto a device (default: CUDA if present). ``denoise``: passes
        of ``denoise.denoise`` (points moved along their normals) before the field; 0 feeds the
        cloud as it is."""
        from npsr.models.weights import shipped_weights_path
        d = _device(device)
        rec = cls(load_model(weights if weights is not None else shipped_weights_path(model), d), d, denoise)
        rec.shipped = model if weights is None else None
        return rec

    def _check_resolution(self, resolution, autograd: bool = False, points: int = 0, name: str = "resolution") -> int:
        return check_resolution(resolution, self.cfg.width, self.cfg.proj_hidden, self.cfg.in_channels,
                                budget=self.max_memory, autograd=autograd, points=points, name=name)

    def _field_dtype(self, points: torch.Tensor, normals: torch.Tensor) -> torch.dtype:
        return next(self.model.parameters()).dtype  # the model's: float64 tensors into float32 weights work too

    def _as_occupancy(self, field: torch.Tensor) -> torch.Tensor:
        """The network's occupancy clamped to [0, 1]: its gradient passes where it lies inside."""
        return field.clamp(0.0, 1.0)

    def field(self, p: torch.Tensor, n: torch.Tensor, resolution: int, sigma: float | None = None,
              neighbours: np.ndarray | None = None) -> torch.Tensor:
        cfg = self.cfg if sigma is None else replace(self.cfg, sigma=sigma, sigma_voxels=0.0, sigma_noise=0.0)
        return self.model(make_inputs(p, n, resolution, cfg, neighbours=neighbours))

    def fields(self, clouds: list[tuple[torch.Tensor, torch.Tensor]], resolution: int, sigma: float,
               stage: Callable[[str], None] = quiet) -> torch.Tensor:
        stage("windows")
        cfg = replace(self.cfg, sigma=sigma, sigma_voxels=0.0, sigma_noise=0.0)
        x = torch.cat([make_inputs(p, n, resolution, cfg) for p, n in clouds])
        stage("network")
        return self.model(x)

    def _solve(self, p: torch.Tensor, n: torch.Tensor, resolution: int, progress: Callable[[str], None],
               neighbours: np.ndarray | None = None) -> torch.Tensor:
        progress("field")
        x = make_inputs(p, n, resolution, self.cfg, neighbours=neighbours)
        progress("network")
        return self.model(x)


class DPSR(GridMethod):
    """The classical spectral Poisson solver on the same rasteriser (the physics-only baseline).

    Smoothing as for a model (``features.smoothing``): max(sigma, sigma_voxels / n, sigma_noise * noise).
    The default is Shape As Points' own setting: its spectral Gaussian ``exp(-0.5 (2 sig |k| / n)^2)``
    with sig = 2 is one spatial Gaussian of 2 / pi = 0.64 voxel at every grid size; the rasteriser
    smooths twice (before and after the divergence), so each pass gets sqrt(2) / pi = 0.45 voxel.
    """

    name = "dpsr"
    SAP_SIGMA_VOXELS = math.sqrt(2.0) / math.pi

    def __init__(self, sigma: float = 0.0, extent: float = 0.8, device: str | torch.device = "cpu",
                 sigma_voxels: float = SAP_SIGMA_VOXELS, sigma_noise: float = 0.0, denoise: int = 0, area_k: int = 0,
                 area_far: float = AREA_STRAY, refine: bool = True, disc: float = 0.0):
        self.sigma, self.sigma_voxels, self.sigma_noise = sigma, sigma_voxels, sigma_noise
        self.disc = disc  # > 0: tangent discs of this x each point's spacing (npsr.field.discs), as a model may ask
        self.refine = refine  # False: the vertices where marching cubes puts them (Shape As Points' own output)
        self.area_k = area_k  # > 0: normals weighted by their points' areas (features.point_areas), as a model may ask
        self.area_far = area_far  # ... and their stray rule (features.point_areas' far)
        self.denoise = denoise
        self.extent = extent
        self.device = _device(device)  # cuda without CUDA: one NpsrError now, not torch's error mid-run

    @classmethod
    def like(cls, cfg, device: str | torch.device = "cpu", denoise: int = 0) -> "DPSR":
        """The solver on exactly the field a model with config ``cfg`` reads (same smoothing rule),
        after ``denoise`` passes of denoising."""
        return cls(cfg.sigma, cfg.extent, device, cfg.sigma_voxels, cfg.sigma_noise, denoise, cfg.area_k, cfg.area_far,
                   disc=cfg.disc)

    def field(self, p: torch.Tensor, n: torch.Tensor, resolution: int, sigma: float | None = None,
              neighbours: np.ndarray | None = None) -> torch.Tensor:
        sigma = self.cloud_sigma(p, resolution) if sigma is None else sigma
        return dpsr(*splatted(p, n, self.area_k, self.area_far, self.disc, neighbours, sigma), resolution, sigma)

    def level(self, field: np.ndarray, threshold: str) -> float | None:
        return 0.0  # the indicator is shifted so that the input points sit on its 0 level
