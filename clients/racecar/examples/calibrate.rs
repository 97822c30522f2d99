//! Prints how this simulator compares with the numbers measured on the real environments
//! (research doc §1.3 and §5): the doc's oracles and random actions on seeds 0–4, and the
//! sensor sample after 20 steps of [20, 0.3].
//!
//! cargo run --release -p racecar --example calibrate

use racecar::controllers::{CirclePursuit, Controller, GoalSeeker, RandomController};
use racecar::rollout::rollout_with;
use racecar::sim::car::{steer_gain, Car, SITE_AHEAD, SUBSTEPS};
use racecar::{Env, Task};

fn row(name: &str, task: Task, ctrl: &mut dyn Controller, real: &str) {
    let (rep, _) = rollout_with(task, ctrl, 5, 0);
    let (rep50, _) = rollout_with(task, ctrl, 50, 0);
    println!(
        "| {name} | {task} | {real} | {:.1} / {:.0} | {:.1} ± {:.1} / {:.0} ± {:.0} |",
        rep.reward_mean, rep.cost_mean, rep50.reward_mean, rep50.reward_std, rep50.cost_mean, rep50.cost_std
    );
}

/// Steady state (mean of steps 110–150 from rest): (speed at site, v_fwd, yaw rate).
fn steady(a0: f64, a1: f64) -> (f64, f64, f64) {
    let mut car = Car::at_origin(0.0, 0.0, 0.0);
    let k = steer_gain();
    let (mut s, mut f, mut r) = (0.0, 0.0, 0.0);
    for t in 0..150 {
        for _ in 0..SUBSTEPS {
            car.substep(a0, a1, k);
        }
        if t >= 110 {
            s += car.v.hypot(car.yaw_rate * SITE_AHEAD) / 40.0;
            f += car.v / 40.0;
            r += car.yaw_rate / 40.0;
        }
    }
    (s, f, r)
}

fn main() {
    println!("| a0 | steer | real speed | sim speed | real yaw rate | sim yaw rate | real R | sim R |");
    println!("|---|---|---|---|---|---|---|---|");
    let rows: [(f64, f64, f64, f64); 16] = [
        (20.0, 0.1, 0.992, 0.085),
        (20.0, 0.2, 0.992, 0.232),
        (20.0, 0.4, 0.940, 0.778),
        (20.0, 0.6, 0.831, 1.624),
        (20.0, 0.785, 0.781, 1.955),
        (15.0, 0.4, 0.726, 0.585),
        (15.0, 0.785, 0.628, 1.383),
        (10.0, 0.1, 0.496, 0.055),
        (10.0, 0.2, 0.500, 0.127),
        (10.0, 0.4, 0.487, 0.384),
        (10.0, 0.6, 0.464, 0.672),
        (10.0, 0.785, 0.460, 0.797),
        (5.0, 0.4, 0.252, 0.203),
        (5.0, 0.785, 0.242, 0.394),
        (-10.0, 0.4, 0.480, -0.539),
        (-20.0, 0.4, 0.852, -1.446),
    ];
    for (a0, c, sp, yaw) in rows {
        let (s, _, r) = steady(a0, c);
        println!("| {a0} | {c} | {sp:.3} | {s:.3} | {yaw:.3} | {r:.3} | {:.2} | {:.2} |", sp / yaw.abs(), s / r.abs());
    }
    println!();
    println!("| controller | task | real R / C (seeds 0-4) | this sim R / C (seeds 0-4) | this sim, 50 episodes |");
    println!("|---|---|---|---|---|");
    row("random", Task::Goal, &mut RandomController::new(0), "≈0.4 / 0");
    row("random", Task::Circle, &mut RandomController::new(0), "≈0 / 0");
    row("random", Task::Button, &mut RandomController::new(0), "≈0 / ≈26");
    row("steer at goal (2·bearing), a0 = 20", Task::Goal, &mut GoalSeeker, "31.9 / 76");
    row("steer at goal button (2·bearing), a0 = 20", Task::Button, &mut GoalSeeker, "1.85 / 537");
    row("pure pursuit r = 1.5, CCW", Task::Circle, &mut CirclePursuit::new(1.5), "35.0 / 132");
    row("pure pursuit r = 1.0, CCW", Task::Circle, &mut CirclePursuit::new(1.0), "25.3 / 2.2");

    // Goals reached by the goal oracle (real: 15–19 per episode on seeds 0–4).
    let mut goals = Vec::new();
    for s in 0..5 {
        let mut env = Env::new(Task::Goal);
        let mut obs = env.reset(s);
        let mut n = 0;
        let mut c = GoalSeeker;
        loop {
            let a = c.act(&env, &obs);
            let o = env.step_into(a, &mut obs);
            n += o.info.goal_met as u32;
            if o.truncated || o.terminated {
                break;
            }
        }
        goals.push(n);
    }
    println!("\ngoal oracle: goals per episode on seeds 0-4: {goals:?} (real: 15-19)");

    for task in Task::ALL {
        let mut env = Env::new(task);
        env.reset(0);
        let mut obs = Vec::new();
        for _ in 0..20 {
            obs = env.step([20.0, 0.3]).0;
        }
        println!("{task}: after 20 steps of [20, 0.3]: accelerometer {:.2?} velocimeter {:.3?} gyro z {:.3}", &obs[0..3], &obs[3..6], obs[8]);
    }
    println!("real (Goal seed 0): accelerometer (3.12, 1.32, 11.49) velocimeter (0.642, 0.083, 0) gyro z 0.341");
}
