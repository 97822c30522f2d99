//! Time-bounded mutation fuzzing of the parsers that read bytes from outside: policy
//! safetensors, PyTorch and SB3 zips (zip + pickle + SB3's `data` JSON), VecNormalize pickles,
//! and request JSON (parsed, validated and, when valid and small, run).
//!
//! Each target starts from real seeds (the fixtures, files written by `to_safetensors`, the
//! malicious files of the hardening tests, example requests) and mutates them with a seeded
//! generator: bit flips, interesting integers over 1/2/4/8 bytes, inserted, deleted and
//! duplicated ranges, splices between seeds, truncation; zip seeds are also mutated inside their
//! `data.pkl` and re-zipped, so the pickle reader sees mutations behind a valid archive. Every
//! input must come back as `Ok` or an `Err` within [`SLOW_INPUT`]; a panic or a slow input fails
//! the test and is written to `target/fuzz-failures/`, to be added to
//! `tests/fuzz-regressions/<target>/` (which every run replays first).
//!
//! Time per target: `RLATTACK_FUZZ_SECONDS` (default 2; CI runs 60), generator seed:
//! `RLATTACK_FUZZ_SEED` (default 1; printed, so a CI failure can be replayed).

use crate::common;
use crate::loaders::{binunicode, zip_stored};
use rlattack::api::request::{parse_json, AttackRequest, Limits};
use rlattack::engine::loader::{load_policy_bytes, to_safetensors};
use rlattack::engine::LoadedPolicy;
use rlattack::engine::Rng;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// An input slower than this is a failure (a hang in the making).
const SLOW_INPUT: Duration = Duration::from_secs(2);

fn budget() -> Duration {
    let s: f64 = std::env::var("RLATTACK_FUZZ_SECONDS").ok().and_then(|v| v.parse().ok()).unwrap_or(2.0);
    Duration::from_secs_f64(s)
}

fn seed() -> u64 {
    std::env::var("RLATTACK_FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(1)
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The committed inputs that once failed, replayed on every run.
fn regressions(target: &str) -> Vec<Vec<u8>> {
    let dir = root().join("tests/fuzz-regressions").join(target);
    let mut out: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(&dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "bin"))
                .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out.into_iter().map(|(_, b)| b).collect()
}

const INTERESTING: [u64; 12] = [0, 1, 2, 0x7f, 0x80, 0xff, 0x7fff, 0xffff, 0x7fff_ffff, 0xffff_ffff, u64::MAX / 2, u64::MAX];

fn mutate(rng: &mut Rng, input: &[u8], seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut b = input.to_vec();
    let pick = |rng: &mut Rng, n: usize| if n == 0 { 0 } else { (rng.uniform() * n as f64) as usize % n };
    let rounds = 1 + pick(rng, 4);
    for _ in 0..rounds {
        let n = b.len();
        match pick(rng, 8) {
            0 if n > 0 => {
                let i = pick(rng, n);
                b[i] ^= 1 << pick(rng, 8);
            }
            1 if n > 0 => {
                let i = pick(rng, n);
                b[i] = [0u8, 0xff, 0x7f, 0x80, b'(', b'.', b'[', b'"', b'9'][pick(rng, 9)];
            }
            2 if n >= 8 => {
                let w = [1usize, 2, 4, 8][pick(rng, 4)];
                let i = pick(rng, n - w + 1);
                let v = INTERESTING[pick(rng, INTERESTING.len())].to_le_bytes();
                b[i..i + w].copy_from_slice(&v[..w]);
            }
            3 if n > 0 => {
                let i = pick(rng, n);
                let len = 1 + pick(rng, 16.min(n - i));
                b.drain(i..i + len);
            }
            4 if n > 0 => {
                let i = pick(rng, n);
                let len = 1 + pick(rng, 64.min(n - i));
                let chunk = b[i..i + len].to_vec();
                let at = pick(rng, n + 1);
                for _ in 0..1 + pick(rng, 4) {
                    b.splice(at..at, chunk.iter().copied());
                }
            }
            5 => {
                let other = &seeds[pick(rng, seeds.len())];
                if !other.is_empty() && n > 0 {
                    let i = pick(rng, n);
                    let j = pick(rng, other.len());
                    b.truncate(i);
                    b.extend_from_slice(&other[j..]);
                }
            }
            6 if n > 0 => b.truncate(pick(rng, n)),
            _ => {
                let at = pick(rng, n + 1);
                let byte = (rng.uniform() * 256.0) as u8;
                b.insert(at, byte);
            }
        }
    }
    b
}

/// Runs `check` on the regressions, the seeds, then mutants until the time budget is spent.
/// Makes the next input from the seeds.
type Mutant<'a> = &'a dyn Fn(&mut Rng, &[Vec<u8>]) -> Vec<u8>;
/// Runs one input; true when the parser accepted it.
type Check<'a> = &'a dyn Fn(&[u8]) -> bool;

fn fuzz(target: &str, seeds: Vec<Vec<u8>>, mutant: Mutant, check: Check) {
    let mut rng = Rng::new(seed() ^ target.bytes().fold(0u64, |h, c| h.wrapping_mul(31).wrapping_add(c as u64)));
    let started = Instant::now();
    let (mut runs, mut accepted) = (0u64, 0u64);
    let run_one = |input: &[u8], runs: &mut u64, accepted: &mut u64| {
        *runs += 1;
        let t = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| check(input)));
        *accepted += matches!(outcome, Ok(true)) as u64;
        let slow = t.elapsed() > SLOW_INPUT;
        if outcome.is_err() || slow {
            let dir = root().join("target/fuzz-failures");
            std::fs::create_dir_all(&dir).unwrap();
            let hash = input.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &c| (h ^ c as u64).wrapping_mul(0x100_0000_01b3));
            let path = dir.join(format!("{target}-{hash:016x}.bin"));
            std::fs::write(&path, input).unwrap();
            panic!(
                "fuzz target {target}: {} on an input of {} bytes, saved to {}",
                if slow { "slow input" } else { "panic" },
                input.len(),
                path.display()
            );
        }
    };
    for input in regressions(target).iter().chain(&seeds) {
        run_one(input, &mut runs, &mut accepted);
    }
    while started.elapsed() < budget() {
        let input = mutant(&mut rng, &seeds);
        run_one(&input, &mut runs, &mut accepted);
    }
    eprintln!("fuzz {target}: {runs} inputs ({accepted} accepted) in {:.1} s (seed {})", started.elapsed().as_secs_f64(), seed());
    assert!(accepted > 0, "no input was accepted: the fuzzer never got past the parser");
}

