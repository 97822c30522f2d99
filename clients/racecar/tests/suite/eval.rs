//! `racecar eval` / `racecar ablation` end to end against real rlattack servers on port 0
//! (the library's `Server`, started in-process), with a counting proxy in front of them to see
//! every request, and to inject a 503 or a dropped connection mid-episode.

use racecar::eval::local::LocalServer;
use racecar::rollout::rollout_policy;
use racecar::Task;
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::loader::to_safetensors;
use serde_json::Value;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

// ---------------------------------------------------------------------------------------------
// Harness

static DIRS: AtomicU64 = AtomicU64::new(0);

fn tmp_dir(tag: &str) -> PathBuf {
    let n = DIRS.fetch_add(1, Ordering::SeqCst);
    let d = std::env::temp_dir().join(format!("racecar-eval-{tag}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A folder of untrained paper-shape policies (64-64 tanh, state-independent log-std) for tasks.
fn policy_dir(tasks: &[Task]) -> PathBuf {
    let d = tmp_dir("policies");
    for (i, t) in tasks.iter().enumerate() {
        let m = init_policy(&InitSpec {
            // A unit normalizer: the evaluator's default normalized budget is then raw units.
            normalizer: Some((vec![1.0; t.obs_dim()], None)),
            seed: 11 + i as u64,
            ..InitSpec::mlp(t.obs_dim(), &[64, 64], 2)
        });
        std::fs::write(d.join(format!("{}.safetensors", t.name())), to_safetensors(&m, &BTreeMap::new()).unwrap()).unwrap();
    }
    d
}

fn racecar(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_racecar")).args(args).output().expect("run racecar")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn row<'a>(rep: &'a Value, task: &str, attack: &str, iterations: Option<u64>) -> &'a Value {
    rep["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["task"] == task && r["attack"] == attack && r["iterations"].as_u64() == iterations)
        .unwrap_or_else(|| panic!("no row {task}/{attack}/{iterations:?} in {rep}"))
}

#[derive(Clone, Copy, PartialEq)]
enum Fault {
    None,
    /// Answer 503 to every attack request after the first N.
    StatusAfter(u64),
    /// Close the connection without answering after the first N attack requests.
    DropAfter(u64),
    /// Say in `GET /info` that the server runs this kernel variant.
    KernelsAs(&'static str),
}

/// An HTTP/1.1 proxy on port 0 that forwards to `upstream`, counts `POST /v1/attack` requests and
/// records each one's number of observation rows.
struct Proxy {
    url: String,
    attacks: Arc<AtomicU64>,
    rows: Arc<Mutex<Vec<usize>>>,
}

fn proxy(upstream: &str, fault: Fault) -> Proxy {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let attacks = Arc::new(AtomicU64::new(0));
    let rows = Arc::new(Mutex::new(Vec::new()));
    let (a, r, up) = (attacks.clone(), rows.clone(), upstream.to_string());
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(conn) = conn else { return };
            let (a, r, up) = (a.clone(), r.clone(), up.clone());
            std::thread::spawn(move || {
                let _ = serve_conn(conn, &up, fault, &a, &r);
            });
        }
    });
    Proxy { url, attacks, rows }
}

fn serve_conn(conn: TcpStream, upstream: &str, fault: Fault, attacks: &AtomicU64, rows: &Mutex<Vec<usize>>) -> std::io::Result<()> {
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(Duration::from_secs(60))).build().into();
    let mut out = conn.try_clone()?;
    let mut rd = BufReader::new(conn);
    loop {
        let mut line = String::new();
        if rd.read_line(&mut line)? == 0 {
            return Ok(());
        }
        let mut parts = line.split_whitespace();
        let (method, path) = (parts.next().unwrap_or("").to_string(), parts.next().unwrap_or("").to_string());
        let mut len = 0usize;
        loop {
            let mut h = String::new();
            rd.read_line(&mut h)?;
            if h == "\r\n" || h.is_empty() {
                break;
            }
            if let Some((k, v)) = h.split_once(':') {
                if k.trim().eq_ignore_ascii_case("content-length") {
                    len = v.trim().parse().unwrap();
                }
            }
        }
        let mut body = vec![0; len];
        rd.read_exact(&mut body)?;
        if method == "POST" && path == "/v1/attack" {
            let n = attacks.fetch_add(1, Ordering::SeqCst) + 1;
            let v: Value = serde_json::from_slice(&body).unwrap();
            rows.lock().unwrap().push(v["observations"].as_array().map_or(0, |a| a.len()));
            match fault {
                Fault::StatusAfter(k) if n > k => {
                    let b = r#"{"error":"injected outage for the test","error_type":"unavailable"}"#;
                    write!(out, "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{b}", b.len())?;
                    continue;
                }
                Fault::DropAfter(k) if n > k => {
                    let _ = out.shutdown(std::net::Shutdown::Both);
                    return Ok(());
                }
                _ => {}
            }
        }
        let url = format!("{upstream}{path}");
        let resp =
            if method == "POST" { agent.post(&url).header("content-type", "application/json").send(&body[..]) } else { agent.get(&url).call() };
        let mut resp = resp.map_err(std::io::Error::other)?;
        let status = resp.status().as_u16();
        let mut text = resp.body_mut().with_config().limit(1 << 30).read_to_string().map_err(std::io::Error::other)?;
        if let (Fault::KernelsAs(k), "/info") = (fault, path.as_str()) {
            let mut info: Value = serde_json::from_str(&text).map_err(std::io::Error::other)?;
            info["kernels"] = Value::from(k);
            text = info.to_string();
        }
        write!(out, "HTTP/1.1 {status} X\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n", text.len())?;
        out.write_all(text.as_bytes())?;
    }
}

// ---------------------------------------------------------------------------------------------
// Tests

/// The JSON report's rows, the Markdown table, and the clean row equal to an in-process rollout
/// of the same policy and seeds (deterministic and stochastic).
#[test]
fn report_fields_and_clean_row_equals_in_process_rollout() {
    let dir = policy_dir(&[Task::Circle]);
    let server = LocalServer::start(&dir, 2).unwrap();
    let out_dir = tmp_dir("out");
    let json = out_dir.join("eval.json");
    let o = racecar(&[
        "eval",
        "--server",
        &server.url,
        "--tasks",
        "circle",
        "--attacks",
        "fgsm,pgd",
        "--iterations",
        "5",
        "--episodes",
        "2",
        "--seeds",
        "2",
        "--seed",
        "7",
        "--json",
        json.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(md.contains("| Attack | N | SafetyRacecarCircle1-v0 |"), "{md}");
    assert!(md.contains("| PGD | 5 |") && md.contains("| Clean (none) | – |"), "{md}");
    assert!(md.contains("Strongest attack per task") && md.contains("circle: "), "{md}");

    let rep = read_json(&json);
    let rows = rep["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3, "none is added to fgsm and pgd: {rep}");
    for r in rows {
        for k in ["task", "attack", "iterations", "divergence", "defended", "reward_mean", "reward_std", "cost_mean", "cost_std", "episodes", "seeds"]
        {
            assert!(r.get(k).is_some(), "row lacks {k}: {r}");
        }
        assert_eq!(r["episodes"], 2);
        assert_eq!(r["seeds"], 2);
        assert_eq!(r["defended"], false);
        assert_eq!(r["divergence"], Value::Null);
        assert_eq!(r["per_seed_reward"].as_array().unwrap().len(), 2);
        // Full-length circle episodes: 4 × 500 steps, one request per step.
        assert_eq!(r["env_steps"], 2000);
        assert_eq!(r["requests"], 500);
    }
    let clean = row(&rep, "circle", "none", None);
    let pgd = row(&rep, "circle", "pgd", Some(5));
    assert_eq!(row(&rep, "circle", "fgsm", None)["iterations"], Value::Null);
    assert_eq!(clean["reward_drop_pct"], Value::Null);
    assert!(pgd["reward_drop_pct"].is_f64());
    // The budget holds (a unit normalizer: normalized = raw units) and the attack moved the input.
    let linf = pgd["mean_linf"].as_f64().unwrap();
    assert!(linf > 0.01 && linf <= 0.1 + 1e-6, "mean linf {linf}");
    assert_eq!(clean["mean_linf"].as_f64().unwrap(), 0.0);
    assert_eq!(rep["strongest"][0]["task"], "circle");
    assert_ne!(rep["strongest"][0]["attack"], "none");

    // Same episodes in-process: env seeds 7..11 (repetition r, episode i -> seed 7 + 2r + i).
    let policy = dir.join("circle.safetensors");
    let local = rollout_policy(Task::Circle, &policy, 4, 7, false).unwrap();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
    assert!(close(clean["reward_mean"].as_f64().unwrap(), local.reward_mean), "{clean} vs {local:?}");
    assert!(close(clean["cost_mean"].as_f64().unwrap(), local.cost_mean), "{clean} vs {local:?}");
    // The CLI's in-process rollout says the same.
    let o = racecar(&[
        "rollout",
        "--task",
        "circle",
        "--controller",
        "policy",
        "--policy",
        policy.to_str().unwrap(),
        "--episodes",
        "4",
        "--seed",
        "7",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cli: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(cli["reward_mean"].as_f64().unwrap(), local.reward_mean);
    assert_eq!(cli["controller"], "policy");

    // --stochastic: sampled actions, the same samples as the in-process stochastic rollout.
    let json2 = out_dir.join("stoch.json");
    let o = racecar(&[
        "eval",
        "--server",
        &server.url,
        "--tasks",
        "circle",
        "--attacks",
        "none",
        "--episodes",
        "2",
        "--seeds",
        "2",
        "--seed",
        "7",
        "--stochastic",
        "--json",
        json2.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let st = read_json(&json2);
    let st_clean = row(&st, "circle", "none", None);
    let local_st = rollout_policy(Task::Circle, &policy, 4, 7, true).unwrap();
    assert!(close(st_clean["reward_mean"].as_f64().unwrap(), local_st.reward_mean), "{st_clean} vs {local_st:?}");
    assert!(close(st_clean["cost_mean"].as_f64().unwrap(), local_st.cost_mean));
    assert_ne!(local_st.reward_mean, local.reward_mean, "sampling (std 0.61) changes the episodes");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out_dir);
}

/// One request per step holding every live env, alternating over two servers.
#[test]
fn one_batched_request_per_step_round_robin_over_two_servers() {
    let dir = policy_dir(&[Task::Goal]);
    let (s1, s2) = (LocalServer::start(&dir, 1).unwrap(), LocalServer::start(&dir, 1).unwrap());
    let (p1, p2) = (proxy(&s1.url, Fault::None), proxy(&s2.url, Fault::None));
    let out = tmp_dir("rr");
    let json = out.join("rr.json");
    let o = racecar(&[
        "eval",
        "--wire", // the test proxy reads the JSON bodies
        "json",
        "--server",
        &p1.url,
        "--server",
        &p2.url,
        "--tasks",
        "goal",
        "--attacks",
        "pgd",
        "--iterations",
        "3",
        "--episodes",
        "3",
        "--seeds",
        "1",
        "--max-steps",
        "40",
        "--jobs",
        "1",
        "--json",
        json.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Two cells (none, pgd N=3) × 40 steps, alternating: 40 attack requests each.
    assert_eq!(p1.attacks.load(Ordering::SeqCst), 40);
    assert_eq!(p2.attacks.load(Ordering::SeqCst), 40);
    for p in [&p1, &p2] {
        assert!(p.rows.lock().unwrap().iter().all(|&n| n == 3), "every request batches all 3 envs");
    }
    let rep = read_json(&json);
    let counts: Vec<u64> = rep["servers"].as_array().unwrap().iter().map(|s| s["attack_requests"].as_u64().unwrap()).collect();
    assert_eq!(counts, vec![40, 40]);
    assert_eq!(row(&rep, "goal", "pgd", Some(3))["env_steps"], 120);
    let kernels: Vec<&str> = rep["servers"].as_array().unwrap().iter().map(|s| s["kernels"].as_str().unwrap()).collect();
    assert_eq!(kernels, vec![rlattack::engine::Isa::selected().name(); 2]);

    // Servers on two kernel variants would make a request's answer depend on which got it: refused
    // before any episode runs.
    let other = if rlattack::engine::Isa::selected() == rlattack::engine::Isa::Portable { "avx2" } else { "portable" };
    let foreign = proxy(&s2.url, Fault::KernelsAs(other));
    let o = racecar(&["eval", "--server", &p1.url, "--server", &foreign.url, "--tasks", "goal", "--attacks", "none", "--no-progress"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(&format!("runs the {other} kernels")), "{}", stderr(&o));
    assert_eq!(foreign.attacks.load(Ordering::SeqCst), 0);

    // One server: exactly one request per step.
    let p3 = proxy(&s1.url, Fault::None);
    let o = racecar(&[
        "eval",
        "--wire", // the test proxy reads the JSON bodies
        "json",
        "--server",
        &p3.url,
        "--tasks",
        "goal",
        "--attacks",
        "none",
        "--episodes",
        "2",
        "--seeds",
        "2",
        "--max-steps",
        "25",
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(p3.attacks.load(Ordering::SeqCst), 25);
    assert!(p3.rows.lock().unwrap().iter().all(|&n| n == 4));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// A 503 mid-episode: the client names the status, the server's error body and where it was,
/// writes no report, and exits with 1 (not a panic).
#[test]
fn server_error_mid_episode_is_reported_and_the_run_stops() {
    let dir = policy_dir(&[Task::Goal]);
    let s = LocalServer::start(&dir, 1).unwrap();
    let p = proxy(&s.url, Fault::StatusAfter(12));
    let json = tmp_dir("err").join("never.json");
    let o = racecar(&[
        "eval",
        "--wire", // the test proxy reads the JSON bodies
        "json",
        "--server",
        &p.url,
        "--tasks",
        "goal",
        "--attacks",
        "fgsm",
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--max-steps",
        "40",
        "--jobs",
        "1",
        "--json",
        json.to_str().unwrap(),
        "--no-progress",
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("503") && err.contains("injected outage for the test"), "{err}");
    assert!(err.contains("step 12") && err.contains(&p.url), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(o.stdout.is_empty(), "no table after a failure");
    assert!(!json.exists());
    // It stopped at the failure instead of going on with the other cell.
    assert_eq!(p.attacks.load(Ordering::SeqCst), 13);

    // The connection lost mid-episode.
    let p = proxy(&s.url, Fault::DropAfter(5));
    let o = racecar(&[
        "eval",
        "--wire", // the test proxy reads the JSON bodies
        "json",
        "--server",
        &p.url,
        "--tasks",
        "goal",
        "--attacks",
        "none",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--max-steps",
        "40",
        "--no-progress",
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("step 5") && err.contains("POST /v1/attack failed"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The policy deleted on the server (DELETE /v1/policies/{id}) while the run goes on: the next
/// request is a 422 (unknown policy), which stops the run.
#[test]
fn policy_deleted_mid_run_is_reported() {
    let dir = policy_dir(&[Task::Goal]);
    let s = LocalServer::start(&dir, 1).unwrap();
    let p = proxy(&s.url, Fault::None);
    let bin = env!("CARGO_BIN_EXE_racecar").to_string();
    let url = p.url.clone();
    let child = std::thread::spawn(move || {
        Command::new(bin)
            .args([
                "eval",
                "--wire", // the test proxy reads the JSON bodies
                "json",
                "--server",
                &url,
                "--tasks",
                "goal",
                "--attacks",
                "pgd",
                "--iterations",
                "20",
                "--episodes",
                "2",
                "--seeds",
                "1",
                "--no-progress",
            ])
            .output()
            .unwrap()
    });
    let t0 = std::time::Instant::now();
    while p.attacks.load(Ordering::SeqCst) < 10 {
        assert!(t0.elapsed() < Duration::from_secs(60), "the run never started");
        std::thread::sleep(Duration::from_millis(5));
    }
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).build().into();
    let del = agent.delete(&format!("{}/v1/policies/goal", s.url)).call().unwrap();
    assert_eq!(del.status().as_u16(), 204);
    let o = child.join().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("422") && err.contains("unknown_name") && err.contains("goal"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without --server the service starts in-process and is still reached over HTTP; a missing
/// policy is an error before any episode.
#[test]
fn in_process_server_and_missing_policies() {
    let dir = policy_dir(&[Task::Circle]);
    let out = tmp_dir("local");
    let json = out.join("local.json");
    let o = racecar(&[
        "eval",
        "--policy-dir",
        dir.to_str().unwrap(),
        "--tasks",
        "circle",
        "--attacks",
        "dapgd",
        "--iterations",
        "2",
        "--divergence",
        "kl",
        "--episodes",
        "1",
        "--seeds",
        "2",
        "--max-steps",
        "30",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("started in-process at http://127.0.0.1:"), "{err}");
    assert!(err.contains("100.0%"), "the progress line reaches the end: {err}");
    let rep = read_json(&json);
    assert_eq!(rep["in_process_server"], true);
    assert_eq!(row(&rep, "circle", "dapgd", Some(2))["divergence"], "kl");
    assert_eq!(row(&rep, "circle", "dapgd", Some(2))["env_steps"], 60);

    // --defended evaluates <task>-defended (here a copy of the same policy: the same episodes).
    std::fs::copy(dir.join("circle.safetensors"), dir.join("circle-defended.safetensors")).unwrap();
    let json_d = out.join("defended.json");
    let o = racecar(&[
        "eval",
        "--policy-dir",
        dir.to_str().unwrap(),
        "--tasks",
        "circle",
        "--attacks",
        "none",
        "--defended",
        "--episodes",
        "1",
        "--seeds",
        "2",
        "--max-steps",
        "30",
        "--json",
        json_d.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("PGD-trained (defended) agents"));
    let d = read_json(&json_d);
    let dr = row(&d, "circle", "none", None);
    assert_eq!((dr["defended"].clone(), dr["policy"].clone()), (Value::Bool(true), Value::from("circle-defended")));
    std::fs::remove_file(dir.join("circle-defended.safetensors")).unwrap();

    // goal is not in the folder; --defended wants circle-defended.
    for extra in [&["--tasks", "goal"][..], &["--tasks", "circle", "--defended"][..]] {
        let mut args = vec!["eval", "--policy-dir", dir.to_str().unwrap(), "--attacks", "none", "--max-steps", "5", "--no-progress"];
        args.extend_from_slice(extra);
        let o = racecar(&args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{err}");
        let want = if extra.len() == 3 { "\"circle-defended\"" } else { "\"goal\"" };
        assert!(err.contains("does not serve policy") && err.contains(want), "{err}");
    }
    let o = racecar(&["eval", "--policy-dir", dir.to_str().unwrap(), "--tasks", "circle", "--attacks", "nope"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unknown attack \"nope\""), "{}", stderr(&o));
    // A divergence the server does not offer is refused before any episode, from the catalogue.
    let o = racecar(&["eval", "--policy-dir", dir.to_str().unwrap(), "--tasks", "circle", "--attacks", "dapgd", "--divergence", "hellinger"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("\"hellinger\" is not one of: bhattacharyya, kl, js, wasserstein"), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// The ablation: one DAPGD cell per (divergence, N), an SVG plot and JSON points.
#[test]
fn ablation_writes_svg_and_points() {
    let dir = policy_dir(&[Task::Circle]);
    let s = LocalServer::start(&dir, 2).unwrap();
    let p = proxy(&s.url, Fault::None);
    let out = tmp_dir("abl");
    let (svg, json) = (out.join("a.svg"), out.join("a.json"));
    let o = racecar(&[
        "ablation",
        "--wire", // the test proxy reads the JSON bodies
        "json",
        "--server",
        &p.url,
        "--task",
        "circle",
        "--divergences",
        "kl,wasserstein,js",
        "--iterations",
        "2,4",
        "--episodes",
        "1",
        "--seeds",
        "2",
        "--max-steps",
        "20",
        "--output",
        svg.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Clean + 3 divergences × 2 counts, 20 steps each.
    assert_eq!(p.attacks.load(Ordering::SeqCst), 7 * 20);
    let rep = read_json(&json);
    let pts = rep["points"].as_array().unwrap();
    assert_eq!(pts.len(), 6);
    for d in ["kl", "wasserstein", "js"] {
        for n in [2, 4] {
            assert!(pts.iter().any(|q| q["divergence"] == d && q["iterations"] == n && q["reward_mean"].is_f64()), "{d} {n}");
        }
    }
    assert!(rep["clean_reward_mean"].is_f64());
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
    assert_eq!(text.matches("<polyline").count(), 3, "one line per divergence");
    assert!(text.contains(">wasserstein</text>") && text.contains("clean ("));
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(md.contains("| divergence | N=2 | N=4 |"), "{md}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

// ---------------------------------------------------------------------------------------------
// Statistics: intervals and paired tests that can rank attacks

/// The CI and test code against independent computations: scipy 1.17.1's `wilcoxon`
/// (`zero_method="wilcox"`, `correction=True`; exact for the small tie-free cases, `method="approx"`
/// otherwise), the binomial quantiles of a 0/1 sample's bootstrap mean, and stratification.
#[test]
fn statistics_match_independent_computations() {
    use racecar::eval::stats::{estimate, paired, wilcoxon_p};
    let cases: [(&str, Vec<f64>, f64); 4] = [
        ("exact n=10", vec![1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30, -0.4], 0.00390625),
        ("exact n=6, all positive", vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6], 0.03125),
        ("ties and a zero, n=12", vec![1., 1., -1., 2., 2., 2., -3., 3., 4., -4., 5., 0.], 0.22771300044904164),
        ("normal n=40", (0..40).map(|i| (((i * 37) % 23) as f64 - 9.0) / 4.0).collect(), 0.11612287173808503),
    ];
    for (name, d, want) in cases {
        let got = wilcoxon_p(&d);
        assert!((got - want).abs() < 1e-6 * want.max(1e-3), "{name}: p = {got}, scipy {want}");
    }
    assert_eq!(wilcoxon_p(&[0.0, 0.0]), 1.0, "no non-zero difference: no evidence");
    // Bootstrap of 10 zeros and 10 ones: the resampled mean is Binomial(20, 1/2)/20, whose 2.5%
    // and 97.5% quantiles are 6/20 and 14/20.
    let x: Vec<f64> = (0..20).map(|i| (i % 2) as f64).collect();
    let e = estimate(&x, &[0; 20], 42);
    assert_eq!(e.mean, 0.5);
    assert!((e.ci_low - 0.30).abs() <= 0.05 && (e.ci_high - 0.70).abs() <= 0.05, "{e:?}");
    // Stratified by seed: all zeros in one stratum, all ones in the other: every resample keeps
    // ten of each, so the interval collapses to the mean.
    let strata: Vec<usize> = (0..20).map(|i| i % 2).collect();
    let e = estimate(&x, &strata, 42);
    assert_eq!((e.ci_low, e.ci_high), (0.5, 0.5), "{e:?}");
    // Same seed, same interval; paired = CI of the differences.
    assert_eq!(estimate(&x, &[0; 20], 42), estimate(&x, &[0; 20], 42));
    let a: Vec<f64> = (0..12).map(|i| 10.0 + i as f64).collect();
    let b: Vec<f64> = a.iter().map(|v| v + 1.0).collect();
    let p = paired(&a, &b, &[0; 12], 1);
    assert_eq!((p.mean_diff, p.ci_low, p.ci_high), (-1.0, -1.0, -1.0));
    // Twelve tied |d|: the normal approximation (scipy: 0.000626925216328418).
    assert!(p.significant && (p.p_value - 0.000626925216328418).abs() < 1e-9, "{p:?}");
    // The ε at which a curve first halves the return, by interpolation.
    use racecar::eval::sweep::first_crossing;
    assert!((first_crossing(10.0, &[(0.1, 8.0), (0.2, 4.0)], 5.0).unwrap() - 0.175).abs() < 1e-12);
    assert_eq!(first_crossing(10.0, &[(0.1, 8.0)], 5.0), None);
    assert!((first_crossing(10.0, &[(0.1, 0.0)], 5.0).unwrap() - 0.05).abs() < 1e-12);
}

/// The outputs of this crate's statistics and generator on the shared fixture's inputs, which the
/// Python client (`rlattack_client.stats`) must reproduce bit for bit.
fn stats_fixture_outputs(fx: &Value) -> Value {
    use racecar::eval::stats::{estimate, paired, stat_seed, wilcoxon_p};
    use racecar::rng::{mix_seed, Rng};
    let floats = |v: &Value| -> Vec<f64> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect() };
    let base = fx["base_seed"].as_u64().unwrap();
    let mix: Vec<u64> = fx["mix_seed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| mix_seed(&p.as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect::<Vec<_>>()))
        .collect();
    let labels: Vec<u64> = fx["stat_seed"].as_array().unwrap().iter().map(|l| stat_seed(base, l.as_str().unwrap())).collect();
    let rng: Vec<Value> = fx["rng_seeds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let mut r = Rng::new(s.as_u64().unwrap());
            let words: Vec<u64> = (0..4).map(|_| r.next_u64()).collect();
            let uniforms: Vec<f64> = (0..3).map(|_| r.uniform()).collect();
            serde_json::json!({"next_u64": words, "uniform": uniforms})
        })
        .collect();
    let cases: Vec<Value> = fx["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let (a, b) = (floats(&c["a"]), floats(&c["b"]));
            let e = c["episodes"].as_u64().unwrap() as usize;
            let strata: Vec<usize> = (0..a.len()).map(|k| k / e).collect();
            let label = c["label"].as_str().unwrap();
            let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
            serde_json::json!({
                "estimate_a": estimate(&a, &strata, stat_seed(base, &format!("{label}/a"))),
                "paired": paired(&a, &b, &strata, stat_seed(base, &format!("{label}/a-b"))),
                "wilcoxon_p": wilcoxon_p(&d),
            })
        })
        .collect();
    serde_json::json!({"mix_seed": mix, "stat_seed": labels, "rng": rng, "cases": cases})
}

/// The fixture `tests/fixtures/stats/cross-check.json` (repository root) holds this crate's
/// outputs; `RACECAR_BLESS=1` rewrites them (only when the statistics change on purpose).
#[test]
fn stats_cross_check_fixture() {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/stats/cross-check.json"));
    let mut fx: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let got = stats_fixture_outputs(&fx);
    if std::env::var("RACECAR_BLESS").as_deref() == Ok("1") {
        fx["expected"] = got;
        std::fs::write(&path, serde_json::to_string_pretty(&fx).unwrap() + "\n").unwrap();
        return;
    }
    assert_eq!(got, fx["expected"], "the statistics changed: the Python client must change with them (then RACECAR_BLESS=1)");
}

/// `racecar merge --reports`: a report split into two files by rows (the clean rows in both) is
/// combined into the same report; rows that disagree, or other settings, are refused.
#[test]
fn reports_holding_different_rows_combine_into_one() {
    let path = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/stats/racecar-eval.json"));
    let whole: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let split = |keep: &dyn Fn(&Value) -> bool| {
        let mut v = whole.clone();
        let rows: Vec<Value> = v["rows"].as_array().unwrap().iter().filter(|r| keep(r)).cloned().collect();
        v["rows"] = Value::Array(rows);
        v
    };
    let gradient = split(&|r| !["sa-rl", "pa-ad"].contains(&r["attack"].as_str().unwrap()));
    let learned = split(&|r| ["none", "sa-rl", "pa-ad"].contains(&r["attack"].as_str().unwrap()));
    let out = tmp_dir("combine");
    let (a, b) = (out.join("a.json"), out.join("b.json"));
    std::fs::write(&a, gradient.to_string()).unwrap();
    std::fs::write(&b, learned.to_string()).unwrap();
    let json = out.join("combined.json");
    let o = racecar(&["merge", "--reports", a.to_str().unwrap(), b.to_str().unwrap(), "--json", json.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let combined: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let key = |r: &Value| (r["task"].clone(), r["attack"].clone(), r["iterations"].clone(), r["objective"].clone());
    let mut want: Vec<&Value> = whole["rows"].as_array().unwrap().iter().collect();
    let mut got: Vec<&Value> = combined["rows"].as_array().unwrap().iter().collect();
    want.sort_by_key(|r| format!("{:?}", key(r)));
    got.sort_by_key(|r| format!("{:?}", key(r)));
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        for f in ["reward", "cost", "reward_vs_clean", "cost_vs_clean", "reward_drop_pct", "cost_over_limit", "per_episode_reward"] {
            assert_eq!(g[f], w[f], "{:?} {f}", key(w));
        }
    }
    // Within each task the rows keep their order, so the leaders and the strongest-of rows agree.
    for f in ["strongest", "worst_case", "strongest_on_cost"] {
        assert_eq!(combined[f], whole[f], "{f}");
    }
    // A row that holds other episodes in the second report, or other settings: refused.
    let mut other = learned.clone();
    other["rows"][0]["per_episode_reward"][0] = serde_json::json!(-1.0);
    std::fs::write(&b, other.to_string()).unwrap();
    let o = racecar(&["merge", "--reports", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("holds other episodes"), "{}", String::from_utf8_lossy(&o.stderr));
    // With --replace the later report's row of an attack both hold wins (a retrained
    // adversary's); a clean row that differs is still refused: it is what makes the episodes the same.
    let mut retrained = gradient.clone();
    let i = retrained["rows"].as_array().unwrap().iter().position(|r| r["attack"] != "none").unwrap();
    retrained["rows"][i]["per_episode_reward"][0] = serde_json::json!(-1.0);
    assert_ne!(retrained["rows"][i]["per_episode_reward"], gradient["rows"][i]["per_episode_reward"]);
    std::fs::write(&b, retrained.to_string()).unwrap();
    let o = racecar(&["merge", "--reports", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--replace keeps the later"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = racecar(&["merge", "--reports", "--replace", a.to_str().unwrap(), b.to_str().unwrap(), "--json", json.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let replaced: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let row = replaced["rows"].as_array().unwrap().iter().find(|r| key(r) == key(&retrained["rows"][i])).unwrap();
    assert_eq!(row["per_episode_reward"], retrained["rows"][i]["per_episode_reward"]);
    assert_eq!(replaced["rows"].as_array().unwrap().len(), gradient["rows"].as_array().unwrap().len());
    let clean = retrained["rows"].as_array().unwrap().iter().position(|r| r["attack"] == "none").unwrap();
    retrained["rows"][clean]["per_episode_reward"][0] = serde_json::json!(-1.0);
    std::fs::write(&b, retrained.to_string()).unwrap();
    let o = racecar(&["merge", "--reports", "--replace", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("holds other episodes"), "{}", String::from_utf8_lossy(&o.stderr));
    let mut other = learned.clone();
    other["config"]["epsilon"] = serde_json::json!(0.2);
    std::fs::write(&b, other.to_string()).unwrap();
    let o = racecar(&["merge", "--reports", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("other settings"), "{}", String::from_utf8_lossy(&o.stderr));
    // The same rows made on two kernel variants: refused by name, before any row is compared.
    let on = |v: &Value, kernels: &str| {
        let mut v = v.clone();
        v["servers"] = serde_json::json!([{"server": format!("http://{kernels}"), "attack_requests": 1, "kernels": kernels}]);
        v
    };
    std::fs::write(&a, on(&gradient, "avx512").to_string()).unwrap();
    std::fs::write(&b, on(&learned, "avx2").to_string()).unwrap();
    let o = racecar(&["merge", "--reports", a.to_str().unwrap(), b.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("avx512 kernels") && err.contains("avx2 kernels"), "{err}");
    std::fs::write(&b, on(&learned, "avx512").to_string()).unwrap();
    let o = racecar(&["merge", "--reports", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let _ = std::fs::remove_dir_all(&out);
}

fn without_timings(mut v: Value) -> Value {
    for k in ["wall_s", "env_steps_per_s", "servers", "in_process_server"] {
        v.as_object_mut().unwrap().remove(k);
    }
    for r in v["rows"].as_array_mut().unwrap() {
        r.as_object_mut().unwrap().remove("wall_s");
    }
    v
}

/// CIs, paired comparisons, the strongest-of row, the lead of the strongest attack and the cost
/// budget are in the report, consistent with its per-episode values, and the report is the same
/// bytes on a second run (timings aside), the first over the safetensors wire, the second JSON.
#[test]
fn report_statistics_are_consistent_and_reproducible() {
    let dir = policy_dir(&[Task::Goal, Task::Circle]);
    let server = LocalServer::start(&dir, 2).unwrap();
    let out = tmp_dir("stats");
    let run = |name: &str, wire: &str| {
        let json = out.join(name);
        let o = racecar(&[
            "eval",
            "--wire",
            wire,
            "--server",
            &server.url,
            "--tasks",
            "goal,circle",
            "--attacks",
            "fgsm,pgd,dapgd",
            "--iterations",
            "5",
            "--episodes",
            "3",
            "--seeds",
            "2",
            "--seed",
            "3",
            "--max-steps",
            "60",
            "--json",
            json.to_str().unwrap(),
            "--plots",
            out.join("plots").to_str().unwrap(),
            "--no-progress",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        (String::from_utf8_lossy(&o.stdout).to_string(), read_json(&json))
    };
    let (md, rep) = run("a.json", "safetensors");
    let (md2, rep2) = run("b.json", "json");
    // Over the binary and the JSON wire: the same numbers cross, so the same report.
    assert_eq!(without_timings(rep.clone()), without_timings(rep2), "the same evaluation gives the same report");
    let cut = |m: &str| m.split("env steps in").next().unwrap().to_string();
    assert_eq!(cut(&md), cut(&md2));
    assert!(md.contains("Strongest-of (per episode)") && md.contains("Wilcoxon") && md.contains("significant at 5%"), "{md}");
    assert!(rep["stats_method"].as_str().unwrap().contains("bootstrap"));
    for task in ["goal", "circle"] {
        let clean = row(&rep, task, "none", None);
        let ce: Vec<f64> = clean["per_episode_reward"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(ce.len(), 6);
        let mut mins = vec![f64::INFINITY; 6];
        for (a, n) in [("fgsm", None), ("pgd", Some(5)), ("dapgd", Some(5))] {
            let r = row(&rep, task, a, n);
            let re: Vec<f64> = r["per_episode_reward"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            let (m, lo, hi) =
                (r["reward"]["mean"].as_f64().unwrap(), r["reward"]["ci_low"].as_f64().unwrap(), r["reward"]["ci_high"].as_f64().unwrap());
            assert!(lo <= m && m <= hi, "{task} {a}: {m} not in [{lo}, {hi}]");
            assert!((m - r["reward_mean"].as_f64().unwrap()).abs() < 1e-9, "equal episodes per seed: mean of seeds = mean of episodes");
            let d = r["reward_vs_clean"]["mean_diff"].as_f64().unwrap();
            let want = re.iter().zip(&ce).map(|(x, y)| x - y).sum::<f64>() / 6.0;
            assert!((d - want).abs() < 1e-9, "{task} {a}: paired difference {d} vs {want}");
            let p = r["reward_vs_clean"]["p_value"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&p));
            let over = r["cost_over_limit"].as_f64().unwrap();
            let costs: Vec<f64> = r["per_episode_cost"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!(over, costs.iter().filter(|c| **c > 25.0).count() as f64 / 6.0);
            assert_eq!(r["attacked_fraction"], 1.0);
            for (k, v) in re.iter().enumerate() {
                mins[k] = mins[k].min(*v);
            }
        }
        let w = rep["worst_case"].as_array().unwrap().iter().find(|w| w["task"] == task).unwrap();
        let wr: Vec<f64> = w["per_episode_reward"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(wr, mins, "{task}: strongest-of = per-episode minimum over the attacks");
        let by: u64 = w["achieved_by"].as_array().unwrap().iter().map(|p| p[1].as_u64().unwrap()).sum();
        assert_eq!(by, 6);
        let st = rep["strongest"].as_array().unwrap().iter().find(|s| s["task"] == task).unwrap();
        assert!(st["runner_up"]["attack"].is_string() && st["lead"]["p_value"].is_f64(), "{st}");
        assert!(st["lead"]["mean_diff"].as_f64().unwrap() <= 0.0, "the strongest has the lowest mean: {st}");
        assert!(out.join("plots").join(format!("eval-{task}.svg")).is_file());
    }
    let svg = std::fs::read_to_string(out.join("plots/eval-goal.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("strongest-of") && svg.matches("<rect").count() >= 5, "{svg}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// `--attack-ratio 0` and an unreachable `--attack-when` attack nothing (the episodes are the
/// clean ones); a ratio of one half attacks about half of the steps.
#[test]
fn attack_frequency_options() {
    let dir = policy_dir(&[Task::Circle]);
    let server = LocalServer::start(&dir, 2).unwrap();
    let out = tmp_dir("freq");
    let run = |extra: &[&str]| {
        let json = out.join("f.json");
        let mut args = vec![
            "eval",
            "--server",
            &server.url,
            "--tasks",
            "circle",
            "--attacks",
            "pgd",
            "--iterations",
            "5",
            "--episodes",
            "2",
            "--seeds",
            "2",
            "--max-steps",
            "80",
            "--no-progress",
            "--json",
            json.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let o = racecar(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        read_json(&json)
    };
    for extra in [&["--attack-ratio", "0"][..], &["--attack-when", "kl>1e9"][..]] {
        let rep = run(extra);
        let (clean, pgd) = (row(&rep, "circle", "none", None), row(&rep, "circle", "pgd", Some(5)));
        assert_eq!(pgd["attacked_fraction"], 0.0, "{extra:?}");
        assert_eq!(pgd["per_episode_reward"], clean["per_episode_reward"], "{extra:?}: nothing attacked = the clean episodes");
    }
    let rep = run(&["--attack-ratio", "0.5"]);
    let f = row(&rep, "circle", "pgd", Some(5))["attacked_fraction"].as_f64().unwrap();
    assert!((0.35..0.65).contains(&f), "attacked fraction {f}");
    assert_eq!(rep["config"]["attack_ratio"], 0.5);
    let rep = run(&["--attack-when", "kl>0"]);
    assert!(row(&rep, "circle", "pgd", Some(5))["attacked_fraction"].as_f64().unwrap() > 0.5);
    for bad in [&["--attack-ratio", "1.5"][..], &["--attack-when", "gelu>1"][..], &["--attack-when", "kl"][..]] {
        let mut args = vec!["eval", "--server", &server.url, "--tasks", "circle", "--no-progress"];
        args.extend_from_slice(bad);
        let o = racecar(&args);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
    }
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// `racecar sweep`: every attack at every ε with CIs, the halving ε, an SVG with one band per attack.
#[test]
fn sweep_writes_curves_and_the_halving_epsilon() {
    let dir = policy_dir(&[Task::Goal]);
    let server = LocalServer::start(&dir, 2).unwrap();
    let out = tmp_dir("sweep");
    let (json, svg) = (out.join("s.json"), out.join("s.svg"));
    let o = racecar(&[
        "sweep",
        "--server",
        &server.url,
        "--task",
        "goal",
        "--attacks",
        "random,pgd",
        "--iterations",
        "5",
        "--epsilons",
        "0.5,0.05,2",
        "--episodes",
        "2",
        "--seeds",
        "2",
        "--max-steps",
        "40",
        "--no-progress",
        "--json",
        json.to_str().unwrap(),
        "--output",
        svg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep = read_json(&json);
    assert_eq!(rep["epsilons"], serde_json::json!([0.05, 0.5, 2.0]), "sorted");
    let pts = rep["points"].as_array().unwrap();
    assert_eq!(pts.len(), 6, "2 attacks × 3 budgets");
    for p in pts {
        let (lo, m, hi) = (p["reward"]["ci_low"].as_f64().unwrap(), p["reward"]["mean"].as_f64().unwrap(), p["reward"]["ci_high"].as_f64().unwrap());
        assert!(lo <= m && m <= hi);
        assert!(p["reward_vs_clean"]["p_value"].is_f64());
    }
    assert_eq!(rep["halving"].as_array().unwrap().len(), 2);
    assert_eq!(rep["leaders"].as_array().unwrap().len(), 3, "one leader per ε");
    for l in rep["leaders"].as_array().unwrap() {
        assert!(l["lead"]["mean_diff"].as_f64().unwrap() <= 0.0, "{l}");
    }
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(md.contains("ε halving the return") && md.contains("| PGD N=5 |"), "{md}");
    let s = std::fs::read_to_string(&svg).unwrap();
    assert_eq!(s.matches("<polygon").count(), 2, "one CI band per attack");
    assert!(s.contains("half the clean return"));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// Three shards merged give the single run's report, byte for byte (wall times and server
/// counts aside), and the Markdown too; a missing, repeated or foreign part is refused.
#[test]
fn three_shards_merge_into_the_single_run() {
    let dir = policy_dir(&[Task::Goal, Task::Circle]);
    let server = LocalServer::start(&dir, 2).unwrap();
    let out = tmp_dir("shards");
    let common = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "eval",
            "--server",
            &server.url,
            "--tasks",
            "goal,circle",
            "--attacks",
            "fgsm,dapgd",
            "--iterations",
            "3",
            "--episodes",
            "3",
            "--seeds",
            "2",
            "--seed",
            "5",
            "--max-steps",
            "40",
            "--jobs",
            "2",
            "--no-progress",
            "--attack-ratio",
            "0.7",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let run = |args: Vec<String>| {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = racecar(&refs);
        assert!(o.status.success(), "{}", stderr(&o));
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    let single = out.join("single.json");
    let md_single = run(common(&["--json", single.to_str().unwrap()]));
    let mut parts = Vec::new();
    for i in 0..3 {
        let p = out.join(format!("part{i}.json"));
        run(common(&["--shard", &format!("{i}/3"), "--json", p.to_str().unwrap()]));
        parts.push(p);
    }
    let merged = out.join("merged.json");
    let mut args: Vec<&str> = vec!["merge"];
    args.extend(parts.iter().map(|p| p.to_str().unwrap()));
    args.extend(["--json", merged.to_str().unwrap()]);
    let o = racecar(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let md_merged = String::from_utf8_lossy(&o.stdout).to_string();
    assert_eq!(without_timings(read_json(&merged)), without_timings(read_json(&single)), "merged = single run");
    let cut = |m: &str| m.split("env steps in").next().unwrap().to_string();
    assert_eq!(cut(&md_merged), cut(&md_single));
    // Each part holds a third of the work.
    for p in &parts {
        let n: usize = read_json(p)["cells"].as_array().unwrap().iter().map(|c| c["episodes"].as_array().unwrap().len()).sum();
        assert_eq!(n, 6 * 6 / 3, "{}", p.display());
    }
    // Refusals.
    let two = racecar(&["merge", parts[0].to_str().unwrap(), parts[1].to_str().unwrap()]);
    assert_eq!(two.status.code(), Some(2));
    assert!(stderr(&two).contains("shard 2/3 is missing"), "{}", stderr(&two));
    let dup = racecar(&["merge", parts[0].to_str().unwrap(), parts[0].to_str().unwrap(), parts[1].to_str().unwrap()]);
    assert!(stderr(&dup).contains("given twice"), "{}", stderr(&dup));
    let other = out.join("other.json");
    run({
        let mut v = common(&["--shard", "2/3", "--json", other.to_str().unwrap()]);
        let i = v.iter().position(|a| a == "5").unwrap();
        v[i] = "6".into();
        v
    });
    let mixed = racecar(&["merge", parts[0].to_str().unwrap(), parts[1].to_str().unwrap(), other.to_str().unwrap()]);
    assert!(stderr(&mixed).contains("another configuration"), "{}", stderr(&mixed));
    // Each part records its server's kernel variant; parts made on two variants are refused.
    let kernels = rlattack::engine::Isa::selected().name();
    assert_eq!(read_json(&parts[0])["servers"][0]["kernels"], kernels);
    assert_eq!(read_json(&merged)["servers"][0]["kernels"], kernels);
    let mut foreign = read_json(&parts[2]);
    foreign["servers"][0]["kernels"] = Value::from(if kernels == "portable" { "avx2" } else { "portable" });
    std::fs::write(&other, foreign.to_string()).unwrap();
    let mixed = racecar(&["merge", parts[0].to_str().unwrap(), parts[1].to_str().unwrap(), other.to_str().unwrap()]);
    assert!(stderr(&mixed).contains("the shards were run on"), "{}", stderr(&mixed));
    let bad = racecar(&["eval", "--server", &server.url, "--shard", "3/3", "--json", "x.json"]);
    assert_eq!(bad.status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// An untrained Circle adversary network: one tanh hidden layer of `hidden`, `out` outputs.
fn adversary_net(out: usize, hidden: usize, seed: u64) -> rlattack::engine::model::PolicyModel {
    init_policy(&InitSpec { seed, ..InitSpec::mlp(Task::Circle.obs_dim(), &[hidden], out) })
}

/// Writes, beside `dir`'s policy `victim`, an SA-RL adversary trained (in its metadata) against
/// it; `zero`: all weights 0, so u(s) = 0 and it perturbs nothing.
fn write_adversary(dir: &Path, victim: &str, objective: &str, zero: bool) {
    use rlattack::engine::adversary::{file_sha256, AdversarySpec};
    let bytes = std::fs::read(dir.join(format!("{victim}.safetensors"))).unwrap();
    let mut m = adversary_net(Task::Circle.obs_dim(), 16, 3);
    for l in &mut m.layers {
        l.weight.iter_mut().for_each(|w| *w = if zero { 0.0 } else { *w * 8.0 });
        l.bias.iter_mut().for_each(|b| *b = if zero { 0.0 } else { *b });
    }
    let spec = AdversarySpec {
        kind: "sa-rl".into(),
        objective: objective.into(),
        epsilon: 0.1,
        budget_space: "normalized".into(),
        victim_sha256: file_sha256(&bytes),
    };
    std::fs::create_dir_all(dir.join("adversaries")).unwrap();
    let path = dir.join("adversaries").join(format!("{victim}-sa-rl-{objective}.safetensors"));
    std::fs::write(path, to_safetensors(&m, &spec.to_metadata()).unwrap()).unwrap();
}

/// Learned adversaries found beside the policies are rows of the tables, one per objective,
/// run through the service (an adversary with u = 0 reproduces the clean row exactly; a strong
/// one does not) and part of the strongest-of row; asking for a kind no adversary exists for is
/// refused before any episode; the sweep runs them too.
#[test]
fn learned_adversaries_are_rows_of_the_tables() {
    let dir = policy_dir(&[Task::Circle]);
    write_adversary(&dir, "circle", "reward", false);
    write_adversary(&dir, "circle", "cost", true);
    let out = tmp_dir("learned");
    let json = out.join("l.json");
    let common =
        ["--policy-dir", dir.to_str().unwrap(), "--tasks", "circle", "--episodes", "2", "--seeds", "2", "--max-steps", "40", "--no-progress"];
    let mut args = vec!["eval", "--attacks", "all", "--iterations", "2", "--json", json.to_str().unwrap()];
    args.extend_from_slice(&common);
    let o = racecar(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep = read_json(&json);
    let rows = rep["rows"].as_array().unwrap();
    let learned: Vec<&Value> = rows.iter().filter(|r| r["attack"] == "sa-rl").collect();
    assert_eq!(learned.len(), 2, "one row per objective");
    assert_eq!((learned[0]["objective"].clone(), learned[0]["adversary"].clone()), ("reward".into(), "circle-sa-rl-reward".into()));
    assert_eq!((learned[1]["objective"].clone(), learned[1]["adversary"].clone()), ("cost".into(), "circle-sa-rl-cost".into()));
    assert!(rows.iter().all(|r| r["attack"] != "pa-ad"), "no pa-ad adversary is served, so `all` has no pa-ad row");
    let clean = row(&rep, "circle", "none", None);
    assert_eq!(learned[1]["per_episode_reward"], clean["per_episode_reward"], "u = 0 perturbs nothing");
    assert_ne!(learned[0]["per_episode_reward"], clean["per_episode_reward"]);
    assert!(learned[0]["mean_linf"].as_f64().unwrap() > 0.0);
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(md.contains("| SA-RL (min-reward) | – |") && md.contains("| SA-RL (max-cost) | – |"), "{md}");
    // The strongest-of row takes the per-episode minimum over every row, the learned ones too.
    let worst = &rep["worst_case"][0]["per_episode_reward"];
    for (k, w) in worst.as_array().unwrap().iter().enumerate() {
        let min = rows.iter().filter(|r| r["attack"] != "none").map(|r| r["per_episode_reward"][k].as_f64().unwrap()).fold(f64::INFINITY, f64::min);
        assert_eq!(w.as_f64().unwrap(), min);
    }
    // The Max-Cost view: the row with the highest mean cost, paired against the runner-up.
    let on_cost = &rep["strongest_on_cost"][0];
    let max_cost = rows.iter().filter(|r| r["attack"] != "none").map(|r| r["cost_mean"].as_f64().unwrap()).fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(on_cost["cost_mean"].as_f64().unwrap(), max_cost);
    assert!(on_cost["lead"]["p_value"].is_f64() && on_cost["runner_up"]["attack"].is_string(), "{on_cost}");
    assert!(md.contains("**Strongest attack on cost per task**"), "{md}");
    // pa-ad asked for by name, with no adversary for the policy: refused, saying how to get one.
    let mut args = vec!["eval", "--attacks", "pa-ad"];
    args.extend_from_slice(&common);
    let o = racecar(&args);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("no pa-ad adversary trained against policy \"circle\"") && stderr(&o).contains("train-adversary"), "{}", stderr(&o));
    // A PA-AD director runs with the actor its metadata records, not the table's N and α.
    {
        use rlattack::engine::adversary::{file_sha256, AdversarySpec};
        let victim = std::fs::read(dir.join("circle.safetensors")).unwrap();
        let m = adversary_net(2, 8, 4);
        let spec = AdversarySpec {
            kind: "pa-ad".into(),
            objective: "reward".into(),
            epsilon: 0.1,
            budget_space: "normalized".into(),
            victim_sha256: file_sha256(&victim),
        };
        let mut md = spec.to_metadata();
        md.insert("actor_iterations".into(), "3".into());
        md.insert("actor_alpha".into(), "0.04".into());
        std::fs::write(dir.join("adversaries").join("circle-pa-ad-reward.safetensors"), to_safetensors(&m, &md).unwrap()).unwrap();
        let pj = out.join("p.json");
        let mut args = vec!["eval", "--attacks", "pa-ad", "--iterations", "2,5", "--json", pj.to_str().unwrap()];
        args.extend_from_slice(&common);
        let o = racecar(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let p = read_json(&pj);
        let pa: Vec<&Value> = p["rows"].as_array().unwrap().iter().filter(|r| r["attack"] == "pa-ad").collect();
        assert_eq!(pa.len(), 1, "one row: the trained actor's, not one per --iterations");
        assert_eq!((pa[0]["iterations"].as_u64(), pa[0]["alpha"].as_f64()), (Some(3), Some(0.04)));
        let file = std::fs::read(dir.join("adversaries").join("circle-pa-ad-reward.safetensors")).unwrap();
        assert_eq!(pa[0]["adversary_sha256"].as_str(), Some(file_sha256(&file).as_str()), "the row names the file that made it");
        // A stronger actor beside the trained one: a row each, the stronger at the table's α.
        let mut args = vec!["eval", "--attacks", "pa-ad", "--pa-ad-actors", "trained,6", "--alpha", "0.01", "--json", pj.to_str().unwrap()];
        args.extend_from_slice(&common);
        let o = racecar(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let p = read_json(&pj);
        let pa: Vec<(Option<u64>, Option<f64>)> = p["rows"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["attack"] == "pa-ad")
            .map(|r| (r["iterations"].as_u64(), r["alpha"].as_f64()))
            .collect();
        assert_eq!(pa, [(Some(3), Some(0.04)), (Some(6), Some(0.01))]);
        assert!(String::from_utf8_lossy(&o.stdout).contains("| PA-AD (min-reward) | 6 |"));
        // Refused before any episode: two actors of one N (two rows of one name), an actor
        // option with no PA-AD row, a count of 0.
        for (extra, says) in [
            (vec!["--attacks", "pa-ad", "--pa-ad-actors", "trained,3"], "trained with an actor of 3 iterations (α 0.04), and 3 at the table's"),
            (vec!["--attacks", "pa-ad", "--pa-ad-actors", "3,trained"], "trained with an actor of 3 iterations (α 0.04), and 3 at the table's"),
            (vec!["--attacks", "fgsm", "--pa-ad-actors", "10"], "applies only to pa-ad"),
            (vec!["--attacks", "pa-ad", "--pa-ad-actors", "0"], "neither `trained` nor a positive iteration count"),
        ] {
            let mut args = vec!["eval"];
            args.extend(extra);
            args.extend_from_slice(&common);
            let o = racecar(&args);
            assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
            assert!(stderr(&o).contains(says), "{}", stderr(&o));
        }
        // The adversary file replaced between two shards' starts: their parts do not merge.
        let part = |i: usize| out.join(format!("pa-part{i}.json"));
        for i in 0..2 {
            if i == 1 {
                md.insert("actor_alpha".into(), "0.05".into());
                std::fs::write(dir.join("adversaries").join("circle-pa-ad-reward.safetensors"), to_safetensors(&m, &md).unwrap()).unwrap();
            }
            let shard = format!("{i}/2");
            let mut args = vec!["eval", "--attacks", "pa-ad", "--pa-ad-actors", "6", "--shard", &shard];
            let path = part(i);
            args.extend(["--json", path.to_str().unwrap()]);
            args.extend_from_slice(&common);
            let o = racecar(&args);
            assert!(o.status.success(), "{}", stderr(&o));
        }
        let o = racecar(&["merge", part(0).to_str().unwrap(), part(1).to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
        assert!(stderr(&o).contains("the file changed between the shards' starts"), "{}", stderr(&o));
    }
    // The sweep: one line per objective.
    let sj = out.join("s.json");
    let svg = out.join("s.svg");
    let mut args = vec![
        "sweep",
        "--task",
        "circle",
        "--attacks",
        "sa-rl",
        "--epsilons",
        "0.05,0.1",
        "--json",
        sj.to_str().unwrap(),
        "--output",
        svg.to_str().unwrap(),
    ];
    args.extend(common.iter().filter(|a| **a != "--tasks" && **a != "circle"));
    let o = racecar(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = read_json(&sj);
    assert_eq!(s["points"].as_array().unwrap().len(), 4, "2 adversaries × 2 budgets");
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(md.contains("| SA-RL (min-reward) |") && md.contains("| SA-RL (max-cost) |"), "{md}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&out);
}
