#!/usr/bin/env bash
# HTTP latency/throughput of POST /v1/attack (DAPGD, N=100) with wrk, next to `rlattack bench`.
#
#   apt-get install wrk && cargo build --release && bench/http/run.sh [seconds-per-cell]
#
# Starts `rlattack serve` (defaults: workers = cores, RAYON_NUM_THREADS=1) on a free loopback
# port with the bundled policy, runs wrk at 1 and 8 connections for batch 1 and 64, prints a
# Markdown table, then the in-process `rlattack bench` figures, then stops the server.
set -euo pipefail
cd "$(dirname "$0")/../.."
secs="${1:-10}"
bin=target/release/rlattack
policy=policies/paper-shape-untrained.safetensors
tmp="$(mktemp -d)"
trap 'kill "$server" 2>/dev/null || true; rm -rf "$tmp"' EXIT
export RAYON_NUM_THREADS=1
load0="$(cut -d' ' -f1-3 /proc/loadavg)"

# Two bodies per batch: the defaults (diagnostics include a 1000-draw Monte-Carlo JS per row), and
# js_samples 0 (closed-form diagnostics only: the attack itself, what `rlattack bench` times).
for b in 1 64; do
    for js in default 0; do
        python3 - "$b" "$js" > "$tmp/body-$b-$js.json" <<'PY'
import json, math, sys
b, js = int(sys.argv[1]), sys.argv[2]
rows = [[round(0.5 * math.sin(0.37 * i + 1.3 * r), 4) for i in range(60)] for r in range(b)]
body = {"policy": "paper-shape-untrained", "observations": rows, "attack": "dapgd", "iterations": 100}
if js != "default":
    body["js_samples"] = int(js)
print(json.dumps(body))
PY
    done
done

"$bin" serve --port 0 --policy "paper-shape-untrained=$policy" --policy-dir "$tmp" >"$tmp/out" 2>"$tmp/err" &
server=$!
for _ in $(seq 1 100); do url="$(sed -n 's/^rlattack: listening on //p' "$tmp/out")"; [ -n "$url" ] && break; sleep 0.1; done
curl -fsS "$url/health" >/dev/null

echo "| js_samples | batch | clients | p50 ms | p99 ms | requests/s | obs-iterations/s | non-2xx |"
echo "|---|---:|---:|---:|---:|---:|---:|---:|"
for js in default 0; do
    for b in 1 64; do
        body="$tmp/body-$b-$js.json"
        BODY_FILE="$body" wrk -t1 -c1 -d2s -s bench/http/post.lua "$url/v1/attack" >/dev/null   # warm-up
        for c in 1 8; do
            t=$(( c < 2 ? 1 : 2 ))
            BODY_FILE="$body" wrk -t"$t" -c"$c" -d"${secs}s" --timeout 10s -s bench/http/post.lua "$url/v1/attack" >"$tmp/wrk"
            awk -v js="$js" -v b="$b" -v c="$c" '
                /^NON2XX/ {bad=$2} /^P50_US/ {p50=$2} /^P99_US/ {p99=$2} /^REQS/ {n=$2} /^SECS/ {s=$2}
                END { rps = n / s; printf "| %s | %d | %d | %.2f | %.2f | %.0f | %.0f | %d |\n", (js == "default" ? "1000 (default)" : js), b, c, p50/1000, p99/1000, rps, rps*b*100, bad }' "$tmp/wrk"
        done
    done
done

echo
echo "In-process, same machine, same session (rlattack bench, 1 thread per attack):"
"$bin" bench --policy "$policy" --attack dapgd --iterations 100 --batch 1,64 --threads 1 --min-seconds 3
echo "(2 threads per attack:)"
"$bin" bench --policy "$policy" --attack dapgd --iterations 100 --batch 64 --threads 2 --min-seconds 3
echo
echo "machine: $(nproc) cores, $(lscpu | sed -n 's/^Model name: *//p'); load before: $load0"
