#!/usr/bin/env bash
# Batch-1 round trip: the pool path (baseline) vs running small requests on the I/O thread.
cd /work/main
PY=/tmp/rlattack-venv-gym/bin/python
out=/work/runs/inline; mkdir -p $out
for round in 1 2 3; do
  for variant in base inline1 inline2; do
    case $variant in
      base) bin=target/release/rlattack; env=0;;
      inline1) bin=/work/runs/bin/rlattack-inline; env=1;;
      inline2) bin=/work/runs/bin/rlattack-inline; env=2;;
    esac
    RLATTACK_INLINE=$env RAYON_NUM_THREADS=1 $bin serve --port 8094 --workers 1 --policy-dir policies > $out/srv.log 2>&1 &
    srv=$!
    for _ in $(seq 1 100); do curl -s http://127.0.0.1:8094/health > /dev/null && break; sleep 0.1; done
    for client in http.client raw; do
      $PY bench/http_overhead.py --url http://127.0.0.1:8094 --rows 1 --repeats 500 --client $client --json $out/$variant-$client-$round.json > $out/$variant-$client-$round.md 2>&1
    done
    kill $srv; wait $srv 2>/dev/null
  done
done
