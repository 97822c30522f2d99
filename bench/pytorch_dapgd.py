#!/usr/bin/env python3
"""PyTorch reference timing of the DAPGD observation attack, for comparison with rlattack.

Loads an rlattack policy safetensors file, rebuilds its mean network as a torch
MLP and times the same DAPGD loop rlattack runs, on the CPU:

    s0 = s + 0.001 * randn
    mu1 = net(normalize(s))                        # once, without grad
    repeat N times:
        mu2 = net(normalize(s_adv))
        D_B = sum_batch sum_act (mu1 - mu2)^2 / (8 v) + 0.5 ln(v / (s1 s2)),
              v = (s1^2 + s2^2) / 2,  s1 = s2 = exp(log_std)
        g = dD_B / ds_adv
        s_adv = s_adv + alpha * sign(g)
        s_adv = s + clamp(s_adv - s, -eps, eps)

with eps = 0.1 and alpha = 2/255.  Only the gradient with respect to the
observations is computed (the network's parameters do not require grad).

Usage (torch, safetensors and numpy installed, e.g. in a venv):

    python bench/pytorch_dapgd.py --policy policy.safetensors \
        --iterations 100 --batch 1,64,1024 --threads 2 --json

See bench/README.md.
"""

import argparse
import json
import re
import struct
import sys
import time

import torch
from safetensors.torch import load_file

EPS = 0.1
ALPHA = 2.0 / 255.0


