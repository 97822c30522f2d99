//! Policy files: rlattack's safetensors format (OmniSafe's tensor names plus a metadata header),
//! OmniSafe `.pt` checkpoints and Stable-Baselines3 PPO `policy.pth` files.
//!
//! Every error names the tensor that is missing or the shape that is wrong. Nothing in a file is
//! trusted: declared shapes are checked against [`LoadLimits`] and against the bytes really
//! present before anything is allocated for them, PyTorch pickles are read by the bounded
//! `pickle` reader (nothing is executed), and zips are read in memory.

use super::model::{Activation, Head, LogStd, LogStdClamp, Normalizer, PolicyModel, Provenance};
use super::sb3;
use super::tensors::{expect_shape, get, linear, linear_chain};
pub use super::tensors::{resident_bytes, LoadLimits, TensorMap, MAX_LAYERS_CEILING};
use super::torchfile;
use super::zipread::Archive;
use crate::error::{Error, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The `format` metadata value of files this crate writes.
pub const FORMAT_V1: &str = "rlattack-policy-v1";

/// Bytes of a policy's safetensors header (its tensor table and metadata). A few dozen tensors
/// and bounded metadata (action bounds of a few thousand dimensions as JSON) fit with room.
pub const MAX_HEADER_BYTES: u64 = 4 << 20;

/// Loads a policy file of any supported format, detected from its content.
pub fn load_policy_file(path: &Path) -> Result<PolicyModel> {
    load_policy_file_with(path, &LoadLimits::default())
}

/// [`load_policy_file`] under explicit limits.
pub fn load_policy_file_with(path: &Path, limits: &LoadLimits) -> Result<PolicyModel> {
    let bytes = std::fs::read(path).map_err(|e| Error::policy_format(format!("cannot read {}: {}", path.display(), e.kind())))?;
    load_policy_bytes_with(&bytes, limits)
}

/// Loads a policy from bytes (an upload), entirely in memory: no temporary file.
pub fn load_policy_bytes(bytes: &[u8]) -> Result<PolicyModel> {
    load_policy_bytes_with(bytes, &LoadLimits::default())
}

/// [`load_policy_bytes`] under explicit limits.
pub fn load_policy_bytes_with(bytes: &[u8], limits: &LoadLimits) -> Result<PolicyModel> {
    if is_pickle(bytes) {
        return Err(Error::policy_format(
            "a Python pickle, not a policy file (an SB3 `vec_normalize.pkl` is a normalizer: attach it to its policy with \
             `--normalizer`, `serve --normalizer ID=PKL` or `PUT /v1/policies/{id}/normalizer`); policies are safetensors files \
             or PyTorch/SB3 zips",
        ));
    }
    let model = if is_zip(bytes) { load_pth(bytes, limits)? } else { load_safetensors_with(bytes, limits)? };
    limits.check_model(&model)?;
    Ok(model)
}

fn is_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04")
}

/// A pickle of protocol 2 or later starts with the PROTO opcode and its version, then an opcode
/// (never 0). A safetensors file whose header length is 0x0280 (…0x0580) starts the same two bytes,
/// but its length's next bytes are 0 and its JSON header opens at byte 8.
fn is_pickle(bytes: &[u8]) -> bool {
    matches!(bytes, [0x80, 2..=5, op, ..] if *op != 0) && bytes.get(8) != Some(&b'{')
}

/// rlattack / OmniSafe-named safetensors, with or without the metadata header.
pub fn load_safetensors(bytes: &[u8]) -> Result<PolicyModel> {
    load_safetensors_with(bytes, &LoadLimits::default())
}

