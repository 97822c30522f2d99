#!/usr/bin/env bash
# The learned adversaries in the real Safety Gymnasium: for each given bundled policy, the clean
# row, PGD and DAPGD at N = 50, and every adversary served for it (both kinds, both objectives,
# PA-AD with the actor its file records), 10 episodes × 3 seeds on env seeds 200–229, through the
# Python evaluator against a server holding policies/ and policies/adversaries/. Run from the
# repository root after a release build, with a Python 3.10 venv holding safety-gymnasium
# (clients/racecar/real/README.md):
#   PY=/path/to/venv/bin/python bash clients/racecar/scripts/real-adversaries.sh OUTDIR POLICY...
# Writes OUTDIR/real-<policy>.json (rows, per-episode values and the report) and .md; a stopped
# run continues where it stopped (--resume). MAX_STEPS cuts episodes (smoke runs only).
set -euo pipefail
PY=${PY:-python3}
EPISODES=${EPISODES:-10}
SEEDS=${SEEDS:-3}
out=$1
shift
mkdir -p "$out"
log="$(mktemp)"
target/release/rlattack serve --port 0 --policy-dir policies >"$log" 2>"$log.err" &
server=$!
trap 'kill "$server" 2>/dev/null || true; rm -f "$log" "$log.err"' EXIT
url=""
for _ in $(seq 1 300); do
  url="$(sed -n 's/^rlattack: listening on //p' "$log")"
  [ -n "$url" ] && break
  sleep 0.1
done
[ -n "$url" ] || { cat "$log.err"; exit 1; }
for policy in "$@"; do
  task="${policy%%-*}"
  env="SafetyRacecar${task^}1-v0"
  defended=()
  [[ $policy == *-defended ]] && defended=(--defended)
  PYTHONPATH=clients/python "$PY" -m rlattack_client.eval --url "$url" --env "$env" --policy "$policy" \
    --attacks pgd,dapgd,sa-rl,pa-ad --iterations 50 --budget-space normalized --episodes "$EPISODES" --seeds "$SEEDS" --seed 200 \
    --action-scale 20,0.785 --max-steps "${MAX_STEPS:-0}" "${defended[@]}" --json "$out/real-$policy.json" --resume \
    --no-progress > "$out/real-$policy.md"
done
