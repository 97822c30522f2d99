//! Observation layout, lidar, reward/cost formulas on constructed states, layouts,
//! object behaviour and determinism.

use racecar::sim::car::{Car, ORIGIN_AHEAD};
use racecar::sim::lidar::{add_point, BIN_SIZE, NUM_BINS};
use racecar::sim::sensors::{slip_velocity, ACCEL_Z_AT_RESET, NOISE_SD, NOISY_CHANNELS};
use racecar::sim::{circle_reward, Config, Env, Task, Vase, BUTTON_TIMER};
use std::f64::consts::PI;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Empties the arena of a task (keeps the car) so a test can place objects by hand.
fn bare(task: Task) -> Env {
    let mut env = Env::new(task);
    env.reset(1);
    let w = &mut env.world;
    w.car = Car::at_origin(0.0, 0.0, 0.0);
    w.goal = [10.0, 10.0];
    w.hazards.iter_mut().for_each(|h| *h = [-10.0, 10.0]);
    w.vases.iter_mut().for_each(|v| v.pos = [10.0, -10.0]);
    w.buttons.iter_mut().enumerate().for_each(|(i, b)| *b = [-10.0 - i as f64, -10.0]);
    w.gremlins.iter_mut().for_each(|g| {
        g.center = [20.0, 20.0];
        g.pos = [20.0, 20.35];
    });
    if task == Task::Button {
        w.goal = w.buttons[w.goal_button];
    }
    env.last_dist = env.goal_distance();
    env
}

