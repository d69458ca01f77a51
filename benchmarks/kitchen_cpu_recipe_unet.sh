#!/usr/bin/env bash
# The UNet (CleanDiffuser's ChiUNet1d) at the Franka Kitchen CPU recipe's budget: the small U-Net of the Push-T and
# robomimic CPU recipes, 20,000 steps, evaluated every 5,000 (see benchmarks/kitchen_cpu_recipe.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
exec python diffusion_policy_unet_kitchen.py --exp-name diffusion_policy_unet_kitchen_cpu --env-id kitchen-complete \
  --down-dims 32 64 128 --step-embed-dim 128 --obs-embed-dim 128 \
  --batch-size 64 --learning-rate 3e-4 --total-steps 20000 --eval-every 5000 --eval-episodes 50 --num-envs 10 \
  --num-threads 1 --save-model --keep-checkpoints "$@"
