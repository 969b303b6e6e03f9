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

from npsr.common.defaults import (MESH_SAMPLES, NORMAL_ESTIMATORS, NORMAL_K, ORIENT_METHODS, OVERLAP, RESOLUTION, SCENE_OVERLAP,
                                  SCENE_WINDOW, THRESHOLDS, WINDOW)
from npsr.errors import NpsrError
from npsr.methods import GRID_METHODS, METHODS


def _thread_count(text: str) -> int | str:
    """--threads: a count, or auto."""
    return text if text == "auto" else int(text)


_thread_count.__name__ = "thread count"  # argparse names the type in its error


def _reconstruct(a: argparse.Namespace) -> int:
    """``npsr reconstruct``: the parsed flags handed to ``pipeline.reconstruct_file``, and one line of summary;
    its time is the whole command's, from ``main``'s start (start-up, reading, normals and writing included)."""
    from npsr.pipeline import reconstruct_file
    mesh = reconstruct_file(a.input, a.output, resolution=a.resolution, voxel_size=a.voxel_size, window=a.window,
                            overlap=a.overlap, method=a.method, model=a.model, weights=a.weights, device=a.device,
                            threshold=a.threshold, denoise=a.denoise, estimate_normals=a.estimate_normals,
                            viewpoint=a.viewpoint, k=a.k, orient=a.orient, estimator=a.estimator, samples=a.samples,
                            fix_orientation=not a.keep_orientation, refine=not a.no_refine, trim=a.trim,
                            closed=a.closed, threads=a.threads, max_memory=a.max_memory, progress=a.progress,
                            poses=a.poses, frames=a.frames)
    if mesh is None:  # a rank other than 0 under torchrun: rank 0 merges the windows and writes
        return 0
    run = mesh.metadata["npsr"]
    seconds = time.perf_counter() - getattr(a, "started", time.perf_counter() - run["seconds"])
    print(f"{a.method}: {run['points']} points -> {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
          f"watertight={mesh.is_watertight}, {run['grid']}, {seconds:.2f} s -> {run['out']}")
    if a.timings:  # the stages of the run, and its whole time since the process started
        from npsr.common.timings import process_seconds, stage_table
        print(stage_table(run["stages"], process_seconds()), file=sys.stderr)
    return 0


