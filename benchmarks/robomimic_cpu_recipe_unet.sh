#!/usr/bin/env bash
# The UNet baseline at the robomimic CPU budget of benchmarks/robomimic_cpu_recipe.sh: the same batch, learning rate,
# steps and evaluation, with the U-Net narrowed as in the Push-T CPU recipe (down dims 32/64/128, 128-wide
# embeddings). Pass --env-id and --dataset-path through, as for the DiT1dLnet recipe.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python diffusion_policy_unet_robomimic.py --exp-name diffusion_policy_unet_robomimic_cpu \
  --down-dims 32 64 128 --step-embed-dim 128 --obs-embed-dim 128 \
  --batch-size 64 --learning-rate 3e-4 --total-steps 10000 --eval-every 5000 --eval-episodes 50 --num-envs 10 \
  --num-threads 1 --save-model --keep-checkpoints "$@"
