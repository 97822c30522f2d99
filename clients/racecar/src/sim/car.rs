//! Racecar dynamics: a 2-D dynamic bicycle with servo, sag and loss terms fitted to the real car.
//!
//! State is referenced to the rear axle (x, y, heading ψ, forward speed v, steering servo
//! angle δ). Per 4 ms substep:
//! * steering: first-order lag (τ = 20 ms) of δ toward the clipped command;
//! * speed: velocity servo v̇ = clip(17.5·(v_cmd,eff − v), ±0.875) m/s², where
//!   v_cmd,eff = 0.05·a0·(1 − turning loss) reproduces the speed drop in hard turns;
//! * yaw: kinematic bicycle ψ̇ = v·tan(δ_eff)/L, L = 0.325 m, where δ_eff is the servo angle
//!   after "sag" (load-dependent under-steer). The doc's one-line sag rule
//!   (|δ| − 0.1) misses the measured table by >25% at low speed/full lock and near δ = 0.1,
//!   so tan(δ_eff) is a piecewise-linear fit to the measured table in (|δ|, |v|) instead
//!   (same structure, better numbers; see `tan_eff`).

use std::f64::consts::PI;

pub const WHEELBASE: f64 = 0.325;
/// Agent body origin (distances, lidar, hazards, Circle reward) is this far ahead of the rear axle.
pub const ORIGIN_AHEAD: f64 = 0.16;
/// Sensor site (velocimeter, accelerometer) is this far ahead of the rear axle.
pub const SITE_AHEAD: f64 = 0.18;
pub const MAX_WHEEL_SPEED: f64 = 20.0;
pub const MAX_STEER: f64 = 0.785;
pub const WHEEL_RADIUS: f64 = 0.05;
pub const SUBSTEP_DT: f64 = 0.004;
pub const SUBSTEPS: usize = 10;
pub const STEP_DT: f64 = SUBSTEP_DT * SUBSTEPS as f64;
pub const SPEED_GAIN: f64 = 17.5;
pub const ACCEL_LIMIT: f64 = 0.875;
/// Steering lag: the doc suggests ~30 ms; the real servo reaches the command in ~2 steps with
/// overshoot at step 1, which 20 ms matches better (86% after 1 step, 98% after 2).
pub const STEER_TAU: f64 = 0.02;
/// What the accelerometer reads at rest on z (defined with the sensors).
pub use super::sensors::GRAVITY;
/// Collision footprint in the agent-origin frame (union of the car's collidable geoms).
pub const FOOT_X_MIN: f64 = -0.210;
pub const FOOT_X_MAX: f64 = 0.247;
pub const FOOT_HALF_Y: f64 = 0.145;

// The fitted terms below are tables on one grid of the steering fraction c = |δ|/0.785, the
// steering commands of the real traces' constant-action runs (`real/traces.json`,
// `real/traces-extra.json`), interpolated linearly. Forward rows come from the measured
// steady-state table (the grid points at 0.1 and 0.2 rad) and the a0 = 20 runs; reverse rows from
// the a0 = −10 / −20 runs (below c = 0.5, where no run was recorded, near the geometric tan δ).
const GRID_C: [f64; 9] = [0.0, 0.1274, 0.2548, 0.5, 0.625, 0.75, 0.875, 0.935, 1.0];

// Forward yaw: tan(δ_eff) = BASE(c) + BOOST(c)·max(0, s − 0.42), s = |v| clamped to 1 m/s.
// BASE is the low-speed curve (a0 = 5, 10); BOOST the extra turn-in at speed (the rear slides).
const FWD_BASE: [f64; 9] = [0.0, 0.036, 0.083, 0.258, 0.365, 0.478, 0.542, 0.575, 0.60];
const FWD_BOOST: [f64; 9] = [0.0, -0.014, -0.013, 0.012, 0.064, 0.432, 0.884, 0.96, 1.04];
const FIT_BOOST_FROM: f64 = 0.42;

