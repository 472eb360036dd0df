#!/usr/bin/env bash
# models/nirc2-vortex-20, the shipped default, within the 45-minute budget on 2 cores (its card's
# training.total_minutes_data_and_training counts every step, data included). Training runs torch on both
# cores with the forward pass under bfloat16 autocast (--precision bf16: this machine's Xeon has AMX).
#  1. 200 000 random pairs of the mixed recipe, trained on for 7 epochs (round 0); then 5 on-policy rounds,
#     each 30 000 pairs along closed loops the last model steers and 3 epochs of fine-tuning; the mean of
#     the five rounds' weights is $WORK/nirc2-vortex-20-mean.
#  2. LOW_FLUX_ROUNDS (4) on-policy rounds from that mean over models/recipes/nirc2-low-flux.json (the same
#     instruments at 3e5-3e7 photons a frame, a tenth of the loops ideal and a tenth noise-free), seeds
#     101-104; the mean of their weights is $WORK/low-flux/mean.
#  3. That mean fine-tuned for LAST_EPOCHS (6) epochs at a peak learning rate of LAST_LR (4e-3) on the loops
#     of both phases together (270 000 pairs; lowfc train --data A,B,...: DAgger's aggregate of what the rounds'
#     loops met): the model. The loops' generation is counted once (training.datasets_counted), in the rounds'
#     cards.
# Every round of both phases fine-tunes at a peak learning rate of ROUND_LR (2e-3). The model before this one
# (commit 0d1ba61) was this recipe on the renderer before (the pupil point-sampled, pupil.rendering sampled; a
# binned pixel sampled at its centre) with WORK=data/v9: a WORK made by an older renderer must not be reused (its
# intermediate models are skipped over when present). The one before that (commit 5823edc) was this recipe with
# LAST_EPOCHS=3 and WORK=data/v8; the one before that (commit 3324f64), with every round and the last step at
# 5e-4 too.
# RECIPE: step 1's recipe (mixed, or a JSON file of recipe fields). LOW_RECIPE and LOW: another recipe for
# step 2's rounds, and the directory they go to (a variant tried with
# models/recipes/nirc2-rounds.json, CHANGELOG.md). ROUND_LR= (empty), LAST_LR=5e-4 and LAST_EPOCHS=3 with
# WORK=data/nirc2-vortex-20-v4 are the chain of the model of commit 3324f64.
# The recipe before this one (the shipped model of commit e81e684: 5 mixed rounds, their mean trained 6 epochs
# on their loops, in float32 on one thread) is `git show e81e684:models/recipes/nirc2-vortex-20.sh`.
#   bash models/recipes/nirc2-vortex-20.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${WORK:-data/v10}
OUT=${OUT:-models/nirc2-vortex-20}
ROUNDS=5
LOW_FLUX_ROUNDS=${LOW_FLUX_ROUNDS:-4}
RECIPE=${RECIPE:-mixed}
LOW_RECIPE=${LOW_RECIPE:-models/recipes/nirc2-low-flux.json}
ROUND_LR=${ROUND_LR-2e-3}
LAST_LR=${LAST_LR:-4e-3}
LAST_EPOCHS=${LAST_EPOCHS:-6}
ROUND_FLAGS=()
[ -z "$ROUND_LR" ] || ROUND_FLAGS=(--loop-learning-rate "$ROUND_LR")
export OMP_NUM_THREADS=1
FLAGS=(--augment --soft-floor 1e-4 --difference-scale 3e-4 --precision bf16)

MEAN=$WORK/nirc2-vortex-20-mean
[ -f "$MEAN/card.json" ] || lowfc train --preset keck-nirc2-lp-vortex --recipe "$RECIPE" --pairs 200000 --data "$WORK" \
    --out "$MEAN" --epochs 7 --max-minutes 10 "${FLAGS[@]}" \
    --loop-rounds $ROUNDS --loop-pairs 30000 --loop-epochs 3 --loop-average $ROUNDS ${ROUND_FLAGS[@]+"${ROUND_FLAGS[@]}"}
LOW=${LOW:-$WORK/low-flux}
prev=$MEAN
for k in $(seq 1 "$LOW_FLUX_ROUNDS"); do
  [ -f "$LOW/r$k/card.json" ] || {
    lowfc data generate "$LOW/loop$k" --preset keck-nirc2-lp-vortex --recipe "$LOW_RECIPE" \
        --pairs 30000 --policy "$prev" --seed $((100 + k))
    lowfc train --init "$prev" --data "$LOW/loop$k" --out "$LOW/r$k" --epochs 3 --learning-rate "${ROUND_LR:-5e-4}" \
        "${FLAGS[@]}"
  }
  prev=$LOW/r$k
done
[ -f "$LOW/mean/card.json" ] || python -c "
import sys
from lowfc.learning.workflow import average_models
average_models([f'{sys.argv[1]}/r{k}' for k in range(1, int(sys.argv[2]) + 1)], sys.argv[1] + '/mean')
" "$LOW" "$LOW_FLUX_ROUNDS"
loops=()
for k in $(seq 1 $ROUNDS); do loops+=("$WORK/rounds/nirc2-vortex-20-mean-loop$k"); done
for k in $(seq 1 "$LOW_FLUX_ROUNDS"); do loops+=("$LOW/loop$k"); done
lowfc train --init "$LOW/mean" --data "$(IFS=,; echo "${loops[*]}")" --out "$OUT" --epochs "$LAST_EPOCHS" \
    --learning-rate "$LAST_LR" "${FLAGS[@]}"
