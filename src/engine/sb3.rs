//! Stable-Baselines3 files: the `model.save()` zip (PPO, A2C, SAC), a bare `policy.pth`, and
//! `VecNormalize.save()` statistics.
//!
//! The zip holds `data` (JSON: the policy class, `policy_kwargs`, the observation and action
//! spaces, `use_sde`, ...) and `policy.pth` (a torch checkpoint of the policy's state dict). What a
//! policy is comes from both: the layers from the tensors, the activation, the action bounds and
//! the squash from `data`. What this reader does not support (gSDE, CNN or dict observations,
//! TD3/DDPG's deterministic actor, DQN, multi-discrete actions) is refused with a message saying so.
//!
//! SB3 semantics kept: PPO/A2C (`ActorCriticPolicy`) act with `action_net(mlp_extractor.policy_net(obs))`
//! and a state-independent `log_std`, Box actions clipped to the space; SAC's actor is
//! `mu(latent_pi(obs))` with a state-dependent `log_std` head clamped to [-20, 2], tanh-squashed and
//! scaled to the space; `VecNormalize` maps `obs` to `clip((obs - mean) / sqrt(var + epsilon), ±clip_obs)`.
//! Its pickles are read at protocols 2 to 5 (numpy arrays as `_reconstruct` + state, `_frombuffer`,
//! protocol 2's `_codecs.encode` bytes).

use super::model::{Activation, Dense, Head, LogStd, LogStdClamp, Normalizer, PolicyModel, Provenance};
use super::pickle::{self, Node, Pickle, V};
use super::tensors::{self, LoadLimits, TensorMap};
use super::torchfile;
use super::zipread::Archive;
use crate::error::{Error, Result};
use serde_json::Value;
use std::collections::BTreeMap;

/// Largest `data` member read (it is JSON with a few base64 blobs; SB3 writes tens of KB).
const MAX_DATA_BYTES: usize = 16 << 20;
/// Largest action-space dimension read from `data` (checked before its bounds are expanded).
const MAX_SPACE_DIM: usize = 65_536;

/// An SB3 zip: a `data` member and a `policy.pth` member.
pub fn is_sb3_zip(archive: &Archive<'_>) -> bool {
    archive.get("data").is_some() && archive.get("policy.pth").is_some()
}

/// Which policy class the tensors and `data` describe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Family {
    /// PPO, A2C: `mlp_extractor.policy_net.*` + `action_net` (+ `log_std`).
    ActorCritic,
    /// SAC: `actor.latent_pi.*` + `actor.mu` + `actor.log_std`.
    Sac,
}

fn unsupported(what: impl std::fmt::Display) -> Error {
    Error::policy_format(format!("this SB3 model is not supported: {what}"))
}

fn family_of(names: &[&str], data: Option<&Value>) -> Result<Family> {
    let module = data.and_then(|d| d["policy_class"]["__module__"].as_str()).unwrap_or("");
    let has = |p: &str| names.iter().any(|n| n.starts_with(p));
    if module.contains("td3") || module.contains("ddpg") || (has("actor.mu.") && !has("actor.log_std")) {
        return Err(unsupported("TD3/DDPG's actor is deterministic (no action distribution to attack with DAPGD)"));
    }
    if module.contains("dqn") || has("q_net.") {
        return Err(unsupported("DQN has no policy network (a Q-network); only PPO, A2C and SAC policies are read"));
    }
    if has("features_extractor.cnn") || has("pi_features_extractor.cnn") || has("actor.features_extractor.cnn") {
        return Err(unsupported("a CNN feature extractor (image observations); only MLP policies are read"));
    }
    if has("features_extractor.extractors") || has("pi_features_extractor.extractors") {
        return Err(unsupported("a dict-observation (MultiInput) policy; only flat Box observations are read"));
    }
    if has("actor.latent_pi.") || module.contains("sac") {
        return Ok(Family::Sac);
    }
    if has("mlp_extractor.") || has("action_net.") {
        return Ok(Family::ActorCritic);
    }
    let mut shown: Vec<&str> = names.to_vec();
    shown.sort();
    shown.truncate(30);
    Err(Error::policy_format(format!(
        "the SB3 policy holds neither an ActorCriticPolicy (`mlp_extractor.policy_net.*`, `action_net.*`) nor a SAC actor \
         (`actor.latent_pi.*`, `actor.mu.*`, `actor.log_std.*`); tensors found: {}",
        if shown.is_empty() { "none".into() } else { shown.join(", ") }
    )))
}

