//! Racecar dynamics: the 2-D dynamic-bicycle fit of research doc §1.3.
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
pub const GRAVITY: f64 = 9.81;
/// Collision footprint in the agent-origin frame (union of the car's collidable geoms).
pub const FOOT_X_MIN: f64 = -0.210;
pub const FOOT_X_MAX: f64 = 0.247;
pub const FOOT_HALF_Y: f64 = 0.145;

// Fit of L/R = tan(δ_eff) from the measured steady-state table (forward driving):
// tan_eff(c, s) = BASE(c) + BOOST(c)·max(0, s − 0.42), c = |δ|, s = |v| clamped to 1 m/s.
// BASE is the low-speed curve (rows a0 = 5, 10); BOOST is the extra turn-in the real car
// shows at high speed in hard turns (rear slides out).
const FIT_C: [f64; 6] = [0.0, 0.1, 0.2, 0.4, 0.6, 0.785];
const FIT_BASE: [f64; 6] = [0.0, 0.036, 0.083, 0.262, 0.49, 0.60];
const FIT_BOOST: [f64; 6] = [0.0, -0.014, -0.013, 0.02, 0.486, 0.91];
const FIT_BOOST_FROM: f64 = 0.42;

/// Piecewise-linear interpolation on the FIT_C grid, clamped at both ends.
fn interp(c: f64, ys: &[f64; 6]) -> f64 {
    if c <= FIT_C[0] {
        return ys[0];
    }
    for i in 1..FIT_C.len() {
        if c <= FIT_C[i] {
            let t = (c - FIT_C[i - 1]) / (FIT_C[i] - FIT_C[i - 1]);
            return ys[i - 1] + t * (ys[i] - ys[i - 1]);
        }
    }
    ys[ys.len() - 1]
}

/// tan of the effective (sagged) steering angle for servo angle `delta` at rear speed `v`.
pub fn tan_eff(delta: f64, v: f64) -> f64 {
    let c = delta.abs().min(MAX_STEER);
    let s = v.abs().min(1.0);
    let mut t = interp(c, &FIT_BASE) + interp(c, &FIT_BOOST) * (s - FIT_BOOST_FROM).max(0.0);
    if v < 0.0 {
        // Reverse turns much tighter in the measured rows (a0 = −10/−20 at 0.4 rad):
        // factor 1 + |v| fits both within ~10%. Capped at the geometric full lock.
        t = (t * (1.0 + s)).min(MAX_STEER.tan());
    }
    t.max(0.0).copysign(delta)
}

/// The servo's acceleration limit shrinks while steering (tyre scrub): the measured sample
/// reaches 0.642 m/s after 20 steps of [20, 0.3] instead of 0.70 straight, i.e. ≈8% less at
/// δ = 0.3 rad. Only that one point is measured; a linear 1 − 0.21·|δ|/0.785 fits it and is
/// the gentler extrapolation to full lock (−21%).
pub fn accel_factor(delta: f64) -> f64 {
    1.0 - ACCEL_TURN_DROP * (delta.abs() / MAX_STEER).min(1.0)
}

pub const ACCEL_TURN_DROP: f64 = 0.21;

/// Fraction of the commanded speed lost in a turn: (δ/0.785)²·(0.07 + 0.21·|v_cmd|),
/// fitted to the measured steady-state speeds (e.g. 0.72 m/s at full lock and a0 = 20).
pub fn turning_loss(delta: f64, v_cmd: f64) -> f64 {
    let c = (delta.abs() / MAX_STEER).min(1.0);
    c * c * (0.07 + 0.21 * v_cmd.abs().min(1.0))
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
}

impl Car {
    /// A car at rest whose agent-body origin is at (ox, oy) with heading yaw.
    pub fn at_origin(ox: f64, oy: f64, yaw: f64) -> Self {
        Car { x: ox - ORIGIN_AHEAD * yaw.cos(), y: oy - ORIGIN_AHEAD * yaw.sin(), yaw, v: 0.0, delta: 0.0, yaw_rate: 0.0, accel: 0.0, yaw_accel: 0.0 }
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
        let lim = ACCEL_LIMIT * accel_factor(self.delta);
        let acc = (SPEED_GAIN * (v_target - self.v)).clamp(-lim, lim);
        let v_old = self.v;
        self.v += acc * dt;
        let r_old = self.yaw_rate;
        let r = self.v * tan_eff(self.delta, self.v) / WHEELBASE;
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
    /// magnetometer (all body frame, at the sensor site). Noise-free (the real
    /// accelerometer is noisy in turns, sd ≈ 1–3 m/s²).
    pub fn sensors(&self, out: &mut [f64]) {
        let r = self.yaw_rate;
        let d = SITE_AHEAD;
        // Accelerometer: acceleration of the site in the body frame, minus gravity.
        out[0] = self.accel - r * r * d;
        out[1] = r * self.v + self.yaw_accel * d;
        out[2] = GRAVITY;
        out[3] = self.v;
        out[4] = r * d;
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
