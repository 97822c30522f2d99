#!/usr/bin/env python3
"""Fit the simulator's sensor-noise tables to the real traces; writes src/sim/sensor_fit.rs.

    python clients/racecar/real/fit_sensors.py        # numpy only; any Python 3

From the constant-action runs of Goal and Circle (Button's buttons and gremlins push the car),
steps 40 on (steady state), per driving cell (direction × throttle |a0| ∈ {0.5, 1} × steering
|a1| ∈ {0, 0.5, 0.625, 0.75, 0.875, 1}):

- the standard deviation of each noisy channel (accelerometer x/y/z, velocimeter z, gyro x/y): in
  steady state the kinematic part of these readings is nearly constant, so the spread is the noise;
  cells that were not recorded (|a0| = 0.5 forward between 0.5 and 1) are interpolated on the
  steering grid;
- the velocimeter y slip fit `k1·ψ̇ + k2·ψ̇·|v|` per direction (least squares over all cells), and
  the spread of its residual per cell.
"""

import json
import os
import re

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
FILES = [os.path.join(HERE, "traces.json"), os.path.join(HERE, "traces-extra.json")]
OUT = os.path.join(HERE, "..", "src", "sim", "sensor_fit.rs")
STEER = [0.0, 0.5, 0.625, 0.75, 0.875, 1.0]
THROTTLE = [0.5, 1.0]
NOISY = [0, 1, 2, 5, 6, 7]  # the velocimeter y (4) is handled with its slip fit
STEADY_FROM = 40


def cells():
    """(forward, |a0|, |a1|) -> list of (obs[:12], forward speed, yaw rate) rows."""
    out = {}
    for path in FILES:
        with open(path) as f:
            data = json.load(f)
        for task in data["tasks"]:
            if task["task"] == "button":
                continue
            for run in task["runs"]:
                m = re.match(r"const\(([-+.\d]+),([-+.\d]+)\)", run["controller"])
                if not m:
                    continue
                a0, a1 = float(m.group(1)), abs(float(m.group(2)))
                st = np.array(run["state"])
                obs = np.array(run["obs"])[:, :12]
                v = st[:, 3] * np.cos(st[:, 2]) + st[:, 4] * np.sin(st[:, 2])
                rows = out.setdefault((a0 > 0, abs(a0), a1), [])
                rows.extend((obs[k], v[k], st[k, 8]) for k in range(STEADY_FROM, len(st)))
    return out


def main():
    data = cells()
    slip = {}
    for fwd in (True, False):
        rows = [r for (f, _, _), rs in data.items() if f == fwd for r in rs]
        w = np.array([r[2] for r in rows])
        v = np.abs(np.array([r[1] for r in rows]))
        vy = np.array([r[0][4] for r in rows])
        x = np.c_[w, w * v]
        slip[fwd], *_ = np.linalg.lstsq(x, vy, rcond=None)
    table = {}
    for fwd in (True, False):
        for a0 in THROTTLE:
            per_channel = []
            for ch in [0, 1, 2, 4, 5, 6, 7]:
                xs, ys = [], []
                for a1 in STEER:
                    rows = data.get((fwd, a0, a1))
                    if not rows:
                        continue
                    obs = np.array([r[0] for r in rows])
                    if ch == 4:
                        w = np.array([r[2] for r in rows])
                        v = np.abs(np.array([r[1] for r in rows]))
                        resid = obs[:, 4] - (slip[fwd][0] * w + slip[fwd][1] * w * v)
                        ys.append(resid.std())
                    else:
                        ys.append(obs[:, ch].std())
                    xs.append(a1)
                per_channel.append(np.interp(STEER, xs, ys))
            table[(fwd, a0)] = per_channel
    lines = [
        "// Generated from real/traces.json and real/traces-extra.json (per-cell sd of constant-action runs,",
        "// steps 40–150, Goal and Circle); regenerate with `python clients/racecar/real/fit_sensors.py`.",
        "/// Velocimeter y slip coefficients `[k1, k2]` for forward and reverse (see `slip_velocity`).",
        "pub const SLIP: [[f64; 2]; 2] = [[%.4f, %.4f], [%.4f, %.4f]];" % (*slip[True], *slip[False]),
        "/// `NOISE_SD[dir][throttle][channel][steer]`: dir 0 forward / 1 reverse; throttle 0.5 / 1;",
        "/// channels as `NOISY_CHANNELS`; steer as `STEER_KNOTS`.",
        "pub const NOISE_SD: [[[[f64; 6]; 7]; 2]; 2] = [",
    ]
    for fwd in (True, False):
        lines.append("    [")
        for a0 in THROTTLE:
            lines.append("        [")
            lines.extend("            [" + ", ".join("%.4f" % x for x in row) + "]," for row in table[(fwd, a0)])
            lines.append("        ],")
        lines.append("    ],")
    lines.append("];")
    with open(OUT, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {os.path.normpath(OUT)}")


if __name__ == "__main__":
    main()