/// SB3's default activation per family, and what to call it.
fn default_activation(f: Family) -> (Activation, &'static str) {
    match f {
        Family::ActorCritic => (Activation::Tanh, "tanh, ActorCriticPolicy's default (PPO, A2C)"),
        Family::Sac => (Activation::Relu, "relu, SAC's default"),
    }
}

/// `"<class 'torch.nn.modules.activation.ReLU'>"` → relu.
fn parse_activation_class(s: &str) -> Result<Activation> {
    let name = s.trim_end_matches("'>").rsplit('.').next().unwrap_or(s);
    match name {
        "Tanh" => Ok(Activation::Tanh),
        "ReLU" => Ok(Activation::Relu),
        other => Err(unsupported(format!("activation_fn {other} (only Tanh and ReLU are implemented)"))),
    }
}

/// The activation `data` records, or SB3's default when `policy_kwargs` names none.
fn activation_of(data: &Value, f: Family) -> Result<(Activation, String)> {
    match data["policy_kwargs"]["activation_fn"].as_str() {
        Some(s) => Ok((parse_activation_class(s)?, format!("recorded: data policy_kwargs.activation_fn = {s}"))),
        None => {
            let (a, what) = default_activation(f);
            Ok((a, format!("recorded: data policy_kwargs sets no activation_fn, so SB3 uses {what}")))
        }
    }
}

/// A numpy array printed by `str()` (`"[-1.  2.5]"`), or one number; `inf` allowed.
fn parse_numpy_str(s: &str, n: usize) -> Option<Vec<f32>> {
    if s.contains("...") {
        return None;
    }
    let inner = s.trim().trim_start_matches('[').trim_end_matches(']');
    let v: Option<Vec<f32>> = inner.split_whitespace().map(|t| t.trim_end_matches(',').parse::<f32>().ok()).collect();
    let v = v?;
    match v.len() {
        1 => Some(vec![v[0]; n]),
        k if k == n => Some(v),
        _ => None,
    }
}

/// The space's `_shape` (JSON list).
fn shape_of(space: &Value) -> Option<Vec<usize>> {
    space["_shape"].as_array()?.iter().map(|d| d.as_u64().map(|d| d as usize)).collect()
}

fn space_type(space: &Value) -> &str {
    space[":type:"].as_str().unwrap_or("")
}

/// The action space: Box bounds, or the number of discrete actions.
enum Actions {
    Box { dim: usize, low: Vec<f32>, high: Vec<f32> },
    Discrete(usize),
}

