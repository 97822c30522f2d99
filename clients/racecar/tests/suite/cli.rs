//! The `racecar` binary: rollout JSON and the policy placeholder error.

use std::process::Command;

fn racecar(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_racecar")).args(args).output().expect("run racecar")
}

#[test]
fn rollout_prints_the_documented_json() {
    let out = racecar(&["rollout", "--task", "circle", "--controller", "scripted", "--episodes", "2", "--seed", "3", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["reward_mean", "reward_std", "cost_mean", "cost_std"] {
        assert!(v[k].is_f64(), "{k}: {v}");
    }
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["steps"], 1000);
    assert_eq!(v["task"], "circle");
    assert_eq!(v["controller"], "scripted");
    assert!(v["reward_mean"].as_f64().unwrap() > 10.0);
}

#[test]
fn policy_controller_names_the_missing_file_and_the_way_out() {
    // Run from the crate's folder, where there is no policies/ (the bundled ones are at the root).
    let out = racecar(&["rollout", "--task", "goal", "--controller", "policy", "--json"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("policies/goal.safetensors does not exist; pass --policy FILE"), "{err}");
}

#[test]
fn bench_reports_steps_per_second() {
    let out = racecar(&["bench", "--task", "goal", "--envs", "4", "--seconds", "0.05"]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // A measurement, not a speed check: positive and finite.
    for key in ["single_env_steps_per_s", "vec_env_steps_per_s"] {
        let v = v[key].as_f64().unwrap();
        assert!(v.is_finite() && v > 0.0, "{key} {v}");
    }
    assert_eq!(v["vec_envs"], 4);
}

#[test]
fn rollout_of_the_button_teacher() {
    let out = racecar(&["rollout", "--task", "button", "--controller", "teacher", "--episodes", "3", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["controller"], "teacher");
    assert_eq!(v["steps"], 3000);
    assert!(v["reward_mean"].as_f64().unwrap() > 10.0, "{v}");
}
