#!/usr/bin/env bash
# Issue 22's GPU measurements in one run, for a machine with an NVIDIA GPU and lowdim[warp]
# installed (LOWDIM: the lowdim command; OUT: where the JSON files go):
#   - env-steps/s of rollouts at 4,096 and 16,384 worlds on MuJoCo Warp (cuda) beside
#     mujoco.batch on the machine's cores, for HalfCheetah, Hopper and Walker2d;
#   - one 50-epoch training run (the paper's N 50, b 20, 1,000 steps) per task on each back end.
# Usage: OUT=gpu-results bash scripts/warp_gpu_check.sh
set -euo pipefail
LOWDIM=${LOWDIM:-lowdim}
OUT=${OUT:-warp-gpu-results}
mkdir -p "$OUT"
(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true) > "$OUT/gpu.txt"
for env in HalfCheetah Hopper Walker2d; do
  "$LOWDIM" bench rollout --physics warp --device cuda --env "$env" --worlds 4096,16384 \
    --steps 1000 --json > "$OUT/bench-$env.json"
done
for env in HalfCheetah Hopper Walker2d; do
  for physics in warp mujoco; do
    device=cpu; [ "$physics" = warp ] && device=cuda
    "$LOWDIM" train --env "$env" --epochs 50 --physics "$physics" --device "$device" \
      --out "$OUT/train-$env-$physics" --no-progress --json > "$OUT/train-$env-$physics.json"
  done
done
