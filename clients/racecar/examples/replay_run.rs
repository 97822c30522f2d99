//! Prints one recorded run beside its replay: step, real/sim forward speed and yaw rate.
//!
//! cargo run --release -p racecar --example replay_run -- 'const(+1.0,+1.0)' [task]
use racecar::replay::{forward_speed, load, simulate};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let want = args.get(1).map(String::as_str).unwrap_or("const(+1.0,+1.0)");
    let task = args.get(2).map(String::as_str).unwrap_or("goal");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("real");
    let runs = load(&[&dir.join("traces.json"), &dir.join("traces-extra.json")]).expect("traces");
    if want == "acc_y" {
        for tr in racecar::replay::replayable(&runs) {
            let sim = simulate(&tr.run, racecar::replay::noise_seed(tr));
            let n = sim.len() - 40;
            let m: f64 = sim[40..].iter().map(|s| s.1[1]).sum::<f64>() / n as f64;
            let r: f64 = tr.run.obs[41..].iter().map(|o| o[1]).sum::<f64>() / n as f64;
            println!("{} {} sim {m:.2} real {r:.2}", tr.task, tr.run.controller);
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
