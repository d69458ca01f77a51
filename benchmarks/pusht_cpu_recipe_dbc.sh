#!/usr/bin/env bash
# DiffusionBC at the Push-T CPU budget of benchmarks/pusht_cpu_recipe.sh: the same 50,000 steps and evaluation
# schedule. Its network is already small (0.85M parameters), so it keeps its paper recipe: batch 512, lr 1e-3,
# 50 DDPM steps + 8 Diffusion-X passes (Table A1).
set -euo pipefail
cd "$(dirname "$0")/.."
exec python diffusion_bc.py --exp-name diffusion_bc_cpu \
  --total-steps 50000 --eval-every 5000 \
  --num-threads 1 --save-model "$@"
