//! Replays the real racecar's recorded actions through this simulator and compares the two
//! (`racecar replay`, and the thresholds of `tests/replay.rs`).
//!
//! The traces are `real/traces.json` and `real/traces-extra.json` (format
//! `rlattack-racecar-traces-v1`, see `real/README.md`). Each run starts a [`Car`] at the run's
//! recorded initial pose, at rest, and feeds it the recorded actions open loop; the Button task is
//! left out because its buttons and gremlins push the real car (this replay has no obstacles), and
//! so are runs that the recorder stopped early.
//!
//! Two comparisons:
//! * **trajectories**: speed, yaw rate and position error after 1, 2 and 5 s, per run;
//! * **sensors**: each of the 12 sensor channels' mean and standard deviation per driving regime
//!   (steps 40 on of the constant-action runs, where the car is in steady state), with the
//!   simulator's sensor noise on and seeded per run.

use serde::Deserialize;
use std::path::Path;

use crate::sim::car::{clip_action, steer_gain, Car, MAX_STEER, MAX_WHEEL_SPEED, SUBSTEPS};
use crate::sim::sensors::SensorNoise;

/// Horizons of the trajectory comparison, in steps of 40 ms: 1 s, 2 s, 5 s.
pub const HORIZONS: [usize; 3] = [25, 50, 125];

/// Steady-state steps of a constant-action run from which the sensor statistics are taken.
pub const STEADY_FROM: usize = 40;

pub const CHANNELS: [&str; 12] = ["acc_x", "acc_y", "acc_z", "vel_x", "vel_y", "vel_z", "gyro_x", "gyro_y", "gyro_z", "mag_x", "mag_y", "mag_z"];

#[derive(Deserialize)]
struct File {
    format: String,
    tasks: Vec<TaskTraces>,
}

#[derive(Deserialize)]
struct TaskTraces {
    task: String,
    runs: Vec<Run>,
}

/// One recorded run.
#[derive(Clone, Debug, Deserialize)]
pub struct Run {
    pub controller: String,
    pub env_seed: u64,
    /// Observations, T + 1 rows (the first 12 columns are the sensors).
    pub obs: Vec<Vec<f64>>,
    /// `x, y, yaw, vx, vy, vz (world), wx, wy, wz (body)`, T + 1 rows.
    pub state: Vec<[f64; 9]>,
    /// Actions in [−1, 1]², T rows.
    pub action: Vec<[f64; 2]>,
}

/// A run with the task it was recorded in.
#[derive(Clone, Debug)]
pub struct TaskRun {
    pub task: String,
    pub run: Run,
}

/// Reads trace files; every run of every task.
pub fn load(paths: &[&Path]) -> Result<Vec<TaskRun>, String> {
    let mut out = Vec::new();
    for p in paths {
        let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
        let f: File = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?;
        if f.format != "rlattack-racecar-traces-v1" {
            return Err(format!("{}: unknown format {:?}", p.display(), f.format));
        }
        for t in f.tasks {
            out.extend(t.runs.into_iter().map(|run| TaskRun { task: t.task.clone(), run }));
        }
    }
    Ok(out)
}

/// The runs a replay without obstacles can follow: Goal and Circle, run to the recorded length.
pub fn replayable(runs: &[TaskRun]) -> impl Iterator<Item = &TaskRun> {
    runs.iter().filter(|r| r.task != "button" && r.run.action.len() >= HORIZONS[HORIZONS.len() - 1])
}

/// The sensor-noise seed of a run: every run gets its own stream (one shared stream would give
/// every run the same noise and bias the pooled statistics).
pub fn noise_seed(tr: &TaskRun) -> u64 {
    let name = format!("{}/{}/{}", tr.task, tr.run.controller, tr.run.env_seed);
    crate::rng::mix_seed(&name.bytes().map(u64::from).collect::<Vec<_>>())
}

/// Forward speed (along the heading) of a recorded state.
pub fn forward_speed(s: &[f64; 9]) -> f64 {
    s[3] * s[2].cos() + s[4] * s[2].sin()
}

