#!/usr/bin/env bash
# Build the shipped default model, checkpoints/vldrive-mini, from this repository and its frozen
# encoder: the simulator's expert collects the data, then issue 14's chain trains the rest on
# top of checkpoints/vldrive-mini-encoder. Every seed is fixed, so the same commands give the
# same data (byte for byte) and, on the same machine and torch build, the same weights.
# `make model` runs this when the checkpoint is missing.
#
# Two recipes (MODEL_RECIPE):
#   chain (default)  the encoder is an input, as in the paper (LMDrive's pre-trained encoder,
#       kept fixed): checkpoints/vldrive-mini-encoder, committed. scripts/make-candidate.sh then
#       runs lm0 (the LM stage on the expert data, 900 steps), two DAgger rounds (lm0 and then
#       its fine-tune drive 72 junction, highway and racetrack routes each while the expert
#       labels every frame and takes over when the car strays) and the final LM stage on all of
#       it (1800 steps, seed 1). Three runs (candidates 48, 50, 51; 50 is the shipped model):
#       short 0.87 ± 0.03 of the expert, tiny 0.78 ± 0.03, long model DS 54-65.
#   scratch  the encoder too: pre-trained per frame (mini-encoder, 1200 steps), then one LM
#       stage (900 steps) on the expert data, no DAgger. ~87 min here; its model is worse
#       (candidate 47: tiny 0.67-0.71, exits 2 / 3 never taken) and its encoder loses the right
#       turns (candidate 2), which is why the chain keeps the committed one.
# Measured on the 2-core AVX2 EPYC (fp32 training, vldrive/precision.py): the chain from nothing
# (candidate 48) ~127 min; collect 14.6, lm0 31-34 (the expert data's frame store and feature
# cache ~16 of it), round 1 17-27, round 2 12-15, final 29-39. Over the 90-minute target.
# Cut to 450 / 1200 steps (candidate 52: 69.9 min after the data and its cache, ~100 in all)
# it lost the left turns and roundabout exit 2 (tiny 0.72, bench/results/candidates/c52_cut.md),
# so the cut is not the default. The rounds' driving (25 min) is a lever: the policy through
# the service stack costs ~33 ms a frame, the expert ~11 (bench/results/dagger_cost.md).
# (The checkpoint is committed, so `make serve` never waits for this.)
# Run it alone: a second busy process makes 2-thread torch collapse (7 s instead of 1 s a step).
#   MODEL_WORK   where the data and the runs go (default .cache/model; ~20 GB with the rounds)
#   MODEL_OUT    the checkpoint directory written at the end (default checkpoints/vldrive-mini;
#                its other files, the model card, are left as they are)
#   MODEL_RECIPE chain (default) or scratch
#   ENCODER      the frozen encoder the chain starts from (default checkpoints/vldrive-mini-encoder;
#                a checkpoint directory works too; scripts/encoder-only.py --encoder writes one)
#   MODEL_STAGES which stages run (default "collect chain", scratch: "collect encoder lm";
#                scripts/make-candidate.sh runs collect alone for its data)
#   LM_ARGS      scratch: extra flags for the LM stage (e.g. '--ema 0.995')
#   LM0_STEPS / FINAL_STEPS / ROUNDS / ROUTES / SEED / TRAIN_ARGS / COLLECT_ARGS / PARTS
#                chain: read by scripts/make-candidate.sh (its defaults: the recipe above)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
WORK=${MODEL_WORK:-.cache/model}
OUT=${MODEL_OUT:-checkpoints/vldrive-mini}
DATA="$WORK/data"
RECIPE=${MODEL_RECIPE:-chain}
case $RECIPE in
  chain) DEFAULT_STAGES="collect chain" ;;
  scratch) DEFAULT_STAGES="collect encoder lm" ;;
  *) echo "MODEL_RECIPE: must be chain or scratch, got '$RECIPE'" >&2; exit 2 ;;
esac
export OMP_WAIT_POLICY=PASSIVE
start=$(date +%s)
stage() { echo "[make-model] $1 done at $(( $(date +%s) - start )) s"; }
STAGES=" ${MODEL_STAGES:-$DEFAULT_STAGES} "
runs() { [[ $STAGES == *" $1 "* ]]; }
# install_model RUN: RUN/model's own files into OUT, and RUN's loss curve; the directory's other files
# (the model card) stay, which `vldrive train --export` (it replaces the directory) would not keep
install_model() {
  mkdir -p "$OUT"
  for f in config.json model.safetensors tokenizer.json; do cp "$1/model/$f" "$OUT/$f"; done
  cp "$1/loss.png" "$OUT/loss-lm.png" 2>/dev/null || true
}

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

# 2. chain: the LM stages on the frozen encoder, with two DAgger rounds (scripts/make-candidate.sh)
if runs chain; then
  ENC_FROM=${ENCODER:-checkpoints/vldrive-mini-encoder} CAND_WORK="$WORK/chain" DATA="$DATA" \
      PY=$PY scripts/make-candidate.sh "$WORK/final"
  install_model "$WORK/final"
  rm -f "$OUT/loss-encoder.png"      # the encoder was not trained here
  stage chain
  echo "default model written to $OUT in $(( $(date +%s) - start )) s"
  exit 0
fi

# 2'. scratch: encoder pre-training (per frame, command-conditioned waypoints), seed 0
if runs encoder; then
"$PY" -m apps.cli train --recipe mini-encoder --data "$DATA" --out "$WORK/encoder" --seed 0
stage encoder
fi
runs lm || exit 0

# 3'. scratch: CCDP + MEFA + LM + heads on clips, frozen encoder through the feature cache, seed 0
"$PY" -m apps.cli train --recipe mini-lm --data "$DATA" --out "$WORK/lm" --seed 0 \
    --init "$WORK/encoder/model" ${LM_ARGS:-}

install_model "$WORK/lm"
cp "$WORK/encoder/loss.png" "$OUT/loss-encoder.png" 2>/dev/null || true
echo "default model written to $OUT in $(( $(date +%s) - start )) s"
