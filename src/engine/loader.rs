//! Policy files: rlattack's safetensors format (OmniSafe's tensor names plus a metadata header),
//! OmniSafe `.pt` checkpoints and Stable-Baselines3 PPO `policy.pth` files.
//!
//! Every error names the tensor that is missing or the shape that is wrong; candle's own error
//! text (which can carry a backtrace) never reaches the caller.

use super::model::{Activation, Dense, Head, LogStd, Normalizer, PolicyModel, Provenance};
use crate::error::{Error, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The `format` metadata value of files this crate writes.
pub const FORMAT_V1: &str = "rlattack-policy-v1";

/// Named f32 tensors: name → (shape, values).
pub type TensorMap = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// Loads a policy file of any supported format, detected from its content.
pub fn load_policy_file(path: &Path) -> Result<PolicyModel> {
    let bytes = std::fs::read(path)
        .map_err(|e| Error::format(format!("cannot read {}: {}", path.display(), e.kind())))?;
    if is_zip(&bytes) {
        return load_pth(path);
    }
    load_safetensors(&bytes)
}

/// Loads a policy from bytes (an upload). PyTorch zips go through a private temporary file,
/// because candle's pickle reader works on paths.
pub fn load_policy_bytes(bytes: &[u8]) -> Result<PolicyModel> {
    if !is_zip(bytes) {
        return load_safetensors(bytes);
    }
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let path = std::env::temp_dir().join(format!("rlattack-upload-{}-{n}.pth", std::process::id()));
    // create_new: never follow or reuse something already at that path.
    let staged = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&path)
        .and_then(|mut f| std::io::Write::write_all(&mut f, bytes));
    staged.map_err(|e| Error::internal(format!("cannot stage upload: {}", e.kind())))?;
    let result = load_pth(&path);
    let _ = std::fs::remove_file(&path);
    result
}

fn is_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04")
}

/// rlattack / OmniSafe-named safetensors, with or without the metadata header.
pub fn load_safetensors(bytes: &[u8]) -> Result<PolicyModel> {
    use safetensors::{Dtype, SafeTensors};
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::format(format!("not a safetensors file or a PyTorch zip checkpoint ({e})")))?;
    let metadata: BTreeMap<String, String> =
        meta.metadata().clone().unwrap_or_default().into_iter().collect();
    let st = SafeTensors::deserialize(bytes).map_err(|e| Error::format(format!("invalid safetensors file ({e})")))?;
    let mut tensors = TensorMap::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            Dtype::F64 => data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
            other => {
                return Err(Error::format(format!("tensor `{name}` has dtype {other:?}; only F32 and F64 are supported")))
            }
        };
        tensors.insert(name, (view.shape().to_vec(), values));
    }
    let source = if metadata.is_empty() { "safetensors" } else { "rlattack-safetensors" };
    from_named(&tensors, "mean.", "log_std", "obs_normalizer._", &metadata, source)
}

fn pth_tensors(path: &Path, key: Option<&str>) -> Result<Option<TensorMap>> {
    use candle_core::pickle::PthTensors;
    let pth = match PthTensors::new(path, key) {
        Ok(p) => p,
        Err(_) if key.is_some() => return Ok(None),
        Err(e) => {
            let first = e.to_string().lines().next().unwrap_or("").to_string();
            return Err(Error::format(format!("cannot read the PyTorch checkpoint ({first})")));
        }
    };
    let mut out = TensorMap::new();
    for name in pth.tensor_infos().keys() {
        let bad = |what: &str| Error::format(format!("tensor `{name}` cannot be read ({what})"));
        let t = pth.get(name).map_err(|_| bad("unsupported layout or storage"))?.ok_or_else(|| bad("missing data"))?;
        let shape = t.dims().to_vec();
        let values = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|_| bad("not convertible to f32"))?;
        out.insert(name.clone(), (shape, values));
    }
    Ok(Some(out))
}

