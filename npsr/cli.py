"""Command line: ``npsr reconstruct | demo | train | evaluate | bench | ablate``.

Bad input prints one line, ``npsr: error: ...``, on stderr and exits with code 2.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

from npsr.common.defaults import MESH_SAMPLES, NORMAL_ESTIMATORS, NORMAL_K, ORIENT_METHODS, OVERLAP, RESOLUTION, THRESHOLDS, WINDOW
from npsr.errors import NpsrError
from npsr.methods import GRID_METHODS, METHODS


def _thread_count(text: str) -> int | str:
    """--threads: a count, or auto."""
    return text if text == "auto" else int(text)


_thread_count.__name__ = "thread count"  # argparse names the type in its error


def _viewpoint(text: str | None):
    """--viewpoint X,Y,Z -> (3,) array, or None."""
    import numpy as np
    if not text:
        return None
    try:
        view = np.array([float(v) for v in text.split(",")])
    except ValueError:
        view = np.zeros(0)
    if view.shape != (3,) or not np.isfinite(view).all():
        raise NpsrError(f"--viewpoint must be X,Y,Z (three numbers), got {text!r}")
    return view


# options of one grid and of windows (--voxel-size), with their defaults and why they do not apply on the other path
GRID_OPTIONS = {"resolution": (RESOLUTION, "with --voxel-size each window is --window voxels"),
                "threshold": (THRESHOLDS[0], "with --voxel-size one level is chosen over all the windows")}
WINDOW_OPTIONS = {"window": (WINDOW, "it sizes the windows of a scene"), "overlap": (OVERLAP, "it is the overlap of a scene's windows")}
# options of --estimate-normals, with their defaults: refused without it, as --viewpoint is
ESTIMATE_OPTIONS = {"k": (NORMAL_K, "sets the neighbours of"), "orient": (ORIENT_METHODS[0], "orients"),
                    "estimator": (NORMAL_ESTIMATORS[0], "sets the directions of")}


def _check_options(a: argparse.Namespace) -> None:
    """Every value of ``reconstruct`` checked before any work, each error naming its flag."""
    from npsr.common.checks import check_count, check_number, check_resolution, memory_budget
    scene = a.voxel_size is not None
    for name, (_, why) in (GRID_OPTIONS if scene else WINDOW_OPTIONS).items():
        if getattr(a, name) is not None:  # given, but not read on this path
            raise NpsrError(f"--{name} does not apply: {why}; drop --{name}" if scene else
                            f"--{name} does not apply without --voxel-size ({why}): add --voxel-size, or drop --{name}")
    for name, (_, what) in ESTIMATE_OPTIONS.items():
        if getattr(a, name) is not None and not a.estimate_normals:
            raise NpsrError(f"--{name} {what} estimated normals: add --estimate-normals, or drop --{name}")
    for name, (default, _) in (GRID_OPTIONS | WINDOW_OPTIONS | ESTIMATE_OPTIONS).items():
        if getattr(a, name) is None:
            setattr(a, name, default)
    check_count("--samples", a.samples, 1, 10 ** 8)
    check_count("--k", a.k, 3, 1000)
    if a.threads != "auto":
        check_count("--threads", a.threads, 1, 4096)
    if a.denoise is not None:
        if a.denoise < 0:
            raise NpsrError(f"--denoise must be 0 or more passes, got {a.denoise}")
        check_count("--denoise", a.denoise, 0, 100)
    if a.max_memory is not None:
        check_number("--max-memory", a.max_memory, 0.0, low_open=True)
    memory_budget(a.max_memory)  # $NPSR_MEMORY_BUDGET too
    if a.viewpoint and not a.estimate_normals:
        raise NpsrError("--viewpoint orients estimated normals: add --estimate-normals")
    _viewpoint(a.viewpoint)
    if a.trim is not None:
        check_number("--trim", a.trim, 0.0, low_open=True)
    if a.weights and a.method != "npsr":
        raise NpsrError(f"--weights are npsr's: --method {a.method} has none, so drop --weights")
    if a.model and (a.weights or a.method != "npsr"):
        raise NpsrError("--model chooses npsr's shipped weights: drop it with " + ("--weights" if a.weights else "--method dpsr"))
    if a.voxel_size is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise NpsrError("torchrun shares the windows of a scene among its processes: add --voxel-size")
    if a.voxel_size is None:
        check_resolution(a.resolution, width=0, proj_hidden=0, in_channels=1, budget=a.max_memory, name="--resolution")
        return
    check_number("--voxel-size", a.voxel_size, 0.0, low_open=True)
    check_resolution(a.window, width=0, proj_hidden=0, in_channels=1, budget=a.max_memory, name="--window",
                     suggest_windows=False)
    check_count("--overlap", a.overlap, 2, a.window // 2)
    if a.overlap % 2:
        raise NpsrError(f"--overlap must be even, got {a.overlap}")


def _estimate(cloud, viewpoint: str | None, k: int, scene: bool, orient: str = "views", estimator: str = "learned"):
    """Normals by kNN PCA, oriented towards --viewpoint, else the file's sensor, else by
    ``--orient`` (``orientation.oriented_normals``)."""
    import numpy as np
    from npsr.common.checks import check_cloud
    from npsr.normals.estimate import plausible_viewpoint
    from npsr.normals.orientation import oriented_normals
    p = cloud.points
    check_cloud(p, np.ones_like(p))  # shape, count, finiteness of the points
    view = _viewpoint(viewpoint)
    if view is None and cloud.viewpoint is not None and plausible_viewpoint(p, cloud.viewpoint):
        view = cloud.viewpoint
    return p, oriented_normals(p, k, view, scene, orient=orient, estimator=estimator)


def _reconstruct(a: argparse.Namespace) -> int:
    from npsr.io import check_input, check_output, read_cloud_file, write_mesh
    from npsr.common.progress import Stages, expected_seconds, show_progress
    _check_options(a)
    check_input(a.input)  # before the model loads: a missing file is refused at once
    out = check_output(a.output, inputs=(a.input, *([a.weights] if a.weights else [])))  # the weights are an input too
    method = plan = None
    if a.voxel_size is None:  # a scene's model loads after its pre-flight, which needs the points
        method = _method(a)
        method.check_grid(a.resolution)
    # before reading, the point count is guessed from the file's size (about 24 bytes a point)
    guess = Path(a.input).stat().st_size // 24 if Path(a.input).is_file() else 0
    show = show_progress(a.progress, expected_seconds(guess, a.resolution, a.estimate_normals))
    with Stages(show and a.voxel_size is None) as stage:
        stage("read")
        cloud = read_cloud_file(a.input, a.samples, fix_orientation=not a.keep_orientation, max_memory=a.max_memory)
        if a.voxel_size is not None:
            from npsr.scenes.windows import plan_windows
            plan = plan_windows(cloud.points, a.voxel_size, a.window, a.overlap, budget=a.max_memory)
            show = show_progress(a.progress, plan.seconds)
            if show:
                print(f"npsr: {plan.describe()}", file=sys.stderr)
        mesh, points, dt, grid = _run(a, method or _method(a), cloud, out, stage, show, plan)
        if mesh is None:  # a rank other than 0 under torchrun: rank 0 merges the windows and writes
            return 0
        stage("write")
        write_mesh(mesh, out)
    print(f"{a.method}: {len(points)} points -> {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
          f"watertight={mesh.is_watertight}, {grid}, {dt:.2f} s -> {out}")
    return 0


def _model(a: argparse.Namespace) -> str:
    """The shipped model the options ask for: --model, else the scene model for --voxel-size."""
    return a.model or ("scene" if a.voxel_size is not None else "object")


def _method(a: argparse.Namespace):
    """The method the options ask for, set up as they say."""
    from npsr.methods import make_method
    method = make_method(a.method, a.weights, a.device, a.denoise, model=_model(a))
    method.threads = a.threads
    method.max_memory = a.max_memory
    method.fix_orientation = not a.keep_orientation
    if hasattr(method, "refine"):
        method.refine = method.refine and not a.no_refine
    return method


def _run(a: argparse.Namespace, method, cloud, out: Path, stage, show: bool, plan=None):
    """Estimate normals if asked, reconstruct (one grid or windows), carry colours:
    (mesh, the points used, seconds of the reconstruction, a description of the grid)."""
    import numpy as np
    from npsr.io import check_float32_room
    from npsr.common.ranks import rank_and_world
    if a.voxel_size is None:
        method.check_grid(a.resolution, points=len(cloud.points))
    points, normals = cloud.points, cloud.normals
    if len(points) and np.isfinite(points).all():  # mesh edges are about half a voxel of the grid over the cloud
        span = float((points.max(axis=0) - points.min(axis=0)).max())
        voxel = a.voxel_size if a.voxel_size is not None else span / (method.extent * a.resolution)
        check_float32_room(out, points, 0.5 * voxel)
    if a.estimate_normals:  # the file's own normals, if any, are replaced
        stage("normals")
        points, normals = _estimate(cloud, a.viewpoint, a.k, scene=a.voxel_size is not None, orient=a.orient,
                                    estimator=a.estimator)
    t = time.perf_counter()
    if a.voxel_size is not None:
        from npsr.scenes.sliding import reconstruct_scene
        mesh = reconstruct_scene(method, points, normals, a.voxel_size, a.window, a.overlap, trim=a.trim, progress=show,
                                 plan=plan)
        grid = f"voxel size {a.voxel_size:g}, windows of {a.window}^3"
        world = rank_and_world()[1]
        grid += f", shared by {world} processes" if world > 1 else ""
        if mesh is None:
            return None, points, 0.0, grid
    else:
        mesh = method.reconstruct(points, normals, a.resolution, threshold=a.threshold, progress=stage, trim=a.trim)
        grid = f"resolution {a.resolution}"
    dt = time.perf_counter() - t
    if a.method == "npsr":
        grid += f", weights {a.weights}" if a.weights else f", the {_model(a)} model"
    if cloud.colors is not None:
        from npsr.io import transfer_colors
        mesh = transfer_colors(mesh, points, cloud.colors)
    return mesh, points, dt, grid


def _demo(a: argparse.Namespace) -> int:
    import numpy as np
    from npsr.training.data import generated_mesh
    from npsr.io import write_atomic, write_mesh
    from npsr.evaluation.metrics import compare_meshes
    from npsr.field.grid import to_unit_cube
    from npsr.reconstruct import Reconstructor
    from npsr.evaluation.render import side_by_side
    from npsr.synthetic.sampling import poisson_disk_sample
    from npsr.common.checks import check_count, check_resolution
    from npsr.io import check_folder, check_writable
    check_count("--seed", a.seed, 0, 2 ** 32 - 1)
    check_count("--points", a.points, 10, 10 ** 7)
    check_resolution(a.resolution, width=0, proj_hidden=0, in_channels=1, points=a.points, name="--resolution")
    out = check_folder(a.out_dir, "--out-dir")
    made = [] if out.exists() else [p for p in [out, *out.parents] if not p.exists()]
    out.mkdir(parents=True, exist_ok=True)
    try:
        for name in ("demo_mesh.ply", "demo.png"):
            check_writable(out / name)
        rec = Reconstructor.load(a.weights, a.device)
        rec.check_grid(a.resolution, a.points)
        gt, _, desc = generated_mesh(a.seed)
        rng = np.random.default_rng(a.seed)
        points, normals = poisson_disk_sample(gt, a.points, rng)
        t = time.perf_counter()
        mesh = rec.reconstruct(points, normals, a.resolution)
        dt = time.perf_counter() - t
        write_mesh(mesh, out / "demo_mesh.ply")
        write_atomic(out / "demo.png", side_by_side(points, mesh))
    except BaseException:
        for p in made:  # the folders this run made, if they are still empty
            try:
                p.rmdir()
            except OSError:
                break
        raise
    # evaluation frame: the ground truth's bounding box centred, longest edge 1
    gv, c, s = to_unit_cube(gt.vertices)
    gt_u = gt.copy()
    gt_u.vertices = gv
    pred_u = mesh.copy()
    pred_u.vertices = (mesh.vertices - c) * s
    sc = compare_meshes(pred_u, gt_u)
    print(f"shape: generated #{a.seed} ({desc}); {a.points} Poisson-disk points; resolution {a.resolution}; {dt:.2f} s")
    print(f"Chamfer-L1 {sc.chamfer_l1:.4f}  F-score@1% {sc.fscore[0.01]:.3f}  normal consistency {sc.normal_consistency:.3f}  "
          f"watertight {mesh.is_watertight}")
    print(f"wrote {out / 'demo_mesh.ply'} and {out / 'demo.png'}")
    return 0


def _train(a: argparse.Namespace) -> int:
    from npsr.training.train import TrainConfig, train
    cfg = TrainConfig()
    if a.config:
        try:
            cfg = TrainConfig.from_dict(json.loads(Path(a.config).read_text()))
        except (OSError, json.JSONDecodeError, ValueError, TypeError) as e:
            raise NpsrError(f"cannot read training config {a.config}: {e}") from None
    try:
        cfg = cfg.override(a.set or [])
    except (ValueError, KeyError, TypeError) as e:
        raise NpsrError(f"bad --set: {e}") from None
    path = train(cfg, resume=not a.no_resume)
    print(f"weights: {path}")
    return 0


def _once_each(a: argparse.Namespace, names: tuple[str, ...]) -> None:
    """Refuse a value given twice to one of the list options ``names``: each would be scored twice, and
    the summary would count every shape once for each repeat."""
    for name in names:
        values = getattr(a, name)
        twice = next((v for i, v in enumerate(values) if v in values[:i]), None)
        if twice is not None:
            raise NpsrError(f"--{name} lists {twice:g} twice" if isinstance(twice, float) else f"--{name} lists {twice} twice")


def _evaluate(a: argparse.Namespace) -> int:
    from npsr.common.checks import check_count
    from npsr.evaluation.evaluate import run_evaluation
    from npsr.models.fno import check_model_grid
    _once_each(a, ("method", "resolution"))
    for r in a.resolution:
        check_model_grid(r, name="--resolution")
    if a.limit is not None:
        check_count("--limit", a.limit, 1)
    run_evaluation(a.folder, a.out, resolutions=a.resolution, weights=a.weights, limit=a.limit, methods=a.method)
    return 0


def _bench(a: argparse.Namespace) -> int:
    from npsr.evaluation.bench import run_bench
    from npsr.common.checks import check_count, check_number
    from npsr.models.fno import check_model_grid
    if (a.folder is None) == (a.scenes is None):
        raise NpsrError("give a FOLDER of meshes, or --scenes street|room for generated scenes (not both)")
    _once_each(a, ("method",) if a.scenes is not None else ("method", "resolution", "points", "noise", "outliers",
                                                             "views", "density"))
    if a.scenes is not None:
        from npsr.methods import SCENE_METHODS, check_method
        for m in a.method:
            check_method(m)
            if m not in SCENE_METHODS:
                raise NpsrError(f"--method {m} does not run on scenes; use {', '.join(SCENE_METHODS)}")
        count = check_count("--limit", 10 if a.limit is None else a.limit, 1)
        from npsr.evaluation.scenes import run_scene_bench, scene_table
        print(scene_table(run_scene_bench(a.scenes, count, a.out, a.method, a.weights), a.scenes))
        return 0
    for p in a.points:  # each value checked before any shape is read, the error naming its flag
        check_count("--points", p, 10, 10 ** 7)
    for name, values in (("--noise", a.noise), ("--outliers", a.outliers)):
        for x in values:
            check_number(name, x, 0.0, 1.0, high_open=True)
    for v in a.views:
        check_count("--views", v, 0, 64)
    for d in a.density:
        check_number("--density", d, 1.0, 1000.0)
    for r in a.resolution:
        check_model_grid(r, name="--resolution")
    if a.limit is not None:
        check_count("--limit", a.limit, 1)
    run_bench(a.folder, a.out, a.points, a.noise, a.outliers, a.resolution, a.method, a.weights, a.limit, a.views, a.density)
    return 0


def _ablate(a: argparse.Namespace) -> int:
    from npsr.training.ablate import run_ablations
    if a.steps < 1:
        raise NpsrError(f"--steps must be at least 1, got {a.steps}")
    try:
        run_ablations(a.out, a.steps, a.cache, a.only, a.set)
    except (ValueError, KeyError, TypeError) as e:
        raise NpsrError(f"bad --set: {e}") from None
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one ``npsr: error:`` line (exit 2), like every other error."""

    def error(self, message: str):
        raise NpsrError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="npsr", description="Neural Poisson Surface Reconstruction: oriented points -> watertight mesh.")
    from npsr import __version__
    ap.add_argument("--version", action="version", version=f"npsr {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("reconstruct", help="reconstruct a mesh from an oriented point cloud",
                       description="Formats in: PLY, text (XYZ/XYZN/XYZRGB/PTS/TXT/CSV/ASC; docs/cli.md), NPY (N, 6), NPZ (points, normals), "
                                   "PCD, KITTI .bin, LAS/LAZ, and meshes (PLY/OBJ/OFF/STL/GLB with faces: sampled by "
                                   "area with face normals). Out: PLY, OBJ, STL, OFF, GLB.")
    r.add_argument("input")
    r.add_argument("-o", "--output", required=True)
    r.add_argument("--resolution", type=int, help=f"grid size, a positive multiple of 8 (default {RESOLUTION}; not with --voxel-size)")
    r.add_argument("--weights", help="safetensors weights (default: the shipped model that --model names)")
    r.add_argument("--model", choices=["object", "scene"],
                   help="the shipped model: object (closed objects; the default without --voxel-size) or scene "
                        "(trained on windows of LiDAR scans; the default with --voxel-size)")
    r.add_argument("--device", choices=["cpu", "cuda"],
                   help="default for npsr: cuda if available, else cpu; --method dpsr runs on the cpu unless this says cuda")
    r.add_argument("--method", choices=GRID_METHODS, default="npsr", help="dpsr: the classical spectral Poisson solver")
    r.add_argument("--threshold", choices=THRESHOLDS,
                   help="where to cut the field: through the input points (default), Otsu (the paper), 0.5, the mean "
                        "(one grid only)")
    r.add_argument("--denoise", type=int, metavar="N",
                   help="passes moving each point along its normal towards its neighbours' surface before "
                        "reconstructing (default: 3 for npsr, 0 for dpsr; 0 turns it off)")
    r.add_argument("--estimate-normals", action="store_true",
                   help="estimate normals by kNN PCA and orient them (towards --viewpoint, the file's sensor, or by "
                        "--orient); normals in the file are ignored")
    r.add_argument("--orient", choices=ORIENT_METHODS,
                   help="how estimated normals of an object are oriented without a sensor: views (default: virtual "
                        "views from all round, for closed objects) or propagation (along the neighbour graph); "
                        "scenes are always propagated")
    r.add_argument("--estimator", choices=NORMAL_ESTIMATORS,
                   help="directions of an object's estimated normals: learned (default: the shipped normal model, "
                        "docs/model_card_normals.md) or pca (the plane of the --k nearest points); scenes use pca")
    r.add_argument("--viewpoint", metavar="X,Y,Z", help="sensor position to orient estimated normals towards")
    r.add_argument("--k", type=int, help=f"neighbours for normal estimation with --estimate-normals (default {NORMAL_K})")
    r.add_argument("--samples", type=int, default=MESH_SAMPLES, metavar="N",
                   help=f"points drawn by area from a mesh input (default {MESH_SAMPLES})")
    r.add_argument("--keep-orientation", action="store_true",
                   help="keep normals that point inwards and bodies wound inside-out (by default they are flipped, "
                        "with a warning)")
    r.add_argument("--no-refine", action="store_true",
                   help="leave the mesh's vertices where marching cubes puts them (by default they are moved onto the "
                        "points' tangent planes, at most a voxel)")
    r.add_argument("--voxel-size", type=float, metavar="S",
                   help="reconstruct a scene in overlapping windows of voxels of edge S (input units)")
    r.add_argument("--window", type=int, help=f"voxels per window edge with --voxel-size (default {WINDOW})")
    r.add_argument("--overlap", type=int, help=f"voxels shared by neighbouring windows with --voxel-size (default {OVERLAP})")
    r.add_argument("--trim", type=float, metavar="VOXELS",
                   help="drop faces farther than this many voxels from every point (an open mesh of the scanned surfaces)")
    r.add_argument("--threads", type=_thread_count, default="auto",
                   help="CPU threads (default auto: the cores no other running task holds now, at most torch's count)")
    r.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                   help="a progress line on stderr naming the stages (auto: on a terminal, for runs expected to take over 2 s)")
    r.add_argument("--max-memory", type=float, metavar="GIB",
                   help="memory budget in GiB (default: $NPSR_MEMORY_BUDGET, else the memory available now)")
    r.set_defaults(func=_reconstruct)

    d = sub.add_parser("demo", help="reconstruct a generated shape from 3 000 points; write a mesh and a PNG")
    d.add_argument("--out-dir", default="npsr_demo")
    d.add_argument("--seed", type=int, default=7)
    d.add_argument("--points", type=int, default=3000)
    d.add_argument("--resolution", type=int, default=128)
    d.add_argument("--weights")
    d.add_argument("--device", choices=["cpu", "cuda"])
    d.set_defaults(func=_demo)

    t = sub.add_parser("train", help="train a model on generated shapes (resumes an interrupted run)")
    t.add_argument("--config", help="JSON file with TrainConfig fields")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a field, e.g. steps=2000 or model.width=24")
    t.add_argument("--no-resume", action="store_true")
    t.set_defaults(func=_train)

    e = sub.add_parser("evaluate", help="score npsr and DPSR on a folder of watertight meshes")
    e.add_argument("folder")
    e.add_argument("--out", default="eval_results", help="folder for the CSV and Markdown table")
    e.add_argument("--resolution", type=int, nargs="+", default=[64, 128])
    e.add_argument("--method", nargs="+", default=["npsr", "dpsr"], choices=list(METHODS),
                   help="spsr (Open3D screened Poisson, depth log2 N), spsr_trim0.05 (density-trimmed), bpa (ball pivoting) "
                        "need npsr[open3d]")
    e.add_argument("--weights")
    e.add_argument("--limit", type=int, help="at most this many meshes")
    e.set_defaults(func=_evaluate)

    methods = list(METHODS)
    b = sub.add_parser("bench", help="Tables 1 and 2 on a folder of meshes or voxel files: CSV, Markdown, PNG plots",
                       description="Every watertight mesh (OBJ/OFF/STL/PLY/GLB) and voxel file (binvox/.mat/.npz/.npy) "
                                   "under FOLDER, sampled at each --points with each --noise, --outliers, --views and --density. "
                                   "Resumable: rows already in OUT/results.csv are skipped.")
    b.add_argument("folder", nargs="?")
    b.add_argument("--scenes", choices=["street", "room"],
                   help="instead of a folder: generated test scenes with ground truth (--limit of them, default "
                        "10), scored in metres; npsr is the scene model, the others run in windows or at the depth "
                        "of the voxel size (--points, --noise, --outliers and --resolution do not apply)")
    b.add_argument("--out", default="bench_results")
    b.add_argument("--points", type=int, nargs="+", default=[1000, 3000, 10000])
    b.add_argument("--noise", type=float, nargs="+", default=[0.0], help="Gaussian noise std, unit-box units")
    b.add_argument("--outliers", type=float, nargs="+", default=[0.0], help="share of points replaced by outliers")
    b.add_argument("--views", type=int, nargs="+", default=[0],
                   help="keep only the points seen from this many random sensor positions (holes from occlusion; 0: all)")
    b.add_argument("--density", type=float, nargs="+", default=[1.0],
                   help="the density falls by this factor across each shape along a random direction (1: even)")
    b.add_argument("--resolution", type=int, nargs="+", default=[64, 128])
    b.add_argument("--method", nargs="+", default=["npsr", "dpsr"], choices=methods)
    b.add_argument("--weights")
    b.add_argument("--limit", type=int, help="at most this many shapes")
    b.set_defaults(func=_bench)

    ab = sub.add_parser("ablate", help="the paper's ablations (Tables 5-8) on small models trained for the purpose")
    ab.add_argument("--out", default="ablations")
    ab.add_argument("--steps", type=int, default=300, help="training steps per variant (default 300)")
    ab.add_argument("--cache", default="cache", help="folder of generated training shapes")
    ab.add_argument("--only", nargs="+", choices=["normals_input", "sigma_1_64", "sigma_4_64", "sigma_rule", "conv3d"],
                    help="these variants only (the base model is always trained)")
    ab.add_argument("--set", action="append", metavar="KEY=VALUE", help="change the base recipe, e.g. shapes=32")
    ab.set_defaults(func=_ablate)
    return ap


