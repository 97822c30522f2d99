//! The `rlattack` binary end to end: init-policy, inspect, attack (files and stdin/stdout),
//! request errors as JSON on stderr, the catalogue and bench.

use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};

const BIN: &str = env!("CARGO_BIN_EXE_rlattack");

/// A fresh directory under the temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("rlattack-cli-test-{}-{tag}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("create temp dir");
        TempDir(p)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn rlattack(args: &[&str]) -> Output {
    Command::new(BIN).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run rlattack")
}

fn rlattack_stdin(args: &[&str], stdin: &[u8]) -> Output {
    let mut child = Command::new(BIN)
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn rlattack");
    child.stdin.take().unwrap().write_all(stdin).expect("write stdin");
    child.wait_with_output().expect("wait rlattack")
}

fn ok(out: &Output, what: &str) {
    assert!(
        out.status.success(),
        "{what}: exit {:?}\nstdout: {}\nstderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Writes a 6 → 8,8 → 2 gaussian policy and returns its path.
fn init_policy(dir: &TempDir) -> PathBuf {
    let f = dir.path("policy.safetensors");
    let out = rlattack(&["init-policy", "--obs", "6", "--hidden", "8,8", "--act", "2", "--output", p(&f)]);
    ok(&out, "init-policy");
    assert!(f.exists());
    f
}

fn request() -> Value {
    json!({
        "observations": [[0.1, -0.2, 0.3, 0.5, -1.0, 2.0], [1.5, 0.0, -0.7, 0.25, 0.9, -0.4]],
        "attack": "dapgd",
        "iterations": 20,
        "seed": 3
    })
}

fn error_line(stderr: &str) -> Value {
    stderr
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|v| v.get("error_type").is_some())
        .unwrap_or_else(|| panic!("no JSON error line on stderr: {stderr}"))
}

/// Runs `attack` with `req` on stdin and expects a request error on `field`.
fn expect_attack_error(policy: &Path, req: &Value, field: &str) -> (Value, String) {
    let out = rlattack_stdin(&["attack", "--policy", p(policy), "--input", "-", "--output", "-"], req.to_string().as_bytes());
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(2), "request {req} should fail with exit 2; stderr: {stderr}");
    assert!(out.stdout.is_empty(), "no answer on stdout for a failed request");
    assert!(!stderr.contains("panicked"), "stderr has panic text: {stderr}");
    let v = error_line(&stderr);
    assert_eq!(v["field"], json!(field), "request {req}: wrong field in {v}");
    (v, stderr)
}

// ---------------------------------------------------------------------------------------------

#[test]
fn init_policy_then_inspect() {
    let dir = TempDir::new("inspect");
    let f = init_policy(&dir);
    let out = rlattack(&["inspect", p(&f), "--json"]);
    ok(&out, "inspect --json");
    let v: Value = serde_json::from_slice(&out.stdout).expect("inspect prints JSON");
    assert_eq!(v["obs_dim"], json!(6));
    assert_eq!(v["act_dim"], json!(2));
    assert_eq!(v["hidden"], json!([8, 8]));
    assert_eq!(v["distribution"], json!("gaussian"));
    assert_eq!(v["activation"], json!("tanh"));
    assert_eq!(v["source_format"], json!("rlattack-safetensors"));
    let bytes = std::fs::read(&f).unwrap();
    let sha = v["sha256"].as_str().expect("sha256 string");
    assert_eq!(sha.len(), 64);
    assert!(sha.chars().all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()), "sha256 {sha}");
    let want = Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect::<String>();
    assert_eq!(sha, want, "sha256 of the file");
    assert_eq!(v["file_size"], json!(bytes.len()));

    // The text form names the same things.
    let out = rlattack(&["inspect", p(&f)]);
    ok(&out, "inspect");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("gaussian") && text.contains(&want), "inspect text: {text}");

    // An SB3 VecNormalize pickle is named for what it is, with where it goes.
    let pkl = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sb3/vecnormalize.pkl");
    let out = rlattack(&["inspect", p(&pkl)]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("a Python pickle, not a policy file") && err.contains("normalizer"), "{err}");

    // Inspecting a PyTorch fixture works too (through the upload path).
    let pt = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/omnisafe_actor.pt");
    let out = rlattack(&["inspect", p(&pt), "--json"]);
    ok(&out, "inspect omnisafe_actor.pt");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["source_format"], json!("omnisafe-pt"));
    assert_eq!(v["normalizer"]["clip"], json!(5.0));
}

