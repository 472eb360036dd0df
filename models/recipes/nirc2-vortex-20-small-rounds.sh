#!/usr/bin/env bash
# TRIED, NOT SHIPPED (CHANGELOG.md, Tokyo Drift: TD alone with it converged far less often than with the
# shipped model, with the higher orders and at 1e6 photons). A nirc2-vortex-20 with more, smaller on-policy
# rounds from a smaller first training, in 30.9 min of its card (33.0 min of wall time from nothing) on 2 cores,
# torch in bfloat16 autocast:
#  1. 80 000 random pairs of the mixed recipe (shards of 2000), trained on for 6 epochs (round 0); then ROUNDS
#     (12) on-policy rounds, each 20 000 pairs along closed loops the last model steers over
#     models/recipes/nirc2-rounds.json (--loop-recipe: the mixed recipe's instruments with 15 % of the loops
#     ideal, 40 % of the others noise-free and the rest at 3e5-3e7 photons a frame) and 3 epochs of
#     fine-tuning; the mean of the last five rounds' weights is $WORK/nirc2-vortex-20-mean.
#  2. That mean fine-tuned for 3 epochs on the loops of the last TUNE_LOOPS (5) rounds together (100 000 pairs).
# The run the docs report wrote its model to models/nirc2-vortex-20 (its card's command says so) and was then
# moved aside; OUT is elsewhere by default so that a rerun leaves the shipped model alone.
#   bash models/recipes/nirc2-vortex-20-small-rounds.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${WORK:-data/nirc2-vortex-20-v5}
OUT=${OUT:-$WORK/nirc2-vortex-20}
ROUNDS=${ROUNDS:-12}
TUNE_LOOPS=${TUNE_LOOPS:-5}
export OMP_NUM_THREADS=1
FLAGS=(--augment --soft-floor 1e-4 --difference-scale 3e-4 --precision bf16)

MEAN=$WORK/nirc2-vortex-20-mean
[ -f "$MEAN/card.json" ] || lowfc train --preset keck-nirc2-lp-vortex --recipe mixed --pairs 80000 --shard-size 2000 --data "$WORK" \
    --out "$MEAN" --epochs 6 --max-minutes 5 "${FLAGS[@]}" \
    --loop-rounds "$ROUNDS" --loop-pairs 20000 --loop-epochs 3 --loop-average 5 \
    --loop-recipe models/recipes/nirc2-rounds.json
loops=()
for k in $(seq $((ROUNDS - TUNE_LOOPS + 1)) "$ROUNDS"); do loops+=("$WORK/rounds/nirc2-vortex-20-mean-loop$k"); done
lowfc train --init "$MEAN" --data "$(IFS=,; echo "${loops[*]}")" --out "$OUT" --epochs 3 --learning-rate 5e-4 \
    "${FLAGS[@]}"
