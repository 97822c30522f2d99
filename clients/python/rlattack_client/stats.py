"""The statistics of ``racecar eval``, in Python, giving the same numbers bit for bit.

- **CI of a mean**: a percentile bootstrap with 2000 resamples. Episodes are resampled with
  replacement *within each seed* (stratified). The statistic is the mean over episodes.
- **Paired difference** ``a − b``: the same bootstrap over the per-episode differences.
  Every cell of an evaluation resets episode ``k`` with the same env seed, so episode ``k`` of one
  row and of another start from the same state.
- **p-value**: a two-sided Wilcoxon signed-rank test on the per-episode differences, with zero
  differences dropped. It uses the exact null distribution when n ≤ 50 and there are neither
  zeros nor tied |d|. Otherwise it uses the normal approximation with tie and continuity
  corrections. These are the choices of ``scipy.stats.wilcoxon(zero_method="wilcox",
  correction=True, method="auto")``.

The generator is the racecar crate's (SplitMix64 seeding xoshiro256++), seeded from the
evaluation's seed and a label per statistic. Sums run left to right, as there. So a report is the
same bytes on every run, and the same numbers as the Rust implementation on the same values: the
functions on the shared fixture ``tests/fixtures/stats/cross-check.json`` (repository root), and a
whole ``racecar eval`` report rebuilt by ``rlattack_client.report`` from its per-episode values
(``tests/fixtures/stats/racecar-eval.json``).
"""

from __future__ import annotations

import math
from typing import Dict, List, Sequence

BOOTSTRAP_RESAMPLES = 2000
ALPHA = 0.05
METHOD = ("95% CIs: percentile bootstrap (2000 resamples) over episodes, stratified by seed; "
          "paired differences per episode (cells of a task share their environment seeds); p-values: two-sided Wilcoxon "
          "signed-rank test on the per-episode differences (zeros dropped; exact for n ≤ 50 without zeros or ties, else "
          "normal approximation with tie and continuity correction)")

_MASK = (1 << 64) - 1


def _splitmix64(state: int):
    """(new state, output) of one SplitMix64 step."""
    state = (state + 0x9E3779B97F4A7C15) & _MASK
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return state, z ^ (z >> 31)


def mix_seed(parts: Sequence[int]) -> int:
    """Several words mixed into one seed (order matters)."""
    s = 0x243F6A8885A308D3
    for p in parts:
        s ^= p & _MASK
        s, _ = _splitmix64(s)
        _, s = _splitmix64(s)
    return s


def stat_seed(base: int, label: str) -> int:
    """The seed of one statistic: the evaluation's seed and an FNV-1a hash of the label."""
    h = 0xCBF29CE484222325
    for c in label.encode():
        h = ((h ^ c) * 0x100000001B3) & _MASK
    return mix_seed([base, h])


def _rotl(x: int, k: int) -> int:
    return ((x << k) | (x >> (64 - k))) & _MASK


class Rng:
    """xoshiro256++, seeded by SplitMix64."""

    def __init__(self, seed: int):
        sm, s = seed & _MASK, []
        for _ in range(4):
            sm, out = _splitmix64(sm)
            s.append(out)
        self.s = s

    def next_u64(self) -> int:
        s = self.s
        result = (_rotl((s[0] + s[3]) & _MASK, 23) + s[0]) & _MASK
        t = (s[1] << 17) & _MASK
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = _rotl(s[3], 45)
        return result

    def uniform(self) -> float:
        """Uniform in [0, 1) with 53 random bits."""
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))


def _sum(xs) -> float:
    # Left to right, as Rust's `Iterator::sum` (Python 3.12's `sum` compensates, math.fsum rounds once).
    t = 0.0
    for x in xs:
        t += x
    return t


def mean(xs: Sequence[float]) -> float:
    return _sum(xs) / max(len(xs), 1)


