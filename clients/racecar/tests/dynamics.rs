//! The car against the measured steady-state table and transients of the research doc §1.3.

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