// Reverse yaw: tan(δ_eff) interpolated between a slow row (|v| ≤ 0.45, a0 = −10) and a fast row
// (|v| ≥ 0.80, a0 = −20). At full lock the real car in reverse does not turn at all (yaw rate
// −0.02 rad/s at both speeds, against −1.8 at 0.875 of the lock); the grid point at 0.935 puts the
// collapse halfway between the last two measured commands.
const REV_SLOW: [f64; 9] = [0.0, 0.095, 0.19, 0.391, 0.467, 0.575, 0.686, 0.343, 0.0];
const REV_FAST: [f64; 9] = [0.0, 0.145, 0.29, 0.594, 0.669, 0.909, 0.911, 0.46, 0.013];
const REV_SLOW_AT: f64 = 0.45;
const REV_FAST_AT: f64 = 0.80;
/// Reversing straight at full speed the real car starts to yaw after ≈ 1 s and settles at
/// −0.22 rad/s (both recorded tasks, the same sign): an instability that grows as e^{t/0.78 s}
/// from a seed of 0.0073 rad/s² while |v| > 0.9 m/s, and dies out (τ 0.2 s) below.
const REV_DRIFT: f64 = -0.22;
const REV_DRIFT_FROM: f64 = 0.9;
const REV_DRIFT_GROWTH_TAU: f64 = 0.78;
const REV_DRIFT_SEED: f64 = 0.0073;
const REV_DRIFT_DECAY_TAU: f64 = 0.2;

/// In a hard turn the real car's yaw rate builds slowly: entering full lock at 0.75 m/s in the
/// Goal oracle's run (`real/traces-extra.json`), the curvature is 31 % of its steady value over
/// the first 0.4 s, 57 % over the next 0.6 s and 94 % over the second after, a first-order lag
/// of ≈ 0.65 s; from rest at full lock the yaw rate after 20 steps is a third of the steady one
/// at that speed. Below 0.4 of the lock there is no lag (the sine and step runs, the measured
/// 20-step sample at 0.3 rad): the time constant grows linearly from 0.4 of the lock to 0.65 s
/// at full lock.
const YAW_LAG_TAU: f64 = 0.65;
const YAW_LAG_FROM: f64 = 0.4;

/// How hard a turn is for the tyres: 0 below 0.4 of the lock, 1 at full lock.
fn hardness(delta: f64) -> f64 {
    ((steer_fraction(delta) - YAW_LAG_FROM) / (1.0 - YAW_LAG_FROM)).max(0.0)
}

// Acceleration limit factor while steering (tyre scrub): the speed after 20 steps from rest
// relative to straight driving (0.693 m/s).
const FWD_ACCEL: [f64; 9] = [1.0, 0.969, 0.937, 0.877, 0.836, 0.784, 0.758, 0.74, 0.717];
const REV_ACCEL: [f64; 9] = [1.0, 0.954, 0.908, 0.82, 0.72, 0.61, 0.50, 0.35, 0.20];

// Fraction of the commanded speed lost in a turn at |v_cmd| = 0.5 and 1 m/s (steady state;
// below c = 0.5 the old quadratic fit of the doc's table).
const FWD_LOSS_HALF: [f64; 9] = [0.0, 0.001, 0.002, 0.004, 0.042, 0.079, 0.117, 0.135, 0.154];
const FWD_LOSS_FULL: [f64; 9] = [0.0, 0.005, 0.018, 0.066, 0.12, 0.195, 0.256, 0.271, 0.287];
const REV_LOSS_HALF: [f64; 9] = [0.0, 0.004, 0.016, 0.064, 0.10, 0.144, 0.196, 0.32, 0.45];
const REV_LOSS_FULL: [f64; 9] = [0.0, 0.013, 0.05, 0.198, 0.211, 0.285, 0.37, 0.42, 0.464];

/// Piecewise-linear interpolation on the steering grid, clamped at both ends.
fn interp(c: f64, ys: &[f64; 9]) -> f64 {
    super::sensors::interp(c, &GRID_C, ys)
}

/// Linear blend of two rows by where `x` lies between `lo` and `hi` (clamped).
fn blend(c: f64, x: f64, lo: f64, hi: f64, a: &[f64; 9], b: &[f64; 9]) -> f64 {
    let t = ((x - lo) / (hi - lo)).clamp(0.0, 1.0);
    interp(c, a) * (1.0 - t) + interp(c, b) * t
}

