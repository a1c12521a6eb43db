#!/usr/bin/env bash
# Issue 14's best chain as one script: candidate 42's recipe rebuilt from make model's data, so
# that a lost cache costs machine time, not archaeology.
#
#   scripts/make-candidate.sh OUT            (the candidate in OUT/model)
#
# Measured (suite seeds 3-5, bench/results/candidates/): three runs of the defaults, candidates
# 48 and 50 (SEED=1, two chains) and 51 (SEED=2 on candidate 50's data), drive short to 0.84 /
# 0.87 / 0.89 of the expert and tiny to 0.76 / 0.81 / 0.77. On the 2-core AVX2 EPYC (fp32),
# 109-127 min with the data: data 14.6, lm0 31-34, round 1 17-27 (collection 12-15; the
# fine-tune 4.9 where the new routes' feature cache was already built), round 2 12-15, final 29-39.
# `make model` runs it (scripts/make-model.sh, recipe chain); the shipped model is candidate 50.
# LM0_STEPS=450 FINAL_STEPS=1200 (candidate 52: 69.9 min after the data and its cache) lost the
# left turns and roundabout exit 2 (tiny 0.72): the defaults stay.
#
# The stages, each skipped when its result is already there (a stopped run resumes at the stage
# it was in; a half-done DAgger round is redone):
#   1. data   make model's expert data (scripts/make-model.sh's stage 1, MODEL_STAGES=collect)
#   2. enc    the frozen encoder with everything else drawn afresh (scripts/encoder-only.py:
#             make model's scratch encoder loses the turns, candidate 2)
#   3. lm0    candidate 28's LM stage on the expert data: a 12 s window (LM-frame stride 6,
#             clips of 150 frames, 25 LM frames: longer than the 20-frame window, so eviction is
#             trained), --instruction-weight 0.5 --counterfactual 0.5, 900 steps, seed 0
#   4. round1…ROUNDS   DAgger (scripts/dagger-round.sh): the last model drives the junction
#             routes (roundabout exits 2 / 3, the three intersection turns) and candidate 38's
#             highway / racetrack routes, ROUTES each, while the expert labels every frame and
#             takes over past 1.5 m / 0.35 rad; the routes are merged into the data and the
#             model fine-tuned 300 steps on it — the next round's driver (the last round
#             only collects: its data is the final stage's)
#   5. final  candidate 42's LM stage: from the encoder up on all of it, FINAL_STEPS steps at
#             training seed SEED (the DAgger models are only drivers, as for candidates 28–42)
#
# What differs from candidate 42 (whose data can no longer be rebuilt: its 336 DAgger routes
# were driven by six earlier candidates of a fine-tuning chain, candidates 14–25 and 28/35/37):
# here the drivers are this chain's own models, ROUNDS × (40 junction + 32 highway / racetrack)
# routes at ROUTES=8 (candidate 42: 200 + 96).
#
#   ENC_FROM     the frozen encoder the chain keeps (default checkpoints/vldrive-mini-encoder, the
#                encoder of every candidate since candidate 3; a checkpoint directory works too)
#   PARTS        the routes the DAgger models drive (dagger-round.sh's NAME:SCENARIOS list;
#                default the junction and the highway / racetrack parts)
#   LM0_STEPS / ROUND_STEPS   lm0's steps (default the recipe's 900) / each fine-tune's (300)
#   TRAIN_ARGS / COLLECT_ARGS extra flags for every training stage / every DAgger collection
#                (tests run the whole chain on a tiny model with these)
#   CAND_WORK    where the rounds and runs go (default .cache/candidate)
#   DATA         the expert data (default .cache/model/data: make model's, shared with it)
#   ROUNDS       DAgger rounds (default 2; ROUNDS=1, candidate 49, 79 min without the data, lost
#                roundabout exits 2 / 3: short 0.65 against candidate 48's 0.84)
#   ROUTES       routes per scenario and round (default 8)
#   SEED         the final stage's training seed (default 1: candidate 42's)
#   FINAL_STEPS  the final stage's steps (default 1800: candidate 42's)
#   FINAL_ARGS   extra flags for the final stage (e.g. '--ema 0.995')
# Run it alone: a second busy process makes 2-thread torch collapse.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -ne 1 ]; then
  echo "usage: $0 OUT" >&2
  exit 2