/// OmniSafe checkpoints (`{"pi": ..., "obs_normalizer": ...}`), bare OmniSafe actor state dicts
/// and SB3 PPO `policy.pth` files.
pub fn load_pth(path: &Path) -> Result<PolicyModel> {
    let meta = BTreeMap::new();
    if let Some(pi) = pth_tensors(path, Some("pi"))?.filter(|t| !t.is_empty()) {
        let mut all = TensorMap::new();
        for (k, v) in pi {
            all.insert(format!("pi.{k}"), v);
        }
        let mut meta = meta;
        if let Some(norm) = pth_tensors(path, Some("obs_normalizer"))? {
            if let Some((_, clip)) = norm.get("_clip") {
                if let Some(c) = clip.first() {
                    meta.insert("obs_clip".into(), c.to_string());
                }
            }
            for (k, v) in norm {
                all.insert(format!("obs_normalizer.{k}"), v);
            }
        }
        return from_named(&all, "pi.mean.", "pi.log_std", "obs_normalizer._", &meta, "omnisafe-pt");
    }
    let flat = pth_tensors(path, None)?.unwrap_or_default();
    if flat.keys().any(|k| k.starts_with("mlp_extractor.") || k.starts_with("action_net.")) {
        return from_sb3(&flat);
    }
    if flat.keys().any(|k| k.starts_with("mean.")) {
        return from_named(&flat, "mean.", "log_std", "obs_normalizer._", &meta, "omnisafe-pt");
    }
    let mut names: Vec<&String> = flat.keys().collect();
    names.sort();
    Err(Error::format(format!(
        "the checkpoint holds neither an OmniSafe actor (`pi` with `mean.*`) nor an SB3 policy \
         (`mlp_extractor.policy_net.*`, `action_net.*`); tensors found: {}",
        if names.is_empty() { "none".to_string() } else { names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ") }
    )))
}

fn get<'a>(t: &'a TensorMap, name: &str) -> Result<&'a (Vec<usize>, Vec<f32>)> {
    t.get(name).ok_or_else(|| Error::format(format!("missing tensor `{name}`")))
}

fn expect_shape(name: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got != want {
        return Err(Error::format(format!("tensor `{name}` has shape {got:?}, expected {want:?}")));
    }
    Ok(())
}

/// A Linear layer `prefix{weight,bias}`; `in_dim` is what the previous layer produces.
fn linear(t: &TensorMap, prefix: &str, in_dim: Option<usize>) -> Result<Dense> {
    let wn = format!("{prefix}weight");
    let bn = format!("{prefix}bias");
    let (ws, wv) = get(t, &wn)?;
    if ws.len() != 2 {
        return Err(Error::format(format!("tensor `{wn}` has shape {ws:?}, expected a 2-D [out, in] weight")));
    }
    if let Some(i) = in_dim {
        if ws[1] != i {
            return Err(Error::format(format!(
                "tensor `{wn}` has shape {ws:?}, expected [{}, {i}] (its input must match the previous layer's {i} outputs)",
                ws[0]
            )));
        }
    }
    let (bs, bv) = get(t, &bn)?;
    expect_shape(&bn, bs, &[ws[0]])?;
    Dense::new(ws[1], ws[0], wv.clone(), bv.clone())
}

fn layer_indices(t: &TensorMap, prefix: &str) -> Result<Vec<usize>> {
    let mut idx: Vec<usize> = Vec::new();
    for k in t.keys() {
        if let Some(rest) = k.strip_prefix(prefix) {
            let n = rest.split('.').next().unwrap_or("");
            match n.parse::<usize>() {
                Ok(i) => idx.push(i),
                Err(_) => return Err(Error::format(format!("unexpected tensor `{k}` (expected `{prefix}<index>.weight`)"))),
            }
        }
    }
    idx.sort_unstable();
    idx.dedup();
    if idx.is_empty() {
        return Err(Error::format(format!("missing tensor `{prefix}0.weight` (no mean-network layers found)")));
    }
    Ok(idx)
}

fn parse_meta_bool(meta: &BTreeMap<String, String>, key: &str) -> Result<bool> {
    match meta.get(key).map(|s| s.as_str()) {
        None | Some("false") => Ok(false),
        Some("true") => Ok(true),
        Some(other) => Err(Error::format(format!("metadata `{key}` must be true or false, got {other:?}"))),
    }
}

