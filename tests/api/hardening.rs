//! The service under attack: each test reproduces one item of the hardening audit (issue #8)
//! against a real server, with the malicious file or request built here, and asserts the
//! documented outcome: a 4xx JSON body naming the limit or the tensor, the server alive, a
//! normal attack afterwards answering the same bytes as before, and the process's memory
//! (from `/proc/PID/status`) bounded where the item is about memory.
//!
//! Memory is measured on the real binary in a child process (`Proc`), so that the other tests
//! running in this process cannot disturb the numbers.

use crate::common;
use crate::http::{agent, get, policy_bytes, policy_dir, post_json, post_raw, put, rows, to_answer, wait_until, Answer, TestServer};
use crate::loaders::{binunicode, zip_stored};
use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::model::PolicyModel;
use serde_json::{json, Value};
use std::io::{BufRead, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------------------------------------
// The binary in a child process

static TMPDIRS: AtomicU64 = AtomicU64::new(0);

/// `rlattack serve` as a child process with its own TMPDIR; killed on drop.
struct Proc {
    server: TestServer,
    child: std::process::Child,
    tmp: PathBuf,
}

impl Proc {
    fn start(policies: &[(&str, &PolicyModel)], args: &[&str]) -> Proc {
        Self::start_with(policies, args, None)
    }

    /// `nofile`: the child's file-descriptor limit (`ulimit -n`).
    fn start_with(policies: &[(&str, &PolicyModel)], args: &[&str], nofile: Option<u32>) -> Proc {
        let dir = policy_dir(policies);
        let n = TMPDIRS.fetch_add(1, Ordering::SeqCst);
        let tmp = std::env::temp_dir().join(format!("rlattack-hardening-tmp-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).unwrap();
        let bin = env!("CARGO_BIN_EXE_rlattack");
        let mut all: Vec<String> = vec!["serve".into(), "--port".into(), "0".into(), "--policy-dir".into(), dir.display().to_string()];
        all.extend(args.iter().map(|s| s.to_string()));
        let mut cmd = match nofile {
            Some(limit) => {
                let mut c = std::process::Command::new("sh");
                c.arg("-c").arg(format!("ulimit -n {limit} && exec \"$0\" \"$@\"")).arg(bin).args(&all);
                c
            }
            None => {
                let mut c = std::process::Command::new(bin);
                c.args(&all);
                c
            }
        };
        let mut child = cmd
            .env("TMPDIR", &tmp)
            .env("RAYON_NUM_THREADS", "1")
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let addr: SocketAddr = line.trim().strip_prefix("rlattack: listening on http://").unwrap_or_else(|| panic!("{line:?}")).parse().unwrap();
        Proc { server: TestServer { addr, dir, local: None }, child, tmp }
    }

    /// A `/proc/PID/status` field in kB (VmRSS, VmHWM) or a count (Threads).
    fn status(&self, key: &str) -> u64 {
        let text = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("the server process is alive");
        text.lines()
            .find_map(|l| l.strip_prefix(key).and_then(|r| r.strip_prefix(':')))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in /proc status"))
    }

    fn rss_mb(&self) -> f64 {
        self.status("VmRSS") as f64 / 1024.0
    }

    fn peak_mb(&self) -> f64 {
        self.status("VmHWM") as f64 / 1024.0
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Files the server left in its TMPDIR.
    fn tmp_files(&self) -> Vec<String> {
        std::fs::read_dir(&self.tmp)
            .map(|rd| rd.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect())
            .unwrap_or_default()
    }

    fn sigterm(&self) {
        assert!(std::process::Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap().success());
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.tmp);
    }
}

const KEY: &str = "hardening-key";

fn auth() -> [(&'static str, &'static str); 1] {
    [("authorization", "Bearer hardening-key")]
}

fn upload(s: &TestServer, id: &str, bytes: &[u8]) -> Answer {
    put(s, &format!("/v1/policies/{id}"), bytes, &auth())
}

/// The reference attack: its answer must be the same bytes before and after every attack on the
/// service.
fn reference_attack(s: &TestServer) -> String {
    let a = post_json(s, "/v1/attack", &json!({"policy": "paper", "observations": rows(4, 60, 11), "attack": "dapgd", "iterations": 20, "seed": 3}));
    assert_eq!(a.status, 200, "{}", a.text);
    a.json()["adversarial_observations"].to_string()
}

fn assert_alive_and_same(p: &mut Proc, before: &str) {
    assert!(p.alive(), "the server process died");
    assert_eq!(get(&p.server, "/health").status, 200);
    assert_eq!(reference_attack(&p.server), before, "a normal attack answers the same bytes as before");
}

// ---------------------------------------------------------------------------------------------
// Malicious files, built here

/// A pickle that opens a torch tensor `{name: tensor}` entry: `(name, rebuild(storage, 0, shape, stride, False, OrderedDict()))`.
fn pickle_tensor(p: &mut Vec<u8>, name: &str, key: &str, shape: &[usize]) {
    binunicode(p, name);
    p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    p.push(b'(');
    binunicode(p, "storage");
    p.extend_from_slice(b"ctorch\nFloatStorage\n");
    binunicode(p, key);
    binunicode(p, "cpu");
    let numel: usize = shape.iter().product();
    p.push(b'J');
    p.extend_from_slice(&(numel.min(i32::MAX as usize) as i32).to_le_bytes());
    p.extend_from_slice(b"tQ");
    p.extend_from_slice(&[b'K', 0]);
    let mut stride = vec![1usize; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        stride[i] = stride[i + 1].saturating_mul(shape[i + 1]);
    }
    for dims in [shape, &stride[..]] {
        p.push(b'(');
        for &d in dims {
            p.push(b'J');
            p.extend_from_slice(&(d.min(i32::MAX as usize) as i32).to_le_bytes());
        }
        p.push(b't');
    }
    p.push(0x89);
    p.extend_from_slice(b"ccollections\nOrderedDict\n)R");
    p.extend_from_slice(b"tR");
}

/// A `torch.save` zip of groups of tensors: `("pi", [...])` nests them under `pi`, `("", ...)`
/// puts them at the top. Each tensor's storage holds `values` (which may be shorter than the
/// shape declares: that is the attack).
/// Named tensors (name, shape, stored values) of one group of a checkpoint.
type Tensors<'a> = Vec<(&'a str, Vec<usize>, Vec<f32>)>;

fn torch_zip(groups: &[(&str, Tensors)]) -> Vec<u8> {
    let mut p = vec![0x80, 0x02, b'}', b'('];
    let mut storages: Vec<(String, Vec<u8>)> = Vec::new();
    for (group, tensors) in groups {
        if !group.is_empty() {
            binunicode(&mut p, group);
            p.extend_from_slice(b"}(");
        }
        for (name, shape, values) in tensors {
            let key = storages.len().to_string();
            pickle_tensor(&mut p, name, &key, shape);
            storages.push((format!("archive/data/{key}"), values.iter().flat_map(|v| v.to_le_bytes()).collect()));
        }
        if !group.is_empty() {
            p.push(b'u');
        }
    }
    p.extend_from_slice(b"u.");
    let mut entries: Vec<(&str, &[u8])> = vec![("archive/data.pkl", &p), ("archive/byteorder", b"little"), ("archive/version", b"3\n")];
    for (name, data) in &storages {
        entries.push((name, data));
    }
    zip_stored(&entries)
}

/// A 3→4→2 OmniSafe actor with a normalizer, as (group, tensors), with `edit` applied.
fn omnisafe_groups(edit: impl Fn(&str, &mut Vec<f32>)) -> Vec<(&'static str, Tensors<'static>)> {
    let mut pi: Tensors = vec![
        ("mean.0.weight", vec![4, 3], (0..12).map(|i| 0.1 * i as f32 - 0.5).collect()),
        ("mean.0.bias", vec![4], vec![0.1; 4]),
        ("mean.2.weight", vec![2, 4], (0..8).map(|i| 0.05 * i as f32 - 0.2).collect()),
        ("mean.2.bias", vec![2], vec![0.0; 2]),
        ("log_std", vec![2], vec![-0.5; 2]),
    ];
    let mut norm: Tensors = vec![("_mean", vec![3], vec![0.1, 0.2, 0.3]), ("_std", vec![3], vec![1.0, 2.0, 0.5]), ("_clip", vec![1], vec![5.0])];
    for (name, _, v) in pi.iter_mut() {
        edit(&format!("pi.{name}"), v);
    }
    for (name, _, v) in norm.iter_mut() {
        edit(&format!("obs_normalizer.{name}"), v);
    }
    vec![("pi", pi), ("obs_normalizer", norm)]
}

/// A deep chain of width-1 tanh layers (`layers` Linear layers).
fn deep_policy(layers: usize) -> PolicyModel {
    init_policy(&InitSpec { seed: 3, ..common::spec(1, &vec![1; layers - 1], 1) })
}

fn paper_server(args: &[&str]) -> (Proc, String) {
    let paper = common::paper_policy();
    let mut all = vec!["--api-key", KEY];
    all.extend_from_slice(args);
    let p = Proc::start(&[("paper", &paper)], &all);
    let before = reference_attack(&p.server);
    (p, before)
}

// ---------------------------------------------------------------------------------------------
// 1-7: uploads

/// Item 1: A ~1 KB checkpoint declaring a [100000, 100000] tensor is refused on its declared size
/// (413 naming the limit) without allocating it; one whose shape passes the limits but exceeds
/// its storage is a 422 naming the tensor. No staging file is ever written.
#[test]
fn declared_tensor_sizes_are_checked_before_allocation() {
    let (mut p, before) = paper_server(&[]);
    let huge = torch_zip(&[("", vec![("mean.0.weight", vec![100_000, 100_000], vec![1.0, 2.0]), ("mean.0.bias", vec![100_000], vec![0.0])])]);
    assert!(huge.len() < 2000, "the attack file is tiny: {} bytes", huge.len());
    let a = upload(&p.server, "huge", &huge);
    let e = a.error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_policy_params", "{e}");
    assert!(e["error"].as_str().unwrap().contains("10000100000"), "{e}");

    // Under the limits but over the storage: named, with both sizes.
    let lying = torch_zip(&[(
        "",
        vec![("mean.0.weight", vec![1000, 1000], vec![1.0, 2.0]), ("mean.0.bias", vec![1000], vec![0.0]), ("log_std", vec![1000], vec![0.0])],
    )]);
    let a = upload(&p.server, "lying", &lying);
    let e = a.error(422, "policy_format");
    let msg = e["error"].as_str().unwrap();
    assert!(msg.contains("mean.0.weight") && msg.contains("[1000, 1000]") && msg.contains("holds only 2 elements"), "{msg}");

    assert!(p.peak_mb() < 300.0, "peak RSS {} MB", p.peak_mb());
    assert!(p.tmp_files().is_empty(), "uploads left files in TMPDIR: {:?}", p.tmp_files());
    assert_eq!(get(&p.server, "/v1/policies").json()["policies"].as_array().unwrap().len(), 1, "nothing was added");
    assert_alive_and_same(&mut p, &before);
}

/// A pickle "billion laughs": each round pairs the previous object with itself.
fn laughs(rounds: usize, dict: bool) -> Vec<u8> {
    // The seed object, memoized as 0; each round is memoized as k + 1 and popped.
    let mut p = vec![b'N', b'q', 0, b'0'];
    for k in 0..rounds as u8 {
        if dict {
            p.push(b'}');
            p.push(b'(');
            binunicode(&mut p, "a");
            p.extend_from_slice(&[b'h', k]);
            binunicode(&mut p, "b");
            p.extend_from_slice(&[b'h', k, b'u']);
        } else {
            p.extend_from_slice(&[b'(', b'h', k, b'h', k, b't']);
        }
        p.extend_from_slice(&[b'q', k + 1, b'0']);
    }
    let mut out = vec![0x80, 0x02];
    out.extend_from_slice(&p);
    if dict {
        // The top level: {"pi": <the last round>}.
        out.extend_from_slice(b"}(");
        binunicode(&mut out, "pi");
        out.extend_from_slice(&[b'h', rounds as u8, b'u', b'.']);
    } else {
        out.extend_from_slice(&[b'h', rounds as u8, b'.']);
    }
    out
}

/// Item 2: Memo amplification: 40 rounds of `MARK BINGET BINGET TUPLE BINPUT` (2^40 nodes if copied)
/// and the same built from dicts (2^40 paths to walk) cost one handle per opcode: refused with a
/// 4xx, memory flat.
#[test]
fn pickle_memo_amplification_is_bounded() {
    let (mut p, before) = paper_server(&[]);
    for (dict, status, error_type) in [(false, 422, "policy_format"), (true, 413, "limit_exceeded")] {
        let pkl = laughs(40, dict);
        assert!(pkl.len() < 1200, "{} bytes", pkl.len());
        let zip = zip_stored(&[("archive/data.pkl", &pkl), ("archive/version", b"3\n")]);
        let t = Instant::now();
        let a = upload(&p.server, "laughs", &zip);
        a.error(status, error_type);
        // A hang guard: the 2^40-node expansion would not end.
        assert!(t.elapsed() < Duration::from_secs(60), "refused, but after {:?}", t.elapsed());
    }
    assert!(p.peak_mb() < 300.0, "peak RSS {} MB", p.peak_mb());
    assert_alive_and_same(&mut p, &before);
}

/// Item 3: Opcode amplification: 20 MB of NONE opcodes is refused at the value limit; memory stays
/// within a small multiple of the upload.
#[test]
fn pickle_opcode_amplification_is_bounded() {
    let (mut p, before) = paper_server(&[]);
    let mut pkl = vec![0x80, 0x02];
    pkl.resize(20 << 20, b'N');
    pkl.push(b'.');
    let zip = zip_stored(&[("archive/data.pkl", &pkl), ("archive/version", b"3\n")]);
    let base = p.rss_mb();
    let e = upload(&p.server, "nones", &zip).error(413, "limit_exceeded");
    assert!(e["error"].as_str().unwrap().contains("values"), "{e}");
    let peak = p.peak_mb();
    eprintln!("opcodes: base {base:.0} MB, peak {peak:.0} MB");
    assert!(peak < base + 200.0, "peak RSS {peak} MB from {base} MB for a 20 MB upload");
    assert_alive_and_same(&mut p, &before);
}

/// Item 4: Depth: 5000 width-1 layers are refused at `--max-layers` before any backend is built; a
/// 1024-layer policy under `--max-layers 1024` runs on the candle backend (recursive backward)
/// without overflowing a worker's stack.
#[test]
fn deep_networks_are_refused_or_fit_the_stack() {
    let (mut p, before) = paper_server(&["--max-layers", "1024"]);
    let e = upload(&p.server, "deep", &policy_bytes(&deep_policy(5000))).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_layers", "{e}");
    let a = upload(&p.server, "deep", &policy_bytes(&deep_policy(1024)));
    assert_eq!(a.status, 201, "{}", a.text);
    let a = post_json(
        &p.server,
        "/v1/attack",
        &json!({"policy": "deep", "observations": [[0.3], [-0.2]], "attack": "dapgd", "iterations": 3, "backend": "candle"}),
    );
    assert_eq!(a.status, 200, "{}", a.text);
    assert_alive_and_same(&mut p, &before);
    // The default is 64.
    let (mut q, before) = paper_server(&[]);
    let e = upload(&q.server, "deep", &policy_bytes(&deep_policy(65))).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_layers");
    assert_eq!(upload(&q.server, "ok", &policy_bytes(&deep_policy(64))).status, 201);
    assert_alive_and_same(&mut q, &before);
    // The flag itself is bounded.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(["serve", "--port", "0", "--max-layers", "5000"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--max-layers"));
}

/// Item 5: Scratch memory: a 60→100000→2 policy answers 1024- and 4096-row `/v1/act` requests in
/// blocks, so the peak stays far below rows × width, and deleting it gives the memory back.
#[test]
fn scratch_memory_is_bounded_and_returned() {
    let (mut p, before) = paper_server(&["--max-policy-params", "8388608"]);
    let wide = init_policy(&InitSpec { seed: 9, ..common::spec(60, &[100_000], 2) });
    let base = p.rss_mb();
    assert_eq!(upload(&p.server, "wide", &policy_bytes(&wide)).status, 201);
    let loaded = p.rss_mb();
    for n in [1024, 4096] {
        let a = post_json(&p.server, "/v1/act", &json!({"policy": "wide", "observations": rows(n, 60, 2)}));
        assert_eq!(a.status, 200, "{}", a.text);
        assert_eq!(a.json()["actions"].as_array().unwrap().len(), n);
    }
    let peak = p.peak_mb();
    eprintln!("scratch: base {base:.0} MB, loaded {loaded:.0} MB, peak {peak:.0} MB, after {:.0} MB", p.rss_mb());
    // Before: 900 MB resident after 1024 rows; 4096 rows aborted on a 3.3 GB allocation.
    assert!(peak < loaded + 400.0, "peak {peak} MB with the policy loaded at {loaded} MB (base {base} MB)");
    let after_requests = p.rss_mb();
    assert!(after_requests < loaded + 150.0, "scratch kept: {after_requests} MB vs {loaded} MB loaded");
    assert_eq!(crate::http::delete(&p.server, "/v1/policies/wide", &auth()).status, 204);
    assert_alive_and_same(&mut p, &before);
    let after_delete = p.rss_mb();
    eprintln!("scratch: after DELETE {after_delete:.0} MB");
    assert!(after_delete < base + 0.5 * (loaded - base) + 30.0, "DELETE gave back too little: {after_delete} MB (base {base}, loaded {loaded})");
}

/// Item 6: Non-finite parameters and an absurd log_std are refused (422 naming the part), in `.pt`
/// and safetensors files alike, and `/ready` stays 200.
#[test]
fn non_finite_parameters_are_refused() {
    let (mut p, before) = paper_server(&[]);
    let cases: Vec<(&str, f32, &str)> = vec![
        ("pi.log_std", f32::NAN, "log_std"),
        ("pi.log_std", f32::INFINITY, "log_std"),
        ("pi.log_std", 100.0, "log_std"),
        ("pi.log_std", -25.0, "log_std"),
        ("obs_normalizer._mean", f32::NAN, "normalizer mean"),
        ("obs_normalizer._std", f32::INFINITY, "normalizer std"),
        ("pi.mean.0.weight", f32::NEG_INFINITY, "layer 0"),
    ];
    for (tensor, value, needle) in cases {
        let zip = torch_zip(&omnisafe_groups(|name, v| {
            if name == tensor {
                v[0] = value;
            }
        }));
        let e = upload(&p.server, "bad", &zip).error(422, "policy_format");
        assert!(e["error"].as_str().unwrap().contains(needle), "{tensor} = {value}: {e}");
    }
    // The same file unedited loads: the refusals are about the values.
    assert_eq!(upload(&p.server, "good", &torch_zip(&omnisafe_groups(|_, _| {}))).status, 201);
    // A state-dependent head (safetensors) with a NaN bias.
    let mut sd = init_policy(&InitSpec { state_dependent_std: true, ..common::spec(7, &[16], 3) });
    if let rlattack::engine::model::Head::Gaussian { log_std: rlattack::engine::model::LogStd::StateDependent { head: d, .. }, .. } = &mut sd.head {
        d.bias[1] = f32::NAN;
    }
    let bytes = rlattack::engine::loader::to_safetensors(&sd, &Default::default()).unwrap();
    let e = upload(&p.server, "bad", &bytes).error(422, "policy_format");
    assert!(e["error"].as_str().unwrap().contains("log_std head"), "{e}");
    assert_eq!(get(&p.server, "/ready").status, 200);
    assert_alive_and_same(&mut p, &before);
}

/// Item 7: What uploads may hold: `--max-policies` counts policies (a replacement is not a new one),
/// `--max-policy-memory` their estimated resident bytes (padding included: a [1, 4M] layer is
/// refused on its declared shape, before it is read).
#[test]
fn policy_count_and_memory_are_capped() {
    let (mut p, before) = paper_server(&["--max-policies", "2", "--max-policy-memory", "300000000"]);
    let small = common::paper_policy();
    assert_eq!(upload(&p.server, "second", &policy_bytes(&small)).status, 201);
    let e = upload(&p.server, "third", &policy_bytes(&small)).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_policies");
    assert_eq!(upload(&p.server, "second", &policy_bytes(&small)).status, 200, "replacing is not adding");

    // [1, 4M]: 16 MB on disk, ~540 MB once padded to 16 lanes.
    let flat = init_policy(&InitSpec { seed: 4, ..common::spec(4 << 20, &[], 1) });
    let bytes = policy_bytes(&flat);
    let base = p.rss_mb();
    let e = upload(&p.server, "second", &bytes).error(413, "limit_exceeded");
    assert_eq!(e["field"], "max_policy_memory", "{e}");
    assert!(p.peak_mb() < base + 150.0, "refused before the padded copies were made: peak {} MB from {base} MB", p.peak_mb());
    let info = get(&p.server, "/info").json();
    assert_eq!(info["limits"]["max_policies"], 2);
    assert!(info["limits"]["policy_memory_used"].as_u64().unwrap() > 0);
    assert_alive_and_same(&mut p, &before);
}

// ---------------------------------------------------------------------------------------------
// 8-15: requests and connections

/// Item 8: Deadlines hold outside the attack loop: a slow `/v1/act`, `/v1/divergence` or attack
/// diagnostics answer 503 at the deadline *and free the worker*, so the next tiny request on
/// the single worker answers at once.
#[test]
fn deadlines_stop_act_divergence_and_diagnostics() {
    let wide = init_policy(&InitSpec { seed: 2, ..common::spec(64, &[2048, 2048], 2) });
    let paper = common::paper_policy();
    let s = TestServer::start(
        &[("wide", &wide), ("paper", &paper)],
        &["--workers", "1", "--request-timeout", "0.5", "--max-rows", "16384", "--max-body-bytes", "64000000"],
    );
    let slow: Vec<(&str, Value)> = vec![
        ("/v1/act", json!({"policy": "wide", "observations": rows(16384, 64, 1)})),
        ("/v1/divergence", json!({"policy": "paper", "p_observations": rows(1000, 60, 1), "q_observations": rows(1000, 60, 2), "js_samples": 20000})),
        ("/v1/attack", json!({"policy": "paper", "observations": rows(2000, 60, 1), "attack": "fgsm", "js_samples": 10000})),
    ];
    for (path, body) in slow {
        let t = Instant::now();
        let a = post_json(&s, path, &body);
        a.error(503, "deadline_exceeded");
        let tiny = Instant::now();
        let b = post_json(&s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 1)}));
        assert_eq!(b.status, 200, "{path}: the next request: {}", b.text);
        assert!(
            tiny.elapsed() < Duration::from_millis(400),
            "{path}: the worker was still busy: next request took {:?} (slow one {:?})",
            tiny.elapsed(),
            t.elapsed()
        );
    }
}

