#!/usr/bin/env bash
# The robomimic CPU recipe: the small DiT1dLnet of the Push-T CPU recipe (0.80M parameters on Lift-ph) trained on a
# 2-core CPU, evaluated on the standard 50 seeds every 5,000 steps. The data is a generated file, e.g.
#   python scripts/generate_robomimic_demos.py --task lift --num-demos 200 \
#     --out data/robomimic/lift/ph200/low_dim_v15.hdf5
# and the run picks the task with --env-id and the file with --dataset-path, e.g.
#   bash benchmarks/robomimic_cpu_recipe.sh --env-id lift-ph --dataset-path data/robomimic/lift/ph200/low_dim_v15.hdf5
# benchmarks/robomimic_cpu_recipe_unet.sh and benchmarks/robomimic_cpu_recipe_dbc.sh run the baselines alike.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python dit1dlnet_robomimic.py --exp-name dit1dlnet_robomimic_cpu \
  --d-model 128 --n-heads 4 --n-dit-blocks 2 --n-res-blocks 1 \
  --batch-size 64 --learning-rate 3e-4 --total-steps 10000 --eval-every 5000 --eval-episodes 50 --num-envs 10 \
  --num-threads 1 --save-model --keep-checkpoints "$@"