/// [`load_safetensors`] under explicit limits.
pub fn load_safetensors_with(bytes: &[u8], limits: &LoadLimits) -> Result<PolicyModel> {
    use safetensors::{Dtype, SafeTensors};
    // The header (tensor table and metadata) is JSON parsed into maps: bounded before it is.
    let header = bytes.get(..8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))).unwrap_or(0);
    // (A length past the file's end is not a safetensors file: left to the parser to say so.)
    if header > MAX_HEADER_BYTES && header <= bytes.len() as u64 - 8 {
        return Err(Error::LimitExceeded {
            field: "metadata".into(),
            message: format!("the safetensors header declares {header} bytes; a policy file's header holds at most {MAX_HEADER_BYTES}"),
        });
    }
    let (_, meta) =
        SafeTensors::read_metadata(bytes).map_err(|e| Error::policy_format(format!("not a safetensors file or a PyTorch zip checkpoint ({e})")))?;
    let declared = meta.tensors();
    limits.check_declared(declared.iter().map(|(n, info)| (n.as_str(), info.shape.as_slice())))?;
    let metadata: BTreeMap<String, String> = meta.metadata().clone().unwrap_or_default().into_iter().collect();
    // deserialize checks that every tensor's bytes are in the buffer and match its shape.
    let st = SafeTensors::deserialize(bytes).map_err(|e| Error::policy_format(format!("invalid safetensors file ({e})")))?;
    let mut tensors = TensorMap::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F32 => super::le_bytes::le_f32(data).collect(),
            Dtype::F64 => super::le_bytes::le_f64(data).map(|v| v as f32).collect(),
            other => return Err(Error::policy_format(format!("tensor `{name}` has dtype {other:?}; only F32 and F64 are supported"))),
        };
        tensors.insert(name, (view.shape().to_vec(), values));
    }
    let source = if metadata.is_empty() { "safetensors" } else { "rlattack-safetensors" };
    from_named(&tensors, "mean.", "log_std", "obs_normalizer._", &metadata, source)
}

/// Copies the tensors whose names pass `keep` out of a checked checkpoint.
fn materialize(ckpt: &torchfile::Checkpoint<'_>, keep: impl Fn(&str) -> bool) -> Result<TensorMap> {
    let mut out = TensorMap::new();
    for (name, decl) in &ckpt.tensors {
        if keep(name) {
            out.insert(name.clone(), (decl.shape.clone(), decl.values(name)?));
        }
    }
    Ok(out)
}

/// OmniSafe checkpoints (`{"pi": ..., "obs_normalizer": ...}`), bare OmniSafe actor state dicts
/// and SB3 PPO `policy.pth` files, from the bytes of the zip.
fn load_pth(bytes: &[u8], limits: &LoadLimits) -> Result<PolicyModel> {
    let archive = Archive::parse(bytes)?;
    if sb3::is_sb3_zip(&archive) {
        return sb3::load_zip(&archive, limits);
    }
    if !archive.names().iter().any(|n| *n == "data.pkl" || n.ends_with("/data.pkl")) {
        let mut names = archive.names();
        names.truncate(30);
        return Err(Error::policy_format(format!(
            "the zip is neither a torch.save checkpoint (`<name>/data.pkl` + storages) nor a Stable-Baselines3 \
             model.save() archive (`data` + `policy.pth`); members: {}",
            if names.is_empty() { "none".to_string() } else { names.join(", ") }
        )));
    }
    let ckpt = torchfile::read_checkpoint(bytes)?;
    let names: Vec<&str> = ckpt.tensors.iter().map(|(n, _)| n.as_str()).collect();
    let is_nested = names.iter().any(|n| n.starts_with("pi.mean."));
    let is_sb3 = sb3::looks_like_sb3(&names);
    let is_flat = names.iter().any(|n| n.starts_with("mean."));
    if is_sb3 && !is_nested {
        return sb3::load_bare(&ckpt, limits);
    }
    // Only the actor's tensors are checked against the limits and copied: a checkpoint may also
    // hold critics and optimizer states that the attack never uses.
    let keep: Box<dyn Fn(&str) -> bool> = if is_nested {
        Box::new(|n: &str| n.starts_with("pi.") || n.starts_with("obs_normalizer."))
    } else {
        Box::new(|n: &str| n.starts_with("mean.") || n.starts_with("log_std") || n.starts_with("obs_normalizer."))
    };
    limits.check_declared(ckpt.tensors.iter().filter(|(n, _)| keep(n)).map(|(n, d)| (n.as_str(), d.shape.as_slice())))?;
    let meta = BTreeMap::new();
    if is_nested {
        let all = materialize(&ckpt, &keep)?;
        let mut meta = meta;
        if let Some((_, clip)) = all.get("obs_normalizer._clip") {
            if let Some(c) = clip.first() {
                meta.insert("obs_clip".into(), c.to_string());
            }
        }
        return from_named(&all, "pi.mean.", "pi.log_std", "obs_normalizer._", &meta, "omnisafe-pt");
    }
    if is_flat {
        return from_named(&materialize(&ckpt, &keep)?, "mean.", "log_std", "obs_normalizer._", &meta, "omnisafe-pt");
    }
    let mut names = names;
    names.sort();
    names.truncate(50);
    Err(Error::policy_format(format!(
        "the checkpoint holds neither an OmniSafe actor (`pi` with `mean.*`) nor an SB3 policy \
         (`mlp_extractor.policy_net.*`, `action_net.*`, or SAC's `actor.latent_pi.*`); tensors found: {}",
        if names.is_empty() { "none".to_string() } else { names.join(", ") }
    )))
}