def read_metadata(path):
    """The `__metadata__` map of a safetensors file, read from its raw header."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n).decode("utf-8"))
    return header.get("__metadata__") or {}


class Policy(torch.nn.Module):
    def __init__(self, linears, activation, log_std, norm_mean, norm_std, clip):
        super().__init__()
        self.linears = torch.nn.ModuleList(linears)
        self.activation = activation
        self.register_buffer("log_std", log_std)
        self.norm_mean = norm_mean
        self.norm_std = norm_std
        self.clip = clip

    def normalize(self, s):
        if self.norm_mean is None:
            return s
        z = (s - self.norm_mean) / self.norm_std
        if self.clip is not None:
            z = torch.clamp(z, -self.clip, self.clip)
        return z

    def forward(self, s):
        x = self.normalize(s)
        last = len(self.linears) - 1
        for i, lin in enumerate(self.linears):
            x = lin(x)
            if i != last:
                x = self.activation(x)
        return x


ACTIVATIONS = {
    "tanh": torch.tanh,
    "relu": torch.relu,
    "elu": torch.nn.functional.elu,
    "leaky_relu": torch.nn.functional.leaky_relu,
    "identity": lambda x: x,
}


def load_policy(path):
    meta = read_metadata(path)
    tensors = load_file(path)
    dist = meta.get("distribution", "gaussian")
    if dist != "gaussian":
        sys.exit("only Gaussian policies are supported by this benchmark (distribution=%r)" % dist)
    act_name = meta.get("activation", "tanh")
    if act_name not in ACTIVATIONS:
        sys.exit("unsupported activation %r" % act_name)

    idx = sorted(
        int(m.group(1))
        for m in (re.fullmatch(r"mean\.(\d+)\.weight", k) for k in tensors)
        if m
    )
    if not idx:
        sys.exit("no mean.<i>.weight tensors in %s" % path)
    linears = []
    for i in idx:
        w = tensors["mean.%d.weight" % i].float()
        b = tensors["mean.%d.bias" % i].float()
        lin = torch.nn.Linear(w.shape[1], w.shape[0])
        with torch.no_grad():
            lin.weight.copy_(w)
            lin.bias.copy_(b)
        linears.append(lin)
    for a, b in zip(linears, linears[1:]):
        if a.out_features != b.in_features:
            sys.exit("layer shapes do not chain: %d -> %d" % (a.out_features, b.in_features))

    if "log_std" not in tensors:
        sys.exit("a state-independent log_std [act_dim] tensor is required")
    log_std = tensors["log_std"].float().reshape(-1)
    if log_std.numel() != linears[-1].out_features:
        sys.exit("log_std has %d entries, expected %d" % (log_std.numel(), linears[-1].out_features))

    norm_mean = tensors.get("obs_normalizer._mean")
    norm_std = tensors.get("obs_normalizer._std")
    if (norm_mean is None) != (norm_std is None):
        sys.exit("obs_normalizer needs both _mean and _std")
    clip = None
    if norm_mean is not None:
        norm_mean = norm_mean.float().reshape(-1)
        norm_std = norm_std.float().reshape(-1)
        if "obs_clip" in meta:
            clip = float(meta["obs_clip"])

    policy = Policy(linears, ACTIVATIONS[act_name], log_std, norm_mean, norm_std, clip)
    policy.requires_grad_(False)
    policy.eval()
    return policy, meta


def dapgd(policy, s, iterations, eps=EPS, alpha=ALPHA):
    """One DAPGD attack of `iterations` steps on the batch `s`; returns s_adv."""
    with torch.no_grad():
        mu1 = policy(s)
        std = torch.exp(policy.log_std)
        s1 = std
        s2 = std
        v = (s1 * s1 + s2 * s2) / 2.0
        log_term = 0.5 * torch.log(v / (s1 * s2))
        s_adv = s + 0.001 * torch.randn_like(s)
    for _ in range(iterations):
        s_adv = s_adv.detach().requires_grad_(True)
        mu2 = policy(s_adv)
        d_b = ((mu1 - mu2) ** 2 / (8.0 * v) + log_term).sum()
        (grad,) = torch.autograd.grad(d_b, s_adv)
        with torch.no_grad():
            s_adv = s_adv + alpha * torch.sign(grad)
            s_adv = s + torch.clamp(s_adv - s, -eps, eps)
    return s_adv.detach()


def pgd(policy, s, iterations, eps=EPS, alpha=ALPHA):
    """PGD for a Gaussian policy: uniform start in the ball; each step follows the gradient of the
    squared error between a fresh sample at s_adv and a sample at the clean s."""
    with torch.no_grad():
        std = torch.exp(policy.log_std)
        mu1 = policy(s)
        a_ref = mu1 + std * torch.randn_like(mu1)
        s_adv = s + (2.0 * torch.rand_like(s) - 1.0) * eps
    for _ in range(iterations):
        s_adv = s_adv.detach().requires_grad_(True)
        a = policy(s_adv) + std * torch.randn_like(mu1)
        loss = ((a - a_ref) ** 2).sum()
        (grad,) = torch.autograd.grad(loss, s_adv)
        with torch.no_grad():
            s_adv = s_adv + alpha * torch.sign(grad)
            s_adv = s + torch.clamp(s_adv - s, -eps, eps)
    return s_adv.detach()


ATTACKS = {"dapgd": dapgd, "pgd": pgd}


def bench_batch(policy, obs_dim, batch, iterations, repeats, min_seconds, seed, attack=dapgd):
    gen = torch.Generator().manual_seed(seed)
    s = torch.randn(batch, obs_dim, generator=gen)
    torch.manual_seed(seed + 1)
    attack(policy, s, iterations)  # warm-up
    t0 = time.perf_counter()
    if repeats is None:
        # Time whole calls until at least `min_seconds` have passed.
        repeats = 0
        while True:
            attack(policy, s, iterations)
            repeats += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_seconds:
                break
    else:
        for _ in range(repeats):
            attack(policy, s, iterations)
        elapsed = time.perf_counter() - t0
    per_call = elapsed / repeats
    return {
        "batch": batch,
        "iterations": iterations,
        "repeats": repeats,
        "seconds_per_call": per_call,
        "obs_iters_per_s": batch * iterations / per_call,
        "threads": torch.get_num_threads(),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="rlattack policy .safetensors file")
    p.add_argument("--attack", choices=sorted(ATTACKS), default="dapgd")
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--batch", default="1,64,1024", help="comma-separated batch sizes")
    p.add_argument("--repeats", type=int, default=None,
                   help="timed calls per batch size (default: enough for --min-seconds)")
    p.add_argument("--min-seconds", type=float, default=2.0,
                   help="target total timed seconds per batch size when --repeats is not given")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args()

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    batches = [int(b) for b in args.batch.split(",") if b.strip()]
    policy, _meta = load_policy(args.policy)
    obs_dim = policy.linears[0].in_features

    results = []
    with torch.enable_grad():
        for b in batches:
            results.append(
                bench_batch(policy, obs_dim, b, args.iterations, args.repeats, args.min_seconds, args.seed, ATTACKS[args.attack])
            )

    if args.json:
        print(json.dumps({
            "results": results,
            "attack": args.attack,
            "torch_version": torch.__version__,
            "threads": torch.get_num_threads(),
        }, indent=2))
    else:
        print("torch %s, %d thread(s), obs_dim %d, hidden %s, act_dim %d" % (
            torch.__version__, torch.get_num_threads(), obs_dim,
            [l.out_features for l in policy.linears[:-1]], policy.linears[-1].out_features))
        print("%8s %10s %8s %16s %16s" % ("batch", "iterations", "repeats", "s/call", "obs*iters/s"))
        for r in results:
            print("%8d %10d %8d %16.6f %16.0f" % (
                r["batch"], r["iterations"], r["repeats"], r["seconds_per_call"], r["obs_iters_per_s"]))


if __name__ == "__main__":
    main()
