//! The service under attack: hostile files and clients against a real server, with the
//! malicious file or request built here, each asserting the documented outcome: a 4xx JSON body
//! naming the limit or the tensor, the server alive, a normal attack afterwards answering the same
//! bytes as before, and the process's memory (from `/proc/PID/status`) bounded where the case is
//! about memory.
//!
//! Memory is measured on the real binary in a child process (`Proc`), so that the other tests
//! running in this process cannot disturb the numbers.

use crate::common;
use crate::http::{agent, get, metric, policy_bytes, policy_dir, post_json, post_raw, put, rows, to_answer, wait_until, Answer, TestServer};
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

mod budgets;
mod clients;
mod crafted_files;
mod files;