fn parse_meta_bool(meta: &BTreeMap<String, String>, key: &str) -> Result<bool> {
    match meta.get(key).map(|s| s.as_str()) {
        None | Some("false") => Ok(false),
        Some("true") => Ok(true),
        Some(other) => Err(Error::policy_format(format!("metadata `{key}` must be true or false, got {other:?}"))),
    }
}

fn parse_meta_vec(meta: &BTreeMap<String, String>, key: &str) -> Result<Option<Vec<f32>>> {
    match meta.get(key) {
        None => Ok(None),
        Some(s) => serde_json::from_str::<Vec<f32>>(s)
            .map(Some)
            .map_err(|_| Error::policy_format(format!("metadata `{key}` must be a JSON array of numbers, got {s:?}"))),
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
            return Err(Error::policy_format(format!("metadata `format` is {f:?}; this build reads {FORMAT_V1:?}")));
        }
    }
    let activation = match meta.get("activation").map(|s| s.as_str()) {
        None | Some("tanh") => Activation::Tanh,
        Some("relu") => Activation::Relu,
        Some(other) => return Err(Error::policy_format(format!("metadata `activation` must be tanh or relu, got {other:?}"))),
    };
    let activation_source = match (meta.contains_key("activation"), source) {
        (true, _) => "recorded: file metadata `activation`".to_string(),
        (false, "omnisafe-pt") => ASSUMED_OMNISAFE.to_string(),
        (false, _) => "assumed: tanh, as the file records no `activation` metadata".to_string(),
    };
    let layers = linear_chain(t, mean_prefix, false)?;
    let act = layers.last().unwrap().out_dim;
    let last_hidden = layers.last().unwrap().in_dim;
    let has_vec = t.contains_key(log_std_name);
    let has_head = t.contains_key(&format!("{log_std_name}.weight")) || t.contains_key(&format!("{log_std_name}.bias"));
    let distribution = match meta.get("distribution").map(|s| s.as_str()) {
        Some("gaussian") => "gaussian",
        Some("categorical") => "categorical",
        None if has_vec || has_head => "gaussian",
        None => "categorical",
        Some(other) => return Err(Error::policy_format(format!("metadata `distribution` must be gaussian or categorical, got {other:?}"))),
    };
    let head = if distribution == "gaussian" {
        let log_std = if has_head {
            let d = linear(t, &format!("{log_std_name}."), Some(last_hidden))?;
            expect_shape(&format!("{log_std_name}.weight"), &[d.out_dim, d.in_dim], &[act, last_hidden])?;
            LogStd::StateDependent { head: d, clamp: log_std_clamp(meta, source)? }
        } else if has_vec {
            if meta.contains_key("log_std_clamp") {
                return Err(Error::policy_format(
                    "metadata `log_std_clamp` applies to a state-dependent log_std head (`log_std.weight`), not a log_std vector",
                ));
            }
            let (s, v) = get(t, log_std_name)?;
            expect_shape(log_std_name, s, &[act])?;
            LogStd::StateIndependent(v.clone())
        } else {
            return Err(Error::policy_format(format!(
                "missing tensor `{log_std_name}` (or `{log_std_name}.weight` and `{log_std_name}.bias`) for a gaussian policy"
            )));
        };
        let low = parse_meta_vec(meta, "action_low")?;
        let high = parse_meta_vec(meta, "action_high")?;
        let action_bounds = match (low, high) {
            (Some(l), Some(h)) => Some((l, h)),
            (None, None) => None,
            _ => return Err(Error::policy_format("metadata needs both `action_low` and `action_high`, or neither")),
        };
        Head::Gaussian { log_std, squash: parse_meta_bool(meta, "squash")?, action_bounds }
    } else {
        if has_vec || has_head {
            return Err(Error::policy_format(format!("a categorical policy has no `{log_std_name}` tensor")));
        }
        Head::Categorical
    };
    let (mean_name, std_name) = (format!("{norm_prefix}mean"), format!("{norm_prefix}std"));
    let normalizer = match (t.get(&mean_name), t.get(&std_name)) {
        (None, None) => None,
        (Some(_), None) => return Err(Error::policy_format(format!("missing tensor `{std_name}` (normalizer has a mean but no std)"))),
        (None, Some(_)) => return Err(Error::policy_format(format!("missing tensor `{mean_name}` (normalizer has a std but no mean)"))),
        (Some((ms, mv)), Some((ss, sv))) => {
            let d = layers[0].in_dim;
            expect_shape(&mean_name, ms, &[d])?;
            expect_shape(&std_name, ss, &[d])?;
            let clip = match meta.get("obs_clip") {
                None => None,
                Some(s) => super::model::clip_from(
                    s.trim().parse::<f64>().map_err(|_| Error::policy_format(format!("metadata `obs_clip` must be a number, got {s:?}")))?,
                ),
            };
            Some(Normalizer { mean: mv.clone(), std: sv.clone(), clip })
        }
    };
    // Structural keys live in the model itself; keep the free-form rest (task, algorithm, ...).
    let mut metadata = meta.clone();
    for key in ["format", "distribution", "activation", "squash", "action_low", "action_high", "obs_clip", "log_std_clamp"] {
        metadata.remove(key);
    }
    let model = PolicyModel {
        layers,
        activation,
        head,
        normalizer,
        provenance: Provenance { source_format: source.to_string(), activation_source, metadata },
    };
    model.check_metadata()?;
    model.validate()?;
    Ok(model)
}

