#!/usr/bin/env python3
# ab.py ROUNDS BATCHES ATTACK label=BIN[:ENV=V,...] ...  -> median and max obs-iter/s per label and batch
# Run from the repository root (the policy is read from policies/); MINS sets --min-seconds.
import json, subprocess, sys, os, statistics
rounds, batches, attack = int(sys.argv[1]), sys.argv[2], sys.argv[3]
cfgs = []
for a in sys.argv[4:]:
    label, rest = a.split('=', 1)
    binp, _, envs = rest.partition(':')
    env = dict(os.environ); env.update(dict(kv.split('=') for kv in envs.split(',') if kv))
    cfgs.append((label, binp, env))
res = {c[0]: {} for c in cfgs}
for i in range(rounds):
    for label, binp, env in cfgs:
        out = subprocess.run(['taskset', '-c', '1', binp, 'bench', '--policy', 'policies/paper-shape-untrained.safetensors', '--attack', attack,
                              '--iterations', '100', '--batch', batches, '--threads', '1', '--min-seconds', os.environ.get('MINS', '0.7'), '--json'],
                             env=env, capture_output=True, text=True).stdout
        for r in json.loads(out)['results']:
            res[label].setdefault(r['batch'], []).append(r['obs_iters_per_s'] / 1e6)
base = cfgs[0][0]
for label in res:
    print(label.ljust(12), '  '.join('%5d: med %.3f max %.3f (%.2fx)' % (b, statistics.median(v), max(v), statistics.median(v) / statistics.median(res[base][b])) for b, v in sorted(res[label].items())))
