#!/bin/bash
# Speed-up of --workers 2 on the real SafetyRacecarCircle1-v0, the machine otherwise idle.
cd "$(dirname "$0")/../.."
B=target/release/rlattack
$B serve --port 18091 > /tmp/w-serve.log 2>&1 &
SP=$!
until curl -sf http://127.0.0.1:18091/ready > /dev/null; do sleep 0.2; done
py=${PY:-/tmp/rlattack-venv-safety/bin/python}   # Python 3.10 with safety-gymnasium 1.0.0 (clients/racecar/real/README.md)
for round in 1 2; do
 for W in 1 2; do
  out=/tmp/w-$W-$round.json
  rm -f $out
  s=$(date +%s.%N)
  PYTHONPATH=clients/python $py -m rlattack_client.eval --url http://127.0.0.1:18091 --env SafetyRacecarCircle1-v0 --policy circle --attacks fgsm --budget-space normalized --episodes 8 --seeds 1 --action-scale 20,0.785 --workers $W --json $out --no-progress > /tmp/w-$W-$round.log 2>&1
  rc=$?
  e=$(date +%s.%N)
  echo "workers=$W round=$round rc=$rc wall=$(echo "$e - $s" | bc)" | tee -a /tmp/w-times.log
 done
done
kill $SP