fn parse_meta_vec(meta: &BTreeMap<String, String>, key: &str) -> Result<Option<Vec<f32>>> {
    match meta.get(key) {
        None => Ok(None),
        Some(s) => serde_json::from_str::<Vec<f32>>(s)
            .map(Some)
            .map_err(|_| Error::format(format!("metadata `{key}` must be a JSON array of numbers, got {s:?}"))),
    }
}

/// Builds a model from OmniSafe-style names under the given prefixes.
fn from_named(
    t: &TensorMap,
    mean_prefix: &str,
    log_std_name: &str,
    norm_prefix: &str,
    meta: &BTreeMap<String, String>,
    source: &str,
) -> Result<PolicyModel> {
    if let Some(f) = meta.get("format") {
        if f != FORMAT_V1 {
            return Err(Error::format(format!("metadata `format` is {f:?}; this build reads {FORMAT_V1:?}")));
        }
    }
    let activation = match meta.get("activation").map(|s| s.as_str()) {
        None | Some("tanh") => Activation::Tanh,
        Some("relu") => Activation::Relu,
        Some(other) => return Err(Error::format(format!("metadata `activation` must be tanh or relu, got {other:?}"))),
    };
    let mut layers = Vec::new();
    let mut prev: Option<usize> = None;
    for i in layer_indices(t, mean_prefix)? {
        let l = linear(t, &format!("{mean_prefix}{i}."), prev)?;
        prev = Some(l.out_dim);
        layers.push(l);
    }
    let act = layers.last().unwrap().out_dim;
    let last_hidden = layers.last().unwrap().in_dim;
    let has_vec = t.contains_key(log_std_name);
    let has_head = t.contains_key(&format!("{log_std_name}.weight")) || t.contains_key(&format!("{log_std_name}.bias"));
    let distribution = match meta.get("distribution").map(|s| s.as_str()) {
        Some("gaussian") => "gaussian",
        Some("categorical") => "categorical",
        None if has_vec || has_head => "gaussian",
        None => "categorical",
        Some(other) => {
            return Err(Error::format(format!("metadata `distribution` must be gaussian or categorical, got {other:?}")))
        }
    };
    let head = if distribution == "gaussian" {
        let log_std = if has_head {
            let d = linear(t, &format!("{log_std_name}."), Some(last_hidden))?;
            expect_shape(&format!("{log_std_name}.weight"), &[d.out_dim, d.in_dim], &[act, last_hidden])?;
            LogStd::StateDependent(d)
        } else if has_vec {
            let (s, v) = get(t, log_std_name)?;
            expect_shape(log_std_name, s, &[act])?;
            LogStd::StateIndependent(v.clone())
        } else {
            return Err(Error::format(format!(
                "missing tensor `{log_std_name}` (or `{log_std_name}.weight` and `{log_std_name}.bias`) for a gaussian policy"
            )));
        };
        let low = parse_meta_vec(meta, "action_low")?;
        let high = parse_meta_vec(meta, "action_high")?;
        let action_bounds = match (low, high) {
            (Some(l), Some(h)) => Some((l, h)),
            (None, None) => None,
            _ => return Err(Error::format("metadata needs both `action_low` and `action_high`, or neither")),
        };
        Head::Gaussian { log_std, squash: parse_meta_bool(meta, "squash")?, action_bounds }
    } else {
        if has_vec || has_head {
            return Err(Error::format(format!("a categorical policy has no `{log_std_name}` tensor")));
        }
        Head::Categorical
    };
    let (mean_name, std_name) = (format!("{norm_prefix}mean"), format!("{norm_prefix}std"));
    let normalizer = match (t.get(&mean_name), t.get(&std_name)) {
        (None, None) => None,
        (Some(_), None) => return Err(Error::format(format!("missing tensor `{std_name}` (normalizer has a mean but no std)"))),
        (None, Some(_)) => return Err(Error::format(format!("missing tensor `{mean_name}` (normalizer has a std but no mean)"))),
        (Some((ms, mv)), Some((ss, sv))) => {
            let d = layers[0].in_dim;
            expect_shape(&mean_name, ms, &[d])?;
            expect_shape(&std_name, ss, &[d])?;
            let clip = match meta.get("obs_clip") {
                None => None,
                Some(s) => Some(s.parse::<f32>().map_err(|_| Error::format(format!("metadata `obs_clip` must be a number, got {s:?}")))?),
            };
            Some(Normalizer { mean: mv.clone(), std: sv.clone(), clip })
        }
    };
    // Structural keys live in the model itself; keep the free-form rest (task, algorithm, ...).
    let mut metadata = meta.clone();
    for key in ["format", "distribution", "activation", "squash", "action_low", "action_high", "obs_clip"] {
        metadata.remove(key);
    }
    let model = PolicyModel {
        layers,
        activation,
        head,
        normalizer,
        provenance: Provenance { source_format: source.to_string(), metadata },
    };
    model.validate()?;
    Ok(model)
}