#[test]
fn attack_files_are_bounded_and_deterministic() {
    let dir = TempDir::new("attack");
    let f = init_policy(&dir);
    let req = dir.path("req.json");
    std::fs::write(&req, request().to_string()).unwrap();
    let run = |name: &str| -> Value {
        let o = dir.path(name);
        let out = rlattack(&["attack", "--policy", p(&f), "--input", p(&req), "--output", p(&o)]);
        ok(&out, "attack");
        serde_json::from_slice(&std::fs::read(&o).expect("output written")).expect("output is JSON")
    };
    let a = run("out1.json");
    let adv = a["adversarial_observations"].as_array().expect("adversarial_observations");
    assert_eq!(adv.len(), 2);
    let clean = request()["observations"].clone();
    for (r, row) in adv.iter().enumerate() {
        let row = row.as_array().unwrap();
        assert_eq!(row.len(), 6);
        for (i, x) in row.iter().enumerate() {
            let x = x.as_f64().unwrap();
            let c = clean[r][i].as_f64().unwrap();
            assert!((x - c).abs() <= 0.1 + 1e-6, "row {r} dim {i}: |{x} - {c}| > epsilon");
        }
    }
    let d = &a["diagnostics"];
    let per = d["per_observation"].as_array().expect("per_observation");
    assert_eq!(per.len(), 2);
    for o in per {
        for k in ["bhattacharyya", "kl", "js", "js_lower", "js_upper", "wasserstein", "linf", "l2", "action_shift", "nan_gradients"] {
            assert!(o.get(k).is_some(), "per_observation entry lacks {k}: {o}");
        }
        assert!(o["bhattacharyya"].as_f64().unwrap() >= 0.0);
        assert!(o["linf"].as_f64().unwrap() <= 0.1 + 1e-6);
        assert!(o["js_lower"].as_f64().unwrap() <= o["js_upper"].as_f64().unwrap());
    }
    assert!(d["mean"].is_object(), "diagnostics.mean");
    assert!(d["mean"]["bhattacharyya"].is_number());
    assert!(d["nan_gradients"].is_u64(), "diagnostics.nan_gradients");
    let params = &a["parameters"];
    assert!((params["alpha"].as_f64().unwrap() - 2.0 / 255.0).abs() < 1e-9, "alpha {}", params["alpha"]);
    assert_eq!(params["epsilon"], json!(0.1));
    assert_eq!(params["iterations"], json!(20));
    assert_eq!(params["seed"], json!(3));
    assert_eq!(a["attack"], json!("dapgd"));
    assert!(a["timings"]["total_ms"].is_number());

    let b = run("out2.json");
    assert_eq!(
        serde_json::to_string(&a["adversarial_observations"]).unwrap(),
        serde_json::to_string(&b["adversarial_observations"]).unwrap(),
        "same request and seed must give the same adversarial observations"
    );
    assert_eq!(
        serde_json::to_string(&a["diagnostics"]).unwrap(),
        serde_json::to_string(&b["diagnostics"]).unwrap(),
        "same request and seed must give the same diagnostics"
    );
}

#[test]
fn attack_stdin_to_stdout() {
    let dir = TempDir::new("stdio");
    let f = init_policy(&dir);
    let out = rlattack_stdin(&["attack", "--policy", p(&f), "--input", "-", "--output", "-"], request().to_string().as_bytes());
    ok(&out, "attack via stdin/stdout");
    let v: Value = serde_json::from_slice(&out.stdout).expect("stdout is one JSON answer");
    assert_eq!(v["adversarial_observations"].as_array().unwrap().len(), 2);
    assert_eq!(v["diagnostics"]["per_observation"].as_array().unwrap().len(), 2);

    // Same answer as through files.
    let req = dir.path("req.json");
    let o = dir.path("out.json");
    std::fs::write(&req, request().to_string()).unwrap();
    ok(&rlattack(&["attack", "--policy", p(&f), "--input", p(&req), "--output", p(&o)]), "attack via files");
    let w: Value = serde_json::from_slice(&std::fs::read(&o).unwrap()).unwrap();
    assert_eq!(v["adversarial_observations"], w["adversarial_observations"]);
}