def _demo(a: argparse.Namespace) -> int:
    import numpy as np
    from npsr.synthetic.generated import generated_mesh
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
    if a.device:
        cfg = cfg.override([f"device={a.device}"])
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
        raise NpsrError("give a FOLDER of meshes, or --scenes KIND for generated scenes (not both)")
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
        if a.trim is not None:
            check_number("--trim", a.trim, 0.0, low_open=True)
        print(scene_table(run_scene_bench(a.scenes, count, a.out, a.method, a.weights, trim=a.trim), a.scenes))
        return 0
    if a.trim is not None:
        raise NpsrError("--trim applies to --scenes only: a folder's meshes are scored closed")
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
    from npsr.training.ablate import base_config, run_ablations
    if a.steps < 1:
        raise NpsrError(f"--steps must be at least 1, got {a.steps}")
    try:  # the recipe checked first: a training's own refusal is not a bad --set
        base_config(Path(a.out), a.steps, a.cache).override(a.set or [])
    except (ValueError, KeyError, TypeError) as e:
        raise NpsrError(f"bad --set: {e}") from None
    run_ablations(a.out, a.steps, a.cache, a.only, a.set)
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
                                   "PCD, KITTI .bin, nuScenes .pcd.bin, LAS/LAZ, and meshes (PLY/OBJ/OFF/STL/GLB with faces: sampled by "
                                   "area with face normals), or a drive: a folder of frames with their poses (KITTI's "
                                   "velodyne/*.bin, or .bin/.ply/.pcd frames beside poses.txt). Out: PLY, OBJ, STL, OFF, GLB.")
    r.add_argument("input", help="the cloud or mesh file to reconstruct (formats above), or a drive folder (with --voxel-size)")
    r.add_argument("-o", "--output", required=True, help="the mesh file to write (its extension picks the format); never an input")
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
    r.add_argument("--window", type=int, help=f"voxels per window edge with --voxel-size (default {SCENE_WINDOW} for the scene "
                                              f"model, the windows it was trained on; {WINDOW} otherwise)")
    r.add_argument("--overlap", type=int, help=f"voxels shared by neighbouring windows with --voxel-size (default {SCENE_OVERLAP} "
                                               f"for the scene model, {OVERLAP} otherwise)")
    r.add_argument("--trim", type=float, metavar="VOXELS",
                   help="drop faces farther than this many voxels from every point (an open mesh of the scanned surfaces); "
                        "by default a scene with known sensors (--viewpoint, the file's) is cut by the free space of its "
                        "rays, a scene without sensors and an open cloud on one grid are trimmed at 3 voxels")
    r.add_argument("--closed", action="store_true",
                   help="keep the closed (watertight) mesh: no cut by free space, no trim of an open cloud")
    r.add_argument("--threads", type=_thread_count, default="auto",
                   help="CPU threads (default auto: the cores no other running task holds now, at most torch's count)")
    r.add_argument("--progress", choices=["auto", "always", "never"], default="auto",
                   help="a progress line on stderr naming the stages (auto: on a terminal, for runs expected to take over 2 s)")
    r.add_argument("--max-memory", type=float, metavar="GIB",
                   help="memory budget in GiB (default: $NPSR_MEMORY_BUDGET, else the memory available now)")
    r.add_argument("--poses", metavar="FILE",
                   help="a drive's poses, one a line in frame order: 12 numbers (3x4 row-major, KITTI), 16 (4x4) or 8 "
                        "(TUM: time x y z qx qy qz qw) (default: poses.txt beside the frames, or KITTI's poses/NN.txt)")
    r.add_argument("--frames", metavar="A:B:STEP", help="a drive's frames to fuse, as a Python slice of them in order (default: all)")
    r.add_argument("--timings", action="store_true",
                   help="print the seconds of each stage (read, normals, windows, network, extract, refine, trim, write) "
                        "and the whole run's, since the process started, on stderr")
    r.set_defaults(func=_reconstruct)

    demo = "reconstruct a generated shape from 3 000 points; write a mesh and a PNG"
    d = sub.add_parser("demo", help=demo, description=demo[0].upper() + demo[1:] + ", and print its scores against the "
                       "shape (Chamfer-L1, F-score, normal consistency).")
    d.add_argument("--out-dir", default="npsr_demo", help="folder for demo_mesh.ply and demo.png (default npsr_demo)")
    d.add_argument("--seed", type=int, default=7, help="which generated shape (default 7)")
    d.add_argument("--points", type=int, default=3000, help="Poisson-disk points sampled from it (default 3000)")
    d.add_argument("--resolution", type=int, default=128, help="grid size, a positive multiple of 8 (default 128)")
    d.add_argument("--weights", help="safetensors weights (default: the shipped object model)")
    d.add_argument("--device", choices=["cpu", "cuda"], help="default: cuda if available, else cpu")
    d.set_defaults(func=_demo)

    train = "train a model on generated shapes or scanned scenes (resumes an interrupted run)"
    t = sub.add_parser("train", help=train, description=train[0].upper() + train[1:] + "; docs/training.md has the recipes.")
    t.add_argument("--config", help="JSON file with TrainConfig fields")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a field, e.g. steps=2000 or model.width=24")
    t.add_argument("--no-resume", action="store_true", help="start over, ignoring a checkpoint in the run's folder")
    t.add_argument("--device", choices=["cpu", "cuda"], help="where the network trains (default: the config's device, else cpu)")
    t.set_defaults(func=_train)

    evaluate = "score npsr and DPSR on a folder of watertight meshes"
    e = sub.add_parser("evaluate", help=evaluate, description=evaluate[0].upper() + evaluate[1:] + " (Chamfer-L1, F-score, "
                       "normal consistency), each from 3 000 points with noise 0.005 and from 1 000 clean points.")
    e.add_argument("folder", help="folder of watertight meshes (OBJ/OFF/STL/PLY/GLB)")
    e.add_argument("--out", default="eval_results", help="folder for the CSV and Markdown table")
    e.add_argument("--resolution", type=int, nargs="+", default=[64, 128], help="grid sizes to score at (default 64 128)")
    e.add_argument("--method", nargs="+", default=["npsr", "dpsr"], choices=list(METHODS),
                   help="spsr (Open3D screened Poisson, depth log2 N), spsr_trim0.05 (density-trimmed), bpa (ball pivoting) "
                        "need npsr[open3d]")
    e.add_argument("--weights", help="safetensors weights for npsr (default: the shipped object model)")
    e.add_argument("--limit", type=int, help="at most this many meshes")
    e.set_defaults(func=_evaluate)

    methods = list(METHODS)
    b = sub.add_parser("bench", help="Tables 1 and 2 on a folder of meshes or voxel files: CSV, Markdown, PNG plots",
                       description="Every watertight mesh (OBJ/OFF/STL/PLY/GLB) and voxel file (binvox/.mat/.npz/.npy) "
                                   "under FOLDER, sampled at each --points with each --noise, --outliers, --views and --density. "
                                   "Resumable: rows already in OUT/results.csv are skipped.")
    b.add_argument("folder", nargs="?", help="folder of meshes and voxel files (or --scenes instead)")
    b.add_argument("--scenes", choices=["street", "room", "room_nosensors", "street16", "street32", "street64", "street128",
                                        "drive", "object1"],
                   help="instead of a folder: generated test scenes with ground truth (--limit of them, default "
                        "10), scored in metres: streets scanned along the road, rooms (room_nosensors: without their sensor "
                        "positions, as an aggregated scan), one turn of a 16- to 128-beam LiDAR in a street, a drive "
                        "of 24 frames with their poses (object1: generated shapes seen from one side, the object model "
                        "on 128^3, in unit-box units); npsr is the scene model, cut by free space like a scan with sensors, the "
                        "others run in windows or at the depth of the voxel size (--points, --noise, --outliers and "
                        "--resolution do not apply)")
    b.add_argument("--trim", type=float, metavar="VOXELS",
                   help="with --scenes: trim npsr's and DPSR's meshes at this many voxels from the points instead of "
                        "cutting them by free space")
    b.add_argument("--out", default="bench_results", help="folder for results.csv, the tables and the plots (default bench_results)")
    b.add_argument("--points", type=int, nargs="+", default=[1000, 3000, 10000], help="point counts sampled (default 1000 3000 10000)")
    b.add_argument("--noise", type=float, nargs="+", default=[0.0], help="Gaussian noise std, unit-box units")
    b.add_argument("--outliers", type=float, nargs="+", default=[0.0], help="share of points replaced by outliers")
    b.add_argument("--views", type=int, nargs="+", default=[0],
                   help="keep only the points seen from this many random sensor positions (holes from occlusion; 0: all)")
    b.add_argument("--density", type=float, nargs="+", default=[1.0],
                   help="the density falls by this factor across each shape along a random direction (1: even)")
    b.add_argument("--resolution", type=int, nargs="+", default=[64, 128], help="grid sizes (default 64 128)")
    b.add_argument("--method", nargs="+", default=["npsr", "dpsr"], choices=methods,
                   help="methods to score (default npsr dpsr); spsr, spsr_trim0.05 and bpa need npsr[open3d]")
    b.add_argument("--weights", help="safetensors weights for npsr (default: the shipped model)")
    b.add_argument("--limit", type=int, help="at most this many shapes")
    b.set_defaults(func=_bench)

    ablate = "the paper's ablations (Tables 5-8) on small models trained for the purpose"
    ab = sub.add_parser("ablate", help=ablate, description=ablate[0].upper() + ablate[1:] + ".")
    ab.add_argument("--out", default="ablations", help="folder for the runs and the table (default ablations)")
    ab.add_argument("--steps", type=int, default=300, help="training steps per variant (default 300)")
    ab.add_argument("--cache", default="cache", help="folder of generated training shapes")
    ab.add_argument("--only", nargs="+", choices=["normals_input", "sigma_1_64", "sigma_4_64", "sigma_rule", "conv3d"],
                    help="these variants only (the base model is always trained)")
    ab.add_argument("--set", action="append", metavar="KEY=VALUE", help="change the base recipe, e.g. shapes=32")
    ab.set_defaults(func=_ablate)
    return ap


