#!/usr/bin/env bash
# The UNet baseline at the Push-T CPU budget of benchmarks/pusht_cpu_recipe.sh: the same batch, learning rate, steps
# and evaluation, with the U-Net narrowed (down dims 32/64/128, 128-wide embeddings) to about the same steps/s.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python diffusion_policy_unet.py --exp-name diffusion_policy_unet_cpu \
  --down-dims 32 64 128 --step-embed-dim 128 --obs-embed-dim 128 \
  --batch-size 64 --learning-rate 3e-4 --total-steps 50000 --eval-every 5000 \
  --num-threads 1 --save-model "$@"
