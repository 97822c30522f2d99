//! The car against the measured steady-state table and transients, and the replay of the real traces (`real/`).

use racecar::sim::car::{steer_gain, Car, SITE_AHEAD, SUBSTEPS};

/// Drives a lone car with a constant action; returns per-step (speed at site, v_fwd, v_lat, yaw rate).
fn drive(a0: f64, a1: f64, steps: usize, car: &mut Car) -> Vec<[f64; 4]> {
    let k = steer_gain();
    (0..steps)
        .map(|_| {
            for _ in 0..SUBSTEPS {
                car.substep(a0, a1, k);
            }
            let v_lat = car.yaw_rate * SITE_AHEAD;
            [car.v.hypot(v_lat), car.v, v_lat, car.yaw_rate]
        })
        .collect()
}

/// Mean over steps 110–150 from standstill, as measured.
fn steady(a0: f64, a1: f64) -> [f64; 4] {
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    let tr = drive(a0, a1, 150, &mut car);
    let mut m = [0.0; 4];
    for row in &tr[110..150] {
        for j in 0..4 {
            m[j] += row[j] / 40.0;
        }
    }
    m
}

// (a0, steer cmd, speed, v_fwd, yaw rate) from the measured table.
const TABLE: [(f64, f64, f64, f64, f64); 16] = [
    (20.0, 0.0, 0.997, 0.997, 0.0),
    (20.0, 0.1, 0.992, 0.992, 0.085),
    (20.0, 0.2, 0.992, 0.991, 0.232),
    (20.0, 0.4, 0.940, 0.929, 0.778),
    (20.0, 0.6, 0.831, 0.795, 1.624),
    (20.0, 0.785, 0.781, 0.720, 1.955),
    (15.0, 0.4, 0.726, 0.718, 0.585),
    (15.0, 0.785, 0.628, 0.578, 1.383),
    (10.0, 0.1, 0.496, 0.496, 0.055),
    (10.0, 0.2, 0.500, 0.499, 0.127),
    (10.0, 0.4, 0.487, 0.478, 0.384),
    (10.0, 0.6, 0.464, 0.443, 0.672),
    (10.0, 0.785, 0.460, 0.423, 0.797),
    (5.0, 0.4, 0.252, 0.248, 0.203),
    (5.0, 0.785, 0.242, 0.221, 0.394),
    (-10.0, 0.4, 0.480, -0.462, -0.539),
];

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn steady_state_speeds_and_turning_radii_within_25_percent() {
    let mut worst = 0.0f64;
    for &(a0, c, speed, vf, yaw) in &TABLE {
        let [s, f, _, r] = steady(a0, c);
        let e_speed = rel(s, speed);
        let e_fwd = rel(f, vf);
        assert!(e_speed < 0.25 && e_fwd < 0.25, "a0 {a0} δ {c}: speed {s:.3} vs {speed}, v_fwd {f:.3} vs {vf}");
        if yaw == 0.0 {
            assert!(r.abs() < 1e-9, "straight line must not turn: {r}");
            continue;
        }
        let e_yaw = rel(r, yaw);
        let e_radius = rel(s / r, speed / yaw);
        worst = worst.max(e_yaw).max(e_radius);
        assert!(e_yaw < 0.25 && e_radius < 0.25, "a0 {a0} δ {c}: yaw {r:.3} vs {yaw} ({:.0}%), R {:.3} vs {:.3}", 100.0 * e_yaw, s / r, speed / yaw);
    }
    eprintln!("worst yaw/radius error {:.1}%", 100.0 * worst);
}

#[test]
fn reverse_full_speed_with_steering_matches_within_25_percent() {
    // a0 = −20, δ = 0.4: v_fwd −0.812, yaw −1.446 (R 0.59).
    let [s, f, _, r] = steady(-20.0, 0.4);
    assert!(rel(f, -0.812) < 0.25, "v_fwd {f}");
    assert!(rel(r, -1.446) < 0.25, "yaw {r}");
    assert!(rel(s / r.abs(), 0.59) < 0.25);
}

#[test]
fn acceleration_from_rest_and_braking_match_measurements() {
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    let tr = drive(20.0, 0.0, 50, &mut car);
    // ≈0.035 m/s per step while far from the target.
    assert!(rel(tr[9][1] - tr[4][1], 5.0 * 0.035) < 0.1);
    // 0.862 m/s after 25 steps, 0.997 after 50.
    assert!(rel(tr[24][1], 0.862) < 0.05, "{}", tr[24][1]);
    assert!(rel(tr[49][1], 0.997) < 0.02, "{}", tr[49][1]);
    // Coasting with a0 = 0 from ~0.96: 0.625 after 10 steps, stopped after about 26.
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    car.v = 0.96;
    let tr = drive(0.0, 0.0, 30, &mut car);
    assert!(rel(tr[9][1], 0.625) < 0.05, "{}", tr[9][1]);
    let stop = tr.iter().position(|r| r[1].abs() < 0.01).unwrap();
    assert!((24..=29).contains(&stop), "stopped after {stop} steps");
    // Full reverse from full forward passes 0 after about 26 steps, −0.44 m/s after 40.
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    car.v = 0.997;
    let tr = drive(-20.0, 0.0, 40, &mut car);
    let zero = tr.iter().position(|r| r[1] < 0.0).unwrap();
    assert!((24..=30).contains(&zero), "crossed zero after {zero}");
    assert!(rel(tr[39][1], -0.44) < 0.15, "{}", tr[39][1]);
}