fn actions_of(data: &Value) -> Result<Option<Actions>> {
    let space = &data["action_space"];
    if space.is_null() {
        return Ok(None);
    }
    let t = space_type(space);
    if t.contains("Discrete") && !t.contains("Multi") {
        let n = space["n"].as_u64().or_else(|| space["n"].as_str().and_then(|s| s.trim().parse().ok()));
        return n
            .map(|n| Some(Actions::Discrete(n as usize)))
            .ok_or_else(|| Error::policy_format("data action_space (Discrete) has no readable `n`"));
    }
    if t.contains("Box") {
        let shape = shape_of(space).ok_or_else(|| Error::policy_format("data action_space (Box) has no `_shape`"))?;
        if shape.len() != 1 {
            return Err(unsupported(format!("a Box action space of shape {shape:?} (only 1-D)")));
        }
        let dim = shape[0];
        if dim == 0 || dim > MAX_SPACE_DIM {
            return Err(unsupported(format!("a Box action space of {dim} dimensions (at most {MAX_SPACE_DIM})")));
        }
        let read = |key: &str, repr: &str| {
            space[repr].as_str().and_then(|s| parse_numpy_str(s, dim)).or_else(|| space[key].as_str().and_then(|s| parse_numpy_str(s, dim)))
        };
        let (low, high) = match (read("low", "low_repr"), read("high", "high_repr")) {
            (Some(l), Some(h)) => (l, h),
            _ => return Err(Error::policy_format("data action_space (Box): cannot read `low`/`high`")),
        };
        return Ok(Some(Actions::Box { dim, low, high }));
    }
    Err(unsupported(format!("action space {t} (only Box and Discrete)")))
}

fn check_observation_space(data: &Value) -> Result<Option<usize>> {
    let space = &data["observation_space"];
    if space.is_null() {
        return Ok(None);
    }
    let t = space_type(space);
    if t.contains("Dict") {
        return Err(unsupported("a Dict observation space"));
    }
    if t.contains("Discrete") || t.contains("MultiBinary") {
        return Err(unsupported(format!("observation space {t} (SB3 one-hot encodes it; only Box is read)")));
    }
    let shape = shape_of(space).ok_or_else(|| Error::policy_format("data observation_space has no `_shape`"))?;
    if shape.len() != 1 {
        return Err(unsupported(format!("observations of shape {shape:?} (images or stacks); only 1-D Box observations")));
    }
    Ok(Some(shape[0]))
}

/// Reads an SB3 `model.save()` zip.
pub fn load_zip(archive: &Archive<'_>, limits: &LoadLimits) -> Result<PolicyModel> {
    let data_bytes = archive.get("data").expect("checked by is_sb3_zip");
    if data_bytes.len() > MAX_DATA_BYTES {
        return Err(Error::policy_format(format!("the SB3 zip's `data` is {} bytes; at most {MAX_DATA_BYTES} are read", data_bytes.len())));
    }
    let data: Value = serde_json::from_slice(data_bytes).map_err(|e| Error::policy_format(format!("the SB3 zip's `data` is not JSON ({e})")))?;
    if data["use_sde"].as_bool() == Some(true) {
        return Err(unsupported("gSDE exploration (use_sde=True): its noise depends on a learned feature matrix; train with use_sde=False"));
    }
    if data["policy_kwargs"]["squash_output"].as_bool() == Some(true) && data["policy_kwargs"]["use_sde"].as_bool() != Some(false) {
        return Err(unsupported("squash_output=True (used with gSDE)"));
    }
    let obs_dim = check_observation_space(&data)?;
    let pth = archive.get("policy.pth").expect("checked by is_sb3_zip");
    let ckpt = torchfile::read_checkpoint(pth)?;
    let names: Vec<&str> = ckpt.tensors.iter().map(|(n, _)| n.as_str()).collect();
    let family = family_of(&names, Some(&data))?;
    let (activation, activation_source) = activation_of(&data, family)?;
    let tensors = actor_tensors(&ckpt, family, limits)?;
    let actions = actions_of(&data)?;
    let mut model = build(&tensors, family, activation, &activation_source, actions.as_ref(), "sb3-zip")?;
    if let Some(d) = obs_dim {
        if model.obs_dim() != d {
            return Err(Error::policy_format(format!("the policy takes {} inputs but data observation_space has shape [{d}]", model.obs_dim())));
        }
    }
    if let Some(v) = data["policy_class"]["__module__"].as_str() {
        model.provenance.metadata.insert("sb3_policy_module".into(), v.into());
    }
    if let Some(v) = archive.get("_stable_baselines3_version") {
        model.provenance.metadata.insert("sb3_version".into(), String::from_utf8_lossy(v).trim().chars().take(32).collect());
    }
    Ok(model)
}

