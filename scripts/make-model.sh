#!/usr/bin/env bash
# Build the shipped default model, checkpoints/vldrive-mini, from nothing but this repository:
# the simulator's expert collects the data, then the two training stages run. Every seed is
# fixed, so the same commands give the same data (byte for byte) and, on the same machine and
# torch build, the same weights. `make model` runs this when the checkpoint is missing.
# Measured on the 2-core dev machine (issue 14's recipe, 45.6k frames): collect 10.3 min,
# frame store ~5 min, encoder 1200 steps ~37 min, feature cache 13.2 min, LM stage 900 steps
# 29.4 min: ~95 min — over the 90-minute budget (the recipe before it: ~70 min on 30k frames).
# The feature cache now encodes through the encoder's fast path: ×1.3–2.0 a frame in three runs
# of bench/train_encoder_cost.py; a whole fast-path cache build, 89.3k frames of the DAgger
# aggregate data-7400, took 15.0 min (10.1 ms a frame, against 17.4 for the eager 13.2 min):
# on these 45.6k frames ~7.7 min, so ~89 min in all (not yet timed as a whole run).
# The LM stage lays out its sequences with one gather since session 35 (bench/train_lm_step.py):
# this recipe's first 60 steps on this data took 80.8 s against 99.1 s before, byte-identical
# weights (x1.23; candidate 28's longer clips x1.38), so ~24 min instead of 29.4: ~83 min expected.
# On a CPU without bf16 arithmetic (the AVX2-only AMD EPYC of session 38) training runs fp32
# (vldrive/precision.py; bf16 emulated would be x9 a step): collect 12.5 min there, and
# bench/results/precision.md's fp32 steps put the encoder stage at ~60 min.
# (The checkpoint is committed, so `make serve` never waits for this; the 40-minute recipe of
# the first model, 700 encoder steps on 24k frames, did not learn to keep its lane.)
# Run it alone: a second busy process makes 2-thread torch collapse (7 s instead of 1 s a step).
#   MODEL_WORK   where the data and the runs go (default .cache/model; ~4 GB)
#   MODEL_OUT    the checkpoint directory written at the end (default checkpoints/vldrive-mini)
#   MODEL_STAGES which stages run (default "collect encoder lm"; scripts/make-candidate.sh runs
#                collect alone for its data)
#   LM_ARGS      extra flags for the LM stage, for experiments on the recipe (default none: the
#                recipe as it is), e.g. LM_ARGS='--ema 0.995' (OUT/model the average of the
#                weights, WORK/lm/model-raw as trained: one run gives both)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
WORK=${MODEL_WORK:-.cache/model}
OUT=${MODEL_OUT:-checkpoints/vldrive-mini}
DATA="$WORK/data"
export OMP_WAIT_POLICY=PASSIVE
start=$(date +%s)
stage() { echo "[make-model] $1 done at $(( $(date +%s) - start )) s"; }
STAGES=" ${MODEL_STAGES:-collect encoder lm} "
runs() { [[ $STAGES == *" $1 "* ]]; }

# 1. data: route seeds 0… (evaluation uses seeds >= 100000), DART-style steering noise.
# 20 routes per roundabout exit (8 left exits 2 / 3 never taken: the model left at exit 1),
# 8 racetrack routes, and 600 m highway / racetrack routes (seeds 5000…, their own directories)
# so that the long split's regime — laps, dense traffic, minutes of lane keeping — is in the data
if runs collect; then
for spec in intersection:30 roundabout:20 highway:4 racetrack:8; do
  "$PY" -m apps.cli collect --out "$DATA" --scenarios "${spec%%:*}" --routes "${spec##*:}" \
      --seed 0 --noise 1.5 --workers 2 --preset vldrive-mini
done
"$PY" -m apps.cli collect --out "$DATA" --scenarios highway-follow,racetrack-follow --routes 3 \
    --seed 5000 --route-m 600 --noise 1.5 --workers 2 --preset vldrive-mini
stage collect
fi

# 2. encoder pre-training (per frame, command-conditioned waypoints), seed 0
if runs encoder; then
"$PY" -m apps.cli train --recipe mini-encoder --data "$DATA" --out "$WORK/encoder" --seed 0
stage encoder
fi
runs lm || exit 0

# 3. CCDP + MEFA + LM + heads on clips, frozen encoder through the feature cache, seed 0
"$PY" -m apps.cli train --recipe mini-lm --data "$DATA" --out "$WORK/lm" --seed 0 \
    --init "$WORK/encoder/model" --export "$OUT" ${LM_ARGS:-}

cp "$WORK/lm/loss.png" "$OUT/loss-lm.png" 2>/dev/null || true
cp "$WORK/encoder/loss.png" "$OUT/loss-encoder.png" 2>/dev/null || true
echo "default model written to $OUT in $(( $(date +%s) - start )) s"
