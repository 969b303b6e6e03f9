"""The whole of ``npsr reconstruct`` as one function: a cloud or mesh file in, a watertight mesh out.

>>> mesh = reconstruct_file("bunny.ply", "bunny_mesh.ply")                        # one grid of 128^3
>>> mesh = reconstruct_file("scan.pcd", estimate_normals=True, voxel_size=0.05, trim=3)  # a scene, in windows

The stages, in order: read the file (``npsr.io``); its normals, or normals estimated and oriented
(``file_normals``); one grid (``Reconstructor`` or ``DPSR``) or overlapping windows of ``voxel_size``
(``npsr.scenes``); the colours of a coloured cloud onto the vertices; the file written atomically.
Every value is checked before any work, each ``NpsrError`` naming its argument in backquotes
(the CLI, a parser over this function, names the flag instead).
"""
from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from npsr.common.defaults import (AUTO_TRIM, MESH_SAMPLES, NORMAL_ESTIMATORS, NORMAL_K, ORIENT_METHODS, OVERLAP, RESOLUTION, SCENE_OVERLAP,
                                  SCENE_WINDOW, THRESHOLDS, WINDOW)
from npsr.errors import NpsrError
from npsr.methods import GRID_METHODS

if TYPE_CHECKING:
    import trimesh

    from npsr.io import CloudFile

MODELS = ("object", "scene")  # the shipped models of npsr
DEVICES = ("cpu", "cuda")
PROGRESS = ("auto", "always", "never")
# options of one grid and of windows (``voxel_size``), with their defaults and why they do not apply on the other path
GRID_OPTIONS = {"resolution": (RESOLUTION, "with `voxel_size` each window is `window` voxels"),
                "threshold": (THRESHOLDS[0], "with `voxel_size` one level is chosen over all the windows")}
WINDOW_OPTIONS = {"window": (WINDOW, "it sizes the windows of a scene"), "overlap": (OVERLAP, "it is the overlap of a scene's windows")}
# options of ``estimate_normals``, with their defaults: refused without it, as ``viewpoint`` is
ESTIMATE_OPTIONS = {"k": (NORMAL_K, "sets the neighbours of"), "orient": (ORIENT_METHODS[0], "orients"),
                    "estimator": (NORMAL_ESTIMATORS[0], "sets the directions of")}
DRIVE_FRAME_SECONDS = 0.2  # about the time to read and merge one frame of a drive (the progress line's guess)
CHOICES = {"method": GRID_METHODS, "threshold": THRESHOLDS, "orient": ORIENT_METHODS, "estimator": NORMAL_ESTIMATORS}


def parse_viewpoint(viewpoint) -> np.ndarray | None:
    """A sensor position: "X,Y,Z" (as the CLI takes it) or three numbers -> (3,) float64 array; None or "" -> None."""
    if viewpoint is None or (isinstance(viewpoint, str) and not viewpoint):
        return None
    if isinstance(viewpoint, str):
        try:
            view = np.array([float(v) for v in viewpoint.split(",")])
        except ValueError:
            view = np.zeros(0)
        if view.shape != (3,) or not np.isfinite(view).all():
            raise NpsrError(f"`viewpoint` must be X,Y,Z (three numbers), got {viewpoint!r}")
        return view
    try:
        view = np.asarray(viewpoint, dtype=np.float64)
    except (TypeError, ValueError):
        view = np.zeros(0)
    if view.shape != (3,) or not np.isfinite(view).all():
        raise NpsrError(f"`viewpoint` must be three finite numbers (x, y, z), got {viewpoint!r}")
    return view