/// One 40 ms step of a recorded action (policy units, scaled and clipped as the env does);
/// returns the wheel-speed command the noise model needs.
fn step_car(car: &mut Car, a: [f64; 2], k: f64) -> f64 {
    let [a0, a1] = clip_action([a[0] * MAX_WHEEL_SPEED, a[1] * MAX_STEER]);
    for _ in 0..SUBSTEPS {
        car.substep(a0, a1, k);
    }
    a0
}

/// The simulator's trajectory and sensor readings for a run's actions: per step after the
/// action, (origin x, origin y, forward speed, yaw rate) and the 12 sensors.
pub fn simulate(run: &Run, noise_seed: u64) -> Vec<([f64; 4], [f64; 12])> {
    let s0 = run.state[0];
    let mut car = Car::at_origin(s0[0], s0[1], s0[2]);
    let mut noise = SensorNoise::new(noise_seed);
    let k = steer_gain();
    let mut out = Vec::with_capacity(run.action.len());
    for a in &run.action {
        let a0 = step_car(&mut car, *a, k);
        noise.draw(car.delta, a0, MAX_WHEEL_SPEED);
        let mut sensors = [0.0; 12];
        car.sensors(&mut sensors);
        noise.apply(&mut sensors);
        let o = car.origin();
        out.push(([o[0], o[1], car.v, car.yaw_rate], sensors));
    }
    out
}

/// Errors of one run at each of [`HORIZONS`]: |Δ speed|, |Δ yaw rate|, position error (m).
#[derive(Clone, Debug)]
pub struct TrajectoryError {
    pub task: String,
    pub controller: String,
    pub speed: [f64; 3],
    pub yaw_rate: [f64; 3],
    pub position: [f64; 3],
}

pub fn trajectory_errors(runs: &[TaskRun]) -> Vec<TrajectoryError> {
    replayable(runs)
        .map(|tr| {
            let sim = simulate(&tr.run, noise_seed(tr));
            let mut e = TrajectoryError {
                task: tr.task.clone(),
                controller: tr.run.controller.clone(),
                speed: [0.0; 3],
                yaw_rate: [0.0; 3],
                position: [0.0; 3],
            };
            for (i, &h) in HORIZONS.iter().enumerate() {
                // Row h of `state` follows action h − 1, as row h − 1 of the simulation.
                let real = tr.run.state[h];
                let (s, _) = sim[h - 1];
                e.speed[i] = (s[2] - forward_speed(&real)).abs();
                e.yaw_rate[i] = (s[3] - real[8]).abs();
                e.position[i] = (s[0] - real[0]).hypot(s[1] - real[1]);
            }
            e
        })
        .collect()
}

/// Length of the windows of [`window_errors`], in steps (1 s).
pub const WINDOW: usize = 25;

/// Errors of one closed-loop run replayed in 1-s windows.
#[derive(Clone, Debug)]
pub struct WindowErrors {
    pub task: String,
    pub controller: String,
    pub windows: usize,
    /// Mean position error (m) and mean absolute heading error (rad) at the end of a window.
    pub position: f64,
    pub heading: f64,
    /// Mean |yaw rate| over the windows' steps, real and simulated.
    pub real_yaw_rate: f64,
    pub sim_yaw_rate: f64,
}