# the API's parameters that library messages name in backquotes, and the flags that set them
FLAGS = {"voxel_size": "--voxel-size", "window": "--window", "overlap": "--overlap", "trim": "--trim", "closed": "--closed",
         "trim=3": "--trim 3",
         "resolution": "--resolution", "max_memory": "--max-memory", "estimate_normals": "--estimate-normals",
         "orient": "--orient", "estimator": "--estimator",
         "fix_orientation=False": "--keep-orientation", "resume=False": "--no-resume", "out": "--out",
         "weights": "--weights", "samples": "--samples", "k": "--k", "threads": "--threads", "denoise": "--denoise",
         "viewpoint": "--viewpoint", "method": "--method", "method=dpsr": "--method dpsr", "model": "--model",
         "poses": "--poses", "frames": "--frames", "threshold": "--threshold", "device": "--device"}


def _flags(message: str) -> str:
    """A library message as the command line says it: ```voxel_size``` -> --voxel-size."""
    return re.sub(r"`([\w=]+)`", lambda m: FLAGS.get(m.group(1), m.group(1)), message)


def _warn(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"npsr: warning: {_flags(str(message))}", file=sys.stderr)


class Terminated(BaseException):
    """A signal that ends the run (``SIGNALS``), raised in the main thread so that every ``with`` and
    ``finally`` cleans up on the way out (the windows' scratch folder, temporary files)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


SIGNALS = ("SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGXCPU")  # their default ends a
# process at once, with no cleanup (SIGXCPU: the CPU time limit of ulimit -t)
GRACE_SECONDS = 5.0  # after a first signal, more of them are ignored this long: the cleanup runs to its end
_first_signal: list[float] = []


def _on_signal(signum, frame):
    import signal
    if _first_signal and time.monotonic() - _first_signal[0] < GRACE_SECONDS:
        return  # torchrun sends a second SIGINT or SIGTERM right after the first
    _first_signal[:] = [time.monotonic()]
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(signum)


def _hold_signals() -> None:
    """Ignore the ending signals from now on: this process has its exit code and its line (under
    torchrun, a signal from torchrun must not turn them into a kill)."""
    import signal
    for name in (*SIGNALS, "SIGINT"):
        signal.signal(getattr(signal, name), signal.SIG_IGN)


def _end(line: str, code: int, wait: bool = True) -> int:
    """Print ``line`` on stderr and return ``code``; under torchrun only rank 0 prints (``ranks.leave``)."""
    from npsr.common.ranks import joined, leave
    if joined():
        _hold_signals()
    leave(code, line, lambda text: print(text, file=sys.stderr), wait)
    return code


SHARED_COMMANDS = ("reconstruct", "train")  # the commands that share their work among torchrun's processes


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading
    import warnings
    from npsr.common.ranks import PeerExit, joined, peer_exit, rank_and_world
    warnings.showwarning = _warn  # one line on stderr, without the source location
    for fd in (0, 1, 2):  # a closed standard stream: /dev/null in its place, or a file opened later would take its number
        try:
            os.fstat(fd)
        except OSError:
            os.open(os.devnull, os.O_RDWR)
    for name in ("stdout", "stderr"):  # and not print's fallback: a note for stderr written on stdout
        if getattr(sys, name) is None:
            setattr(sys, name, open(os.devnull, "w"))
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for name in (*SIGNALS, "SIGINT"):  # only where the default would act: nohup's ignored SIGHUP stays ignored
            sig = getattr(signal, name)
            if signal.getsignal(sig) in (signal.SIG_DFL, signal.default_int_handler):
                previous[sig] = signal.signal(sig, _on_signal)
    _first_signal.clear()
    try:
        from npsr.common.threads import check_thread_env
        check_thread_env()  # before torch loads and reads them
        world = rank_and_world()[1]  # torchrun's variables checked and the processes met, before any work
        args = build_parser().parse_args(argv)
        if world > 1 and args.command not in SHARED_COMMANDS:
            raise NpsrError(f"npsr {args.command} runs in one process; under torchrun only "
                            f"{' and '.join(SHARED_COMMANDS)} share their work: run it without torchrun")
        return args.func(args)
    except NpsrError as e:
        return _end(f"npsr: error: {_flags(str(e))}", 2)
    except PeerExit as e:
        return _end(f"{e.line} (rank {e.rank})", e.code)
    except KeyboardInterrupt:
        return _end("npsr: interrupted", 130, wait=False)
    except Terminated as e:
        return _end(f"npsr: terminated by {signal.Signals(e.signum).name}", 128 + e.signum, wait=False)
    except Warning as e:  # a warnings filter of "error" (python -W error, PYTHONWARNINGS) raises them
        return _end(f"npsr: error: {_flags(str(e))} (a warning, raised as an error by the warnings filter)", 2)
    except MemoryError:
        return _end("npsr: error: out of memory; use a lower --resolution or fewer points", 2)
    except OSError as e:  # e.g. a full disk while appending to a log
        where = f": {e.filename}" if e.filename else ""
        return _end(f"npsr: error: {e.strerror or e}{where}", 2)
    except RuntimeError:  # under torchrun: torch's collective when another rank has left first
        gone = peer_exit() if joined() else None
        if gone is None:
            raise
        return _end(f"{gone.line} (rank {gone.rank})", gone.code)
    finally:
        if joined():
            _hold_signals()  # a torchrun worker keeps its exit code to the end
        else:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def entry() -> None:
    """The ``npsr`` command (and ``python -m npsr``): ``main``, then exit. After ``npsr reconstruct``,
    whose mesh is written and closed by then, the process leaves at once (``os._exit``, the streams
    flushed), skipping the interpreter's teardown of torch, scipy and trimesh: about 1 s on 2 cores,
    a fifth of a LiDAR frame's run. The other commands (training's worker processes) and torchrun's
    ranks exit as usual."""
    code = main()
    from npsr.common.ranks import joined
    if sys.argv[1:2] != ["reconstruct"] or joined():
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
