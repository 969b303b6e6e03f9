"""Scenes with ground truth, for docs: generated streets or rooms, scanned, reconstructed in windows.

    python bench/scenes.py --scenes 10                    # streets -> docs/scenes.md
    python bench/scenes.py --kind room --scenes 10        # rooms -> runs/rooms.md

``npsr bench --scenes KIND`` (``npsr.evaluation.scenes``) with more rows: npsr's object model and its
shipped scene model, a candidate scene model (``--scene-weights``, if given), DPSR alone and DPSR
given npsr's denoising (its classical twin), all in windows with ``trim`` 3, and Open3D's
screened Poisson with density trimming (the Open3D recipe: vertices below the 5 % density quantile
dropped). The scenes, settings and scores are those of ``npsr.evaluation.scenes``.
"""
from __future__ import annotations

import argparse

from npsr.methods.baselines import ScreenedPoisson
from npsr.field.denoise import DENOISE_ITERATIONS
from npsr.io import write_atomic
from npsr.reconstruct import DPSR, Reconstructor
from npsr.evaluation.scenes import SCENE_KINDS, run_scene_bench, scene_table
from npsr.synthetic.scans import TEST_SCENE_SEED0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kind", choices=sorted(SCENE_KINDS), default="street")
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--scene-weights", help="a candidate scene model's weights: one more row")
    ap.add_argument("--work", default="runs/scene_bench", help="folder for the CSV")
    ap.add_argument("--out", help="default: docs/scenes.md for streets, runs/rooms.md for rooms")
    a = ap.parse_args()
    k = SCENE_KINDS[a.kind]
    rows = {"npsr, object model (windows)": Reconstructor.load(model="object"),
            "npsr, scene model (windows)": Reconstructor.load(model="scene"),
            **({f"npsr, candidate {a.scene_weights} (windows)": Reconstructor.load(a.scene_weights)}
               if a.scene_weights else {}),
            "dpsr (windows)": DPSR(),
            "dpsr + npsr's denoising (windows)": DPSR(denoise=DENOISE_ITERATIONS),
            "spsr, density trim 0.05": ScreenedPoisson(trim=0.05)}
    result = run_scene_bench(a.kind, a.scenes, f"{a.work}/{a.kind}", methods=(), extra=rows)
    points = sum(r["points"] for r in result) / len(result)
    seeds = f"seeds {TEST_SCENE_SEED0}..{TEST_SCENE_SEED0 + a.scenes - 1}"
    what = (f"Generated street scenes (`worlds.city_block`, {seeds}, 40 m blocks) scanned by a 32-beam LiDAR from 10 "
            "positions along the street" if a.kind == "street" else
            f"Generated furnished rooms (`worlds.room`, {seeds}) scanned from inside by a tripod LiDAR and depth-camera "
            "views (`scene_data.scan_room`)")
    head = (f"{what} ({points:.0f} points on average), voxel size {k.voxel_size:g} m; `python bench/scenes.py --kind "
            f"{a.kind} --scenes {a.scenes}`. Means over the scenes; CD-L1 in metres, F-score and completeness at "
            f"{k.tau:g} m; the observed surface is the true surface within {k.observed:g} m of a scan point. Screened "
            "Poisson runs at the octree depth whose cells are at most the voxel size.\n\n")
    text = head + scene_table(result, a.kind)
    write_atomic(a.out or ("docs/scenes.md" if a.kind == "street" else "runs/rooms.md"), text.encode())
    print(text)


if __name__ == "__main__":
    main()
