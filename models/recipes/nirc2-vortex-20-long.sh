#!/usr/bin/env bash
# models/nirc2-vortex-20-long: a nirc2-vortex-20 ($FROM), two phases of on-policy rounds, and a fine-tune on
# their loops together. Each round makes
# 30 000 pairs along closed loops that the last model steers and fine-tunes it for 3 epochs on them. About
# 2.5 min a round on 2 cores; every round's card adds its cost to the one before
# (training.total_minutes_data_and_training).
#  1. ROUNDS (30) rounds over the mixed recipe's instruments (seed 10 + k). The mean of the last five
#     rounds' weights is the first phase's model, $WORK/phase1.
#  2. LOW_FLUX_ROUNDS rounds from that mean over models/recipes/nirc2-low-flux.json (seed 100 + k): the
#     same instruments at 3e5-3e7 photons a frame, with a tenth of the loops ideal and a tenth noise-free.
#     The mean of the last five of these rounds' weights is the second phase's model, $LOW_WORK/phase2.
#  3. That mean fine-tuned for 3 epochs on the loops of both phases' last five rounds together (300 000 pairs;
#     lowfc train --data A,B,...): the model. The shipped model's card counts those loops' generation a second
#     time, 17 min (its cards predate training.datasets_counted); a rerun counts it once. Unlike the rounds, a
#     rerun trains this step again.
# The shipped model was made with WORK=data/ext and LOW_WORK=data/lf (its cards name those directories), from
# the nirc2-vortex-20 of commit 7537ccd, the default model before the one shipped now (weights sha256 2921f7b8...).
# FROM names the first model; to start where the shipped one did:
#   mkdir -p data/nirc2-vortex-20-7537ccd && for f in card.json weights.safetensors model.onnx; do
#     git show 7537ccd:models/nirc2-vortex-20/$f > data/nirc2-vortex-20-7537ccd/$f; done
#   FROM=data/nirc2-vortex-20-7537ccd bash models/recipes/nirc2-vortex-20-long.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${WORK:-data/nirc2-vortex-20-long}
LOW_WORK=${LOW_WORK:-$WORK/low-flux}
ROUNDS=${ROUNDS:-30}
LOW_FLUX_ROUNDS=${LOW_FLUX_ROUNDS:-8}
OUT=${OUT:-models/nirc2-vortex-20-long}
FROM=${FROM:-models/nirc2-vortex-20}
export OMP_NUM_THREADS=1

# rounds DIR RECIPE SEED_BASE COUNT FROM: on-policy rounds DIR/rK from the model FROM
rounds() {
  local dir=$1 recipe=$2 seed=$3 count=$4 prev=$5 k
  for k in $(seq 1 "$count"); do
    [ -f "$dir/r$k/card.json" ] || {
      lowfc data generate "$dir/loop$k" --preset keck-nirc2-lp-vortex --recipe "$recipe" --pairs 30000 \
          --policy "$prev" --seed $((seed + k))
      lowfc train --init "$prev" --data "$dir/loop$k" --out "$dir/r$k" --epochs 3 --learning-rate 5e-4 --augment \
          --soft-floor 1e-4 --difference-scale 3e-4
    }
    prev="$dir/r$k"
  done
}

# mean_of_last DIR COUNT OUT: the mean of the weights of the last five rounds DIR/rK
mean_of_last() {
  python -c "
import sys
from lowfc.learning.workflow import average_models
work, rounds, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
average_models([f'{work}/r{k}' for k in range(rounds - 4, rounds + 1)], out)
" "$1" "$2" "$3"
}

rounds "$WORK" mixed 10 "$ROUNDS" "$FROM"
[ -f "$WORK/phase1/card.json" ] || mean_of_last "$WORK" "$ROUNDS" "$WORK/phase1"
rounds "$LOW_WORK" models/recipes/nirc2-low-flux.json 100 "$LOW_FLUX_ROUNDS" "$WORK/phase1"
[ -f "$LOW_WORK/phase2/card.json" ] || mean_of_last "$LOW_WORK" "$LOW_FLUX_ROUNDS" "$LOW_WORK/phase2"
loops=()
for k in $(seq $((LOW_FLUX_ROUNDS - 4)) "$LOW_FLUX_ROUNDS"); do loops+=("$LOW_WORK/loop$k"); done
for k in $(seq $((ROUNDS - 4)) "$ROUNDS"); do loops+=("$WORK/loop$k"); done
lowfc train --init "$LOW_WORK/phase2" --data "$(IFS=,; echo "${loops[*]}")" --out "$OUT" --epochs 3 \
    --learning-rate 5e-4 --augment --soft-floor 1e-4 --difference-scale 3e-4