/// Sustained driving: the closed-loop runs (the oracles, full-length episodes) cut into 1-s
/// windows every 0.2 s; each window starts the car at the recorded pose, speed and yaw rate, with
/// the servo at the previous command, and replays the window's actions. An open-loop replay of a
/// whole closed-loop run diverges for want of the feedback, so its windows are what can be
/// compared: how far the car goes and how hard it turns under the same commands.
pub fn window_errors(runs: &[TaskRun]) -> Vec<WindowErrors> {
    let k = steer_gain();
    runs.iter()
        .filter(|tr| tr.task != "button" && tr.run.controller.starts_with("oracle"))
        .map(|tr| {
            let run = &tr.run;
            let mut e = WindowErrors {
                task: tr.task.clone(),
                controller: run.controller.clone(),
                windows: 0,
                position: 0.0,
                heading: 0.0,
                real_yaw_rate: 0.0,
                sim_yaw_rate: 0.0,
            };
            for t in (WINDOW..run.action.len().saturating_sub(WINDOW)).step_by(5) {
                let s = run.state[t];
                let mut car = Car::at_origin(s[0], s[1], s[2]);
                car.v = forward_speed(&s);
                car.yaw_rate = s[8];
                car.delta = run.action[t - 1][1].clamp(-1.0, 1.0) * MAX_STEER;
                for j in 0..WINDOW {
                    let a = run.action[t + j];
                    step_car(&mut car, a, k);
                    e.sim_yaw_rate += car.yaw_rate.abs();
                    e.real_yaw_rate += run.state[t + j + 1][8].abs();
                }
                let end = run.state[t + WINDOW];
                let o = car.origin();
                e.position += (o[0] - end[0]).hypot(o[1] - end[1]);
                e.heading += crate::sim::car::wrap_angle(car.yaw - end[2]).abs();
                e.windows += 1;
            }
            let n = e.windows.max(1) as f64;
            e.position /= n;
            e.heading /= n;
            e.real_yaw_rate /= n * WINDOW as f64;
            e.sim_yaw_rate /= n * WINDOW as f64;
            e
        })
        .collect()
}

/// Driving regimes of the constant-action runs, by the command.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Regime {
    ForwardStraight,
    ForwardTurning,
    ReverseStraight,
    ReverseTurning,
}

impl Regime {
    pub const ALL: [Regime; 4] = [Regime::ForwardStraight, Regime::ForwardTurning, Regime::ReverseStraight, Regime::ReverseTurning];

    /// The regime of a constant action, or None for a run whose action changes.
    pub fn of(run: &Run) -> Option<Regime> {
        let a = *run.action.first()?;
        if run.action.iter().any(|b| *b != a) || a[0] == 0.0 {
            return None;
        }
        let turning = a[1] != 0.0;
        Some(match (a[0] > 0.0, turning) {
            (true, false) => Regime::ForwardStraight,
            (true, true) => Regime::ForwardTurning,
            (false, false) => Regime::ReverseStraight,
            (false, true) => Regime::ReverseTurning,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Regime::ForwardStraight => "forward, straight",
            Regime::ForwardTurning => "forward, turning",
            Regime::ReverseStraight => "reverse, straight",
            Regime::ReverseTurning => "reverse, turning",
        }
    }
}

/// Mean and standard deviation (population) of each sensor channel, real and simulated.
#[derive(Clone, Debug)]
pub struct ChannelStats {
    pub regime: Regime,
    pub samples: usize,
    pub real_mean: [f64; 12],
    pub real_std: [f64; 12],
    pub sim_mean: [f64; 12],
    pub sim_std: [f64; 12],
}

fn mean_std(rows: &[[f64; 12]]) -> ([f64; 12], [f64; 12]) {
    let n = rows.len().max(1) as f64;
    let mut m = [0.0; 12];
    let mut s = [0.0; 12];
    for r in rows {
        for c in 0..12 {
            m[c] += r[c] / n;
        }
    }
    for r in rows {
        for c in 0..12 {
            s[c] += (r[c] - m[c]).powi(2) / n;
        }
    }
    (m, s.map(f64::sqrt))
}

/// Channel statistics per regime over the steady part of the constant-action runs. The
/// magnetometer depends on the heading only, so its statistics compare headings as much as
/// sensors; they are reported all the same.
pub fn channel_stats(runs: &[TaskRun]) -> Vec<ChannelStats> {
    let mut real: std::collections::BTreeMap<Regime, Vec<[f64; 12]>> = Default::default();
    let mut sim: std::collections::BTreeMap<Regime, Vec<[f64; 12]>> = Default::default();
    for tr in replayable(runs) {
        let Some(regime) = Regime::of(&tr.run) else { continue };
        let simulated = simulate(&tr.run, noise_seed(tr));
        // Observation row t + 1 follows action t, as simulated row t does.
        for (obs, (_, sensors)) in tr.run.obs[STEADY_FROM + 1..].iter().zip(&simulated[STEADY_FROM..]) {
            let mut r = [0.0; 12];
            r.copy_from_slice(&obs[..12]);
            real.entry(regime).or_default().push(r);
            sim.entry(regime).or_default().push(*sensors);
        }
    }
    Regime::ALL
        .iter()
        .filter_map(|&regime| {
            let r = real.get(&regime)?;
            let (real_mean, real_std) = mean_std(r);
            let (sim_mean, sim_std) = mean_std(&sim[&regime]);
            Some(ChannelStats { regime, samples: r.len(), real_mean, real_std, sim_mean, sim_std })
        })
        .collect()
}

/// Median of a slice (NaN-free).
pub fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        0.5 * (xs[n / 2 - 1] + xs[n / 2])
    }
}