fi
OUT=${1%/}
PY=${PY:-.venv/bin/python}
WORK=${CAND_WORK:-.cache/candidate}
DATA=${DATA:-.cache/model/data}
ROUNDS=${ROUNDS:-2}
ROUTES=${ROUTES:-8}
SEED=${SEED:-1}
FINAL_STEPS=${FINAL_STEPS:-1800}
ENC_FROM=${ENC_FROM:-checkpoints/vldrive-mini-encoder}
PARTS=${PARTS:-"roundabout:roundabout-exit-2,roundabout-exit-3 \
intersection:intersection-left,intersection-right,intersection-straight \
highway:highway-follow,highway-lane-left,highway-lane-right,racetrack-follow"}
export OMP_WAIT_POLICY=PASSIVE
# candidate 28's LM flags, shared by lm0 and the final stage (dagger-round.sh reads the stride
# from its model and sets the same clips)
LM_FLAGS=(--instruction-weight 0.5 --counterfactual 0.5 --lm-frame-stride 6 --clip-frames 150)
mkdir -p "$WORK"
start=$(date +%s)
stage() { echo "[make-candidate] $1 done at $(( $(date +%s) - start )) s"; }
have() { [ -f "$1/config.json" ]; }

# 1. data
if [ ! -f "$DATA/dataset_index.txt" ]; then
  [ "$(basename "$DATA")" = data ] || { echo "DATA: $DATA/dataset_index.txt not found (make-model.sh \
would write <dir>/data)" >&2; exit 2; }
  MODEL_WORK=$(dirname "$DATA") MODEL_STAGES=collect scripts/make-model.sh
fi
stage data

# 2. enc
have "$WORK/enc" || "$PY" scripts/encoder-only.py "$ENC_FROM" "$WORK/enc" --seed 0
stage enc

# 3. lm0
if ! have "$WORK/lm0/model"; then
  "$PY" -m apps.cli train --recipe mini-lm --data "$DATA" --out "$WORK/lm0" --seed 0 \
      --init "$WORK/enc" --no-progress --threads 2 "${LM_FLAGS[@]}" \
      ${LM0_STEPS:+--steps "$LM0_STEPS"} ${TRAIN_ARGS:-}
fi
stage lm0

# 4. DAgger rounds: round r's routes from route seed 7000 + 100 r (DAgger routes are 7000–7999)
driver="$WORK/lm0/model"; data="$DATA"
for r in $(seq 1 "$ROUNDS"); do
  seed=$(( 7000 + 100 * r ))
  last=$([ "$r" -eq "$ROUNDS" ] && echo 1 || echo 0)
  # done: its model, or for the last round its collection (a round that was last in an earlier
  # run with fewer ROUNDS is redone, since it now has to drive the next)
  if ! have "$WORK/round$r/model" && ! { [ "$last" = 1 ] && [ -f "$WORK/round$r/collected" ]; }; then
    rm -rf "$WORK/round$r" "$WORK/data-$seed" "$WORK"/dagger-$seed-*
    # dagger-round.sh writes next to its DATA; the first round's DATA is the expert data, so
    # give it a link inside WORK
    [ "$r" -gt 1 ] || { ln -sfn "$(realpath "$DATA")" "$WORK/data-expert"; data="$WORK/data-expert"; }
    PARTS=$PARTS COLLECT_ONLY=$last ROUTES=$ROUTES STEPS=${ROUND_STEPS:-300} PY=$PY \
        scripts/dagger-round.sh "$driver" "$data" "$seed" "$WORK/round$r"
    [ "$last" = 0 ] || { mkdir -p "$WORK/round$r"; touch "$WORK/round$r/collected"; }
  fi
  driver="$WORK/round$r/model"; data="$WORK/data-$seed"
  stage "round$r"
done

# 5. final
if ! have "$OUT/model"; then
  "$PY" -m apps.cli train --recipe mini-lm --data "$data" --out "$OUT" --seed "$SEED" \
      --init "$WORK/enc" --no-progress --threads 2 --steps "$FINAL_STEPS" "${LM_FLAGS[@]}" \
      ${TRAIN_ARGS:-} ${FINAL_ARGS:-}
fi
stage final
echo "candidate written to $OUT/model in $(( $(date +%s) - start )) s (data: $data)"
