#!/usr/bin/env bash
# QMIX and RiskQ on Hallway Group (paper config) for the learning-core issue's closing note, at 100k steps.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p runs/logs
for algo in qmix riskq; do
  .venv/bin/mask train --algo $algo --env hallway_group --seed 1 --t-max 100000 --experiment issue3 \
    > "runs/logs/hg_${algo}_s1_100k.log" 2>&1
done
