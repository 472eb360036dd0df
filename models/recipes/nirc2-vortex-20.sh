#!/usr/bin/env bash
# models/nirc2-vortex-20, the shipped default, within the 45-minute budget on 2 cores (its card's
# training.total_minutes_data_and_training counts every step, data included):
#  1. 200 000 random pairs of the mixed recipe, trained on for up to 14 min (round 0); then 5 on-policy
#     rounds, each 30 000 pairs along closed loops the last model steers and 3 epochs of fine-tuning;
#     the mean of the five rounds' weights is $WORK/nirc2-vortex-20-mean.
#  2. That mean fine-tuned for 6 epochs on the five rounds' loops together (150 000 pairs; lowfc train
#     --data A,B,...: DAgger's aggregate of what the rounds' loops met): the model. The loops' generation
#     is counted once (training.datasets_counted), in the rounds' cards.
# The card's run trained torch on one thread (OMP_NUM_THREADS=1 limited it then); lowfc train now takes both
# cores whatever OMP_NUM_THREADS says, so a rerun trains faster (docs/results.md, Speed).
#   bash models/recipes/nirc2-vortex-20.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${WORK:-data/nirc2-vortex-20-mixed}
OUT=${OUT:-models/nirc2-vortex-20}
ROUNDS=5
export OMP_NUM_THREADS=1
FLAGS=(--augment --soft-floor 1e-4 --difference-scale 3e-4)

MEAN=$WORK/nirc2-vortex-20-mean
[ -f "$MEAN/card.json" ] || lowfc train --preset keck-nirc2-lp-vortex --recipe mixed --pairs 200000 --data "$WORK" \
    --out "$MEAN" --epochs 11 --max-minutes 14 "${FLAGS[@]}" \
    --loop-rounds $ROUNDS --loop-pairs 30000 --loop-epochs 3 --loop-average $ROUNDS
loops=()
for k in $(seq 1 $ROUNDS); do loops+=("$WORK/rounds/nirc2-vortex-20-mean-loop$k"); done
lowfc train --init "$MEAN" --data "$(IFS=,; echo "${loops[*]}")" --out "$OUT" --epochs 6 --learning-rate 5e-4 \
    "${FLAGS[@]}"
