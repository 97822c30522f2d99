#!/usr/bin/env bash
# A wider sweep for one bundled adversary: seeds × TRPO target KLs, checkpoints chosen on more
# validation episodes than train-adversaries.sh uses, the kept run reported on more test episodes.
# Run from the repository root after a release build:
#   bash clients/racecar/scripts/sweep-adversary.sh OUT_DIR POLICY KIND OBJECTIVE
# SEEDS, TARGET_KL, STEPS, EVAL_EPISODES, EVAL_EVERY, TEST_EPISODES and RACECAR override the defaults.
# Writes OUT_DIR/POLICY-KIND-OBJECTIVE.{safetensors,json,-curve.svg} and the run's CPU and
# memory (/usr/bin/time -v) beside them; the bundled file is left alone, to be compared first.
set -euo pipefail
out=$1 policy=$2 kind=$3 objective=$4
RACECAR=${RACECAR:-target/release/racecar}
name="$policy-$kind-$objective"
mkdir -p "$out"
extra=()
# PA-AD's actor as the bundled adversaries have it: 10 signed steps of ε/4 from a random start.
[ "$kind" = pa-ad ] && extra=(--iterations 10 --alpha 0.025)
RAYON_NUM_THREADS=1 /usr/bin/time -v -o "$out/$name.time.txt" "$RACECAR" train-adversary \
  --policy "$policy" --kind "$kind" --objective "$objective" --epsilon 0.1 \
  --steps "${STEPS:-1500000}" --seed "${SEEDS:-0,1}" --target-kl "${TARGET_KL:-0.02,0.1}" \
  --eval-every "${EVAL_EVERY:-10}" --eval-episodes "${EVAL_EPISODES:-64}" --test-episodes "${TEST_EPISODES:-200}" \
  "${extra[@]}" --output "$out/$name.safetensors" --curve "$out/$name-curve.svg" --report "$out/$name.json.tmp"
mv "$out/$name.json.tmp" "$out/$name.json"
