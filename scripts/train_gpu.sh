#!/usr/bin/env bash
# Train the shipped models at the grid of inference on one CUDA machine (docs/training.md):
#   object: the object model fine-tuned on 14 000 clouds at 128^3 (configs/gpu_object128.json)
#   scene:  the scene model on windows of 96^3 voxels, the window of inference (configs/gpu_scene.json)
# usage: scripts/train_gpu.sh object|scene|both [npsr train options, e.g. --set steps=100 --device cpu]
# Each run resumes where it stopped (runs/gpu_*); the weights are runs/gpu_*/model.safetensors.
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
  object) configs=(configs/gpu_object128.json) ;;
  scene) configs=(configs/gpu_scene.json) ;;
  both) configs=(configs/gpu_object128.json configs/gpu_scene.json) ;;
  *) echo "usage: scripts/train_gpu.sh object|scene|both [npsr train options]" >&2; exit 2 ;;
esac
shift
for config in "${configs[@]}"; do
  echo "npsr train --config $config $*" >&2
  python -m npsr train --config "$config" "$@"
done