fn from_sb3(t: &TensorMap) -> Result<PolicyModel> {
    let mut layers = Vec::new();
    let mut prev = None;
    if t.keys().any(|k| k.starts_with("mlp_extractor.policy_net.")) {
        for i in layer_indices(t, "mlp_extractor.policy_net.")? {
            let l = linear(t, &format!("mlp_extractor.policy_net.{i}."), prev)?;
            prev = Some(l.out_dim);
            layers.push(l);
        }
    }
    layers.push(linear(t, "action_net.", prev)?);
    let head = match t.get("log_std") {
        Some((s, v)) => {
            expect_shape("log_std", s, &[layers.last().unwrap().out_dim])?;
            Head::Gaussian { log_std: LogStd::StateIndependent(v.clone()), squash: false, action_bounds: None }
        }
        None => Head::Categorical,
    };
    let mut metadata = BTreeMap::new();
    metadata.insert("activation_assumed".into(), "tanh (SB3 PPO default)".into());
    let model = PolicyModel {
        layers,
        activation: Activation::Tanh,
        head,
        normalizer: None,
        provenance: Provenance { source_format: "sb3-pth".into(), metadata },
    };
    model.validate()?;
    Ok(model)
}

/// Writes a model in rlattack's safetensors format. `extra` metadata (task, algorithm, steps, ...)
/// is stored beside the structural keys.
pub fn to_safetensors(model: &PolicyModel, extra: &BTreeMap<String, String>) -> Result<Vec<u8>> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    for (i, l) in model.layers.iter().enumerate() {
        named.push((format!("mean.{}.weight", 2 * i), vec![l.out_dim, l.in_dim], bytes(&l.weight)));
        named.push((format!("mean.{}.bias", 2 * i), vec![l.out_dim], bytes(&l.bias)));
    }
    let mut meta: HashMap<String, String> = extra.clone().into_iter().collect();
    meta.insert("format".into(), FORMAT_V1.into());
    meta.insert("activation".into(), model.activation.name().into());
    match &model.head {
        Head::Gaussian { log_std, squash, action_bounds } => {
            meta.insert("distribution".into(), "gaussian".into());
            meta.insert("squash".into(), squash.to_string());
            match log_std {
                LogStd::StateIndependent(v) => named.push(("log_std".into(), vec![v.len()], bytes(v))),
                LogStd::StateDependent(d) => {
                    named.push(("log_std.weight".into(), vec![d.out_dim, d.in_dim], bytes(&d.weight)));
                    named.push(("log_std.bias".into(), vec![d.out_dim], bytes(&d.bias)));
                }
            }
            if let Some((lo, hi)) = action_bounds {
                meta.insert("action_low".into(), serde_json::to_string(lo).unwrap());
                meta.insert("action_high".into(), serde_json::to_string(hi).unwrap());
            }
        }
        Head::Categorical => {
            meta.insert("distribution".into(), "categorical".into());
        }
    }
    if let Some(n) = &model.normalizer {
        named.push(("obs_normalizer._mean".into(), vec![n.mean.len()], bytes(&n.mean)));
        named.push(("obs_normalizer._std".into(), vec![n.std.len()], bytes(&n.std)));
        if let Some(c) = n.clip {
            meta.insert("obs_clip".into(), c.to_string());
        }
    }
    let views: Vec<(String, TensorView)> = named
        .iter()
        .map(|(n, s, b)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).expect("consistent tensor")))
        .collect();
    safetensors::serialize(views, Some(meta)).map_err(|e| Error::internal(format!("safetensors: {e}")))
}