/// Reads until the server closes the connection; returns how long that took (None: still open
/// after `limit`).
fn closed_within(mut sock: TcpStream, limit: Duration) -> Option<Duration> {
    let t = Instant::now();
    sock.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let mut buf = [0u8; 4096];
    while t.elapsed() < limit {
        match sock.read(&mut buf) {
            Ok(0) => return Some(t.elapsed()),
            Ok(_) => {}
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => return Some(t.elapsed()),
        }
    }
    None
}

/// Item 9: Header, body and idle timeouts and the connection cap: silent, slowloris and idle
/// kept-alive connections are closed after `--header-read-timeout`, a slow body answers 408, and
/// more connections than the cap (with a file-descriptor limit below the attack) are shed with
/// a 503 while `/health` keeps answering.
#[test]
fn slow_and_silent_connections_are_timed_out_and_capped() {
    let paper = common::paper_policy();
    let p =
        Proc::start_with(&[("paper", &paper)], &["--header-read-timeout", "1", "--body-read-timeout", "1", "--max-connections", "100"], Some(256));
    let addr = p.server.addr;
    // Silent, slowloris, idle after one request.
    let silent: Vec<TcpStream> = (0..20).map(|_| TcpStream::connect(addr).unwrap()).collect();
    let slowloris = TcpStream::connect(addr).unwrap();
    let mut loris = slowloris.try_clone().unwrap();
    let dribble = std::thread::spawn(move || {
        for b in b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa".iter() {
            if loris.write_all(&[*b]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    });
    let mut idle = TcpStream::connect(addr).unwrap();
    write!(idle, "GET /health HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut first = [0u8; 512];
    let n = idle.read(&mut first).unwrap();
    assert!(String::from_utf8_lossy(&first[..n]).starts_with("HTTP/1.1 200"));
    for (what, sock) in silent.into_iter().map(|s| ("silent", s)).chain([("slowloris", slowloris), ("idle keep-alive", idle)]) {
        // Without the 1-s timeouts these would stay open for good.
        closed_within(sock, Duration::from_secs(60)).unwrap_or_else(|| panic!("a {what} connection stayed open 60 s"));
    }
    let _ = dribble.join();

    // A slow body: 408 with the JSON body.
    let mut slow = TcpStream::connect(addr).unwrap();
    write!(slow, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{{\"obs").unwrap();
    let mut text = String::new();
    slow.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = slow.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("\"error_type\":\"body_timeout\""), "{text}");

    // Over the cap (and over the fd limit of 256 if there were no cap): 300 silent connections.
    let flood: Vec<TcpStream> = (0..300).filter_map(|_| TcpStream::connect(addr).ok()).collect();
    let h = to_answer(agent().get(&p.server.url("/health")).call());
    assert!(h.status == 200 || (h.status == 503 && h.json()["error_type"] == "overloaded"), "{} {}", h.status, h.text);
    // Once the header timeout has shed the flood, /health is 200 again.
    wait_until("the flood to be shed", Duration::from_secs(60), || get(&p.server, "/health").status == 200);
    drop(flood);
}

/// Item 10: SIGTERM while clients hold a half-sent header and a half-sent body: the server exits 0
/// within `--shutdown-grace` (plus a margin), instead of hanging.
#[cfg(unix)]
#[test]
fn sigterm_drains_within_the_grace_time() {
    let paper = common::paper_policy();
    let mut p = Proc::start(&[("paper", &paper)], &["--header-read-timeout", "600", "--body-read-timeout", "600", "--shutdown-grace", "2"]);
    let addr = p.server.addr;
    let mut header = TcpStream::connect(addr).unwrap();
    write!(header, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Ty").unwrap();
    let mut body = TcpStream::connect(addr).unwrap();
    write!(body, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n{{\"observations\":").unwrap();
    wait_until("both connections to be open, the body's bytes received", Duration::from_secs(30), || {
        crate::http::metric(&p.server, "rlattack_open_connections").is_some_and(|n| n >= 2.0)
            && crate::http::metric(&p.server, "rlattack_body_memory_bytes").is_some_and(|b| b > 0.0)
    });
    let t = Instant::now();
    p.sigterm();
    let status = loop {
        if let Some(s) = p.child.try_wait().unwrap() {
            break s;
        }
        // The grace is 2 s and the connections' timeouts 600 s: a server that waited for them hangs.
        assert!(t.elapsed() < Duration::from_secs(60), "still running {:?} after SIGTERM", t.elapsed());
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status.code(), Some(0));
    drop((header, body));
}

/// Item 11: Bodies are received under a shared byte budget and parsed only behind the engine's
/// admission limit, on a worker: with the only slot taken a 16 MB body is refused 429 unparsed;
/// slow bodies hold budget, not engine slots (a normal request still runs); past
/// `--max-body-memory` a new body is refused 429 before it is read; `/health` stays fast while
/// big bodies are parsed, and peak memory stays bounded.
#[test]
fn bodies_are_budgeted_and_parsed_behind_admission() {
    let paper = common::paper_policy();
    let p = Proc::start(
        &[("paper", &paper)],
        &[
            "--workers",
            "1",
            "--max-concurrent",
            "1",
            "--max-body-memory",
            "20000000",
            "--max-body-bytes",
            "16777216",
            "--max-upload-bytes",
            "16777216",
        ],
    );
    let s = &p.server;
    // Slow bodies (more of them than engine slots) do not block the engine, and declaring a size
    // reserves nothing: budget is taken as bytes arrive.
    let slow: Vec<TcpStream> = (0..4)
        .map(|_| {
            let mut c = TcpStream::connect(s.addr).unwrap();
            write!(c, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 5000000\r\n\r\n{{").unwrap();
            c
        })
        .collect();
    wait_until("the slow bodies' first bytes", Duration::from_secs(30), || {
        crate::http::metric(s, "rlattack_body_memory_bytes").is_some_and(|b| b >= 4.0)
    });
    let a = post_json(s, "/v1/act", &json!({"policy": "paper", "observations": rows(1, 60, 1)}));
    assert_eq!(a.status, 200, "slow bodies held the engine: {}", a.text);
    // A client that has sent 12 MB of its body holds 12 MB of the 20 MB budget: a 10 MB body then
    // runs out of room and is refused (without the 12 MB one it would fit).
    let ten = format!("{{\"policy\":\"paper\",\"observations\":[[0]],\"pad\":\"{}\"}}", "x".repeat(10_000_000));
    let mut first = TcpStream::connect(s.addr).unwrap();
    write!(first, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 15000000\r\n\r\n").unwrap();
    first.write_all(&vec![b' '; 12_000_000]).unwrap();
    wait_until("12 MB of the first body", Duration::from_secs(30), || {
        crate::http::metric(s, "rlattack_body_memory_bytes").is_some_and(|b| b >= 12_000_000.0)
    });
    let a = post_raw(s, "/v1/act", Some("application/json"), ten.as_bytes(), &[]);
    let e = a.error(429, "overloaded");
    assert!(e["error"].as_str().unwrap().contains("--max-body-memory"), "{e}");
    drop((slow, first));

    let big = format!("{{\"policy\":\"paper\",\"observations\":[[0]],\"attack\":\"fgsm\",\"epsilon\":[{}0]}}", "0,".repeat(8_300_000));
    assert!(big.len() > 16_000_000 && big.len() < 16 << 20);
    let heavy = crate::http::send_raw(s.addr, "POST", "/v1/attack", &crate::http::heavy_attack("paper").to_string());
    wait_until("the heavy attack to hold the slot", Duration::from_secs(20), || crate::http::metric(s, "rlattack_in_flight") == Some(1.0));
    // Refused, not queued behind the heavy attack (which would parse it and answer 413 or 422).
    let a = post_raw(s, "/v1/attack", Some("application/json"), big.as_bytes(), &[]);
    let e = a.error(429, "overloaded");
    assert!(e["error"].as_str().unwrap().contains("concurrent engine requests"), "{e}");
    // The heavy attack's client resets (a clean close would leave the job to its deadline).
    socket2::SockRef::from(&heavy).set_linger(Some(Duration::ZERO)).unwrap();
    drop(heavy);
    wait_until("the slot to free", Duration::from_secs(10), || crate::http::metric(s, "rlattack_in_flight") == Some(0.0));

    // Two clients sending 16 MB bodies (parsed on the worker, then refused): /health stays fast.
    let base = p.rss_mb();
    let url = s.url("/v1/attack");
    let senders: Vec<_> = (0..2)
        .map(|_| {
            let (url, big) = (url.clone(), big.clone());
            std::thread::spawn(move || {
                let mut statuses = Vec::new();
                for _ in 0..3 {
                    statuses.push(to_answer(agent().post(&url).header("content-type", "application/json").send(big.as_bytes())).status);
                }
                statuses
            })
        })
        .collect();
    // /health answers throughout (its latency is a benchmark's business, printed below).
    let mut worst = Duration::ZERO;
    for _ in 0..40 {
        let t = Instant::now();
        assert_eq!(get(s, "/health").status, 200);
        worst = worst.max(t.elapsed());
    }
    for h in senders {
        for st in h.join().unwrap() {
            assert!(st == 413 || st == 422 || st == 429, "big body answered {st}");
        }
    }
    let peak = p.peak_mb();
    eprintln!("big bodies: base {base:.0} MB, peak {peak:.0} MB, worst /health {worst:?}");
    assert!(peak < base + 600.0, "peak {peak} MB from {base} MB: parse memory is bounded by the admission limit");
}

/// Item 12: `/ready` does no work and starts no thread: 64 concurrent calls leave the thread count as
/// it was.
#[test]
fn ready_is_a_lookup() {
    let paper = common::paper_policy();
    let p = Proc::start(&[("paper", &paper)], &["--workers", "2"]);
    assert_eq!(get(&p.server, "/ready").status, 200);
    let threads = p.status("Threads");
    let url = p.server.url("/ready");
    let callers: Vec<_> = (0..64)
        .map(|_| {
            let url = url.clone();
            std::thread::spawn(move || to_answer(agent().get(&url).call()))
        })
        .collect();
    for c in callers {
        let a = c.join().unwrap();
        assert_eq!(a.status, 200, "{}", a.text);
        assert!(a.json()["checked"]["paper"].as_f64().is_some());
    }
    assert_eq!(p.status("Threads"), threads, "/ready started threads");
}

/// Item 13: An empty API key refuses to start (flag and environment); `--api-key-file` works; the
/// bearer scheme is case-insensitive.
#[test]
fn api_keys_cannot_be_empty_and_bearer_is_case_insensitive() {
    let bin = env!("CARGO_BIN_EXE_rlattack");
    for (args, env) in [(vec!["--api-key", ""], None), (vec![], Some("")), (vec!["--api-key", "  "], None)] {
        let mut c = std::process::Command::new(bin);
        c.args(["serve", "--port", "0", "--policy-dir", "/nonexistent-dir-x"]).args(&args).env_remove("RLATTACK_API_KEY");
        if let Some(v) = env {
            c.env("RLATTACK_API_KEY", v);
        }
        let out = c.output().unwrap();
        assert!(!out.status.success(), "{args:?} {env:?} must not start");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--api-key"), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let paper = common::paper_policy();
    let keyfile = std::env::temp_dir().join(format!("rlattack-keyfile-{}", std::process::id()));
    std::fs::write(&keyfile, "file-key\n").unwrap();
    let p = Proc::start(&[("paper", &paper)], &["--api-key-file", keyfile.to_str().unwrap()]);
    let bytes = policy_bytes(&paper);
    put(&p.server, "/v1/policies/x", &bytes, &[]).error(401, "unauthorized");
    put(&p.server, "/v1/policies/x", &bytes, &[("authorization", "Bearer wrong")]).error(401, "unauthorized");
    for scheme in ["Bearer", "bearer", "BEARER"] {
        let a = put(&p.server, "/v1/policies/x", &bytes, &[("authorization", &format!("{scheme} file-key"))]);
        assert!(a.status == 201 || a.status == 200, "{scheme}: {}", a.text);
    }
    let _ = std::fs::remove_file(keyfile);
}

/// Item 14: Bytes after the JSON value are a 400, and a huge unknown field name is not echoed back in
/// full.
#[test]
fn trailing_bytes_and_huge_field_names_are_refused_briefly() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &[]);
    let one = json!({"policy": "paper", "observations": rows(1, 60, 1)}).to_string();
    for body in [format!("{one} xyz"), format!("{one}{one}"), format!("{one}\n}}")] {
        let a = post_raw(&s, "/v1/act", Some("application/json"), body.as_bytes(), &[]);
        let e = a.error(400, "invalid_json");
        assert_eq!(e["field"], "body", "{e}");
    }
    assert_eq!(post_raw(&s, "/v1/act", Some("application/json"), format!("{one}\n  \t").as_bytes(), &[]).status, 200, "trailing whitespace is fine");
    let name = "f".repeat(10 << 20);
    let body = format!("{{\"policy\":\"paper\",\"observations\":[[0]],\"{name}\":1}}");
    let a = post_raw(&s, "/v1/act", Some("application/json"), body.as_bytes(), &[]);
    a.error(400, "invalid_json");
    assert!(a.text.len() < 2048, "the error body is {} bytes", a.text.len());
}

/// Item 15: An over-limit body reaches a client that writes it all before reading (a raw socket, and
/// the project's Python client on urllib) as the 413 JSON body, not a broken pipe.
#[test]
fn over_limit_bodies_reach_writing_clients_as_413() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--max-body-bytes", "100000"]);
    let big = json!({"policy": "paper", "observations": rows(2000, 60, 1)}).to_string();
    assert!(big.len() > 1_000_000);
    // Raw: write everything, then read.
    let mut sock = TcpStream::connect(s.addr).unwrap();
    write!(sock, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n", big.len()).unwrap();
    sock.write_all(big.as_bytes()).expect("the whole body is accepted (drained) before the answer");
    let mut text = String::new();
    sock.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let _ = sock.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 413"), "{text}");
    assert!(text.contains("\"error_type\":\"body_too_large\""), "{text}");
    // The Python client.
    let client_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("clients/python");
    let script = format!(
        "import sys, rlattack_client as r\n\
         c = r.Client('{}')\n\
         try:\n    c.act([[0.1] * 60] * 2000, policy='paper')\nexcept r.ApiError as e:\n    print(e.status, e.error_type, e.field)\n",
        s.url("")
    );
    let out = std::process::Command::new("python3").arg("-c").arg(&script).env("PYTHONPATH", &client_dir).output().expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.trim(), "413 body_too_large body", "stderr: {}", String::from_utf8_lossy(&out.stderr));
}

// ---------------------------------------------------------------------------------------------
// Found in review: more malicious files and requests

/// A pickle whose `_rebuild_parameter` wraps itself (a cycle through a list), a tensor with a
/// dimension of 0 beside a huge one, a stride of 0, a STACK_GLOBAL that would copy a memoised
/// long string on every opcode, and a dict of many entries sharing one key and one tensor: each
/// is refused with a 4xx, quickly, the server alive and its memory flat.
#[test]
fn review_findings_in_pickles_are_refused() {
    let (mut p, before) = paper_server(&[]);
    let base = p.rss_mb();
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    // C = _rebuild_parameter(L); L.append(C); {"mean.0.weight": C}
    let mut cyc = vec![0x80, 0x02, b'}', b'('];
    binunicode(&mut cyc, "mean.0.weight");
    cyc.extend_from_slice(b"ctorch._utils\n_rebuild_parameter\n]q\x00(h\x00tRq\x010h\x00h\x01a0h\x01u.");
    cases.push(("parameter cycle", zip_stored(&[("archive/data.pkl", &cyc), ("archive/version", b"3\n")])));
    cases.push((
        "zero dimension",
        torch_zip(&[(
            "",
            vec![
                ("mean.0.weight", vec![0, 1_000_000_000], vec![]),
                ("mean.0.bias", vec![0], vec![]),
                ("mean.1.weight", vec![2, 0], vec![]),
                ("mean.1.bias", vec![2], vec![0.0, 0.0]),
                ("log_std", vec![2], vec![0.0, 0.0]),
            ],
        )]),
    ));
    // A long memoised string, then STACK_GLOBAL of it again and again.
    let mut sg = vec![0x80, 0x04, b'X'];
    sg.extend_from_slice(&(4u32 << 20).to_le_bytes());
    sg.resize(sg.len() + (4 << 20), b'a');
    sg.extend_from_slice(b"q\x00");
    for _ in 0..200 {
        sg.extend_from_slice(b"h\x00h\x00\x930");
    }
    sg.push(b'.');
    cases.push(("STACK_GLOBAL of a long string", zip_stored(&[("archive/data.pkl", &sg), ("archive/version", b"3\n")])));
    // 200 000 dict entries with one shared key and one shared tensor.
    let mut shared = vec![0x80, 0x02];
    binunicode(&mut shared, &"k".repeat(1000));
    shared.extend_from_slice(b"q\x00");
    pickle_tensor(&mut shared, "", "0", &[2]);
    // pickle_tensor pushed (name, tensor): drop the empty name, keep the tensor memoised.
    shared.extend_from_slice(b"q\x01");
    shared.extend_from_slice(b"0"); // the tensor
    shared.extend_from_slice(b"0"); // the empty name
    shared.extend_from_slice(b"}(");
    for _ in 0..200_000 {
        shared.extend_from_slice(b"h\x00h\x01");
    }
    shared.extend_from_slice(b"u.");
    let data: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
    cases.push(("shared key and tensor", zip_stored(&[("archive/data.pkl", &shared), ("archive/data/0", &data), ("archive/version", b"3\n")])));
    // Stride 0: one stored float standing for a million.
    let mut st0 = vec![0x80, 0x02, b'}', b'('];
    binunicode(&mut st0, "mean.0.weight");
    st0.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((");
    binunicode(&mut st0, "storage");
    st0.extend_from_slice(b"ctorch\nFloatStorage\n");
    binunicode(&mut st0, "0");
    binunicode(&mut st0, "cpu");
    st0.extend_from_slice(b"K\x01tQK\x00(J\x40\x42\x0f\x00t(K\x00t\x89ccollections\nOrderedDict\n)RtRu.");
    cases.push(("stride 0", zip_stored(&[("archive/data.pkl", &st0), ("archive/data/0", &data[..4]), ("archive/version", b"3\n")])));
    for (what, file) in cases {
        let t = Instant::now();
        let a = upload(&p.server, "evil", &file);
        assert!(a.status == 413 || a.status == 422, "{what}: {} {}", a.status, a.text);
        assert!(t.elapsed() < Duration::from_secs(60), "{what}: a hang guard, took {:?}", t.elapsed());
        assert!(p.alive(), "{what} killed the server");
    }
    assert!(p.peak_mb() < base + 250.0, "peak {} MB from {base} MB", p.peak_mb());
    assert_alive_and_same(&mut p, &before);
}

/// Sixteen connections that declare 16 MiB bodies and send nothing hold no body budget: a normal
/// request still answers 200 (budget is reserved as bytes arrive).
#[test]
fn declared_but_unsent_bodies_hold_no_budget() {
    let paper = common::paper_policy();
    let p = Proc::start(&[("paper", &paper)], &["--max-body-memory", "20000000", "--max-body-bytes", "16000000", "--max-upload-bytes", "16000000"]);
    let idle: Vec<TcpStream> = (0..16)
        .map(|_| {
            let mut c = TcpStream::connect(p.server.addr).unwrap();
            write!(c, "POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 15000000\r\n\r\n").unwrap();
            c
        })
        .collect();
    wait_until("the 16 connections to be open", Duration::from_secs(30), || {
        crate::http::metric(&p.server, "rlattack_open_connections").is_some_and(|n| n >= 16.0)
    });
    let a = post_json(&p.server, "/v1/act", &json!({"policy": "paper", "observations": rows(2, 60, 1)}));
    assert_eq!(a.status, 200, "{}", a.text);
    drop(idle);
    // The budget must hold the largest single body.
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_rlattack")).args(["serve", "--port", "0", "--max-body-memory", "1000000"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--max-body-memory"));
}

/// An API key with spaces around it (a key file's line, an env var) matches the same key sent
/// back.
#[test]
fn api_keys_are_trimmed_on_both_sides() {
    let paper = common::paper_policy();
    let s = TestServer::start(&[("paper", &paper)], &["--api-key", "  spaced-key "]);
    let a = put(&s, "/v1/policies/x", &policy_bytes(&paper), &[("authorization", "Bearer spaced-key")]);
    assert_eq!(a.status, 201, "{}", a.text);
}

/// Statistics attached by PUT are attached to the policy held *then*: a policy replaced between
/// the read and the swap is not overwritten (the registry's compare-and-swap).
#[test]
fn replace_if_current_does_not_undo_a_concurrent_change() {
    use rlattack::http::registry::{entry_from_model, Registry};
    let reg = Registry::default();
    let a = common::paper_policy();
    let b = init_policy(&InitSpec { seed: 99, ..common::spec(60, &[64, 64], 2) });
    reg.insert(entry_from_model("p", "upload", a.clone(), b"a").unwrap()).unwrap();
    let seen = reg.get("p").unwrap();
    reg.insert(entry_from_model("p", "upload", b.clone(), b"b").unwrap()).unwrap();
    let stale = entry_from_model("p", "upload", a, b"a").unwrap();
    assert!(!reg.replace_if_current(&seen, stale).unwrap(), "the entry changed: no swap");
    assert_eq!(reg.get("p").unwrap().policy.model(), &b, "the newer upload stays");
    let now = reg.get("p").unwrap();
    assert!(reg.replace_if_current(&now, entry_from_model("p", "upload", b, b"b").unwrap()).unwrap());
    reg.remove("p").unwrap();
    assert!(
        !reg.replace_if_current(&now, entry_from_model("p", "upload", common::paper_policy(), b"a").unwrap()).unwrap(),
        "a deleted policy is not brought back"
    );
    assert!(reg.get("p").is_err());
}