/// A bare `policy.pth` (state dict only): the activation is not recorded, so SB3's default is
/// assumed and said so; no action bounds.
pub fn load_bare(ckpt: &torchfile::Checkpoint<'_>, limits: &LoadLimits) -> Result<PolicyModel> {
    let names: Vec<&str> = ckpt.tensors.iter().map(|(n, _)| n.as_str()).collect();
    let family = family_of(&names, None)?;
    let (activation, what) = default_activation(family);
    let source = format!("assumed: a bare policy.pth does not record it; {what} (override it, or load the model.save() zip, which records it)");
    let tensors = actor_tensors(ckpt, family, limits)?;
    build(&tensors, family, activation, &source, None, "sb3-pth")
}

/// Whether a checkpoint's tensor names are an SB3 policy's.
pub fn looks_like_sb3(names: &[&str]) -> bool {
    names
        .iter()
        .any(|n| n.starts_with("mlp_extractor.") || n.starts_with("action_net.") || n.starts_with("actor.latent_pi.") || n.starts_with("actor.mu."))
}

/// Checks the actor's declared shapes against the limits, then copies them out.
fn actor_tensors(ckpt: &torchfile::Checkpoint<'_>, family: Family, limits: &LoadLimits) -> Result<TensorMap> {
    let keep = |n: &str| match family {
        Family::ActorCritic => n.starts_with("mlp_extractor.policy_net.") || n.starts_with("action_net.") || n == "log_std",
        Family::Sac => n.starts_with("actor.latent_pi.") || n.starts_with("actor.mu.") || n.starts_with("actor.log_std."),
    };
    limits.check_declared(ckpt.tensors.iter().filter(|(n, _)| keep(n)).map(|(n, d)| (n.as_str(), d.shape.as_slice())))?;
    let mut out = TensorMap::new();
    for (name, decl) in &ckpt.tensors {
        if keep(name) {
            out.insert(name.clone(), (decl.shape.clone(), decl.values(name)?));
        }
    }
    Ok(out)
}

