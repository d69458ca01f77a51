#!/usr/bin/env bash
# DiffusionBC at the robomimic CPU budget of benchmarks/robomimic_cpu_recipe.sh: the same steps and evaluation, with
# its own default network and optimizer (the 0.86M MLP sieve, batch 512, lr 1e-3; 50 DDPM steps + 8 Diffusion-X
# passes, Table A1), as in the Push-T CPU recipe. Pass --env-id and --dataset-path through.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python diffusion_bc_robomimic.py --exp-name diffusion_bc_robomimic_cpu \
  --total-steps 10000 --eval-every 5000 --eval-episodes 50 --num-envs 10 \
  --num-threads 1 --save-model --keep-checkpoints "$@"