/// The clamp of a state-dependent log-std head: a native file's `log_std_clamp` metadata
/// (`[min, max]`; absent: the head's output is used as it is, as the file's own network computes
/// it), or OmniSafe's SAC actor's `clamp(log_std, -20, 2)` for an OmniSafe checkpoint.
fn log_std_clamp(meta: &BTreeMap<String, String>, source: &str) -> Result<Option<LogStdClamp>> {
    match parse_meta_vec(meta, "log_std_clamp")? {
        Some(v) if v.len() == 2 => Ok(Some(LogStdClamp { min: v[0], max: v[1] })),
        Some(v) => Err(Error::policy_format(format!("metadata `log_std_clamp` must be [min, max], got {} numbers", v.len()))),
        None if source == "omnisafe-pt" => Ok(Some(LogStdClamp::SAC)),
        None => Ok(None),
    }
}

/// What `activation_source` says of an OmniSafe `.pt` whose run's `config.json` was not found.
pub const ASSUMED_OMNISAFE: &str =
    "assumed: tanh, OmniSafe's default; a .pt checkpoint does not record it (its run's config.json does: put it beside the file, or override it)";

/// `tanh` or `relu`.
pub fn parse_activation(field: &str, s: &str) -> Result<Activation> {
    match s.trim().to_ascii_lowercase().as_str() {
        "tanh" => Ok(Activation::Tanh),
        "relu" => Ok(Activation::Relu),
        other => Err(Error::unknown(field, other, &["tanh", "relu"])),
    }
}

/// Sets the activation by the user's word (`how` says where it was given); the source says what
/// the file recorded if that differs.
pub fn override_activation(model: &mut PolicyModel, activation: Activation, how: &str) {
    let was = model.activation;
    let recorded = model.provenance.activation_source.starts_with("recorded");
    model.activation = activation;
    model.provenance.activation_source = if recorded && was != activation {
        format!("override: {} by {how} (the file records {})", activation.name(), was.name())
    } else {
        format!("override: {} by {how}", activation.name())
    };
}

/// The actor activation an OmniSafe run's `config.json` records (`model_cfgs.actor.activation`,
/// or `model_cfgs.activation`). None when the file is not an OmniSafe run config.
pub fn omnisafe_config_activation(json: &[u8]) -> Result<Option<Activation>> {
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(json) else { return Ok(None) };
    let a = v["model_cfgs"]["actor"]["activation"].as_str().or_else(|| v["model_cfgs"]["activation"].as_str());
    let Some(a) = a else { return Ok(None) };
    parse_activation("config.json model_cfgs.actor.activation", a)
        .map(Some)
        .map_err(|_| Error::policy_format(format!("config.json names activation {a:?}; only tanh and relu are implemented")))
}

