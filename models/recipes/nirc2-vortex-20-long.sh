#!/usr/bin/env bash
# models/nirc2-vortex-20-long: models/nirc2-vortex-20 and ROUNDS more on-policy rounds, each 30 000 pairs
# along closed loops that the last round's model steers (the mixed recipe's instruments) and 3 epochs of
# fine-tuning on them; the model is the mean of the last five rounds' weights. About 2.5 min a round on
# 2 cores; every round's card adds its cost to the one before (training.total_minutes_data_and_training).
# The shipped model was made with WORK=data/ext (its cards name those directories).
#   bash models/recipes/nirc2-vortex-20-long.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
WORK=${WORK:-data/nirc2-vortex-20-long}
ROUNDS=${ROUNDS:-30}
OUT=${OUT:-models/nirc2-vortex-20-long}
export OMP_NUM_THREADS=1
prev=models/nirc2-vortex-20
for k in $(seq 1 "$ROUNDS"); do
  [ -f "$WORK/r$k/card.json" ] || {
    lowfc data generate "$WORK/loop$k" --preset keck-nirc2-lp-vortex --recipe mixed --pairs 30000 \
        --policy "$prev" --seed $((10 + k))
    lowfc train --init "$prev" --data "$WORK/loop$k" --out "$WORK/r$k" --epochs 3 --learning-rate 5e-4 --augment \
        --soft-floor 1e-4 --difference-scale 3e-4
  }
  prev="$WORK/r$k"
done
python -c "
import sys
from service.learning.workflow import average_models
work, rounds, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
average_models([f'{work}/r{k}' for k in range(rounds - 4, rounds + 1)], out)
" "$WORK" "$ROUNDS" "$OUT"
