//! Prints one recorded run beside its replay (step, real/sim forward speed and yaw rate), or with
//! `oracle` the simulated Goal oracle's goals, speed and full-lock share on seeds 0–4, to set
//! beside the recorded real run (`real/traces-extra.json`: 15 goals, mean speed 0.78, 74 % at full lock).
//!
//! cargo run --release -p racecar --example replay_run -- 'const(+1.0,+1.0)' [task]
//! cargo run --release -p racecar --example replay_run -- oracle
use racecar::replay::{forward_speed, load, simulate};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let want = args.get(1).map(String::as_str).unwrap_or("const(+1.0,+1.0)");
    let task = args.get(2).map(String::as_str).unwrap_or("goal");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("real");
    let runs = load(&[&dir.join("traces.json"), &dir.join("traces-extra.json")]).expect("traces");
    if want == "oracle" {
        use racecar::controllers::{Controller, GoalSeeker};
        for seed in 0..5 {
            let mut env = racecar::Env::new(racecar::Task::Goal);
            let mut obs = env.reset(seed);
            let (mut ret, mut goals, mut v, mut lock) = (0.0, 0, 0.0, 0);
            for _ in 0..1000 {
                let a = GoalSeeker.act(&env, &obs);
                let (o, r, _, _, _, info) = env.step(a);
                obs = o;
                ret += r;
                goals += usize::from(info.goal_met);
                v += env.world.car.v / 1000.0;
                lock += usize::from(a[1].abs() >= 0.785 * 0.999);
            }
            println!("seed {seed}: return {ret:.2} goals {goals} mean v {v:.3} full-lock share {:.2}", lock as f64 / 1000.0);
        }
        return;
    }
    let Some(tr) = runs.iter().find(|r| r.run.controller == want && r.task == task) else {
        eprintln!("no run {want} in {task}");
        std::process::exit(1);
    };
    let sim = simulate(&tr.run, 0);
    println!("step  v_real  v_sim  r_real  r_sim");
    for t in (0..sim.len()).step_by(5) {
        let s = tr.run.state[t + 1];
        println!("{t:4} {:7.3} {:6.3} {:7.3} {:6.3}", forward_speed(&s), sim[t].0[2], s[8], sim[t].0[3]);
    }
}