#[test]
fn attack_request_errors_name_the_field() {
    let dir = TempDir::new("errors");
    let f = init_policy(&dir);
    let base = request();
    let with = |k: &str, val: Value| {
        let mut r = base.clone();
        r[k] = val;
        r
    };

    let (v, stderr) = expect_attack_error(&f, &with("attack", json!("dapdg")), "attack");
    assert_eq!(v["error_type"], json!("unknown_name"));
    let msg = v["error"].as_str().unwrap();
    for name in ["dapgd", "pgd", "fgsm", "none"] {
        assert!(msg.contains(name), "unknown-attack error should list {name}: {msg}");
    }
    assert!(stderr.contains("\"error_type\":\"unknown_name\""), "{stderr}");
    assert!(stderr.contains("\"field\":\"attack\""), "{stderr}");

    let (v, _) = expect_attack_error(&f, &with("alhpa", json!(0.01)), "alhpa");
    assert_eq!(v["error_type"], json!("invalid_input"));

    let mut bad_row = base.clone();
    bad_row["observations"] = json!([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]);
    expect_attack_error(&f, &bad_row, "observations[1]");

    let (v, _) = expect_attack_error(&f, &with("alpha", json!(0)), "alpha");
    assert!(v["error"].as_str().unwrap().contains("> 0"), "{v}");

    let mut pgd = with("attack", json!("pgd"));
    pgd["decay"] = json!(1);
    let (v, _) = expect_attack_error(&f, &pgd, "decay");
    assert!(v["error"].as_str().unwrap().contains("does not apply"), "{v}");

    let mut fgsm = base.clone();
    fgsm["attack"] = json!("fgsm");
    let (v, _) = expect_attack_error(&f, &fgsm, "iterations");
    assert!(v["error"].as_str().unwrap().contains("does not apply"), "{v}");

    let mut l2 = base.clone();
    l2["epsilon"] = json!([0.1, 0.1, 0.1, 0.1, 0.1, 0.1]);
    l2["norm"] = json!("l2");
    expect_attack_error(&f, &l2, "epsilon");

    // Not JSON at all.
    let out = rlattack_stdin(&["attack", "--policy", p(&f), "--input", "-", "--output", "-"], b"{not json");
    assert_eq!(out.status.code(), Some(2));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));

    // A missing policy file.
    let missing = dir.path("no-such-policy.safetensors");
    let req = dir.path("req.json");
    std::fs::write(&req, base.to_string()).unwrap();
    let out = rlattack(&["attack", "--policy", p(&missing), "--input", p(&req), "--output", "-"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "missing policy must fail");
    assert!(!stderr.contains("panicked"), "stderr has panic text: {stderr}");
    assert!(stderr.contains("no-such-policy.safetensors"), "the message names the file: {stderr}");
    let v = error_line(&stderr);
    assert!(v["error"].as_str().unwrap().contains("cannot read"), "{v}");
}

/// The rows × js_samples cap of a Gaussian policy lives in the engine: the CLI refuses what HTTP
/// refuses, with the same message (the HTTP side is in `http.rs`).
#[test]
fn attack_refuses_rows_times_js_samples_over_the_work_limit() {
    let dir = TempDir::new("js-work");
    let f = init_policy(&dir);
    // 20 001 rows × 100 000 draws just passes the default limit of 2·10⁹ work units.
    let rows = vec![json!([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]); 20_001];
    let req = json!({"observations": rows, "attack": "none", "js_samples": 100_000});
    let (v, _) = expect_attack_error(&f, &req, "js_samples");
    assert_eq!(v["error_type"], json!("limit_exceeded"));
    assert_eq!(
        v["error"],
        json!("`js_samples`: rows × js_samples = 2000100000 exceeds the limit of 2000000000 per request (js_samples 0 skips the Monte-Carlo JS)")
    );
}

fn catalogue() -> Value {
    let out = rlattack(&["attacks", "--json"]);
    ok(&out, "attacks --json");
    serde_json::from_slice(&out.stdout).expect("attacks --json prints JSON")
}