def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Percentile q ∈ [0, 1] of sorted data, linear interpolation (numpy's default)."""
    if not sorted_values:
        return math.nan
    pos = q * (len(sorted_values) - 1)
    lo, hi = math.floor(pos), math.ceil(pos)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


def bootstrap_means(values: Sequence[float], strata: Sequence[int], resamples: int, seed: int) -> List[float]:
    """The sorted bootstrap distribution of the mean, resampled within each stratum."""
    groups: List[List[float]] = []
    for v, s in zip(values, strata):
        while len(groups) <= s:
            groups.append([])
        groups[s].append(v)
    groups = [g for g in groups if g]
    n = sum(len(g) for g in groups)
    rng = Rng(seed)
    out = []
    for _ in range(resamples):
        total = 0.0
        for g in groups:
            m = len(g)
            for _ in range(m):
                total += g[min(int(rng.uniform() * m), m - 1)]
        out.append(total / max(n, 1))
    out.sort()
    return out


def estimate(values: Sequence[float], strata: Sequence[int], seed: int) -> Dict[str, float]:
    """Mean and its 95 % percentile-bootstrap CI, stratified."""
    boot = bootstrap_means(values, strata, BOOTSTRAP_RESAMPLES, seed)
    return {"mean": mean(values), "ci_low": percentile(boot, ALPHA / 2), "ci_high": percentile(boot, 1 - ALPHA / 2)}


def paired(a: Sequence[float], b: Sequence[float], strata: Sequence[int], seed: int) -> Dict[str, object]:
    """a − b per episode: its mean with a CI, and the Wilcoxon p-value."""
    d = [x - y for x, y in zip(a, b)]
    e = estimate(d, strata, seed)
    p = wilcoxon_p(d)
    return {"mean_diff": e["mean"], "ci_low": e["ci_low"], "ci_high": e["ci_high"], "p_value": p, "significant": p < ALPHA}


def wilcoxon_p(d: Sequence[float]) -> float:
    """Two-sided Wilcoxon signed-rank p-value of the differences (see the module docs)."""
    had_zeros = any(x == 0.0 for x in d)
    nz = sorted((x for x in d if x != 0.0 and math.isfinite(x)), key=abs)
    n = len(nz)
    if n == 0:
        return 1.0
    ranks = [0.0] * n
    ties = []
    i = 0
    while i < n:
        j = i
        while j + 1 < n and abs(nz[j + 1]) == abs(nz[i]):
            j += 1
        r = (i + j) / 2 + 1
        for k in range(i, j + 1):
            ranks[k] = r
        ties.append(j - i + 1)
        i = j + 1
    w_plus = _sum(r for x, r in zip(nz, ranks) if x > 0.0)
    total = n * (n + 1) / 2
    if n <= 50 and all(t == 1 for t in ties) and not had_zeros:
        return _exact_two_sided(n, min(w_plus, total - w_plus))
    mean_w = total / 2
    tie_term = _sum(float(t * t * t - t) for t in ties) / 48.0
    var = n * (n + 1) * (2 * n + 1) / 24 - tie_term
    if var <= 0.0:
        return 1.0
    t = min(w_plus, total - w_plus)
    z = (t - mean_w + 0.5) / math.sqrt(var)
    return min(2.0 * normal_cdf(-abs(z)), 1.0)


def _exact_two_sided(n: int, w: float) -> float:
    top = n * (n + 1) // 2
    counts = [0.0] * (top + 1)
    counts[0] = 1.0
    for k in range(1, n + 1):
        for s in range(top, k - 1, -1):
            counts[s] += counts[s - k]
    tail = _sum(counts[:min(math.floor(w), top) + 1])
    return min(2.0 * tail / 2.0 ** n, 1.0)


def normal_cdf(z: float) -> float:
    return 0.5 * _erfc(-z / math.sqrt(2.0))


def _erfc(x: float) -> float:
    # Numerical Recipes' Chebyshev fit (relative error < 1.2e-7), evaluated in the Rust order.
    z = abs(x)
    t = 1.0 / (1.0 + 0.5 * z)
    r = t * math.exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (
        -0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277)))))))))
    return r if x >= 0.0 else 2.0 - r