fn plain_mutant(rng: &mut Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    let i = (rng.uniform() * seeds.len() as f64) as usize % seeds.len();
    mutate(rng, &seeds[i], seeds)
}

/// A policy file must load or fail; what loads is a valid, runnable policy.
/// Returns whether the input was accepted.
fn check_policy_bytes(input: &[u8]) -> bool {
    match load_policy_bytes(input) {
        Ok(model) => {
            model.validate().expect("a loaded model validates");
            LoadedPolicy::new(model).is_ok()
        }
        Err(e) => {
            assert_not_a_bug(&e);
            false
        }
    }
}

/// Bad input is the caller's error; an internal error or a budget violation is ours.
fn assert_not_a_bug(e: &rlattack::Error) {
    assert!(!matches!(e, rlattack::Error::Internal { .. } | rlattack::Error::BudgetViolation { .. }), "{e}");
}

#[test]
fn fuzz_safetensors_loader() {
    let mut seeds: Vec<Vec<u8>> = common::architectures().iter().map(|(_, m)| to_safetensors(m, &Default::default()).unwrap()).collect();
    seeds.push(b"{}".to_vec());
    fuzz("safetensors", seeds, &plain_mutant, &check_policy_bytes);
}

/// The PyTorch fixtures: real torch.save layouts (OmniSafe nested and flat, SB3, a broken shape).
fn pickle_seeds() -> Vec<Vec<u8>> {
    let fixtures = root().join("tests/fixtures");
    let mut out: Vec<Vec<u8>> = ["omnisafe_actor.pt", "omnisafe_state_dict.pt", "sb3_ppo_policy.pth", "sb3_ppo_discrete.pth", "broken_shape.pt"]
        .iter()
        .map(|name| std::fs::read(fixtures.join(name)).unwrap())
        .collect();
    // SB3 model.save() zips: their `data` JSON and nested policy.pth are mutated too.
    for name in ["ppo_tanh.zip", "ppo_discrete.zip", "sac.zip", "ppo_relu_policy.pth"] {
        out.push(std::fs::read(fixtures.join("sb3").join(name)).unwrap());
    }
    out
}

#[test]
fn fuzz_vecnormalize_reader() {
    let dir = root().join("tests/fixtures/sb3");
    let seeds: Vec<Vec<u8>> =
        ["vecnormalize.pkl", "vecnormalize_p5.pkl", "vecnormalize_p2.pkl"].iter().map(|n| std::fs::read(dir.join(n)).unwrap()).collect();
    let check = |input: &[u8]| match rlattack::engine::read_vecnormalize(input) {
        Ok(n) => {
            assert!(n.mean.iter().all(|m| m.is_finite()) && n.std.iter().all(|s| s.is_finite() && *s > 0.0), "{n:?}");
            true
        }
        Err(e) => {
            assert_not_a_bug(&e);
            false
        }
    };
    fuzz("vecnormalize", seeds, &plain_mutant, &check);
}

