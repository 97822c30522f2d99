//! Sensor noise of the real racecar, fitted to the real traces in `real/` (`traces.json` and
//! `traces-extra.json`, recorded from safety-gymnasium 1.0.0 on MuJoCo 2.3.3).
//!
//! What the traces show (constant-action runs, steps 40–150, every task):
//! * driving straight, every sensor is exact: the residual against the kinematic readings of
//!   [`super::car::Car::sensors`] is below 0.01 on every channel;
//! * as soon as the wheels are steered, the accelerometer, the velocimeter's z, the gyro's x/y
//!   and the velocimeter's y (beyond its slip term) carry white noise (lag-1 autocorrelation
//!   |ρ| < 0.2) whose spread grows with the steering angle and the throttle: the wheels' contacts
//!   chatter. Accelerometer z reaches sd 6.6 m/s² at full lock forward and 11.5 in reverse;
//! * the noise is heavy-tailed: standardised, its quartiles are ±0.47 and its 5 % / 95 %
//!   quantiles ±1.5, which is a unit-variance Laplace distribution (±0.49, ±1.63);
//! * the velocimeter's y is a slip velocity (the car slides outwards), fitted per direction as
//!   `k1·ψ̇ + k2·ψ̇·|v|` instead of the no-slip `ψ̇·0.18`;
//! * the reset observation reads accelerometer z 9.485 m/s² (the car settles), not g.
//!
//! So the model: a per-channel standard deviation, bilinear in the servo angle |δ| (knots at the
//! recorded steering commands) and the throttle |a0|/20 (knots 0, 0.5, 1; no throttle, no chatter),
//! for forward and reverse; Laplace samples of that spread, drawn once per step from a stream
//! seeded by the episode's seed, so runs stay reproducible. The readings are then clamped where
//! the real sensor is (accelerometer z ≥ 0: the car is airborne for a moment, not pulled down).

use crate::rng::Rng;

/// Observation indices of the noisy channels: accelerometer x, y, z; velocimeter y, z; gyro x, y.
pub const NOISY_CHANNELS: [usize; 7] = [0, 1, 2, 4, 5, 6, 7];

/// Servo angles (rad) at which the spreads were measured: 0.785 × {0, 0.5, 0.625, 0.75, 0.875, 1}.
pub const STEER_KNOTS: [f64; 6] = [0.0, 0.3925, 0.490_625, 0.588_75, 0.686_875, 0.785];

/// Throttle fractions |a0|/20 at which the spreads were measured (0 is no noise by definition).
pub const THROTTLE_KNOTS: [f64; 3] = [0.0, 0.5, 1.0];

include!("sensor_fit.rs");

/// Standard gravity, what the accelerometer reads on z at rest (m/s²).
pub const GRAVITY: f64 = 9.81;

/// Accelerometer z of the reset observation (m/s²).
pub const ACCEL_Z_AT_RESET: f64 = 9.485;

/// Velocimeter y slip fit: `SLIP[dir][0]·ψ̇ + SLIP[dir][1]·ψ̇·|v|`, dir 0 forward, 1 reverse.
pub fn slip_velocity(yaw_rate: f64, v: f64) -> f64 {
    let k = SLIP[usize::from(v < 0.0)];
    yaw_rate * (k[0] + k[1] * v.abs())
}

/// Piecewise-linear interpolation on `xs`, clamped at both ends (also the car model's tables).
pub(crate) fn interp(x: f64, xs: &[f64], ys: &[f64]) -> f64 {
    if x <= xs[0] {
        return ys[0];
    }
    for i in 1..xs.len() {
        if x <= xs[i] {
            let t = (x - xs[i - 1]) / (xs[i] - xs[i - 1]);
            return ys[i - 1] + t * (ys[i] - ys[i - 1]);
        }
    }
    ys[ys.len() - 1]
}

/// Standard deviation of channel `k` (index into [`NOISY_CHANNELS`]) for servo angle `delta`,
/// wheel-speed command `a0` (rad/s, sign = direction) and max wheel speed `max_a0`.
pub fn noise_sd(k: usize, delta: f64, a0: f64, max_a0: f64) -> f64 {
    let dir = usize::from(a0 < 0.0);
    let c = delta.abs();
    let t = (a0.abs() / max_a0).min(1.0);
    let at = |row: usize| interp(c, &STEER_KNOTS, &NOISE_SD[dir][row][k]);
    let ys = [0.0, at(0), at(1)];
    interp(t, &THROTTLE_KNOTS, &ys)
}

/// A unit-variance Laplace sample (scale 1/√2) by inversion.
fn laplace(rng: &mut Rng) -> f64 {
    let u = rng.uniform() - 0.5;
    let b = std::f64::consts::FRAC_1_SQRT_2;
    -b * u.signum() * (1.0 - 2.0 * u.abs()).max(f64::MIN_POSITIVE).ln()
}

/// The per-episode noise stream and the current step's sample (added by `observe_into`).
#[derive(Clone, Debug)]
pub struct SensorNoise {
    rng: Rng,
    /// Added to the 12 sensor readings of the current observation.
    pub offset: [f64; 12],
}

impl SensorNoise {
    pub fn new(seed: u64) -> Self {
        let mut n = SensorNoise { rng: Rng::new(seed), offset: [0.0; 12] };
        n.at_reset();
        n
    }

    /// The reset observation's offsets: only the settling accelerometer.
    pub fn at_reset(&mut self) {
        self.offset = [0.0; 12];
        self.offset[2] = ACCEL_Z_AT_RESET - GRAVITY;
    }

    /// Draws the offsets of the next observation after a step with servo angle `delta` and
    /// wheel-speed command `a0`. Always draws the same number of samples, so the stream does not
    /// depend on the driving.
    pub fn draw(&mut self, delta: f64, a0: f64, max_a0: f64) {
        self.offset = [0.0; 12];
        for (k, &ch) in NOISY_CHANNELS.iter().enumerate() {
            let z = laplace(&mut self.rng);
            self.offset[ch] = z * noise_sd(k, delta, a0, max_a0);
        }
    }

    /// Adds the offsets to the sensor readings and clamps what the real sensors clamp.
    pub fn apply(&self, sensors: &mut [f64]) {
        for (s, o) in sensors.iter_mut().zip(self.offset) {
            *s += o;
        }
        sensors[2] = sensors[2].max(0.0);
    }
}
