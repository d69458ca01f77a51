#!/usr/bin/env bash
# The Push-T CPU recipe: a small DiT1dLnet trained for at most 60 minutes on a 2-core CPU, then evaluated on the
# standard 50 seeds every 5,000 steps. Results land in runs/<run_name>/eval.json and TensorBoard; the learning
# curve is drawn by benchmarks/plot_learning_curves.py. Pass extra flags through, e.g. `--seed 1`.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python dit1dlnet_pusht.py --exp-name dit1dlnet_pusht_cpu \
  --d-model 128 --n-heads 4 --n-dit-blocks 2 --n-res-blocks 1 \
  --batch-size 64 --learning-rate 3e-4 --total-steps 50000 --eval-every 5000 \
  --num-threads 1 --save-model "$@"