def _check_types(o: dict) -> None:
    """What the CLI's parser already guarantees: paths, choices, flags."""
    for name in ("path", "out", "weights"):
        if not (isinstance(o[name], (str, os.PathLike)) or (name != "path" and o[name] is None)):
            raise NpsrError(f"`{name}` must be a path, got {o[name]!r}")
    for name, allowed in CHOICES.items():
        if o[name] is not None and o[name] not in allowed:
            raise NpsrError(f"`{name}` must be one of {', '.join(allowed)}, got {o[name]!r}")
    if o["model"] is not None and o["model"] not in MODELS:
        raise NpsrError(f"`model` must be one of {', '.join(MODELS)}, got {o['model']!r}")
    if o["device"] is not None and str(o["device"]).split(":")[0] not in DEVICES:
        raise NpsrError(f"`device` must be cpu or cuda, got {o['device']!r}")
    if not (isinstance(o["progress"], bool) or o["progress"] in PROGRESS):
        raise NpsrError(f"`progress` must be True, False, or one of {', '.join(PROGRESS)}, got {o['progress']!r}")
    for name in ("estimate_normals", "fix_orientation", "refine", "closed"):
        if not isinstance(o[name], bool):
            raise NpsrError(f"`{name}` must be True or False, got {o[name]!r}")