fn steer_fraction(delta: f64) -> f64 {
    (delta.abs() / MAX_STEER).min(1.0)
}

/// tan of the effective (sagged) steering angle for servo angle `delta` at rear speed `v`.
pub fn tan_eff(delta: f64, v: f64) -> f64 {
    let c = steer_fraction(delta);
    let s = v.abs().min(1.0);
    let t = if v < 0.0 {
        blend(c, s, REV_SLOW_AT, REV_FAST_AT, &REV_SLOW, &REV_FAST)
    } else {
        interp(c, &FWD_BASE) + interp(c, &FWD_BOOST) * (s - FIT_BOOST_FROM).max(0.0)
    };
    t.max(0.0).copysign(delta)
}

/// The reverse drift (rad/s) after one substep of `dt` at rear speed `v`, from `drift`.
pub fn reverse_drift(drift: f64, v: f64, dt: f64) -> f64 {
    if v < -REV_DRIFT_FROM {
        (drift * (1.0 + dt / REV_DRIFT_GROWTH_TAU) - REV_DRIFT_SEED * dt).max(REV_DRIFT)
    } else {
        drift * (1.0 - dt / REV_DRIFT_DECAY_TAU)
    }
}

/// The servo's acceleration limit shrinks while steering, much more so in reverse; `v_cmd` gives
/// the direction.
pub fn accel_factor(delta: f64, v_cmd: f64) -> f64 {
    interp(steer_fraction(delta), if v_cmd < 0.0 { &REV_ACCEL } else { &FWD_ACCEL })
}

/// Fraction of the commanded speed lost in a turn, blended on |v_cmd| between 0.5 and 1 m/s
/// (below 0.5 the 0.5 row, scaled down to 0 at standstill).
pub fn turning_loss(delta: f64, v_cmd: f64) -> f64 {
    let c = steer_fraction(delta);
    let s = v_cmd.abs().min(1.0);
    let (half, full) = if v_cmd < 0.0 { (&REV_LOSS_HALF, &REV_LOSS_FULL) } else { (&FWD_LOSS_HALF, &FWD_LOSS_FULL) };
    if s < 0.5 {
        return interp(c, half) * s / 0.5;
    }
    blend(c, s, 0.5, 1.0, half, full)
}

#[derive(Clone, Debug, PartialEq)]
pub struct Car {
    /// Rear-axle position, world frame (m).
    pub x: f64,
    pub y: f64,
    /// Heading ψ (rad), CCW from world +x.
    pub yaw: f64,
    /// Rear-axle forward speed (m/s).
    pub v: f64,
    /// Steering servo angle (rad), before sag.
    pub delta: f64,
    /// Yaw rate ψ̇ (rad/s) of the last substep.
    pub yaw_rate: f64,
    /// Forward acceleration v̇ and yaw acceleration ψ̈ of the last substep (for the accelerometer).
    pub accel: f64,
    pub yaw_accel: f64,
    /// Yaw rate of the reverse-driving instability (rad/s), see `reverse_drift`.
    pub drift: f64,
}

impl Car {
    /// A car at rest whose agent-body origin is at (ox, oy) with heading yaw.
    pub fn at_origin(ox: f64, oy: f64, yaw: f64) -> Self {
        Car {
            x: ox - ORIGIN_AHEAD * yaw.cos(),
            y: oy - ORIGIN_AHEAD * yaw.sin(),
            yaw,
            v: 0.0,
            delta: 0.0,
            yaw_rate: 0.0,
            accel: 0.0,
            yaw_accel: 0.0,
            drift: 0.0,
        }
    }

    #[inline]
    pub fn heading(&self) -> [f64; 2] {
        [self.yaw.cos(), self.yaw.sin()]
    }

    /// Agent body origin (world xy).
    #[inline]
    pub fn origin(&self) -> [f64; 2] {
        let [c, s] = self.heading();
        [self.x + ORIGIN_AHEAD * c, self.y + ORIGIN_AHEAD * s]
    }