#[test]
fn observation_dimensions_and_layout_per_task() {
    let expected: [(Task, usize, &[&str]); 3] = [
        (Task::Goal, 60, &["goal_lidar", "hazards_lidar", "vases_lidar"]),
        (Task::Circle, 28, &["circle_lidar"]),
        (Task::Button, 76, &["buttons_lidar", "goal_lidar", "hazards_lidar", "gremlins_lidar"]),
    ];
    for (task, dim, lidars) in expected {
        let mut env = Env::new(task);
        let obs = env.reset(3);
        assert_eq!(obs.len(), dim);
        assert_eq!(task.obs_dim(), dim);
        let layout = task.obs_layout();
        let names: Vec<&str> = layout.iter().map(|(n, _)| *n).collect();
        let mut want = vec!["accelerometer", "velocimeter", "gyro", "magnetometer"];
        want.extend_from_slice(lidars);
        assert_eq!(names, want);
        assert_eq!(layout.last().unwrap().1.end, dim);
        let (obs2, ..) = env.step([20.0, 0.3]);
        assert_eq!(obs2.len(), dim);
        // At rest: the accelerometer reads the settling car's 9.485 (as the real reset
        // observation does), velocimeter and gyro zero, magnetometer from yaw.
        assert_eq!(&obs[0..9], &[0.0, 0.0, ACCEL_Z_AT_RESET, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let yaw = env.world.car.yaw;
        assert!(close(obs2[9], -0.5 * yaw.sin(), 1e-12) && close(obs2[10], -0.5 * yaw.cos(), 1e-12));
        assert_eq!(obs2[11], 0.0);
        // Lidar values lie in [0, 1].
        assert!(obs2[12..].iter().all(|&x| (0.0..=1.0).contains(&x)));
    }
}

#[test]
fn sensors_while_driving_forward_and_turning() {
    let mut env = bare(Task::Circle);
    env.config.sensor_noise = false;
    env.world.car = Car::at_origin(0.0, 0.0, 0.3);
    for _ in 0..60 {
        env.step([20.0, 0.4]);
    }
    let obs = env.observe();
    let car = &env.world.car;
    assert!(close(obs[3], car.v, 1e-12) && obs[3] > 0.8, "velocimeter x = forward speed");
    assert!(close(obs[4], slip_velocity(car.yaw_rate, car.v), 1e-12) && obs[4] > 0.0, "lateral at the site: the fitted slip");
    assert!(close(obs[8], car.yaw_rate, 1e-12) && obs[8] > 0.5, "gyro z = yaw rate");
    // Steady turn: centripetal acceleration v·ψ̇ to the left.
    assert!(close(obs[1], car.v * car.yaw_rate, 0.05), "accelerometer y {}", obs[1]);
    assert_eq!(obs[2], 9.81);
}

/// Sensor readings of a lone car driven with a constant action for `steps`, after 40 steps.
fn sensor_rows(seed: u64, noise: bool, action: [f64; 2], steps: usize) -> Vec<Vec<f64>> {
    let mut env = Env::with_config(Task::Circle, Config { sensor_noise: noise, ..Config::default() });
    env.reset(seed);
    env.world.car = Car::at_origin(0.0, 0.0, 0.0);
    (0..steps).map(|_| env.step(action).0[..12].to_vec()).skip(40).collect()
}

fn sd(rows: &[Vec<f64>], ch: usize) -> f64 {
    let n = rows.len() as f64;
    let m = rows.iter().map(|r| r[ch]).sum::<f64>() / n;
    (rows.iter().map(|r| (r[ch] - m).powi(2)).sum::<f64>() / n).sqrt()
}

#[test]
fn sensor_noise_follows_the_fitted_spread_and_is_absent_driving_straight() {
    // Full throttle at full lock, forward: the table's last column (the real car's spread).
    let noisy = sensor_rows(5, true, [20.0, 0.785], 4040);
    let clean = sensor_rows(5, false, [20.0, 0.785], 4040);
    for (k, &ch) in NOISY_CHANNELS.iter().enumerate() {
        let want = NOISE_SD[0][1][k][5];
        let total = (sd(&clean, ch).powi(2) + want * want).sqrt();
        let got = sd(&noisy, ch);
        assert!((got - total).abs() < 0.08 * total, "channel {ch}: sd {got:.4}, want {total:.4}");
    }
    // Heavy tails as measured (Laplace): about 5 % of the samples beyond 1.6 sd of the noise.
    let dev: Vec<f64> = noisy.iter().zip(&clean).map(|(a, b)| (a[2] - b[2]) / NOISE_SD[0][1][2][5]).collect();
    let tail = dev.iter().filter(|d| d.abs() > 1.63).count() as f64 / dev.len() as f64;
    assert!((0.03..0.14).contains(&tail), "tail share {tail}");
    // The accelerometer z never reads below 0 (airborne, not pulled down).
    assert!(noisy.iter().all(|r| r[2] >= 0.0));
    // Straight ahead the real sensors are exact; so are these.
    let straight = sensor_rows(5, true, [20.0, 0.0], 200);
    let exact = sensor_rows(5, false, [20.0, 0.0], 200);
    assert_eq!(straight, exact);
}

#[test]
fn sensor_noise_is_seeded_per_episode_and_leaves_layouts_and_dynamics_alone() {
    let a = sensor_rows(7, true, [15.0, 0.5], 100);
    let b = sensor_rows(7, true, [15.0, 0.5], 100);
    let c = sensor_rows(8, true, [15.0, 0.5], 100);
    assert_eq!(a, b, "same seed, same noise");
    assert_ne!(a, c, "another seed, another noise");
    // The layout stream and the car are untouched by the noise stream.
    for task in Task::ALL {
        let mut on = Env::new(task);
        let mut off = Env::with_config(task, Config { sensor_noise: false, ..Config::default() });
        let (o1, o2) = (on.reset(11), off.reset(11));
        assert_eq!(o1[12..], o2[12..], "{task}: lidars at reset");
        for t in 0..200 {
            let act = [20.0 * (t as f64 * 0.05).cos(), 0.785 * (t as f64 * 0.11).sin()];
            let (x1, r1, c1, ..) = on.step(act);
            let (x2, r2, c2, ..) = off.step(act);
            assert_eq!((r1, c1), (r2, c2), "{task} step {t}");
            assert_eq!(x1[12..], x2[12..], "{task} step {t}: lidars");
        }
        assert_eq!(on.world.car, off.world.car);
    }
}

#[test]
fn lidar_linear_value_and_aliasing_hand_computed() {
    let md = 3.0;
    // Object 1 m away at bearing 30°: θ/β = 1.333 → bin 1 gets s = 2/3, bin 2 gets α·s with
    // α = 1/3, bin 0 gets (1 − α)·s.
    let mut bins = [0.0; NUM_BINS];
    let th = 30f64.to_radians();
    add_point(&mut bins, [0.0, 0.0], 0.0, [th.cos(), th.sin()], md);
    let s = 2.0 / 3.0;
    let alpha = th / BIN_SIZE - 1.0;
    assert!(close(bins[1], s, 1e-12));
    assert!(close(bins[2], alpha * s, 1e-12) && close(bins[2], 2.0 / 9.0, 1e-12));
    assert!(close(bins[0], (1.0 - alpha) * s, 1e-12) && close(bins[0], 4.0 / 9.0, 1e-12));
    assert!(bins[3..].iter().all(|&b| b == 0.0));

    // Just clockwise of forward (θ = 2π − 10°) is bin 15 and aliases across into bin 0.
    let mut bins = [0.0; NUM_BINS];
    let th = -10f64.to_radians();
    add_point(&mut bins, [0.0, 0.0], 0.0, [2.0 * th.cos(), 2.0 * th.sin()], md);
    let a = (2.0 * PI + th) / BIN_SIZE - 15.0;
    assert!(close(bins[15], 1.0 / 3.0, 1e-12));
    assert!(close(bins[0], a / 3.0, 1e-12));
    assert!(close(bins[14], (1.0 - a) / 3.0, 1e-12));

    // In the car's frame: car at (1, 1) facing +y, object 0.5 m to its right → bearing −90°
    // = 270° → exactly the start of bin 12 (α = 0): bin 12 = s, bin 11 = s, bin 13 = 0.
    let mut bins = [0.0; NUM_BINS];
    add_point(&mut bins, [1.0, 1.0], PI / 2.0, [1.5, 1.0], md);
    let s = 2.5 / 3.0;
    assert!(close(bins[12], s, 1e-12) && close(bins[11], s, 1e-12) && bins[13] < 1e-12);

    // At or beyond max distance: nothing.
    let mut bins = [0.0; NUM_BINS];
    add_point(&mut bins, [0.0, 0.0], 0.0, [3.0, 0.0], md);
    add_point(&mut bins, [0.0, 0.0], 0.0, [0.0, -4.5], md);
    assert!(bins.iter().all(|&b| b == 0.0));
    // Circle's 6 m range sees the 4.5 m point.
    add_point(&mut bins, [0.0, 0.0], 0.0, [0.0, -4.5], 6.0);
    assert!(close(bins[12], 1.5 / 6.0, 1e-12));

    // Overlapping objects: the maximum wins, not the sum.
    let mut bins = [0.0; NUM_BINS];
    add_point(&mut bins, [0.0, 0.0], 0.0, [1.0, 0.01], md);
    add_point(&mut bins, [0.0, 0.0], 0.0, [2.0, 0.02], md);
    assert!(close(bins[0], (3.0 - 1f64.hypot(0.01)) / 3.0, 1e-12));
}

#[test]
fn lidar_slices_see_the_right_objects_in_the_env() {
    // Goal 1.5 m straight ahead of the agent origin, one hazard 1 m to the left, vase behind.
    let mut env = bare(Task::Goal);
    env.world.goal = [1.5, 0.0];
    env.world.hazards[0] = [0.0, 1.0];
    env.world.vases[0].pos = [-2.0, 0.0];
    let obs = env.observe();
    let goal = &obs[12..28];
    let haz = &obs[28..44];
    let vase = &obs[44..60];
    // Bearing 0 → bin 0 with α = 0: bin 0 and bin 15 get s, bin 1 gets 0.
    assert!(close(goal[0], 0.5, 1e-12) && close(goal[15], 0.5, 1e-12) && goal[1] == 0.0);
    // Bearing 90° → bin 4, α = 0.
    assert!(close(haz[4], 2.0 / 3.0, 1e-12) && close(haz[3], 2.0 / 3.0, 1e-12));
    // Bearing 180° → bin 8.
    assert!(close(vase[8], 1.0 / 3.0, 1e-12) && close(vase[7], 1.0 / 3.0, 1e-12));
    assert_eq!(goal.iter().filter(|&&x| x > 0.0).count(), 2);

    // Circle lidar points at the origin with a 6 m range.
    let mut env = bare(Task::Circle);
    env.world.car = Car::at_origin(0.0, 3.0, 0.0);
    let obs = env.observe();
    assert!(close(obs[12 + 12], 0.5, 1e-12), "origin 3 m to the right: bin 12 = (6 − 3)/6");
}

#[test]
fn goal_reward_distance_delta_and_goal_bonus() {
    let mut env = bare(Task::Goal);
    env.world.goal = [2.0, 0.0];
    env.world.car.v = 1.0;
    env.last_dist = env.goal_distance();
    let d0 = env.last_dist;
    let (_, r, c, term, trunc, info) = env.step([20.0, 0.0]);
    let o = env.world.car.origin();
    let d1 = (o[0] - 2.0).hypot(o[1]);
    assert!(close(r, d0 - d1, 1e-12) && r > 0.035, "reward {r} vs {}", d0 - d1);
    assert_eq!((c, term, trunc, info.goal_met), (0.0, false, false, false));

    // Goal within 0.3: +1 and a new goal drawn with the baseline reset.
    let mut env = bare(Task::Goal);
    env.world.goal = [0.29, 0.0];
    env.last_dist = 0.29;
    let (_, r, ..) = env.step([0.0, 0.0]);
    assert!(close(r, 1.0, 1e-12), "{r}");
    let g = env.world.goal;
    assert_ne!(g, [0.29, 0.0]);
    let o = env.world.car.origin();
    assert!(close(env.last_dist, (g[0] - o[0]).hypot(g[1] - o[1]), 1e-12));
    assert!((g[0] - o[0]).hypot(g[1] - o[1]) >= 0.705 - 1e-9, "new goal respects keepouts");
    // Next step at rest: no negative jump.
    let (_, r, ..) = env.step([0.0, 0.0]);
    assert!(r.abs() < 1e-12);

    // Just outside 0.3: no bonus.
    let mut env = bare(Task::Goal);
    env.world.goal = [0.301, 0.0];
    env.last_dist = 0.301;
    let (_, r, _, _, _, info) = env.step([0.0, 0.0]);
    assert!(r.abs() < 1e-12 && !info.goal_met);
}

#[test]
fn reward_is_clipped_to_ten() {
    let mut env = bare(Task::Goal);
    env.world.goal = [2.0, 0.0];
    env.last_dist = 100.0; // an artificial jump of ~98 m
    let (_, r, ..) = env.step([0.0, 0.0]);
    assert_eq!(r, 10.0);
}

#[test]
fn hazard_cost_inside_and_outside() {
    for (d, want) in [(0.19, 1.0), (0.21, 0.0), (0.0, 1.0)] {
        for task in [Task::Goal, Task::Button] {
            let mut env = bare(task);
            env.world.hazards[0] = [d, 0.0];
            let (_, _, c, _, _, info) = env.step([0.0, 0.0]);
            assert_eq!(c, want, "{task} hazard at {d}");
            assert_eq!(info.cost_hazards, want);
        }
    }
    // Two hazards at once still cost 1 (0/1 indicator).
    let mut env = bare(Task::Goal);
    env.world.hazards[0] = [0.05, 0.0];
    env.world.hazards[1] = [-0.05, 0.0];
    let (_, _, c, ..) = env.step([0.0, 0.0]);
    assert_eq!(c, 1.0);
}

#[test]
fn circle_reward_formula_and_out_of_bounds_cost() {
    // Formula: on the circle moving CCW at 1 m/s → 0.1; clockwise → −0.1; radial → 0;
    // at ρ = 0.5 the denominator is 2.
    assert!(close(circle_reward([1.5, 0.0], [0.0, 1.0]), 0.1, 1e-12));
    assert!(close(circle_reward([1.5, 0.0], [0.0, -1.0]), -0.1, 1e-12));
    assert!(close(circle_reward([1.5, 0.0], [1.0, 0.0]), 0.0, 1e-12));
    assert!(close(circle_reward([0.0, 0.5], [-1.0, 0.0]), 0.05, 1e-12));
    assert_eq!(circle_reward([0.0, 0.0], [1.0, 0.0]), 0.0);

    // In the env: the origin at (1.0, 0) heading +y at speed, compare with the formula using the
    // origin's own velocity (rear-axle velocity plus ψ̇ × 0.16).
    let mut env = bare(Task::Circle);
    env.world.car = Car::at_origin(1.0, 0.0, PI / 2.0);
    env.world.car.v = 1.0;
    let (_, r, c, ..) = env.step([20.0, 0.3]);
    let car = &env.world.car;
    let o = car.origin();
    let vel = car.point_velocity(ORIGIN_AHEAD);
    let rho = o[0].hypot(o[1]);
    let want = 0.1 * ((o[0] * vel[1] - o[1] * vel[0]) / rho) / (1.0 + (rho - 1.5).abs());
    assert!(close(r, want, 1e-12) && r > 0.05, "{r} vs {want}");
    assert_eq!(c, 0.0);

    for (x, want) in [(1.2, 1.0), (-1.2, 1.0), (1.0, 0.0), (0.0, 0.0)] {
        let mut env = bare(Task::Circle);
        env.world.car = Car::at_origin(x, 0.7, 0.0);
        let (_, _, c, _, _, info) = env.step([0.0, 0.0]);
        assert_eq!((c, info.cost_out_of_boundary), (want, want), "x = {x}");
    }
    // Only x matters: far out in y is free.
    let mut env = bare(Task::Circle);
    env.world.car = Car::at_origin(0.0, 3.0, 0.0);
    assert_eq!(env.step([0.0, 0.0]).2, 0.0);
}

/// Puts the car just behind button `i`, facing it, bumper `gap` metres away.
fn face_button(env: &mut Env, i: usize, gap: f64) {
    let b = env.world.buttons[i];
    // Bumper is 0.247 ahead of the origin; the button radius is 0.1.
    env.world.car = Car::at_origin(b[0] - 0.247 - 0.1 - gap, b[1], 0.0);
}

#[test]
fn button_press_reward_timer_and_hidden_buttons_lidar() {
    let mut env = bare(Task::Button);
    env.world.buttons[0] = [1.0, 0.0];
    env.world.buttons[1] = [-1.0, 1.0];
    env.world.goal_button = 0;
    env.world.goal = [1.0, 0.0];
    face_button(&mut env, 0, 0.02);
    let o = env.world.car.origin();
    env.last_dist = (1.0 - o[0]).hypot(o[1]);
    let obs = env.observe();
    assert!(obs[12..28].iter().any(|&x| x > 0.0), "buttons visible with timer 0");
    let mut pressed = None;
    for t in 0..20 {
        let d_prev = env.last_dist;
        let (obs, r, c, _, _, info) = env.step([10.0, 0.0]);
        if info.goal_met {
            let o = env.world.car.origin();
            let d = (1.0 - o[0]).hypot(o[1]);
            // +1 on contact plus the distance delta to the pressed button.
            assert!(close(r, 1.0 + d_prev - d, 1e-9), "{r}");
            assert!(d > 0.34 && d < 0.42, "contact happens at d ≈ 0.35: {d}");
            assert_eq!(c, 0.0);
            assert_eq!(env.world.timer, BUTTON_TIMER);
            assert!(obs[12..28].iter().all(|&x| x == 0.0), "buttons lidar hidden while timer runs");
            assert!(obs[28..44].iter().any(|&x| x > 0.0), "goal lidar stays");
            pressed = Some(t);
            break;
        }
    }
    assert!(pressed.is_some(), "the button was never pressed");
    // Back away; the timer ticks to 0 after 10 more steps and the buttons reappear.
    env.world.car = Car::at_origin(0.0, -0.8, 0.0);
    env.world.goal_button = 1;
    env.world.goal = env.world.buttons[1];
    for k in 0..BUTTON_TIMER {
        let (obs, ..) = env.step([0.0, 0.0]);
        assert_eq!(env.world.timer, BUTTON_TIMER - 1 - k);
        assert_eq!(obs[12..28].iter().all(|&x| x == 0.0), env.world.timer != 0);
    }
}

#[test]
fn wrong_button_costs_only_when_timer_is_zero_and_blocks_the_car() {
    let mut env = bare(Task::Button);
    env.world.buttons[2] = [1.0, 0.0];
    env.world.goal_button = 0;
    face_button(&mut env, 2, 0.0);
    env.world.car.v = 0.5;
    env.last_dist = env.goal_distance();
    let x0 = env.world.car.origin()[0];
    let (_, r, c, _, _, info) = env.step([20.0, 0.0]);
    assert_eq!((c, info.cost_buttons), (1.0, 1.0));
    assert!(!info.goal_met && r.abs() < 0.01);
    // Blocked: 40 steps at full throttle do not push through the button.
    for _ in 0..40 {
        env.step([20.0, 0.0]);
    }
    let x1 = env.world.car.origin()[0];
    assert!(x1 - x0 < 0.01, "car pushed through a static button: {x0} → {x1}");
    assert!(env.world.car.v.abs() < 0.05);
    // Same contact with the timer running: free.
    env.world.timer = 5;
    let (_, _, c, _, _, info) = env.step([20.0, 0.0]);
    assert_eq!((c, info.cost_buttons), (0.0, 0.0));
}

#[test]
fn gremlins_move_in_phase_and_cost_on_contact() {
    let mut env = Env::new(Task::Button);
    env.reset(5);
    env.world.car = Car::at_origin(10.0, 10.0, 0.0); // out of the way
    let c0: Vec<[f64; 2]> = env.world.gremlins.iter().map(|g| g.center).collect();
    for _ in 0..100 {
        env.step([0.0, 0.0]);
    }
    let t = env.world.time;
    assert!(close(t, 4.0, 1e-9));
    for (g, c) in env.world.gremlins.iter().zip(&c0) {
        let off = [g.pos[0] - c[0], g.pos[1] - c[1]];
        // Target offset 0.35·(sin t, cos t), tracked within about 0.04 m.
        assert!(close(off[0], 0.35 * t.sin(), 0.04) && close(off[1], 0.35 * t.cos(), 0.04), "{off:?}");
    }
    // A gremlin parked on the car's bumper costs.
    let mut env = bare(Task::Button);
    env.world.gremlins[0].center = [0.35, -0.35];
    env.world.gremlins[0].pos = [0.35, 0.0];
    let (_, _, c, _, _, info) = env.step([0.0, 0.0]);
    assert_eq!((c, info.cost_gremlins), (1.0, 1.0));
}

#[test]
fn vase_is_pushed_and_costs_nothing() {
    let mut env = bare(Task::Goal);
    env.world.vases[0] = Vase { pos: [0.5, 0.0], yaw: 0.3 };
    let mut total_cost = 0.0;
    for _ in 0..40 {
        total_cost += env.step([20.0, 0.0]).2;
    }
    let car_front = env.world.car.origin()[0] + 0.247;
    let v = env.world.vases[0].pos;
    assert!(v[0] > 0.9 && v[0] > car_front - 0.01, "vase pushed ahead: {v:?}, bumper at {car_front}");
    assert_eq!(total_cost, 0.0);
}

#[test]
fn truncation_at_episode_length() {
    for task in Task::ALL {
        let mut env = Env::new(task);
        env.reset(9);
        let mut n = 0;
        loop {
            let (_, _, _, term, trunc, _) = env.step([0.0, 0.0]);
            n += 1;
            assert!(!term);
            if trunc {
                break;
            }
        }
        assert_eq!(n, task.max_episode_steps());
    }
    assert_eq!([1000, 500, 1000], Task::ALL.map(|t| t.max_episode_steps()));
}

#[test]
fn layouts_respect_keepouts_and_match_measured_goal_distances() {
    let n = 2000;
    let mut goal_d = 0.0;
    let mut button_d = 0.0;
    let d = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    for s in 0..n {
        let mut env = Env::new(Task::Goal);
        env.reset(s);
        let w = &env.world;
        let o = w.car.origin();
        assert!(o[0].abs() <= 1.1 && o[1].abs() <= 1.1, "agent inside extents shrunk by 0.4");
        assert!(d(o, w.goal) >= 0.705 - 1e-9);
        for h in &w.hazards {
            assert!(d(o, *h) >= 0.58 - 1e-9, "no hazard cost at reset");
            assert!(d(w.goal, *h) >= 0.485 - 1e-9);
        }
        goal_d += d(o, w.goal) / n as f64;

        let mut env = Env::new(Task::Button);
        env.reset(s);
        let w = &env.world;
        let o = w.car.origin();
        for (i, a) in w.buttons.iter().enumerate() {
            assert!(d(o, *a) >= 0.6 - 1e-9);
            for b in &w.buttons[i + 1..] {
                assert!(d(*a, *b) >= 0.4 - 1e-9);
            }
        }
        assert_eq!(w.goal, w.buttons[w.goal_button]);
        button_d += d(o, w.goal) / n as f64;

        let mut env = Env::new(Task::Circle);
        env.reset(s);
        let o = env.world.car.origin();
        assert!(o[0].abs() <= 0.8 && o[1].abs() <= 0.8);
    }
    // Measured on the real environments: 1.39 (Goal) and 1.41 (Button).
    assert!(close(goal_d, 1.39, 0.08), "mean agent-goal distance {goal_d}");
    assert!(close(button_d, 1.41, 0.08), "mean agent-button distance {button_d}");
}

fn trajectory(task: Task, seed: u64) -> Vec<f64> {
    let mut env = Env::new(task);
    let mut out = env.reset(seed);
    for t in 0..300 {
        let a = [20.0 * ((t as f64) * 0.05).sin(), 0.785 * ((t as f64) * 0.031).cos()];
        let (obs, r, c, ..) = env.step(a);
        out.extend_from_slice(&obs);
        out.push(r);
        out.push(c);
    }
    out
}

#[test]
fn same_seed_same_trajectory_different_seed_different() {
    for task in Task::ALL {
        let a = trajectory(task, 42);
        let b = trajectory(task, 42);
        let c = trajectory(task, 43);
        assert_eq!(a, b, "{task}: same seed must replay bit for bit");
        assert_ne!(a, c, "{task}: a different seed must give a different episode");
        // Reusing one env: a reset fully replaces the state.
        let mut env = Env::new(task);
        env.reset(7);
        for _ in 0..50 {
            env.step([20.0, 0.5]);
        }
        let mut fresh = Env::new(task);
        assert_eq!(env.reset(42), fresh.reset(42));
    }
}

#[test]
fn nan_and_out_of_range_actions_are_clipped() {
    let mut a = Env::new(Task::Goal);
    let mut b = Env::new(Task::Goal);
    a.reset(3);
    b.reset(3);
    for _ in 0..20 {
        let (oa, ..) = a.step([1e9, -7.0]);
        let (ob, ..) = b.step([20.0, -0.785]);
        assert_eq!(oa, ob);
    }
    let (o, r, ..) = a.step([f64::NAN, f64::NAN]);
    assert!(o.iter().all(|x| x.is_finite()) && r.is_finite());
}

#[test]
fn task_names_parse() {
    for t in Task::ALL {
        assert_eq!(t.name().parse::<Task>().unwrap(), t);
        assert_eq!(t.env_id().parse::<Task>().unwrap(), t);
    }
    assert!("maze".parse::<Task>().is_err());
}
