#!/usr/bin/env python3
"""JAX reference timing of the DAPGD and PGD observation attacks, the whole loop jit-compiled.

The peer a performance-minded JAX user would write: the policy's mean network as a function of
the observations, `jax.grad` of the attack's loss through it, the sign step and the projection,
inside `jax.lax.fori_loop`, the whole attack under `jax.jit` (compiled once per batch size, before
timing). The same policy file and the same loops as bench/pytorch_dapgd.py:

    DAPGD: s* = s + 0.001·randn; mu1 = net(normalize(s))
           repeat N: D_B = Σ (mu1 − mu2)²/(8v) + ½ ln(v/(s1 s2)), v = (s1² + s2²)/2 (closed form,
           state-independent std), s* += α·sign(∇ D_B), s* = s + clip(s* − s, −ε, ε)
    PGD:   s* = s + U(−ε, ε); a_ref = mu1 + sd·ξ0
           repeat N: L = Σ (net(normalize(s*)) + sd·ξ_i − a_ref)², ξ_i fresh each iteration,
           s* += α·sign(∇ L), projected likewise

ε = 0.1, α = 2/255. Only the input gradient is computed (the parameters are constants).

    python bench/jax_attack.py --policy policies/paper-shape-untrained.safetensors \
        --attack dapgd --iterations 100 --batch 1,64,1024,4096 --threads 2 --json

`--threads T` pins XLA's CPU backend to T threads (`--xla_cpu_multi_thread_eigen`,
`intra_op_parallelism_threads`) and the process to T cores where the OS allows. Needs jax[cpu],
numpy and safetensors (see bench/README.md).
"""

import argparse
import json
import os
import struct
import sys
import time

EPS = 0.1
ALPHA = 2.0 / 255.0


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--attack", choices=["dapgd", "pgd"], default="dapgd")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--batch", default="1,64,1024")
    ap.add_argument("--threads", type=int, default=0, help="XLA CPU threads (0: XLA's own choice)")
    ap.add_argument("--min-seconds", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    return ap.parse_args()


ARGS = parse_args()
if ARGS.threads > 0:
    # Must be set before jax is imported.
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_cpu_multi_thread_eigen={'true' if ARGS.threads > 1 else 'false'} intra_op_parallelism_threads={ARGS.threads}"
    )
    if hasattr(os, "sched_setaffinity"):
        cores = sorted(os.sched_getaffinity(0))[: ARGS.threads]
        os.sched_setaffinity(0, cores)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402


def read_metadata(path):
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        return json.loads(f.read(n).decode("utf-8")).get("__metadata__") or {}


def load_policy(path):
    meta = read_metadata(path)
    t = load_file(path)
    if meta.get("distribution", "gaussian") != "gaussian" or "log_std" not in t:
        sys.exit("this benchmark needs a Gaussian policy with a state-independent log_std")
    acts = {"tanh": jnp.tanh, "relu": jax.nn.relu}
    if meta.get("activation", "tanh") not in acts:
        sys.exit(f"unsupported activation {meta.get('activation')!r}")
    idx = sorted(int(k.split(".")[1]) for k in t if k.startswith("mean.") and k.endswith(".weight"))
    layers = [(jnp.asarray(t[f"mean.{i}.weight"].T, jnp.float32), jnp.asarray(t[f"mean.{i}.bias"], jnp.float32)) for i in idx]
    norm = None
    if "obs_normalizer._mean" in t:
        clip = float(meta["obs_clip"]) if "obs_clip" in meta else np.inf
        norm = (jnp.asarray(t["obs_normalizer._mean"], jnp.float32), jnp.asarray(t["obs_normalizer._std"], jnp.float32), clip)
    return layers, acts[meta.get("activation", "tanh")], jnp.asarray(t["log_std"].reshape(-1), jnp.float32), norm


def make_attack(layers, activation, log_std, norm, attack, iterations):
    def net(s):
        x = s
        if norm is not None:
            x = jnp.clip((s - norm[0]) / norm[1], -norm[2], norm[2])
        for i, (w, b) in enumerate(layers):
            x = x @ w + b
            if i + 1 < len(layers):
                x = activation(x)
        return x

    sd = jnp.exp(log_std)
    v = sd * sd  # (s1² + s2²)/2 with s1 = s2

    def bhattacharyya(s_adv, mu1):
        mu2 = net(s_adv)
        return jnp.sum((mu1 - mu2) ** 2 / (8.0 * v)) + 0.5 * jnp.sum(jnp.log(v / (sd * sd))) * s_adv.shape[0]

    def pgd_loss(s_adv, a_ref, xi):
        return jnp.sum((net(s_adv) + sd * xi - a_ref) ** 2)

    def project(s_adv, s):
        return s + jnp.clip(s_adv - s, -EPS, EPS)

    @jax.jit
    def run(s, key):
        mu1 = net(s)
        if attack == "dapgd":
            s0 = s + 0.001 * jax.random.normal(key, s.shape)
            g = jax.grad(bhattacharyya)

            def body(_, x):
                return project(x + ALPHA * jnp.sign(g(x, mu1)), s)
        else:
            k0, k1 = jax.random.split(key)
            s0 = s + jax.random.uniform(k0, s.shape, minval=-EPS, maxval=EPS)
            a_ref = mu1 + sd * jax.random.normal(k1, mu1.shape)
            g = jax.grad(pgd_loss)

            def body(i, x):
                xi = jax.random.normal(jax.random.fold_in(k1, i + 1), mu1.shape)
                return project(x + ALPHA * jnp.sign(g(x, a_ref, xi)), s)

        return jax.lax.fori_loop(0, iterations, body, s0)

    return run


def main():
    layers, activation, log_std, norm = load_policy(ARGS.policy)
    obs_dim = layers[0][0].shape[0]
    run = make_attack(layers, activation, log_std, norm, ARGS.attack, ARGS.iterations)
    key = jax.random.PRNGKey(ARGS.seed)
    results = []
    for b in (int(x) for x in ARGS.batch.split(",")):
        s = jax.random.normal(jax.random.PRNGKey(ARGS.seed + b), (b, obs_dim), jnp.float32)
        run(s, key).block_until_ready()  # compile + warm-up
        calls, t0 = 0, time.perf_counter()
        while True:
            run(s, key).block_until_ready()
            calls += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= ARGS.min_seconds:
                break
        per_call = elapsed / calls
        results.append({"batch": b, "iterations": ARGS.iterations, "repeats": calls, "seconds_per_call": per_call,
                        "obs_iters_per_s": b * ARGS.iterations / per_call, "threads": ARGS.threads})
    out = {"results": results, "attack": ARGS.attack, "jax_version": jax.__version__, "threads": ARGS.threads}
    if ARGS.json:
        print(json.dumps(out))
    else:
        for r in results:
            print(f"batch {r['batch']:>5}: {r['obs_iters_per_s']:>12,.0f} obs-iter/s ({r['seconds_per_call'] * 1e3:.2f} ms per call)")


if __name__ == "__main__":
    main()