fn build(
    t: &TensorMap,
    family: Family,
    activation: Activation,
    activation_source: &str,
    actions: Option<&Actions>,
    source_format: &str,
) -> Result<PolicyModel> {
    let (trunk, out, log_std_prefix) = match family {
        Family::ActorCritic => ("mlp_extractor.policy_net.", "action_net.", None),
        Family::Sac => ("actor.latent_pi.", "actor.mu.", Some("actor.log_std.")),
    };
    let mut layers = tensors::linear_chain(t, trunk, true)?;
    let prev = layers.last().map(|l: &Dense| l.out_dim);
    layers.push(tensors::linear(t, out, prev)?);
    let act = layers.last().unwrap().out_dim;
    let last_hidden = layers.last().unwrap().in_dim;
    let head = match (family, actions) {
        (Family::ActorCritic, Some(Actions::Discrete(n))) => {
            if t.contains_key("log_std") {
                return Err(Error::policy_format("a Discrete action space with a `log_std` tensor"));
            }
            if *n != act {
                return Err(Error::policy_format(format!("action_net has {act} outputs but the Discrete action space has {n} actions")));
            }
            Head::Categorical
        }
        (Family::ActorCritic, _) => match t.get("log_std") {
            Some((s, v)) => {
                tensors::expect_shape("log_std", s, &[act])?;
                let bounds = match actions {
                    Some(Actions::Box { dim, low, high }) => {
                        if *dim != act {
                            return Err(Error::policy_format(format!("action_net has {act} outputs but the action space has shape [{dim}]")));
                        }
                        // SB3 clips a Box action into the space, dimension by dimension; an
                        // infinite bound clips nothing, which ±f32::MAX does too while keeping the
                        // bounds finite (and JSON numbers).
                        let finite = |v: &[f32]| v.iter().map(|x| x.clamp(-f32::MAX, f32::MAX)).collect::<Vec<f32>>();
                        let unbounded = low.iter().chain(high).all(|v| !v.is_finite());
                        (!unbounded).then(|| (finite(low), finite(high)))
                    }
                    _ => None,
                };
                Head::Gaussian { log_std: LogStd::StateIndependent(v.clone()), squash: false, action_bounds: bounds }
            }
            None if actions.is_none() => Head::Categorical,
            None => return Err(Error::policy_format("missing tensor `log_std` for a Box action space")),
        },
        (Family::Sac, actions) => {
            let prefix = log_std_prefix.unwrap();
            let head = tensors::linear(t, prefix, Some(last_hidden))?;
            tensors::expect_shape(&format!("{prefix}weight"), &[head.out_dim, head.in_dim], &[act, last_hidden])?;
            let bounds = match actions {
                Some(Actions::Box { dim, low, high }) => {
                    if *dim != act {
                        return Err(Error::policy_format(format!("actor.mu has {act} outputs but the action space has shape [{dim}]")));
                    }
                    if !low.iter().chain(high).all(|v| v.is_finite()) {
                        return Err(unsupported("SAC with an unbounded action space"));
                    }
                    Some((low.clone(), high.clone()))
                }
                Some(Actions::Discrete(_)) => return Err(unsupported("SAC with a Discrete action space")),
                // A bare actor: SB3 squashes into [-1, 1] before scaling to the (unknown) space.
                None => None,
            };
            // SB3's SAC actor clamps log σ to [-20, 2] (LOG_STD_MIN/MAX in sb3's sac/policies.py).
            Head::Gaussian { log_std: LogStd::StateDependent { head, clamp: Some(LogStdClamp::SAC) }, squash: true, action_bounds: bounds }
        }
    };
    let mut metadata = BTreeMap::new();
    metadata.insert(
        "algorithm_family".into(),
        match family {
            Family::ActorCritic => "ppo/a2c",
            Family::Sac => "sac",
        }
        .into(),
    );
    let model = PolicyModel {
        layers,
        activation,
        head,
        normalizer: None,
        provenance: Provenance { source_format: source_format.into(), activation_source: activation_source.into(), metadata },
    };
    model.validate()?;
    Ok(model)
}

// ---------------------------------------------------------------------------------------------
// VecNormalize

fn vn_err(what: impl std::fmt::Display) -> Error {
    Error::policy_format(format!("VecNormalize statistics: {what}"))
}

/// The object a `NEWOBJ`/`REDUCE` + `BUILD` restores: its state dict.
fn state_of(pk: &Pickle, v: V) -> Option<V> {
    match pk.node(v) {
        Some(Node::Call { state: Some(s), .. }) => Some(*s),
        Some(Node::Dict(_)) => Some(v),
        _ => None,
    }
}

fn float(pk: &Pickle, v: V) -> Option<f64> {
    match v {
        V::Float(f) => Some(f),
        V::Int(i) => Some(i as f64),
        _ => pk.node(v).and_then(|_| numpy_array(pk, v).ok()).and_then(|a| (a.len() == 1).then(|| a[0])),
    }
}

/// A numpy dtype call record → (kind, item size, little-endian).
fn dtype_of(pk: &Pickle, v: V) -> Result<(char, usize, bool)> {
    let Some(Node::Call { func, args, state }) = pk.node(v) else { return Err(vn_err("an array without a dtype")) };
    match pk.global(*func) {
        Some((m, "dtype")) if m.starts_with("numpy") => {}
        _ => return Err(vn_err("an array whose dtype is not numpy.dtype")),
    }
    let code = pk.seq(*args).and_then(|a| a.first()).and_then(|c| pk.str(*c)).ok_or_else(|| vn_err("a dtype without its code"))?;
    let mut chars = code.chars();
    let kind = chars.next().ok_or_else(|| vn_err("an empty dtype code"))?;
    let size: usize = chars.as_str().parse().map_err(|_| vn_err(format!("dtype {code:?}")))?;
    if !matches!((kind, size), ('f', 4 | 8) | ('i', 8)) {
        return Err(vn_err(format!("arrays of dtype {code:?} are not read (float32/float64 only)")));
    }
    let order = state.and_then(|s| pk.seq(s)).and_then(|s| s.get(1)).and_then(|o| pk.str(*o)).unwrap_or("<");
    Ok((kind, size, order != ">"))
}