def check_options(o: dict) -> dict:
    """The keyword arguments of ``reconstruct_file`` (a dict of all of them), checked before any work,
    each error naming its argument; returns them with the defaults of those left None filled in."""
    from npsr.common.checks import check_count, check_number, check_resolution, memory_budget
    _check_types(o)
    o = dict(o)
    scene = o["voxel_size"] is not None
    for name, (_, why) in (GRID_OPTIONS if scene else WINDOW_OPTIONS).items():
        if o[name] is not None:  # given, but not read on this path
            raise NpsrError(f"`{name}` does not apply: {why}; drop `{name}`" if scene else
                            f"`{name}` does not apply without `voxel_size` ({why}): add `voxel_size`, or drop `{name}`")
    for name, (_, what) in ESTIMATE_OPTIONS.items():
        if o[name] is not None and not o["estimate_normals"]:
            raise NpsrError(f"`{name}` {what} estimated normals: add `estimate_normals`, or drop `{name}`")
    if scene and o["method"] == "npsr" and not o["weights"] and shipped_model(o["model"], o["voxel_size"]) == "scene":
        o["window"] = SCENE_WINDOW if o["window"] is None else o["window"]     # the windows the scene model was trained on
        o["overlap"] = SCENE_OVERLAP if o["overlap"] is None else o["overlap"]
    for name, (default, _) in (GRID_OPTIONS | WINDOW_OPTIONS | ESTIMATE_OPTIONS).items():
        if o[name] is None:
            o[name] = default
    check_count("`samples`", o["samples"], 1, 10 ** 8)
    check_count("`k`", o["k"], 3, 1000)
    if o["threads"] not in ("auto", None):
        check_count("`threads`", o["threads"], 1, 4096)
    if o["denoise"] is not None:
        if not isinstance(o["denoise"], bool) and isinstance(o["denoise"], (int, np.integer)) and o["denoise"] < 0:
            raise NpsrError(f"`denoise` must be 0 or more passes, got {o['denoise']}")
        check_count("`denoise`", o["denoise"], 0, 100)
    if o["max_memory"] is not None:
        check_number("`max_memory`", o["max_memory"], 0.0, low_open=True)
    memory_budget(o["max_memory"])  # $NPSR_MEMORY_BUDGET too
    given_view = o["viewpoint"] is not None and not (isinstance(o["viewpoint"], str) and not o["viewpoint"])
    if given_view and not o["estimate_normals"]:
        raise NpsrError("`viewpoint` orients estimated normals: add `estimate_normals`")
    o["viewpoint"] = parse_viewpoint(o["viewpoint"])
    if o["trim"] is not None:
        check_number("`trim`", o["trim"], 0.0, low_open=True)
        if o["closed"]:
            raise NpsrError("`closed` keeps the closed mesh and `trim` opens it: drop one")
    if o["weights"] and o["method"] != "npsr":
        raise NpsrError(f"`weights` are npsr's: `method` {o['method']} has none, so drop `weights`")
    if o["model"] and (o["weights"] or o["method"] != "npsr"):
        raise NpsrError("`model` chooses npsr's shipped weights: drop it with " + ("`weights`" if o["weights"] else "`method=dpsr`"))
    from npsr.common.ranks import world_size
    if not scene and world_size() > 1:
        raise NpsrError("torchrun shares the windows of a scene among its processes: add `voxel_size`")
    if not scene:
        check_resolution(o["resolution"], width=0, proj_hidden=0, in_channels=1, budget=o["max_memory"], name="`resolution`")
        return o
    check_number("`voxel_size`", o["voxel_size"], 0.0, low_open=True)
    check_resolution(o["window"], width=0, proj_hidden=0, in_channels=1, budget=o["max_memory"], name="`window`",
                     suggest_windows=False)
    from npsr.scenes.windows import check_window
    check_window(o["window"])
    check_count("`overlap`", o["overlap"], 2, o["window"] // 2)
    if o["overlap"] % 2:
        raise NpsrError(f"`overlap` must be even, got {o['overlap']}")
    return o


def file_normals(cloud: CloudFile, viewpoint=None, k: int = NORMAL_K, scene: bool = False, orient: str = ORIENT_METHODS[0],
                 estimator: str = NORMAL_ESTIMATORS[0], neighbours: np.ndarray | None = None, return_sensors: bool = False):
    """(N, 3) points and (N, 3) unit normals estimated for a file's cloud (its own normals are ignored),
    oriented towards ``viewpoint`` ("X,Y,Z", three numbers or None), else the file's sensor where it
    is plausible (``estimate.plausible_viewpoint``), else by ``orient`` (``orientation.oriented_normals``).
    ``return_sensors``: also the (N, 3) sensor positions inferred for a scene without any
    (``normals.interior``), or None, third."""
    from npsr.common.checks import check_cloud
    from npsr.normals.estimate import plausible_viewpoint, viewpoint_problem
    from npsr.normals.orientation import oriented_normals
    p = cloud.points
    check_cloud(p, np.ones_like(p))  # shape, count, finiteness of the points
    view = parse_viewpoint(viewpoint)
    if view is None and cloud.viewpoint is not None and plausible_viewpoint(p, cloud.viewpoint):
        view = cloud.viewpoint
    elif view is None and cloud.viewpoint is not None and (why := viewpoint_problem(p, cloud.viewpoint, "the file's sensor")):
        warnings.warn(f"{why}: the normals are oriented without it", stacklevel=2)
    n, inferred = oriented_normals(p, k, view, scene, orient=orient, estimator=estimator, neighbours=neighbours, return_sensors=True)
    return (p, n, inferred) if return_sensors else (p, n)


def file_sensors(cloud: CloudFile, viewpoint=None) -> np.ndarray | None:
    """The sensor of a file's points: ``viewpoint`` ("X,Y,Z", three numbers or None), else the file's own
    sensor position or positions where plausible (``estimate.plausible_viewpoint``), else None."""
    from npsr.normals.estimate import plausible_viewpoint
    view = parse_viewpoint(viewpoint)
    if view is None and cloud.viewpoint is not None and len(cloud.points) and plausible_viewpoint(cloud.points, cloud.viewpoint):
        view = cloud.viewpoint
    return view


def shipped_model(model: str | None, voxel_size: float | None) -> str:
    """The shipped model asked for: ``model``, else the scene model for windows (``voxel_size``), else the object model."""
    return model or ("scene" if voxel_size is not None else "object")


def _method(o: dict):
    """The method the options ask for, set up as they say."""
    from npsr.methods import make_method
    method = make_method(o["method"], o["weights"], o["device"], o["denoise"], model=shipped_model(o["model"], o["voxel_size"]))
    method.threads = o["threads"]
    method.max_memory = o["max_memory"]
    method.fix_orientation = o["fix_orientation"]
    if hasattr(method, "refine"):
        method.refine = method.refine and o["refine"]
    return method


def _checked(points, normals) -> tuple | None:
    """The cloud as ``checks.check_cloud`` gives it to the reconstruction (float64, unit normals), or None
    where that refuses it (the reconstruction then says why, in one line)."""
    from npsr.common.checks import check_cloud
    try:
        return check_cloud(points, normals)
    except NpsrError:
        return None


def _closed_why(points, normals, threads) -> str | None:
    """Why the cloud is a closed object (``meshing.closed.closed_object``, answered once a cloud, so the
    scene's own refusal asks it again for free), or None: not one, or a cloud the reconstruction refuses."""
    from npsr.common.threads import limited_threads
    from npsr.meshing.closed import closed_object
    checked = _checked(points, normals)
    with limited_threads(threads):
        return None if checked is None else closed_object(*checked)


def _run(o: dict, method, cloud, out: Path | None, stage, show: bool, plan=None):
    """Estimate normals if asked, reconstruct (one grid or windows), carry colours:
    (mesh, the points used, seconds of the reconstruction, a description of the grid)."""
    from npsr.common.ranks import rank_and_world
    from npsr.io import check_float32_room
    voxel_size = o["voxel_size"]
    if voxel_size is None:
        method.check_grid(o["resolution"], points=len(cloud.points))
    points, normals = cloud.points, cloud.normals
    if out is not None and len(points) and np.isfinite(points).all():  # mesh edges are about half a voxel of the grid
        span = float((points.max(axis=0) - points.min(axis=0)).max())
        voxel = voxel_size if voxel_size is not None else span / (method.extent * o["resolution"])
        check_float32_room(out, points, 0.5 * voxel)
    inferred = None   # sensor positions inferred for a scene's estimated normals (``normals.interior``)
    shared = None   # a scene's neighbour query, one for the normals' estimation and the denoising (``DENOISE_K`` of them)
    if o["estimate_normals"]:  # the file's own normals, if any, are replaced
        stage("normals")
        from npsr.field.denoise import DENOISE_K
        if voxel_size is not None and o["k"] == DENOISE_K and len(points) >= DENOISE_K and np.isfinite(points).all():
            from npsr.common.knn import neighbours as knn_neighbours
            shared = knn_neighbours(np.asarray(points, dtype=np.float64), DENOISE_K)
        points, normals, inferred = file_normals(cloud, o["viewpoint"], o["k"], scene=voxel_size is not None, orient=o["orient"],
                                                 estimator=o["estimator"], neighbours=shared, return_sensors=True)
    why, asked = None, False   # ``_closed_why`` of the cloud, asked at most once
    if voxel_size is not None and o["method"] == "npsr" and o["model"] is None and not o["weights"]:
        from npsr.meshing.closed import object_grid
        why, asked = _closed_why(points, normals, o["threads"]), True   # the default scene model is not made for a closed object
        if why is not None:
            o = dict(o, model="object")
            method = _method(o)
            r = object_grid(method, points, voxel_size) if rank_and_world()[1] == 1 else None
            where = f"on one grid of {r}^3" if r else "in the same windows"
            warnings.warn(f"the cloud is a closed object ({why}), which the scene model is not made for: the object "
                          f"model reconstructs it {where} (`model` scene refuses it; `model` object keeps the windows)",
                          stacklevel=2)
            if r:
                o.update(voxel_size=None, resolution=r)
                voxel_size = None
    t = time.perf_counter()
    if voxel_size is not None:
        from npsr.scenes.sliding import reconstruct_scene
        # with the sensors known and no trim asked for, free space cuts the mesh (``scenes.freespace``)
        sensors = None if o["closed"] or o["trim"] is not None else file_sensors(cloud, o["viewpoint"])
        if sensors is None and not o["closed"] and o["trim"] is None:
            sensors = inferred   # none known: those inferred in the free space an indoor scan encloses, or None
        trim = o["trim"]
        if sensors is None and not o["closed"] and trim is None:
            why = why if asked else _closed_why(points, normals, o["threads"])
            if why is None:
                trim = AUTO_TRIM   # an open scene without sensors: the windows' closed mesh would cap it in slabs, a box a window
        mesh = reconstruct_scene(method, points, normals, voxel_size, o["window"], o["overlap"], trim=trim, progress=show,
                                 plan=plan, sensors=sensors, stage=stage, neighbours=shared)
        grid = f"voxel size {voxel_size:g}, windows of {o['window']}^3"
        world = rank_and_world()[1]
        grid += f", shared by {world} processes" if world > 1 else ""
        if mesh is None:
            return None, points, 0.0, grid
    else:
        trim = o["trim"] if o["trim"] is not None or o["closed"] else "auto"   # an open cloud is trimmed by default
        mesh = method.reconstruct(points, normals, o["resolution"], threshold=o["threshold"], progress=stage, trim=trim)
        grid = f"resolution {o['resolution']}"
    dt = time.perf_counter() - t
    if o["method"] == "npsr":
        grid += f", weights {o['weights']}" if o["weights"] else f", the {shipped_model(o['model'], voxel_size)} model"
    if cloud.colors is not None:
        from npsr.io import transfer_colors
        mesh = transfer_colors(mesh, points, cloud.colors)
    return mesh, points, dt, grid


def reconstruct_file(path: str | os.PathLike, out: str | os.PathLike | None = None, *, resolution: int | None = None,
                     voxel_size: float | None = None, window: int | None = None, overlap: int | None = None,
                     method: str = "npsr", model: str | None = None, weights: str | os.PathLike | None = None,
                     device: str | None = None, threshold: str | None = None, denoise: int | None = None,
                     estimate_normals: bool = False, viewpoint=None, k: int | None = None, orient: str | None = None,
                     estimator: str | None = None, samples: int = MESH_SAMPLES, fix_orientation: bool = True,
                     refine: bool = True, trim: float | None = None, closed: bool = False, threads: int | str | None = "auto",
                     max_memory: float | None = None, progress: bool | str = False, poses: str | os.PathLike | None = None,
                     frames: str | None = None) -> trimesh.Trimesh | None:
    """Reconstruct the cloud (or mesh) in the file ``path`` as ``npsr reconstruct`` does, and write the
    mesh to ``out`` (atomically; its extension picks the format: PLY, OBJ, STL, OFF, GLB) unless it is None.

    Returns the ``trimesh.Trimesh`` in the file's coordinates (input units), with
    ``mesh.metadata["npsr"]``: the method, ``points`` (the count used), ``grid`` (a description),
    ``seconds`` (this call, reading and writing included), ``reconstruction_seconds`` and ``out``.
    Under torchrun every process but rank 0 returns None (rank 0 merges the windows and writes).

    Arguments (None: the default, or "not given", as the CLI's flags; the CLI's docs/cli.md has each):

    - one grid: ``resolution`` (a multiple of 8, default 128) and ``threshold`` ("points", "otsu", "iso", "mean");
    - a scene in overlapping windows: ``voxel_size`` (input units), ``window`` (voxels, default 96),
      ``overlap`` (voxels, default 32); ``resolution`` and ``threshold`` do not apply there;
    - ``method`` "npsr" or "dpsr"; ``model`` "object" or "scene" (default: scene with ``voxel_size``),
      or ``weights`` (a safetensors file); ``device`` "cpu" or "cuda" (default: cuda if available);
    - ``denoise``: passes along the normals before the field (default 3 for npsr, 0 for dpsr);
    - ``estimate_normals``: estimate and orient normals (the file's are ignored), towards ``viewpoint``
      ((3,) or "X,Y,Z"), the file's sensor, or by ``orient`` ("views", "propagation"); ``k`` neighbours,
      ``estimator`` "learned" or "pca";
    - ``samples``: points drawn from a mesh input; ``fix_orientation``: flip inward parts (with a warning);
      ``refine``: move vertices onto the points' tangent planes; ``trim``: drop faces farther than this
      many voxels from every point; by default a scene whose sensors are known (``viewpoint``, or the
      file's) is cut by the free space of its rays instead (vertex attribute ``confidence``), a scene
      without any is trimmed at 3 voxels (``AUTO_TRIM``), and an open cloud on one grid is trimmed at 3
      voxels, with a warning; ``closed``: keep the closed mesh;
    - ``threads`` (a count, "auto", or None for torch's own), ``max_memory`` (GiB), ``progress``
      (True, False, or "auto", "always", "never": a line on stderr);
    - a drive: ``path`` a folder of frames with their poses (``npsr.io.drives``: KITTI's odometry
      layout, or frames beside a poses file), fused with each point's sensor (``scenes.drive``) and
      reconstructed as a scene (``voxel_size``; normals estimated); ``poses`` the poses file (default:
      found beside the frames), ``frames`` "A:B:STEP" of them.

    ``mesh.metadata["npsr"]["stages"]`` holds the seconds of each stage ("start-up", "import", "model", "read",
    "plan", "normals", "denoise", "windows", "network", "extract", "refine", "trim", "write", as they
    ran; one grid's "field" and "mesh"; ``timings.StageClock``),
    ``["stage_cpu"]`` their CPU seconds (all threads), and ``["since_start"]`` the seconds since the process started.
    """
    from npsr.common.progress import Stages, expected_seconds, show_progress
    from npsr.io import check_input, check_output, read_cloud_file, write_mesh
    from npsr.common.timings import StageClock
    from npsr.scenes.drive import drive_input, fuse_drive
    started = time.perf_counter()
    clock = StageClock()   # the time before this call, from the process's start, is "start-up"
    drive = drive_input(path, poses, frames, voxel_size, viewpoint)  # None for a file
    estimate_normals = estimate_normals or drive is not None      # a drive's frames have no normals
    o = check_options(dict(path=path, out=out, resolution=resolution, voxel_size=voxel_size, window=window, overlap=overlap,
                           method=method, model=model, weights=weights, device=device, threshold=threshold, denoise=denoise,
                           estimate_normals=estimate_normals, viewpoint=viewpoint, k=k, orient=orient, estimator=estimator,
                           samples=samples, fix_orientation=fix_orientation, refine=refine, trim=trim, closed=closed, threads=threads,
                           max_memory=max_memory, progress=progress))
    mode = {True: "always", False: "never"}.get(progress, progress)
    if drive is None:
        check_input(path)  # before the numerical stack and the model load: a missing file is refused at once
    clock("import")   # the numerical stack, timed apart from the stage that would first import it
    import torch  # noqa: F401
    import trimesh  # noqa: F401
    target = None if out is None else check_output(out, inputs=(path, *([weights] if weights else [])))  # the weights are an input too
    runner = plan = None
    if voxel_size is None:  # a scene's model loads after its pre-flight, which needs the points
        clock("model")
        runner = _method(o)
        runner.check_grid(o["resolution"])
    # before reading, the point count is guessed from the file's size (about 24 bytes a point)
    guess = Path(path).stat().st_size // 24 if Path(path).is_file() else 0
    show = show_progress(mode, expected_seconds(guess, o["resolution"], estimate_normals) if drive is None
                         else DRIVE_FRAME_SECONDS * len(drive))
    with Stages(show and voxel_size is None) as bar:
        def stage(name: str) -> None:
            bar(name)
            clock(name)
        stage("read")
        if drive is None:
            cloud = read_cloud_file(path, samples, fix_orientation=fix_orientation, max_memory=max_memory)
        else:
            cloud = fuse_drive(drive, voxel_size, max_memory, progress=show)[0]
        if voxel_size is not None:
            from npsr.scenes.windows import plan_windows
            stage("plan")
            plan = plan_windows(cloud.points, voxel_size, o["window"], o["overlap"], budget=max_memory)
            show = show_progress(mode, plan.seconds)
            if show:
                print(f"npsr: {plan.describe()}", file=sys.stderr)
        if runner is None:
            stage("model")
            runner = _method(o)
        mesh, points, dt, grid = _run(o, runner, cloud, target, stage, show, plan)
        if mesh is None:  # a rank other than 0 under torchrun: rank 0 merges the windows and writes
            return None
        if target is not None:
            stage("write")
            write_mesh(mesh, target)
    since_start = clock.stop()
    mesh.metadata["npsr"] = {"method": method, "points": len(points), "grid": grid, "reconstruction_seconds": dt,
                             "seconds": time.perf_counter() - started, "out": None if target is None else str(target),
                             "stages": dict(clock.times), "stage_cpu": dict(clock.cpu_times), "since_start": since_start}
    return mesh