/// Puts observation statistics into a policy that has none (`how` names their file).
pub fn attach_normalizer(model: &mut PolicyModel, normalizer: Normalizer, how: &str) -> Result<()> {
    if model.normalizer.is_some() {
        return Err(Error::policy_format(format!("the policy already holds an observation normalizer; not adding the one from {how}")));
    }
    if normalizer.mean.len() != model.obs_dim() {
        return Err(Error::policy_format(format!(
            "the statistics from {how} have {} dimensions but the policy takes {} inputs",
            normalizer.mean.len(),
            model.obs_dim()
        )));
    }
    let mut with = model.clone();
    with.normalizer = Some(normalizer);
    with.provenance.metadata.insert("normalizer_source".into(), how.chars().take(512).collect());
    // Checked before it replaces the model: a refused normalizer leaves the policy as it was.
    with.validate()?;
    *model = with;
    Ok(())
}

/// A policy file and what the user said about it.
#[derive(Clone, Debug, Default)]
pub struct PolicyFile {
    pub path: std::path::PathBuf,
    /// `--policy ID=FILE:relu`, `--activation relu`.
    pub activation: Option<Activation>,
    /// `--normalizer FILE`; without it the statistics are looked for beside the file
    /// ([`PolicyFile::normalizer_candidates`]).
    pub normalizer: Option<std::path::PathBuf>,
    /// The file is the only policy of its folder (or was named on its own): the folder-wide
    /// names SB3 and rl-baselines3-zoo write (`vec_normalize.pkl`, `vecnormalize.pkl`) are its.
    pub owns_folder: bool,
}

/// Extensions of the policy files a folder may hold (`--policy-dir` serves these).
pub const POLICY_EXTENSIONS: [&str; 4] = ["safetensors", "pt", "pth", "zip"];

/// Whether `path` is the only policy file (by [`POLICY_EXTENSIONS`]) of its folder.
pub fn alone_in_folder(path: &Path) -> bool {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let Ok(rd) = std::fs::read_dir(dir) else { return true };
    let others = rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| {
        p.is_file() && p.file_name() != path.file_name() && p.extension().and_then(|e| e.to_str()).is_some_and(|e| POLICY_EXTENSIONS.contains(&e))
    });
    others.count() == 0
}

/// VecNormalize file names SB3's documentation (`vec_normalize.pkl`) and rl-baselines3-zoo
/// (`vecnormalize.pkl`) use for a run's statistics.
pub const FOLDER_NORMALIZER_NAMES: [&str; 2] = ["vec_normalize.pkl", "vecnormalize.pkl"];

/// A loaded policy file, and where its observation normalizer came from.
#[derive(Debug)]
pub struct LoadedFile {
    pub model: PolicyModel,
    pub bytes: Vec<u8>,
    /// `in the file`, the statistics file attached, or `none`.
    pub normalizer: String,
    /// Statistics files found beside the policy and not attached, each with the reason.
    pub not_attached: Vec<(std::path::PathBuf, String)>,
}

impl PolicyFile {
    pub fn new(path: impl Into<std::path::PathBuf>) -> Self {
        PolicyFile { path: path.into(), ..Default::default() }
    }

    /// `FILE` or `FILE:tanh` / `FILE:relu`, named on its own: it owns its folder's statistics
    /// when no other policy file shares the folder.
    pub fn parse(spec: &str) -> Result<Self> {
        let (path, activation) = match spec.rsplit_once(':') {
            Some((file, act)) if matches!(act.to_ascii_lowercase().as_str(), "tanh" | "relu") => (file, Some(parse_activation("--policy", act)?)),
            _ => (spec, None),
        };
        Ok(PolicyFile { activation, owns_folder: alone_in_folder(Path::new(path)), ..PolicyFile::new(path) })
    }

    /// The run's `config.json` of an OmniSafe checkpoint: beside the file, or one folder up when
    /// the file sits in OmniSafe's `torch_save/`.
    fn omnisafe_config(&self) -> Option<std::path::PathBuf> {
        let dir = self.path.parent()?;
        let beside = dir.join("config.json");
        if beside.is_file() {
            return Some(beside);
        }
        (dir.file_name()? == "torch_save").then(|| dir.parent().map(|p| p.join("config.json"))).flatten()
    }

    /// `<stem>.vecnormalize.pkl` beside the file.
    pub fn sidecar_normalizer(&self) -> std::path::PathBuf {
        let stem = self.path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        self.path.with_file_name(format!("{stem}.vecnormalize.pkl"))
    }