fn decode(kind: char, size: usize, little: bool, raw: &[u8]) -> Result<Vec<f64>> {
    let chunks = raw.chunks_exact(size);
    let word = |c: &[u8]| -> [u8; 8] {
        let mut b = [0u8; 8];
        if little {
            b[..size].copy_from_slice(c);
        } else {
            for (i, x) in c.iter().rev().enumerate() {
                b[i] = *x;
            }
        }
        b
    };
    Ok(match (kind, size) {
        ('f', 8) => chunks.map(|c| f64::from_le_bytes(word(c))).collect(),
        ('f', 4) => chunks.map(|c| f32::from_le_bytes(word(c)[..4].try_into().unwrap()) as f64).collect(),
        ('i', 8) => chunks.map(|c| i64::from_le_bytes(word(c)) as f64).collect(),
        other => return Err(vn_err(format!("arrays of dtype {}{} are not read (float32/float64 only)", other.0, other.1))),
    })
}

/// A numpy array: `_reconstruct` + BUILD `(version, shape, dtype, fortran, bytes)` (protocols 2-4)
/// or `_frombuffer(bytes, dtype, shape, order)` (protocol 5); protocol 2's `_codecs.encode` bytes too.
fn numpy_array(pk: &Pickle, v: V) -> Result<Vec<f64>> {
    let Some(Node::Call { func, args, state }) = pk.node(v) else { return Err(vn_err("expected a numpy array")) };
    let (module, name) = pk.global(*func).ok_or_else(|| vn_err("expected a numpy array"))?;
    if !module.starts_with("numpy") {
        return Err(vn_err(format!("expected a numpy array, found {module}.{name}")));
    }
    let bytes_of = |x: V| -> Option<std::borrow::Cow<'_, [u8]>> {
        match pk.node(x) {
            Some(Node::Bytes(b)) => Some(std::borrow::Cow::Borrowed(b.as_slice())),
            Some(Node::Str(s)) => Some(std::borrow::Cow::Borrowed(s.as_bytes())),
            // Protocol 2 under Python 3 writes bytes as `_codecs.encode(text, "latin1")`.
            Some(Node::Call { func, args, .. }) if pk.global(*func) == Some(("_codecs", "encode")) => {
                let a = pk.seq(*args)?;
                let text = pk.str(*a.first()?)?;
                text.chars().map(|c| u8::try_from(c as u32).ok()).collect::<Option<Vec<u8>>>().map(std::borrow::Cow::Owned)
            }
            _ => None,
        }
    };
    let (raw, dtype, shape) = match name {
        "_reconstruct" => {
            let st = state.and_then(|s| pk.seq(s)).ok_or_else(|| vn_err("an array without its state"))?;
            if st.len() < 5 {
                return Err(vn_err("an array state of the wrong length"));
            }
            (bytes_of(st[4]).ok_or_else(|| vn_err("an array whose data is not bytes"))?, st[2], st[1])
        }
        "_frombuffer" => {
            let a = pk.seq(*args).filter(|a| a.len() >= 3).ok_or_else(|| vn_err("_frombuffer with too few arguments"))?;
            (bytes_of(a[0]).ok_or_else(|| vn_err("an out-of-band buffer (pickle protocol 5 with buffer_callback) cannot be read"))?, a[1], a[2])
        }
        other => return Err(vn_err(format!("expected a numpy array, found {module}.{other}"))),
    };
    let (kind, size, little) = dtype_of(pk, dtype)?;
    let numel = match pk.seq(shape) {
        Some(dims) => dims.iter().try_fold(1i64, |acc, d| pk.int(*d).filter(|d| *d >= 0).and_then(|d| acc.checked_mul(d))),
        None => Some(1),
    };
    let numel = numel.ok_or_else(|| vn_err("an array with a negative or overflowing shape"))?;
    if (raw.len() as u128) != numel as u128 * size as u128 {
        return Err(vn_err(format!("an array declares {numel} elements of {size} bytes but holds {} bytes", raw.len())));
    }
    decode(kind, size, little, &raw)
}