#[test]
fn fuzz_pytorch_loader() {
    let mut seeds = pickle_seeds();
    // A hand-built memo chain and a bare tensor pickle, so mutations reach those opcodes.
    let mut p = vec![0x80, 0x02, b'}', b'('];
    binunicode(&mut p, "mean.0.weight");
    p.extend_from_slice(b"N(h\x00h\x00tq\x01u.");
    seeds.push(zip_stored(&[("archive/data.pkl", &p), ("archive/version", b"3\n")]));
    // Mutate either the whole archive, or only the data.pkl inside it (re-zipped).
    let inner = |rng: &mut Rng, seeds: &[Vec<u8>]| -> Vec<u8> {
        let i = (rng.uniform() * seeds.len() as f64) as usize % seeds.len();
        if rng.uniform() < 0.5 {
            return mutate(rng, &seeds[i], seeds);
        }
        let Ok(archive) = rlattack::engine::ZipArchive::parse(&seeds[i]) else { return mutate(rng, &seeds[i], seeds) };
        let pkls: Vec<Vec<u8>> = archive.entries.iter().filter(|e| e.name.ends_with("data.pkl")).map(|e| e.data.to_vec()).collect();
        let entries: Vec<(String, Vec<u8>)> = archive
            .entries
            .iter()
            .map(|e| (e.name.clone(), if e.name.ends_with("data.pkl") { mutate(rng, e.data, &pkls) } else { e.data.to_vec() }))
            .collect();
        let refs: Vec<(&str, &[u8])> = entries.iter().map(|(n, d)| (n.as_str(), d.as_slice())).collect();
        zip_stored(&refs)
    };
    fuzz("pytorch", seeds, &inner, &check_policy_bytes);
}

#[test]
fn fuzz_request_json() {
    let policy = LoadedPolicy::new(common::paper_policy()).unwrap();
    let limits = Limits { max_rows: 8, max_iterations: 20, max_work: 4000 };
    let example = std::fs::read(root().join("examples/attack-request.json")).unwrap();
    let row: Vec<String> = (0..60).map(|i| format!("{:.3}", (i as f64 * 0.37).sin())).collect();
    let row = format!("[{}]", row.join(","));
    let mut seeds = vec![example];
    for (attack, extra) in [
        ("dapgd", r#","divergence":"js","js_samples":10,"epsilon":[0.1],"norm":"linf""#),
        ("pgd", r#","norm":"l2","epsilon":0.5,"obs_low":-1,"obs_high":[1,null]"#),
        ("difgsm", r#","diversity_prob":0.7,"resize_rate":0.8,"budget_space":"normalized""#),
        ("eotpgd", r#","eot_samples":3,"include_actions":true,"backend":"candle""#),
        ("mifgsm", r#","decay":0.5,"alpha":0.01,"seed":18446744073709551615"#),
    ] {
        seeds.push(format!(r#"{{"observations":[{row},{row}],"attack":"{attack}","iterations":5{extra}}}"#).into_bytes());
    }
    let check = |input: &[u8]| {
        let Ok(req) = parse_json::<AttackRequest>(input) else { return false };
        let never = || false;
        // Valid and small: it runs, and the engine's own ε-ball check holds (an error otherwise).
        match rlattack::api::run_attack_request(&policy, &req, &limits, 1, &never) {
            Ok(resp) => {
                assert_eq!(resp.adversarial_observations.len(), req.observations.len());
                true
            }
            Err(e) => {
                assert_not_a_bug(&e);
                false
            }
        }
    };
    fuzz("request-json", seeds, &plain_mutant, &check);
}

/// The binary encoding of an attack request (a safetensors file with the parameters as metadata):
/// decodes or fails as the caller's error; what decodes runs and stays in its ε-ball.
#[test]
fn fuzz_request_safetensors() {
    use safetensors::tensor::TensorView;
    let policy = LoadedPolicy::new(common::paper_policy()).unwrap();
    let limits = Limits { max_rows: 8, max_iterations: 20, max_work: 4000 };
    let mut seeds = vec![];
    for (rows, dtype, params) in [
        (2, safetensors::Dtype::F32, r#"{"attack":"dapgd","iterations":5,"divergence":"js","js_samples":10}"#),
        (1, safetensors::Dtype::F64, r#"{"attack":"pgd","iterations":4,"norm":"l2","epsilon":0.5,"include_actions":true}"#),
        (3, safetensors::Dtype::F32, r#"{"attack":"fgsm","obs_low":-1,"obs_high":1}"#),
    ] {
        let values: Vec<f64> = (0..rows * 60).map(|i| (i as f64 * 0.37).sin()).collect();
        let bytes: Vec<u8> = match dtype {
            safetensors::Dtype::F32 => values.iter().flat_map(|v| (*v as f32).to_le_bytes()).collect(),
            _ => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        };
        let view = TensorView::new(dtype, vec![rows, 60], &bytes).unwrap();
        let meta: std::collections::HashMap<String, String> = [("request".to_string(), params.to_string())].into();
        seeds.push(safetensors::serialize([("observations", view)], Some(meta)).unwrap());
    }
    let check = |input: &[u8]| {
        let req = match rlattack::api::binary::decode_attack_request(input) {
            Ok(req) => req,
            Err(e) => {
                assert_not_a_bug(&e);
                return false;
            }
        };
        let never = || false;
        match rlattack::api::run_attack_request(&policy, &req, &limits, 1, &never) {
            Ok(resp) => {
                assert_eq!(resp.adversarial_observations.len(), req.observations.len());
                rlattack::api::binary::encode_attack_response(resp).expect("an answer encodes");
                true
            }
            Err(e) => {
                assert_not_a_bug(&e);
                false
            }
        }
    };
    fuzz("request-safetensors", seeds, &plain_mutant, &check);
}
