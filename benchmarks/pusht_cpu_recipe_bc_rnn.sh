#!/usr/bin/env bash
# BC-RNN at the Push-T CPU budget of benchmarks/pusht_cpu_recipe.sh: about 60 minutes of training on one core, with
# 10 evaluations on the standard 50 seeds. Its network is robomimic's (LSTM 2 x 400, 5-mode GMM, 1.97M parameters)
# at robomimic's batch 100 and constant lr 1e-4, so only the length changes: at batch 100 a step took 0.14 s on one
# quiet core with one thread (7.1 steps/s over 200 steps, where DiT1dLnet's CPU-recipe step ran at 16.5), so
# 25,000 steps (1/8 of robomimic's 200,000) take about 59 minutes; each of the 10 evaluations adds 8-16 s.
set -euo pipefail
cd "$(dirname "$0")/.."
exec python bc_rnn.py --exp-name bc_rnn_cpu \
  --total-steps 25000 --eval-every 2500 \
  --num-threads 1 --save-model "$@"