/// The report `racecar replay` prints: per-run errors (median and worst) and the channel table.
pub fn report_markdown(runs: &[TaskRun]) -> String {
    use std::fmt::Write;
    let errs = trajectory_errors(runs);
    let mut s = String::new();
    let _ = writeln!(s, "{} runs replayed (Goal and Circle, open loop from the recorded start)\n", errs.len());
    let _ = writeln!(s, "| error after | speed, median | speed, worst | yaw rate, median | yaw rate, worst | position, median | position, 90th pct | position, worst |");
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|");
    for (i, h) in HORIZONS.iter().enumerate() {
        let sp: Vec<f64> = errs.iter().map(|e| e.speed[i]).collect();
        let yr: Vec<f64> = errs.iter().map(|e| e.yaw_rate[i]).collect();
        let mut po: Vec<f64> = errs.iter().map(|e| e.position[i]).collect();
        let worst = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
        let p90 = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[((v.len() as f64 * 0.9) as usize).min(v.len() - 1)]
        };
        let _ = writeln!(
            s,
            "| {:.0} s | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            *h as f64 * 0.04,
            median(&mut sp.clone()),
            worst(&sp),
            median(&mut yr.clone()),
            worst(&yr),
            median(&mut po.clone()),
            p90(&mut po),
            worst(&po)
        );
    }
    let mut worst: Vec<&TrajectoryError> = errs.iter().collect();
    worst.sort_by(|a, b| b.position[2].total_cmp(&a.position[2]));
    let _ = writeln!(
        s,
        "\nLargest position errors after 5 s (m), with the errors after 1 / 2 s: {}",
        worst
            .iter()
            .take(6)
            .map(|e| format!("{} {} {:.2} ({:.2} / {:.2})", e.task, e.controller, e.position[2], e.position[0], e.position[1]))
            .collect::<Vec<_>>()
            .join("; ")
    );
    let _ = writeln!(s, "\nClosed-loop runs in 1-s windows (start at the recorded state, replay the window's actions):\n");
    let _ = writeln!(s, "| run | windows | position error (m) | heading error (rad) | mean yaw rate, real | mean yaw rate, sim |");
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|");
    for w in window_errors(runs) {
        let _ = writeln!(
            s,
            "| {} {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
            w.task, w.controller, w.windows, w.position, w.heading, w.real_yaw_rate, w.sim_yaw_rate
        );
    }
    let _ = writeln!(s, "\nSensor channels in steady state (steps {STEADY_FROM} on of the constant-action runs), real mean ± std vs simulated:\n");
    let _ = writeln!(s, "| regime | samples | {} |", CHANNELS.join(" | "));
    let _ = writeln!(s, "|---|---:|{}", "---|".repeat(12));
    for c in channel_stats(runs) {
        let cells: Vec<String> =
            (0..12).map(|k| format!("{:.2}±{:.2} / {:.2}±{:.2}", c.real_mean[k], c.real_std[k], c.sim_mean[k], c.sim_std[k])).collect();
        let _ = writeln!(s, "| {} | {} | {} |", c.regime.name(), c.samples, cells.join(" | "));
    }
    s
}