/// Reads `VecNormalize.save()` statistics into the normalizer they define. Nothing in the pickle
/// is executed; only `obs_rms.mean`, `obs_rms.var`, `clip_obs`, `epsilon` and `norm_obs` are read.
pub fn read_vecnormalize(bytes: &[u8]) -> Result<Normalizer> {
    let pk = pickle::read(bytes)?;
    let state = state_of(&pk, pk.root).ok_or_else(|| vn_err("not a pickled VecNormalize object"))?;
    if let Some(Node::Call { func, .. }) = pk.node(pk.root) {
        if let Some((m, n)) = pk.global(*func) {
            if n != "VecNormalize" {
                return Err(vn_err(format!("the pickle holds a {m}.{n}, not a VecNormalize")));
            }
        }
    }
    let field = |key: &str| pk.get(state, key);
    if field("norm_obs") == Some(V::Bool(false)) {
        return Err(vn_err("norm_obs is False: these statistics do not normalize observations"));
    }
    let rms = field("obs_rms").ok_or_else(|| vn_err("no obs_rms"))?;
    if pk.dict(rms).is_some() && pk.get(rms, "mean").is_none() {
        return Err(unsupported("per-key statistics of a Dict observation space"));
    }
    let rms_state = state_of(&pk, rms).ok_or_else(|| vn_err("obs_rms is not a RunningMeanStd"))?;
    let mean = numpy_array(&pk, pk.get(rms_state, "mean").ok_or_else(|| vn_err("obs_rms has no mean"))?)?;
    let var = numpy_array(&pk, pk.get(rms_state, "var").ok_or_else(|| vn_err("obs_rms has no var"))?)?;
    if mean.len() != var.len() || mean.is_empty() {
        return Err(vn_err(format!("obs_rms mean has {} entries and var {}", mean.len(), var.len())));
    }
    let epsilon = field("epsilon").and_then(|v| float(&pk, v)).unwrap_or(1e-8);
    let clip = field("clip_obs").and_then(|v| float(&pk, v));
    if !(epsilon.is_finite() && epsilon >= 0.0) {
        return Err(vn_err(format!("epsilon is {epsilon}")));
    }
    if var.iter().any(|v| !(v.is_finite() && *v >= 0.0)) || mean.iter().any(|m| !m.is_finite()) {
        return Err(vn_err("obs_rms holds a non-finite mean or a negative or non-finite var"));
    }
    let std: Vec<f32> = var.iter().map(|v| (v + epsilon).sqrt() as f32).collect();
    if std.iter().any(|s| !(*s > 0.0 && s.is_finite())) {
        return Err(vn_err("sqrt(var + epsilon) is 0 for some dimension"));
    }
    let mean: Vec<f32> = mean.iter().map(|m| *m as f32).collect();
    // float64 statistics past f32's range become infinite in the policy's arithmetic.
    if mean.iter().chain(&std).any(|v| !v.is_finite()) {
        return Err(vn_err("obs_rms holds a mean or variance beyond float32's range"));
    }
    // The clip by the rule every format shares (+inf: none; 0, negative or NaN: refused).
    let normalizer = Normalizer { mean, std, clip: clip.and_then(super::model::clip_from) };
    normalizer.check().map_err(|e| vn_err(e.to_string()))?;
    Ok(normalizer)
}
