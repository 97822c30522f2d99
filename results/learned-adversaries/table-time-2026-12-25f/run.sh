#!/bin/bash
# Table 1 at full size: its 6 shards, three after another on each core (0, 2, 4 on core 0;
# 1, 3, 5 on core 1). Run from the repository root after `cargo build --release --workspace`;
# OUT receives each shard's /usr/bin/time -v output and its part for `racecar merge`.
OUT=${OUT:-/tmp/t1}
mkdir -p "$OUT"
lane() {
  for i in "$@"; do
    /usr/bin/time -v -o "$OUT/t1-shard-$i.time.txt" taskset -c $((i % 2)) target/release/racecar eval \
      --episodes 1000 --seeds 3 --no-progress --jobs 1 --shard "$i/6" --json "$OUT/part-$i.json" > "$OUT/shard-$i.out" 2>&1
  done
}
lane 0 2 4 &
lane 1 3 5 &
wait
target/release/racecar merge "$OUT"/part-?.json > "$OUT/table1-merged.md"
