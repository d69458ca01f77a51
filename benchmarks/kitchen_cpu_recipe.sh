#!/usr/bin/env bash
# The Franka Kitchen CPU recipe: the small DiT1dLnet of the Push-T and robomimic CPU recipes trained on a 2-core CPU
# for 20,000 steps, evaluated every 5,000 steps on the standard 50 episodes of 280 steps (all 7 tasks count). The
# data is a generated Minari dataset, by default data/minari/dit1dlnet/kitchen-complete-v0 from
#   python scripts/generate_kitchen_demos.py --dataset complete --num-demos 50
# benchmarks/kitchen_cpu_recipe_unet.sh and benchmarks/kitchen_cpu_recipe_dbc.sh run the baselines alike; pass
# extra flags through, e.g. `--seed 1` or `--env-id kitchen-mixed`.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python dit1dlnet_kitchen.py --exp-name dit1dlnet_kitchen_cpu --env-id kitchen-complete \
  --d-model 128 --n-heads 4 --n-dit-blocks 2 --n-res-blocks 1 \
  --batch-size 64 --learning-rate 3e-4 --total-steps 20000 --eval-every 5000 --eval-episodes 50 --num-envs 10 \
  --num-threads 1 --save-model --keep-checkpoints "$@"