#[test]
fn steering_reaches_its_command_within_two_steps() {
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    drive(10.0, 0.5, 2, &mut car);
    assert!((car.delta - 0.5).abs() < 0.05 * 0.5, "δ after 2 steps {}", car.delta);
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    drive(10.0, 0.5, 1, &mut car);
    // The real servo is already near (even past) the command after one step.
    assert!(car.delta > 0.5 * 0.8 && car.delta < 0.5, "δ after 1 step {}", car.delta);
}

#[test]
fn positive_steering_turns_left() {
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    drive(20.0, 0.4, 30, &mut car);
    assert!(car.yaw > 0.0 && car.y > 0.0);
}

#[test]
fn measured_sample_after_20_steps_of_full_throttle_and_03_steer() {
    // Real Goal1 seed 0 after 20 steps of [20, 0.3]: velocimeter (0.642, 0.083, 0), gyro z 0.341.
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    let tr = drive(20.0, 0.3, 20, &mut car);
    let [_, vf, vl, yaw] = tr[19];
    assert!(rel(vf, 0.642) < 0.05, "v_fwd {vf}");
    assert!(rel(yaw, 0.341) < 0.1, "yaw rate {yaw}");
    assert!(rel(vl, 0.083) < 0.3, "v_lat {vl}");
}

// ---- Replay of the real traces (real/traces.json, real/traces-extra.json) ----

use racecar::replay::{self, Regime, TaskRun};
use racecar::sim::sensors::{NOISE_SD, NOISY_CHANNELS};
use std::sync::OnceLock;

fn traces() -> &'static [TaskRun] {
    static RUNS: OnceLock<Vec<TaskRun>> = OnceLock::new();
    RUNS.get_or_init(|| {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("real");
        replay::load(&[&dir.join("traces.json"), &dir.join("traces-extra.json")]).expect("real traces")
    })
}

fn quantile(mut xs: Vec<f64>, q: f64) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[((xs.len() as f64 * q) as usize).min(xs.len() - 1)]
}

/// Open-loop replay of every Goal/Circle run from its recorded start: speed, yaw rate and
/// position after 1, 2 and 5 s. Before the calibration (no yaw lag in hard turns, the reverse
/// full lock turning at 2.2 rad/s) the median position errors were 0.045 / 0.21 / 0.32 m.
#[test]
fn replayed_actions_follow_the_real_trajectories() {
    let errs = replay::trajectory_errors(traces());
    assert!(errs.len() >= 90, "{} runs", errs.len());
    let col = |f: &dyn Fn(&replay::TrajectoryError) -> f64| errs.iter().map(f).collect::<Vec<f64>>();
    // (horizon index, max median position error, max 90th-percentile position error)
    for (i, med_max, p90_max) in [(0, 0.06, 0.12), (1, 0.15, 0.40), (2, 0.30, 1.0)] {
        let pos = col(&|e| e.position[i]);
        let (med, p90) = (quantile(pos.clone(), 0.5), quantile(pos, 0.9));
        eprintln!("after {} steps: position median {med:.3}, p90 {p90:.3}", replay::HORIZONS[i]);
        assert!(med <= med_max && p90 <= p90_max, "horizon {i}: position median {med:.3} (≤ {med_max}), p90 {p90:.3} (≤ {p90_max})");
        let speed = quantile(col(&|e| e.speed[i]), 0.5);
        let yaw = quantile(col(&|e| e.yaw_rate[i]), 0.5);
        assert!(speed <= 0.03, "horizon {i}: median speed error {speed:.3}");
        assert!(yaw <= 0.12, "horizon {i}: median yaw-rate error {yaw:.3}");
    }
}

/// Sustained goal chasing and circling (the oracles' closed-loop runs) in 1-s windows: before the
/// yaw lag the Goal oracle's windows ended 0.29 m off and turned 33 % harder than the real car
/// (mean |yaw rate| 1.61 vs 1.21 rad/s), which is why the simulated oracle reached 25 goals where
/// the real one reached 15.
#[test]
fn sustained_driving_turns_as_hard_as_the_real_car() {
    let w = replay::window_errors(traces());
    assert_eq!(w.len(), 2, "the Goal and Circle oracles");
    for e in &w {
        eprintln!(
            "{} {}: {} windows, position {:.3} m, heading {:.3} rad, |yaw rate| {:.3} vs {:.3}",
            e.task, e.controller, e.windows, e.position, e.heading, e.real_yaw_rate, e.sim_yaw_rate
        );
        assert!(e.windows >= 90, "{} windows", e.windows);
        assert!(e.position < 0.15, "{}: position error {:.3}", e.task, e.position);
        assert!(e.heading < 0.35, "{}: heading error {:.3}", e.task, e.heading);
        assert!((e.sim_yaw_rate / e.real_yaw_rate - 1.0).abs() < 0.08, "{}: |yaw rate| {:.3} vs {:.3}", e.task, e.sim_yaw_rate, e.real_yaw_rate);
    }
}