# the API's parameters that library messages name in backquotes, and the flags that set them
FLAGS = {"voxel_size": "--voxel-size", "window": "--window", "overlap": "--overlap", "trim": "--trim",
         "trim=3": "--trim 3",
         "resolution": "--resolution", "max_memory": "--max-memory", "estimate_normals": "--estimate-normals",
         "orient": "--orient", "estimator": "--estimator",
         "fix_orientation=False": "--keep-orientation", "resume=False": "--no-resume", "out": "--out",
         "weights": "--weights"}


def _flags(message: str) -> str:
    """A library message as the command line says it: ```voxel_size``` -> --voxel-size."""
    return re.sub(r"`([\w=]+)`", lambda m: FLAGS.get(m.group(1), m.group(1)), message)


def _warn(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"npsr: warning: {_flags(str(message))}", file=sys.stderr)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``with`` and ``finally`` cleans up on the way out."""


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading
    import warnings
    warnings.showwarning = _warn  # one line on stderr, without the source location
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except NpsrError as e:
        print(f"npsr: error: {_flags(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("npsr: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("npsr: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except MemoryError:
        print("npsr: error: out of memory; use a lower --resolution or fewer points", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. a full disk while appending to a log
        where = f": {e.filename}" if e.filename else ""
        print(f"npsr: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