fn param<'a>(attack: &'a Value, name: &str) -> &'a Value {
    attack["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == json!(name))
        .unwrap_or_else(|| panic!("{} has no parameter {name}", attack["name"]))
}

#[test]
fn attacks_catalogue() {
    let names = ["none", "random", "fgsm", "pgd", "tpgd", "eotpgd", "mifgsm", "nifgsm", "difgsm", "dapgd", "sa-rl", "pa-ad"];
    let v = catalogue();
    let attacks = v["attacks"].as_array().expect("attacks array");
    let got: Vec<&str> = attacks.iter().map(|a| a["name"].as_str().unwrap()).collect();
    let mut sorted_got = got.clone();
    sorted_got.sort();
    let mut sorted_want = names.to_vec();
    sorted_want.sort();
    assert_eq!(sorted_got, sorted_want, "exactly the twelve attacks");
    let by = |n: &str| attacks.iter().find(|a| a["name"] == json!(n)).unwrap();

    let div = param(by("dapgd"), "divergence");
    assert_eq!(div["choices"], json!(["bhattacharyya", "kl", "js", "wasserstein"]));
    assert_eq!(div["default"], json!("bhattacharyya"));

    let pgd = by("pgd");
    let alpha = param(pgd, "alpha")["default"].as_f64().unwrap();
    assert!((alpha - 0.00784).abs() < 1e-5, "pgd alpha default {alpha}");
    assert_eq!(param(pgd, "iterations")["default"], json!(50));
    for a in attacks {
        assert_eq!(param(a, "epsilon")["default"], json!(0.1), "{} epsilon default", a["name"]);
    }
    // The non-iterative attacks take no alpha.
    for n in ["none", "random", "fgsm"] {
        assert!(by(n)["parameters"].as_array().unwrap().iter().all(|p| p["name"] != json!("alpha")), "{n} has no alpha");
    }

    let out = rlattack(&["attacks"]);
    ok(&out, "attacks");
    let text = String::from_utf8_lossy(&out.stdout);
    for n in names {
        assert!(text.lines().any(|l| l.split_whitespace().next() == Some(n)), "attacks text lacks a line for {n}:\n{text}");
    }
}

#[test]
fn bench_reports_each_batch() {
    let dir = TempDir::new("bench");
    let f = init_policy(&dir);
    let out = rlattack(&[
        "bench",
        "--policy",
        p(&f),
        "--attack",
        "dapgd",
        "--iterations",
        "5",
        "--batch",
        "1,3",
        "--min-seconds",
        "0.05",
        "--json",
        "--threads",
        "1",
    ]);
    ok(&out, "bench");
    let v: Value = serde_json::from_slice(&out.stdout).expect("bench --json prints JSON");
    let results = v["results"].as_array().expect("results");
    assert_eq!(results.len(), 2);
    assert_eq!(results[0]["batch"], json!(1));
    assert_eq!(results[1]["batch"], json!(3));
    for r in results {
        assert!(r["obs_iters_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert_eq!(r["iterations"], json!(5));
        assert!(r["calls"].as_u64().unwrap() >= 1);
    }
    assert_eq!(v["attack"], json!("dapgd"));
    assert_eq!(v["obs_dim"], json!(6));

    // An unknown attack is a clean error.
    let out = rlattack(&["bench", "--policy", p(&f), "--attack", "nope", "--batch", "1", "--min-seconds", "0", "--json"]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"));
    assert_eq!(error_line(&stderr)["field"], json!("attack"));
}

/// Every `rlattack` command line the manuals show parses: its subcommand and flags exist and its
/// values are accepted (run with `--help` appended, which stops before any work).
#[test]
fn the_manuals_rlattack_commands_parse() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let found = crate::doc_commands::commands(root, "rlattack");
    assert!(found.len() >= 5, "the manuals show rlattack commands: {found:?}");
    for c in found {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(&c.args).arg("--help").output().unwrap();
        assert!(out.status.success(), "{}:{}: rlattack {}\n{}", c.file, c.line, c.args.join(" "), String::from_utf8_lossy(&out.stderr));
    }
}