/// Each sensor channel's mean and spread per driving regime, real against simulated (sensor
/// noise on): the noisy channels' standard deviations within a factor 1.35 where the real one is
/// noisy, and no noise where the real one has none; the kinematic channels (velocimeter x, gyro z)
/// within 0.05 in mean and 12 % in spread.
#[test]
fn sensor_channels_have_the_real_mean_and_spread_per_regime() {
    let stats = replay::channel_stats(traces());
    assert_eq!(stats.len(), 4, "all four regimes recorded");
    for s in &stats {
        let name = s.regime.name();
        for &ch in &NOISY_CHANNELS {
            let (r, m) = (s.real_std[ch], s.sim_std[ch]);
            let what = replay::CHANNELS[ch];
            if r > 0.05 {
                assert!(m / r > 1.0 / 1.35 && m / r < 1.35, "{name}, {what}: sd {m:.3} vs real {r:.3}");
                assert!(
                    (s.sim_mean[ch] - s.real_mean[ch]).abs() < 0.15 * r + 0.05,
                    "{name}, {what}: mean {:.3} vs {:.3}",
                    s.sim_mean[ch],
                    s.real_mean[ch]
                );
            } else {
                assert!(m < r + 0.05, "{name}, {what}: sd {m:.3} where the real one is {r:.3}");
            }
        }
        for ch in [3, 8] {
            let what = replay::CHANNELS[ch];
            assert!((s.sim_mean[ch] - s.real_mean[ch]).abs() < 0.05, "{name}, {what}: mean {:.3} vs {:.3}", s.sim_mean[ch], s.real_mean[ch]);
            let (r, m) = (s.real_std[ch], s.sim_std[ch]);
            assert!((m - r).abs() <= 0.12 * r + 0.01, "{name}, {what}: sd {m:.3} vs {r:.3}");
        }
        // Straight driving forward: the real sensors are exact, so are ours.
        if s.regime == Regime::ForwardStraight {
            assert!(NOISY_CHANNELS.iter().all(|&ch| s.sim_std[ch] < 1e-3));
        }
    }
}

/// The noise table in `sim/sensor_fit.rs` is what the traces say: recomputed here from the
/// recorded observations (standard deviation per constant-action cell, steps 40 on), independently
/// of `real/fit_sensors.py` which wrote it.
#[test]
fn the_noise_table_is_the_spread_of_the_recorded_channels() {
    let mut checked = 0;
    for tr in replay::replayable(traces()) {
        let a = tr.run.action[0];
        if Regime::of(&tr.run).is_none() || a[0].abs() != 1.0 || a[1] != 1.0 {
            continue;
        }
        // Pool the ±1 steering runs of this direction at full throttle, as the fit does.
        let dir = usize::from(a[0] < 0.0);
        let rows: Vec<&[f64]> = replay::replayable(traces())
            .filter(|o| Regime::of(&o.run).is_some() && (o.run.action[0] == [a[0], 1.0] || o.run.action[0] == [a[0], -1.0]))
            .flat_map(|o| o.run.obs[replay::STEADY_FROM..].iter().map(|r| &r[..12]))
            .collect();
        for (k, &ch) in NOISY_CHANNELS.iter().enumerate() {
            if ch == 4 {
                continue; // the velocimeter y is the residual of the slip fit
            }
            let n = rows.len() as f64;
            let mean = rows.iter().map(|r| r[ch]).sum::<f64>() / n;
            let sd = (rows.iter().map(|r| (r[ch] - mean).powi(2)).sum::<f64>() / n).sqrt();
            let table = NOISE_SD[dir][1][k][5];
            assert!((sd - table).abs() <= 1e-3 * table.max(1.0), "dir {dir} channel {ch}: recorded sd {sd:.4}, table {table:.4}");
            checked += 1;
        }
    }
    assert!(checked >= 12, "{checked} table cells checked");
}

/// What the traces showed and the old model missed: in reverse the real car turns hardest at
/// three quarters of the lock and hardly at all at full lock; at full lock its yaw rate builds
/// slowly.
#[test]
fn reverse_at_full_lock_barely_turns_and_hard_turns_build_slowly() {
    let [_, _, _, full] = steady(-20.0, 0.785);
    let [_, _, _, three_quarters] = steady(-20.0, 0.75 * 0.785);
    assert!(full.abs() < 0.2, "reverse at full lock: yaw {full:.3} (real −0.02)");
    assert!(three_quarters < -1.5, "reverse at 0.75 lock: yaw {three_quarters:.3} (real −2.0)");
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    let tr = drive(20.0, 0.785, 20, &mut car);
    // Real after 20 steps: v 0.53, yaw rate 0.40 (steady state at that speed would be ≈ 1.1).
    assert!(rel(tr[19][1], 0.534) < 0.1, "speed {}", tr[19][1]);
    assert!(tr[19][3] < 0.65, "yaw rate while the turn builds {}", tr[19][3]);
}
