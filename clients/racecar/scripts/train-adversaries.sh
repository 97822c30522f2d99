#!/usr/bin/env bash
# Trains the bundled learned adversaries: every bundled policy × {sa-rl, pa-ad} × {reward, cost},
# into policies/adversaries/<policy>-<kind>-<objective>.safetensors with its report (.json) and
# learning curve (-curve.svg). Run from the repository root after a release build:
#   bash clients/racecar/scripts/train-adversaries.sh [POLICY...]
# STEPS, TARGET_KL and SEEDS override the run size and the sweep (comma-separated lists).
set -euo pipefail
STEPS=${STEPS:-1500000}
TARGET_KL=${TARGET_KL:-0.05}
SEEDS=${SEEDS:-0}
policies=("$@")
[ ${#policies[@]} -gt 0 ] || policies=(circle goal button circle-defended goal-defended button-defended)
out=policies/adversaries
mkdir -p "$out"
for objective in reward cost; do
  for policy in "${policies[@]}"; do
    # PA-AD first: it is the teacher of the SA-RL warm start below.
    for kind in pa-ad sa-rl; do
      name="$policy-$kind-$objective"
      [ -f "$out/$name.safetensors" ] && [ -f "$out/$name.json" ] && continue
      # PA-AD's actor: 10 signed steps of ε/4 from a random start (the service runs it the same way).
      extra=()
      [ "$kind" = pa-ad ] && extra=(--iterations 10 --alpha 0.025)
      # SA-RL on the 60-D observations (all but the Circles) learns nothing from noise; it starts
      # from the PA-AD adversary's perturbations of the same objective (docs/attacks.md).
      if [ "$kind" = sa-rl ] && [[ $policy != circle* ]]; then
        extra=(--init-log-std=-1.5 --warm-start "$out/$policy-pa-ad-$objective.safetensors" --warm-start-episodes 40
          --eval-episodes 64 --test-episodes 200)
      fi
      RAYON_NUM_THREADS=1 target/release/racecar train-adversary --policy "$policy" --kind "$kind" \
        --objective "$objective" --epsilon 0.1 --steps "$STEPS" --seed "$SEEDS" --target-kl "$TARGET_KL" \
        "${extra[@]}" --output "$out/$name.safetensors" --curve "$out/$name-curve.svg" --report "$out/$name.json.tmp"
      mv "$out/$name.json.tmp" "$out/$name.json"
    done
  done
done