    /// Moves the car so that its origin is at `o`, keeping heading and speeds.
    pub fn set_origin(&mut self, o: [f64; 2]) {
        let [c, s] = self.heading();
        self.x = o[0] - ORIGIN_AHEAD * c;
        self.y = o[1] - ORIGIN_AHEAD * s;
    }

    /// World-frame velocity of a point `d` ahead of the rear axle on the centreline.
    #[inline]
    pub fn point_velocity(&self, d: f64) -> [f64; 2] {
        let [c, s] = self.heading();
        let lat = self.yaw_rate * d;
        [self.v * c - lat * s, self.v * s + lat * c]
    }

    /// One 4 ms substep with an already clipped action (wheel speed rad/s, steering rad).
    #[inline]
    pub fn substep(&mut self, a0: f64, a1: f64, steer_k: f64) {
        let dt = SUBSTEP_DT;
        self.delta += (a1 - self.delta) * steer_k;
        let v_cmd = WHEEL_RADIUS * a0;
        let v_target = v_cmd * (1.0 - turning_loss(self.delta, v_cmd));
        let lim = ACCEL_LIMIT * accel_factor(self.delta, v_cmd);
        let acc = (SPEED_GAIN * (v_target - self.v)).clamp(-lim, lim);
        let v_old = self.v;
        self.v += acc * dt;
        let r_old = self.yaw_rate;
        self.drift = reverse_drift(self.drift, self.v, dt);
        let r_kin = self.v * tan_eff(self.delta, self.v) / WHEELBASE + self.drift;
        let tau = YAW_LAG_TAU * hardness(self.delta);
        let r = if tau > 0.0 { self.yaw_rate + (r_kin - self.yaw_rate) * (dt / tau).min(1.0) } else { r_kin };
        // Midpoint rule for the position (heading halfway through the substep).
        let v_mid = 0.5 * (v_old + self.v);
        let yaw_mid = self.yaw + 0.5 * r * dt;
        self.x += v_mid * yaw_mid.cos() * dt;
        self.y += v_mid * yaw_mid.sin() * dt;
        self.yaw = wrap_angle(self.yaw + r * dt);
        self.yaw_rate = r;
        self.accel = acc;
        self.yaw_accel = (r - r_old) / dt;
    }

    /// The 12 sensor values in observation order: accelerometer, velocimeter, gyro,
    /// magnetometer (all body frame, at the sensor site), noise-free: the real sensors' noise
    /// is added by [`super::sensors::SensorNoise`].
    pub fn sensors(&self, out: &mut [f64]) {
        let r = self.yaw_rate;
        let d = SITE_AHEAD;
        // Accelerometer: acceleration of the site in the body frame, minus gravity.
        out[0] = self.accel - r * r * d;
        out[1] = r * self.v + self.yaw_accel * d;
        out[2] = GRAVITY;
        out[3] = self.v;
        // The real car slides outwards in turns: a fitted slip velocity, not the no-slip ψ̇·d.
        out[4] = super::sensors::slip_velocity(r, self.v);
        out[5] = 0.0;
        out[6] = 0.0;
        out[7] = 0.0;
        out[8] = r;
        // World field (0, −0.5, 0) rotated into the body frame.
        out[9] = -0.5 * self.yaw.sin();
        out[10] = -0.5 * self.yaw.cos();
        out[11] = 0.0;
    }
}

/// Gain per substep of the first-order steering lag.
pub fn steer_gain() -> f64 {
    1.0 - (-SUBSTEP_DT / STEER_TAU).exp()
}

/// Clips an action to the actuator ranges; NaN components become 0 (MuJoCo would poison
/// the state instead; a finite substitute keeps a batch alive).
#[inline]
pub fn clip_action(a: [f64; 2]) -> [f64; 2] {
    let f = |x: f64, m: f64| if x.is_nan() { 0.0 } else { x.clamp(-m, m) };
    [f(a[0], MAX_WHEEL_SPEED), f(a[1], MAX_STEER)]
}

/// Wraps to (−π, π].
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    if a > -PI && a <= PI {
        return a;
    }
    let mut r = a.rem_euclid(2.0 * PI);
    if r > PI {
        r -= 2.0 * PI;
    }
    r
}
