#!/usr/bin/env bash
# MACF runs of the learning-core issue's closing note (K = 1 for MASK), one after another; the same
# configs as in issue3_runs.sh, so whichever script reaches a finished run skips it.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p runs/logs
for seed in ${SEEDS:-1}; do
  for algo in mask masia qmix riskq; do
    k=""; [ "$algo" = mask ] && k="--k 1"
    .venv/bin/mask train --algo $algo --env macf $k --seed $seed --t-max 100000 --experiment issue3 \
      > "runs/logs/macf_${algo}_s${seed}.log" 2>&1
  done
done