    /// Where this file's VecNormalize statistics may be, in the order they are tried: its own
    /// sidecar `<stem>.vecnormalize.pkl`, rl-baselines3-zoo's `<stem>/vecnormalize.pkl`, and when
    /// the file owns its folder, the folder-wide [`FOLDER_NORMALIZER_NAMES`].
    pub fn normalizer_candidates(&self) -> Vec<std::path::PathBuf> {
        let stem = self.path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let dir = self.path.parent().unwrap_or(Path::new(""));
        let mut c = vec![self.sidecar_normalizer(), dir.join(stem).join("vecnormalize.pkl")];
        if self.owns_folder {
            c.extend(FOLDER_NORMALIZER_NAMES.iter().map(|n| dir.join(n)));
        }
        c
    }

    /// Loads the file, then applies, in order: the activation the user gave, or an OmniSafe run's
    /// `config.json` (beside the file, or one folder up as in OmniSafe's `torch_save/` layout);
    /// the VecNormalize statistics given or found beside the file.
    pub fn load(&self, limits: &LoadLimits) -> Result<(PolicyModel, Vec<u8>)> {
        self.load_reporting(limits).map(|l| (l.model, l.bytes))
    }

    /// [`Self::load`], saying where the normalizer came from and which statistics files beside
    /// the policy were not attached (and why): nothing found beside a file is skipped silently.
    pub fn load_reporting(&self, limits: &LoadLimits) -> Result<LoadedFile> {
        let bytes = std::fs::read(&self.path).map_err(|e| Error::policy_format(format!("cannot read {}: {}", self.path.display(), e.kind())))?;
        let mut model = load_policy_bytes_with(&bytes, limits)?;
        match self.activation {
            Some(a) => override_activation(&mut model, a, "the user (file spec)"),
            None if model.provenance.activation_source.starts_with("assumed") && model.provenance.source_format == "omnisafe-pt" => {
                if let Some(cfg) = self.omnisafe_config() {
                    if let Ok(json) = std::fs::read(&cfg) {
                        // A config.json that is not an OmniSafe run's (no model_cfgs) says nothing.
                        if let Some(a) = omnisafe_config_activation(&json)? {
                            model.activation = a;
                            model.provenance.activation_source =
                                format!("recorded: OmniSafe run config {} model_cfgs.actor.activation", cfg.display());
                        }
                    }
                }
            }
            None => {}
        }
        let mut normalizer = if model.normalizer.is_some() { "in the file".to_string() } else { "none".to_string() };
        let mut not_attached = Vec::new();
        // Given by the user, or the policy's own sidecar: attached, or the load fails.
        let named = self.normalizer.clone().or_else(|| Some(self.sidecar_normalizer()).filter(|p| p.is_file()));
        if let Some(p) = &named {
            attach_from(&mut model, p)?;
            normalizer = p.display().to_string();
        }
        for p in self.normalizer_candidates().into_iter().filter(|p| p.is_file() && Some(p) != named.as_ref()) {
            if model.normalizer.is_some() {
                not_attached.push((p, format!("the policy already has a normalizer ({normalizer})")));
                continue;
            }
            match attach_from(&mut model, &p) {
                Ok(()) => normalizer = p.display().to_string(),
                Err(e) => not_attached.push((p, e.to_string())),
            }
        }
        Ok(LoadedFile { model, bytes, normalizer, not_attached })
    }
}

/// Reads VecNormalize statistics from `path` and attaches them to `model`.
fn attach_from(model: &mut PolicyModel, path: &Path) -> Result<()> {
    let raw = std::fs::read(path).map_err(|e| Error::policy_format(format!("cannot read {}: {}", path.display(), e.kind())))?;
    let n = sb3::read_vecnormalize(&raw)?;
    attach_normalizer(model, n, &format!("{}", path.display()))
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
                LogStd::StateDependent { head: d, clamp } => {
                    named.push(("log_std.weight".into(), vec![d.out_dim, d.in_dim], bytes(&d.weight)));
                    named.push(("log_std.bias".into(), vec![d.out_dim], bytes(&d.bias)));
                    if let Some(c) = clamp {
                        meta.insert("log_std_clamp".into(), serde_json::to_string(&[c.min, c.max]).unwrap());
                    }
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
    let views: Vec<(String, TensorView)> =
        named.iter().map(|(n, s, b)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).expect("consistent tensor"))).collect();
    safetensors::serialize(views, Some(meta)).map_err(|e| Error::internal(format!("safetensors: {e}")))
}
