#!/usr/bin/env bash
# The runs behind the learning-core issue's closing note (Hallway Group paper config, MACF K = 1), two at a
# time on 2 cores, into the project's MLflow store (experiment "issue3"). Re-running skips finished runs and
# resumes unfinished ones from their checkpoints. Budgets are below the paper's (see the closing note).
set -euo pipefail
cd "$(dirname "$0")/../.."
MASK=.venv/bin/mask
HG_T=${HG_T:-300000}
jobs=(
  "--algo mask --env hallway_group --k 4 --seed 1 --t-max $HG_T"
  "--algo masia --env hallway_group --seed 1 --t-max $HG_T"
  "--algo mask --env hallway_group --k 4 --seed 2 --t-max $HG_T"
  "--algo masia --env hallway_group --seed 2 --t-max $HG_T"
  "--algo mask --env macf --k 1 --seed 1 --t-max 100000"
  "--algo masia --env macf --seed 1 --t-max 100000"
  "--algo qmix --env macf --seed 1 --t-max 100000"
  "--algo riskq --env macf --seed 1 --t-max 100000"
  "--algo qmix --env hallway_group --seed 1 --t-max 200000"
  "--algo riskq --env hallway_group --seed 1 --t-max 200000"
  "--algo mask --env hallway_group --k 4 --seed 3 --t-max $HG_T"
  "--algo masia --env hallway_group --seed 3 --t-max $HG_T"
)
mkdir -p runs/logs
printf '%s\n' "${jobs[@]}" | xargs -P "${JOBS:-2}" -I{} sh -c \
  "$MASK train {} --experiment issue3 > \"runs/logs/\$(echo '{}' | tr -d ' -' | cut -c1-60).log\" 2>&1"
