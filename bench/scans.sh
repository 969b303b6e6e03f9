#!/usr/bin/env bash
# Meshes from the PCL scans of the project's data (room scans, table scene, terrain tiles), with the
# wall time and peak RSS of each `npsr reconstruct` process (GNU time). Writes a Markdown table:
#     bash bench/scans.sh ../shared/data/scans/pcl OUT_DIR > runs/scans.md
set -euo pipefail
src=${1:?folder of .pcd scans}
out=${2:-scan_meshes}
mkdir -p "$out"
echo "| scan | points | voxel size | options | wall s | peak RSS MiB | faces |"
echo "|---|---|---|---|---|---|---|"
while read -r name vs extra; do
  [ -f "$src/$name.pcd" ] || continue
  log=$( { /usr/bin/time -f "TIME %e %M" npsr reconstruct "$src/$name.pcd" -o "$out/$name.ply" \
           --estimate-normals --voxel-size "$vs" --trim 3 $extra ; } 2>&1 | tr '\r' '\n' | grep -E "^npsr|^TIME")
  line=$(echo "$log" | grep "^npsr")
  pts=$(echo "$line" | sed 's/npsr: \([0-9]*\) points.*/\1/')
  faces=$(echo "$line" | sed 's/.*vertices, \([0-9]*\) faces.*/\1/')
  read -r _ t m <<< "$(echo "$log" | grep "^TIME")"
  echo "| $name | $pts | $vs | --estimate-normals --trim 3 $extra | $t | $((m / 1024)) | $faces |"
done <<'LIST'
room_scan1 0.05 --viewpoint 0,0,0
room_scan2 0.05 --viewpoint 0,0,0
table_scene_mug_stereo_textured 0.005
region_growing_tutorial 20
lamppost 0.02
samp11-utm 1.0
samp21-utm 1.0
CSite1_red2-utm 2.0
LIST
