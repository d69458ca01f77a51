#!/usr/bin/env bash
# DiffusionBC at the Franka Kitchen CPU recipe's budget: its own Table A1 network, batch and learning rate (velocity
# actions), 20,000 steps, evaluated every 5,000 (see benchmarks/kitchen_cpu_recipe.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
exec python diffusion_bc_kitchen.py --exp-name diffusion_bc_kitchen_cpu --env-id kitchen-complete \
  --total-steps 20000 --eval-every 5000 --eval-episodes 50 --num-envs 10 \
  --num-threads 1 --save-model --keep-checkpoints "$@"
