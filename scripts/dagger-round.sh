#!/usr/bin/env bash
# One DAgger round of issue 14 (candidate 22's; candidate 21's drew its roundabout routes 3×):
# MODEL drives the junction routes — the roundabout's exits 2 / 3 and the three intersection
# turns, 8 routes each from route seed SEED — while the simulator's expert labels every frame
# and takes over past the bounds (`vldrive collect --policy-checkpoint`); the new routes are
# merged with DATA (hard links, its built caches reused) and MODEL is fine-tuned on the result
# for 300 steps at lr 3e-4, the DAgger routes (route seeds 7000-7999) drawn WEIGHT times as often.
#
#   scripts/dagger-round.sh MODEL DATA SEED OUT [WEIGHT=2]
#
#   PARTS   which routes the model drives, space-separated NAME:SCENARIOS (default the two junction
#           parts below); scripts/make-candidate.sh adds candidate 38's highway / racetrack part,
#           highway:highway-follow,highway-lane-left,highway-lane-right,racetrack-follow
#   ROUTES  routes per scenario (default 8)
#   STEPS   fine-tune steps (default 300)
#   COLLECT_ARGS / TRAIN_ARGS  extra flags for the collection / the fine-tune (tests: shorter
#           routes, smaller batches)
#   COLLECT_ONLY=1  stop after the merge (no fine-tune; OUT unused): the last round of a chain
#           whose next model trains from the encoder up (scripts/make-candidate.sh)
#
# Writes WORKDIR/dagger-SEED-NAME for each part (the collected routes), WORKDIR/data-SEED
# (the merged dataset, the DATA of the next round) and OUT (the training run; the model in
# OUT/model), WORKDIR being DATA's parent. Measured on the 2-core dev machine: collection
# ~4 + 3 min alone, feature encoding of the new ~9k frames ~3 min, 300 steps ~5.5 min (2 threads).
# Run it alone: a second busy process makes 2-thread torch collapse.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 4 ]; then
  echo "usage: $0 MODEL DATA SEED OUT [WEIGHT]" >&2
  exit 2
fi
MODEL=$1; DATA=${2%/}; SEED=$3; OUT=$4; WEIGHT=${5:-2}
case $SEED in 7[0-9][0-9][0-9]) ;; *) echo "SEED: must lie in 7000-7999 (the DAgger routes' \
seeds, which the weights pick out), got $SEED" >&2; exit 2 ;; esac
[ -f "$MODEL/config.json" ] || { echo "MODEL: $MODEL/config.json not found" >&2; exit 2; }
[ -f "$DATA/dataset_index.txt" ] || { echo "DATA: $DATA/dataset_index.txt not found" >&2; exit 2; }
PY=${PY:-.venv/bin/python}
WORK=$(dirname "$DATA")
export OMP_WAIT_POLICY=PASSIVE
start=$(date +%s)

# 1. the model drives, the expert labels (no steering noise: the model's own errors are the point)
PARTS=${PARTS:-"roundabout:roundabout-exit-2,roundabout-exit-3 intersection:intersection-left,intersection-right,intersection-straight"}
collected=()
for part in $PARTS; do
  OMP_NUM_THREADS=1 "$PY" -m apps.cli collect --out "$WORK/dagger-$SEED-${part%%:*}" \
      --scenarios "${part#*:}" --routes "${ROUTES:-8}" --seed "$SEED" --noise 0 \
      --policy-checkpoint "$MODEL" --workers 2 ${COLLECT_ARGS:-}
  collected+=("$WORK/dagger-$SEED-${part%%:*}")
done
echo "DAgger round $SEED: collected in $(( $(date +%s) - start )) s"

# 2. one dataset: DATA's routes and caches plus the new routes
"$PY" -m apps.data.merge "$WORK/data-$SEED" "$DATA" "${collected[@]}"

if [ "${COLLECT_ONLY:-0}" = 1 ]; then
  echo "DAgger round $SEED from $MODEL merged into $WORK/data-$SEED in $(( $(date +%s) - start )) s"
  exit 0
fi

# 3. fine-tune MODEL (its training flags: candidate 14's recipe, at MODEL's own LM-frame stride:
# an 8 s or 12 s window; clips of 25 LM frames, longer than the 20-frame window, so eviction
# is trained)
STRIDE=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['config']['lm_frame_stride'])" \
    "$MODEL/config.json")
"$PY" -m apps.cli train --recipe mini-lm --data "$WORK/data-$SEED" --out "$OUT" --seed 0 \
    --init "$MODEL" --no-progress --steps "${STEPS:-300}" --lr 3e-4 --warmup 20 --threads 2 \
    --instruction-weight 0.5 --counterfactual 0.5 --lm-frame-stride "$STRIDE" --clip-frames $(( 25 * STRIDE )) \
    --sample-weights "(roundabout-exit-[23]|intersection-.*)/seed07.*=$WEIGHT" ${TRAIN_ARGS:-}
echo "DAgger round from $MODEL written to $OUT/model in $(( $(date +%s) - start )) s"
