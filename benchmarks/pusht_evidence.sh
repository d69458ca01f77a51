#!/usr/bin/env bash
# One run of the Push-T evidence grid (docs/results.md): a method or a Table 3 ablation, one seed, at the CPU
# evidence budget of 30,000 steps, evaluated on Diffusion Policy's 50 test states every 3,000 steps (10
# evaluations: MAX is the best of all 10), keeping every checkpoint so it can be re-evaluated under another
# protocol (benchmarks/pusht_protocols.py). The networks and optimizers are the CPU recipes'
# (benchmarks/pusht_cpu_recipe*.sh).
#
#   bash benchmarks/pusht_evidence.sh dit1dlnet 0       # methods: dit1dlnet, unet, dbc
#   bash benchmarks/pusht_evidence.sh only_dit 1        # ablations: only_dit, only_cnn, film_shift, single_residual,
#                                                       #            no_residual
# Extra flags pass through, e.g. `--resume runs/<run>/checkpoint.pt` to continue an interrupted run.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 2 ]; then
  echo "usage: bash benchmarks/pusht_evidence.sh <method or ablation> <seed> [extra flags]" >&2
  exit 2
fi
variant=$1 seed=$2
shift 2
budget=(--total-steps 30000 --eval-every 3000 --keep-checkpoints --seed "$seed")
case "$variant" in
  dit1dlnet)       exec bash benchmarks/pusht_cpu_recipe.sh --exp-name evidence_dit1dlnet "${budget[@]}" "$@" ;;
  unet)            exec bash benchmarks/pusht_cpu_recipe_unet.sh --exp-name evidence_unet "${budget[@]}" "$@" ;;
  dbc)             exec bash benchmarks/pusht_cpu_recipe_dbc.sh --exp-name evidence_dbc "${budget[@]}" "$@" ;;
  only_dit)        exec bash benchmarks/pusht_cpu_recipe.sh --exp-name evidence_only_dit --no-cnn-decoder \
                     "${budget[@]}" "$@" ;;
  only_cnn)        exec bash benchmarks/pusht_cpu_recipe.sh --exp-name evidence_only_cnn --no-dit-blocks \
                     "${budget[@]}" "$@" ;;
  film_shift)      exec bash benchmarks/pusht_cpu_recipe.sh --exp-name evidence_film_shift --film-shift \
                     "${budget[@]}" "$@" ;;
  single_residual) exec bash benchmarks/pusht_cpu_recipe.sh --exp-name evidence_single_residual --residual single \
                     "${budget[@]}" "$@" ;;
  no_residual)     exec bash benchmarks/pusht_cpu_recipe.sh --exp-name evidence_no_residual --residual none \
                     "${budget[@]}" "$@" ;;
  *) echo "unknown method or ablation '$variant': dit1dlnet, unet, dbc, only_dit, only_cnn, film_shift," \
          "single_residual, no_residual" >&2
     exit 2 ;;
esac
