#!/bin/sh
# Wall time of one process (torch's threads) and of torchrun with 2 processes (1 thread each) on the
# shared scans with the most points (the table scene) and the longest run (CSite1), and whether the
# two meshes are the same bytes:
#     sh bench/torchrun_times.sh ../shared/data/scans/pcl
set -eu
src=${1:?folder of .pcd scans}
tmp=${TMPDIR:-/tmp}
for spec in "table_scene_mug_stereo_textured 0.005" "CSite1_red2-utm 2.0"; do
  set -- $spec
  for rep in 1 2; do
    /usr/bin/time -f "$1 one-process %e s %M KB" npsr reconstruct "$src/$1.pcd" -o "$tmp/tr_one.ply" \
      --estimate-normals --voxel-size "$2" --trim 3 --progress never 2>&1 | grep -E "one-process"
    /usr/bin/time -f "$1 torchrun-2 %e s %M KB" torchrun --standalone --nproc-per-node=2 -m npsr reconstruct \
      "$src/$1.pcd" -o "$tmp/tr_two.ply" --estimate-normals --voxel-size "$2" --trim 3 --progress never 2>&1 \
      | grep -E "torchrun-2"
    cmp -s "$tmp/tr_one.ply" "$tmp/tr_two.ply" && echo "$1 same bytes" || echo "$1 DIFFERENT bytes"
  done
done
