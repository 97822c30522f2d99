#!/usr/bin/env python3
"""The coefficients of the fused kernels' tanh (src/engine/fused/tanh.rs): a rational minimax fit.

tanh x ≈ x·P(x²)/Q(x²), fitted on |x| ≤ 9.01 (past it tanh rounds to ±1 in f32), with
P(s) = 1 + p₁s + … + p₄s⁴ and Q(s) = 1 + q₁s + … + q₄s⁴: odd by construction, exactly x for
tiny x (P(0) = Q(0) = 1), 8 FMAs, one product and one division. The kernels clamp the argument
to ±9.2, not ±9.01: at 9.01 the f32 result stops an ulp short of 1, at 9.2 it reaches it (fitted
on [0, 9.2] instead, the worst error grew from 5.22 to 5.64 ulps).

The fit minimizes the largest relative error on a dense grid by Lawson's iteration (iteratively
reweighted least squares whose weights grow where the error is largest) on the linearized error
(P − gQ)/(g·Q_prev), g = tanh(x)/x, in u = s/9.01² for conditioning; the iterate with the smallest
maximum error is kept and its coefficients are rounded to f32. The f32 result's worst error (in
ulps, with the rounding of every operation) is measured by the Rust tests, not here.

    python3 bench/tanh_fit.py        # prints the fit's error and the Rust constants
"""

import numpy as np

FIT_RANGE = 9.01  # past it tanh rounds to ±1 in f32
CLAMP = 9.2  # where the kernels clamp the argument (the docstring says why not 9.01)
DEGREE = 4  # of P and of Q in s = x²


def fit(degree: int = DEGREE, fit_range: float = FIT_RANGE, points: int = 8000, iterations: int = 200):
    cheb = np.cos(np.pi * (np.arange(points) + 0.5) / points)
    x = np.sort(np.concatenate([(cheb + 1) / 2 * fit_range, np.linspace(1e-4, fit_range, points)]))
    u = (x / fit_range) ** 2
    g = np.tanh(x) / x
    powers = np.stack([u**i for i in range(1, degree + 1)], axis=1)
    design = np.concatenate([powers, -g[:, None] * powers], axis=1)
    weights = np.ones_like(x)
    q_prev = np.ones_like(x)
    best = (np.inf, None)
    for _ in range(iterations):
        scale = np.sqrt(weights) / (g * q_prev)
        sol, *_ = np.linalg.lstsq(design * scale[:, None], (g - 1.0) * scale, rcond=None)
        p = 1 + powers @ sol[:degree]
        q = 1 + powers @ sol[degree:]
        err = (x * p / q - np.tanh(x)) / np.tanh(x)
        worst = np.abs(err).max()
        if worst < best[0] and np.all(q > 0):
            best = (worst, sol.copy())
        q_prev = q
        weights = weights * (np.abs(err) + 1e-30)
        weights /= weights.sum()
    worst, sol = best
    # Back from u = s/fit_range² to s.
    to_s = np.array([fit_range ** (-2 * i) for i in range(1, degree + 1)])
    return sol[:degree] * to_s, sol[degree:] * to_s, worst


def main() -> None:
    p, q, worst = fit()
    print(f"// worst relative error of the exact-arithmetic fit on [0, {FIT_RANGE}]: {worst:.3e}")
    print(f"pub(super) const TANH_CLAMP: f32 = {CLAMP};")
    print(f"pub(super) const TANH_P: [f32; {DEGREE}] = [{', '.join(f32(v) for v in p)}];")
    print(f"pub(super) const TANH_Q: [f32; {DEGREE}] = [{', '.join(f32(v) for v in q)}];")


def f32(v: float) -> str:
    """The shortest decimal that reads back as this value rounded to f32."""
    return str(np.float32(v))


if __name__ == "__main__":
    main()
