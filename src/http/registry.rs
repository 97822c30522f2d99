//! The policies the service holds, by id: loaded at start from `--policy-dir` and `--policy
//! ID=FILE`, replaced or added by `PUT /v1/policies/{id}`, removed by `DELETE`.
//!
//! A policy is fully loaded and validated before it is swapped in, so a failed upload leaves the
//! registry exactly as it was. Requests hold an `Arc` to the entry they resolved, so a policy
//! deleted or replaced mid-request finishes on the version it started with.

use crate::api::adversary::AdversaryInfo;
use crate::engine::adversary::{self, AdversarySpec};
use crate::engine::loader::{self, LoadLimits};
use crate::engine::model::{Activation, Head, LogStd, PolicyModel};
use crate::engine::LoadedPolicy;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, RwLock};
use utoipa::ToSchema;

/// Longest policy id accepted.
pub const MAX_ID_LEN: usize = 128;

/// File extensions `--policy-dir` serves.
pub use crate::engine::loader::POLICY_EXTENSIONS;

/// The normalizer inside a policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct NormalizerInfo {
    pub clip: Option<f32>,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// What `GET /v1/policies/{id}` says about a policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(example = json!({
    "id": "paper-shape-untrained", "source": "file", "source_format": "rlattack-safetensors",
    "obs_dim": 60, "act_dim": 2, "hidden": [64, 64], "activation": "tanh", "distribution": "gaussian",
    "log_std": "state_independent", "log_std_clamp": null, "squash": false, "action_low": null, "action_high": null,
    "normalizer": null, "sha256": "5f1c…", "file_size": 34208, "metadata": {"algorithm": "untrained"}
}))]
pub struct PolicyInfo {
    pub id: String,
    /// `file` (loaded at start) or `upload`.
    pub source: String,
    /// `rlattack-safetensors`, `safetensors`, `omnisafe-pt`, `sb3-pth` or `sb3-zip`.
    pub source_format: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    /// `tanh` or `relu`.
    pub activation: String,
    /// Where the activation came from: `recorded: ...` (the file or its run config says it),
    /// `assumed: ...` (the format does not record it; the library's default was taken: check it),
    /// or `override: ...` (given with the file: `--policy ID=FILE:relu`, `?activation=relu`).
    pub activation_source: String,
    /// `gaussian` or `categorical`.
    pub distribution: String,
    /// `state_independent`, `state_dependent`, or null (categorical).
    pub log_std: Option<String>,
    /// `[min, max]` the state-dependent log-std head's output is clamped to, where the file's
    /// library clamps it (SB3's and OmniSafe's SAC: [-20, 2]; a native file's `log_std_clamp`
    /// metadata); null: the head's output is used as the file's network computes it.
    pub log_std_clamp: Option<[f32; 2]>,
    pub squash: bool,
    pub action_low: Option<Vec<f32>>,
    pub action_high: Option<Vec<f32>>,
    pub normalizer: Option<NormalizerInfo>,
    /// Hex SHA-256 of the policy file's bytes.
    pub sha256: String,
    pub file_size: u64,
    pub metadata: BTreeMap<String, String>,
    /// What a learned adversary is (kind, objective, ε, budget space, victim's sha256); absent
    /// for a policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary: Option<AdversaryInfo>,
}

/// One entry of `GET /v1/policies`: a fixed handful of short fields, whatever the file held
/// (its metadata, bounds and normalizer are in `GET /v1/policies/{id}`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PolicySummary {
    pub id: String,
    /// `file` or `upload`.
    pub source: String,
    pub source_format: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `gaussian` or `categorical`.
    pub distribution: String,
    /// Whether the policy has an observation normalizer.
    pub normalizer: bool,
    pub sha256: String,
    /// A learned adversary's spec (`GET /v1/adversaries`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adversary: Option<AdversaryInfo>,
}

impl From<&PolicyInfo> for PolicySummary {
    fn from(i: &PolicyInfo) -> Self {
        PolicySummary {
            id: i.id.clone(),
            source: i.source.clone(),
            source_format: i.source_format.clone(),
            obs_dim: i.obs_dim,
            act_dim: i.act_dim,
            distribution: i.distribution.clone(),
            normalizer: i.normalizer.is_some(),
            sha256: i.sha256.clone(),
            adversary: i.adversary.clone(),
        }
    }
}

pub struct PolicyEntry {
    pub info: PolicyInfo,
    pub policy: LoadedPolicy,
    /// Estimated resident bytes (counted against `--max-policy-memory`).
    pub resident_bytes: u64,
    /// A learned adversary's spec, as its file declares it (None for a policy).
    pub adversary: Option<AdversarySpec>,
    /// Milliseconds the load-time self-check (a forward pass of both backends) took; `/ready`
    /// reports it instead of running the policies again.
    pub check_ms: f64,
}

/// Checks a policy id: 1..=128 of `[A-Za-z0-9_.-]`, not starting with `.` (no `.`/`..`, no
/// hidden names, no path meaning).
pub fn validate_id(field: &str, id: &str) -> Result<()> {
    if id.is_empty() || id.len() > MAX_ID_LEN {
        return Err(Error::invalid(field, format!("must be 1 to {MAX_ID_LEN} characters, got {}", id.len())));
    }
    if let Some(c) = id.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))) {
        return Err(Error::invalid(field, format!("may hold only A-Z a-z 0-9 _ . - (found {c:?})")));
    }
    if id.starts_with('.') {
        return Err(Error::invalid(field, "must not start with `.`"));
    }
    Ok(())
}

/// The adversary spec a model's metadata holds (None for a policy; an adversary entry's spec was
/// checked when it was loaded).
fn spec_in(model: &PolicyModel) -> Option<AdversarySpec> {
    AdversarySpec::from_metadata(&model.provenance.metadata).ok().flatten()
}

fn describe(id: &str, source: &str, model: &PolicyModel, bytes: &[u8]) -> PolicyInfo {
    let (log_std, squash, bounds) = match &model.head {
        Head::Gaussian { log_std, squash, action_bounds } => (
            Some(match log_std {
                LogStd::StateIndependent(_) => "state_independent".to_string(),
                LogStd::StateDependent { .. } => "state_dependent".to_string(),
            }),
            *squash,
            action_bounds.clone(),
        ),
        Head::Categorical => (None, false, None),
    };
    PolicyInfo {
        id: id.to_string(),
        source: source.to_string(),
        source_format: model.provenance.source_format.clone(),
        obs_dim: model.obs_dim(),
        act_dim: model.act_dim(),
        hidden: model.hidden_sizes(),
        activation: model.activation.name().to_string(),
        activation_source: model.provenance.activation_source.clone(),
        distribution: match model.kind() {
            crate::engine::model::DistKind::Gaussian => "gaussian".into(),
            crate::engine::model::DistKind::Categorical => "categorical".into(),
        },
        log_std,
        log_std_clamp: model.log_std_clamp().map(|c| [c.min, c.max]),
        squash,
        action_low: bounds.as_ref().map(|b| b.0.clone()),
        action_high: bounds.as_ref().map(|b| b.1.clone()),
        normalizer: model.normalizer.as_ref().map(|n| NormalizerInfo { clip: n.clip, mean: n.mean.clone(), std: n.std.clone() }),
        sha256: crate::engine::adversary::file_sha256(bytes),
        file_size: bytes.len() as u64,
        metadata: model.provenance.metadata.clone(),
        adversary: spec_in(model).as_ref().map(AdversaryInfo::from),
    }
}

/// Loads and validates a policy from a file's bytes (CPU work: call it off the async threads);
/// `activation` overrides what the file says or assumes.
pub fn load_entry(id: &str, source: &str, bytes: &[u8], activation: Option<Activation>, limits: &LoadLimits) -> Result<PolicyEntry> {
    let model = load_model(id, bytes, activation, limits)?;
    entry_from_model(id, source, model, bytes)
}

/// The model of a file under `id`, with the activation an upload names in place of the file's.
fn load_model(id: &str, bytes: &[u8], activation: Option<Activation>, limits: &LoadLimits) -> Result<PolicyModel> {
    validate_id("id", id)?;
    let mut model = loader::load_policy_bytes_with(bytes, limits)?;
    if let Some(a) = activation {
        loader::override_activation(&mut model, a, "the upload's ?activation= parameter");
    }
    Ok(model)
}

/// [`load_entry`] for a learned adversary: its metadata, or the spec `declared` beside a file
/// that has none ([`adversary::declare`]), must say what it is (kind, objective, ε, budget
/// space, victim), by the rules of [`adversary::spec_of`].
pub fn load_adversary_entry(
    id: &str,
    source: &str,
    bytes: &[u8],
    declared: &BTreeMap<String, String>,
    activation: Option<Activation>,
    limits: &LoadLimits,
) -> Result<PolicyEntry> {
    let mut model = load_model(id, bytes, activation, limits)?;
    adversary::declare(&mut model, declared)?;
    adversary::spec_of(&model)?;
    entry_from_model(id, source, model, bytes)
}

/// Builds both backends (the load-time self-check included) and the policy's description.
pub fn entry_from_model(id: &str, source: &str, model: PolicyModel, bytes: &[u8]) -> Result<PolicyEntry> {
    let info = describe(id, source, &model, bytes);
    let adversary = spec_in(&model);
    let resident_bytes = loader::resident_bytes(&model);
    let t = std::time::Instant::now();
    let policy = LoadedPolicy::new(model)?;
    Ok(PolicyEntry { info, policy, resident_bytes, adversary, check_ms: t.elapsed().as_secs_f64() * 1e3 })
}

/// The entry with VecNormalize statistics attached (`PUT /v1/policies/{id}/normalizer`).
pub fn with_normalizer(entry: &PolicyEntry, stats: &[u8]) -> Result<PolicyEntry> {
    let normalizer = crate::engine::sb3::read_vecnormalize(stats)?;
    let mut model = entry.policy.model().clone();
    let digest = crate::engine::adversary::file_sha256(stats);
    loader::attach_normalizer(&mut model, normalizer, &format!("upload (VecNormalize, sha256 {})", &digest[..16]))?;
    let mut info = describe(&entry.info.id, &entry.info.source, &model, &[]);
    info.sha256 = entry.info.sha256.clone();
    info.file_size = entry.info.file_size;
    let resident_bytes = loader::resident_bytes(&model);
    let t = std::time::Instant::now();
    let policy = LoadedPolicy::new(model)?;
    Ok(PolicyEntry { info, policy, resident_bytes, adversary: entry.adversary.clone(), check_ms: t.elapsed().as_secs_f64() * 1e3 })
}

/// What the registry may hold in total (`--max-policies`, `--max-policy-memory`) and what one
/// file may declare.
#[derive(Clone, Debug)]
pub struct RegistryLimits {
    pub max_policies: usize,
    /// Per file: layers and parameters; `max_memory_bytes` is the total over all policies.
    pub load: LoadLimits,
}

impl Default for RegistryLimits {
    fn default() -> Self {
        RegistryLimits { max_policies: 64, load: LoadLimits::default() }
    }
}

/// Resident bytes of every network held, by all the registries that share it (the policies and
/// the learned adversaries count against one `--max-policy-memory`); changes are made under its
/// lock, so two uploads into different registries cannot both squeeze in.
#[derive(Default)]
pub struct MemoryBudget {
    held: std::sync::Mutex<u64>,
}

#[derive(Default)]
pub struct Registry {
    map: RwLock<BTreeMap<String, Arc<PolicyEntry>>>,
    limits: RegistryLimits,
    memory: Arc<MemoryBudget>,
}

impl Registry {
    pub fn new(limits: RegistryLimits) -> Self {
        Registry { map: RwLock::default(), limits, memory: Arc::default() }
    }

    /// A registry whose networks count against the same memory budget as `other`'s.
    pub fn sharing_memory(limits: RegistryLimits, other: &Registry) -> Self {
        Registry { map: RwLock::default(), limits, memory: other.memory.clone() }
    }

    /// Estimated resident bytes of every network held in this registry and those sharing its budget.
    pub fn resident_bytes(&self) -> u64 {
        *self.memory.held.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The limits a new file under `id` is loaded with: the memory left once `id`'s current
    /// version (if any) is replaced, so an upload that cannot fit is refused on its declared
    /// shapes, before its tensors are copied.
    pub fn load_limits_for(&self, id: &str) -> LoadLimits {
        let held = self.resident_bytes();
        let map = self.map.read().unwrap_or_else(|p| p.into_inner());
        let used = held.saturating_sub(map.get(id).map_or(0, |e| e.resident_bytes));
        LoadLimits { max_memory_bytes: self.limits.load.max_memory_bytes.saturating_sub(used), ..self.limits.load.clone() }
    }

    /// `--max-policy-memory` for `entry` replacing whatever is held under `id` (`held`: the
    /// budget's bytes now); gives the bytes held after the change.
    fn check_memory(&self, held: u64, map: &BTreeMap<String, Arc<PolicyEntry>>, id: &str, entry: &PolicyEntry) -> Result<u64> {
        let others = held.saturating_sub(map.get(id).map_or(0, |e| e.resident_bytes));
        let limit = self.limits.load.max_memory_bytes;
        if others + entry.resident_bytes > limit {
            return Err(Error::LimitExceeded {
                field: "max_policy_memory".into(),
                message: format!(
                    "this policy takes about {} bytes and the others {others}; together over the limit of {limit} bytes (--max-policy-memory)",
                    entry.resident_bytes
                ),
            });
        }
        Ok(others + entry.resident_bytes)
    }

    pub fn ids(&self) -> Vec<String> {
        self.map.read().map(|m| m.keys().cloned().collect()).unwrap_or_default()
    }

    pub fn list(&self) -> Vec<PolicySummary> {
        self.map.read().map(|m| m.values().map(|e| PolicySummary::from(&e.info)).collect()).unwrap_or_default()
    }

    pub fn entries(&self) -> Vec<Arc<PolicyEntry>> {
        self.map.read().map(|m| m.values().cloned().collect()).unwrap_or_default()
    }

    pub fn len(&self) -> usize {
        self.map.read().map(|m| m.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The entry a path names (`GET/DELETE /v1/policies/{id}`): 404 when absent.
    pub fn get(&self, id: &str) -> Result<Arc<PolicyEntry>> {
        self.map.read().ok().and_then(|m| m.get(id).cloned()).ok_or_else(|| Error::PolicyNotFound { id: id.to_string() })
    }

    /// The policy a request body names: the `policy` field, or the only policy when exactly one is
    /// loaded. An unknown id is a 422 that lists the loaded ones.
    pub fn resolve(&self, requested: Option<&str>) -> Result<Arc<PolicyEntry>> {
        let map = self.map.read().map_err(|_| Error::internal("policy registry lock poisoned"))?;
        match requested {
            Some(id) => {
                validate_id("policy", id)?;
                map.get(id).cloned().ok_or_else(|| {
                    let valid: Vec<&str> = map.keys().map(String::as_str).collect();
                    Error::unknown("policy", id, &valid)
                })
            }
            None if map.len() == 1 => Ok(map.values().next().cloned().expect("one entry")),
            None => Err(Error::invalid(
                "policy",
                format!("is required when the service holds {} policies (loaded: {})", map.len(), map.keys().cloned().collect::<Vec<_>>().join(", ")),
            )),
        }
    }

    /// Adds or replaces; returns true when an entry was replaced. Fails (changing nothing) when
    /// the registry would hold more than `--max-policies` policies or `--max-policy-memory` bytes;
    /// checked under the write lock, so concurrent uploads cannot both squeeze in.
    pub fn insert(&self, entry: PolicyEntry) -> Result<bool> {
        let mut held = self.memory.held.lock().unwrap_or_else(|p| p.into_inner());
        let mut map = self.map.write().unwrap_or_else(|p| p.into_inner());
        let id = entry.info.id.as_str();
        let replaces = map.contains_key(id);
        if !replaces && map.len() >= self.limits.max_policies {
            return Err(Error::LimitExceeded {
                field: "max_policies".into(),
                message: format!("the service holds {} policies, its limit (--max-policies); delete one first", self.limits.max_policies),
            });
        }
        *held = self.check_memory(*held, &map, id, &entry)?;
        Ok(map.insert(entry.info.id.clone(), Arc::new(entry)).is_some())
    }

    /// Swaps `entry` in for `current` only if `current` is still what the registry holds under
    /// its id; false when it was deleted or replaced meanwhile. Memory is checked as in
    /// [`Self::insert`].
    pub fn replace_if_current(&self, current: &Arc<PolicyEntry>, entry: PolicyEntry) -> Result<bool> {
        let mut held = self.memory.held.lock().unwrap_or_else(|p| p.into_inner());
        let mut map = self.map.write().unwrap_or_else(|p| p.into_inner());
        let id = current.info.id.as_str();
        if !map.get(id).is_some_and(|e| Arc::ptr_eq(e, current)) {
            return Ok(false);
        }
        *held = self.check_memory(*held, &map, id, &entry)?;
        map.insert(id.to_string(), Arc::new(entry));
        Ok(true)
    }

    pub fn remove(&self, id: &str) -> Result<()> {
        let mut held = self.memory.held.lock().unwrap_or_else(|p| p.into_inner());
        let mut map = self.map.write().unwrap_or_else(|p| p.into_inner());
        let gone = map.remove(id).ok_or_else(|| Error::PolicyNotFound { id: id.to_string() })?;
        *held = held.saturating_sub(gone.resident_bytes);
        Ok(())
    }

    /// Loads every `*.safetensors|*.pt|*.pth|*.zip` file in `dir` under its file stem, with its
    /// VecNormalize statistics attached ([`loader::PolicyFile::normalizer_candidates`]; the
    /// folder-wide `vec_normalize.pkl` / `vecnormalize.pkl` when the folder holds one policy).
    /// Any file that does not load stops the start, naming the file; any other `*.pkl` in the
    /// folder that holds VecNormalize statistics is reported with a warning.
    /// `normalizers`: statistics named by id (`--normalizer`); those used are taken out.
    pub fn load_dir(&self, dir: &Path, normalizers: &mut BTreeMap<String, std::path::PathBuf>) -> Result<usize> {
        let rd = std::fs::read_dir(dir).map_err(|e| Error::invalid("--policy-dir", format!("cannot read {}: {}", dir.display(), e.kind())))?;
        let mut paths: Vec<_> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| POLICY_EXTENSIONS.contains(&e)))
            .collect();
        paths.sort();
        let mut seen = std::collections::BTreeSet::new();
        let mut considered = std::collections::BTreeSet::new();
        for p in &paths {
            let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
            if !seen.insert(stem.clone()) {
                return Err(Error::invalid("--policy-dir", format!("two files have the stem {stem:?}; ids must be unique")));
            }
            let file = loader::PolicyFile { owns_folder: paths.len() == 1, normalizer: normalizers.remove(&stem), ..loader::PolicyFile::new(p) };
            considered.extend(file.normalizer_candidates().into_iter().chain(file.normalizer.clone()));
            self.load_file(&stem, &file)?;
        }
        self.report_stray_statistics(dir, &considered);
        Ok(paths.len())
    }

    /// Loads every policy file in `dir` as a learned adversary, under its file stem (`--adversary-dir`);
    /// a file that is not one stops the start, naming it.
    pub fn load_adversary_dir(&self, dir: &Path) -> Result<usize> {
        let rd = std::fs::read_dir(dir).map_err(|e| Error::invalid("--adversary-dir", format!("cannot read {}: {}", dir.display(), e.kind())))?;
        let mut paths: Vec<_> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && p.extension().and_then(|e| e.to_str()).is_some_and(|e| POLICY_EXTENSIONS.contains(&e)))
            .collect();
        paths.sort();
        for p in &paths {
            let id = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
            let fail = |e: Error| Error::policy_format(format!("{} (adversary {id:?}): {e}", p.display()));
            validate_id("--adversary-dir", &id)?;
            let bytes = std::fs::read(p).map_err(|e| Error::policy_format(format!("cannot read {}: {}", p.display(), e.kind())))?;
            let declared = adversary::spec_beside(p).map_err(fail)?;
            let entry = load_adversary_entry(&id, "file", &bytes, &declared, None, &self.load_limits_for(&id)).map_err(fail)?;
            self.insert(entry).map_err(fail)?;
            tracing::info!(adversary = %id, file = %p.display(), "adversary loaded");
        }
        Ok(paths.len())
    }

    /// Warns about every `*.pkl` in `dir` that holds VecNormalize statistics and that no policy
    /// tried: such a file would otherwise be ignored without a word.
    fn report_stray_statistics(&self, dir: &Path, considered: &std::collections::BTreeSet<std::path::PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else { return };
        let mut strays: Vec<_> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "pkl") && !considered.contains(p))
            .filter(|p| std::fs::read(p).ok().is_some_and(|b| crate::engine::read_vecnormalize(&b).is_ok()))
            .collect();
        strays.sort();
        for p in strays {
            let name = p.display().to_string();
            tracing::warn!(
                file = %name,
                "VecNormalize statistics not attached to any policy: name the file <stem>.vecnormalize.pkl beside its policy, or pass --normalizer ID={name}"
            );
        }
    }

    /// Loads a policy file (with its activation override, and the VecNormalize statistics and
    /// OmniSafe `config.json` found beside it; see [`loader::PolicyFile::load_reporting`]), and
    /// logs one line naming the policy and its normalizer, and a warning for each statistics
    /// file beside it that was not attached.
    pub fn load_file(&self, id: &str, file: &loader::PolicyFile) -> Result<()> {
        validate_id("--policy", id)?;
        let path = &file.path;
        let loaded =
            file.load_reporting(&self.load_limits_for(id)).map_err(|e| Error::policy_format(format!("{} (id {id:?}): {e}", path.display())))?;
        let (normalizer, not_attached) = (loaded.normalizer, loaded.not_attached);
        entry_from_model(id, "file", loaded.model, &loaded.bytes)
            .and_then(|entry| self.insert(entry))
            .map_err(|e| Error::policy_format(format!("{} (id {id:?}): {e}", path.display())))?;
        tracing::info!(policy = id, file = %path.display(), normalizer = %normalizer, "policy loaded");
        for (p, why) in not_attached {
            tracing::warn!(policy = id, file = %p.display(), reason = %why, "VecNormalize statistics beside the policy not attached");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_with_path_meaning_are_refused() {
        for bad in ["", ".", "..", "../x", "a/b", "a\\b", ".hidden", "sp ace", "é", &"x".repeat(129)] {
            assert!(validate_id("id", bad).is_err(), "{bad:?} must be refused");
        }
        for good in ["a", "paper-shape-untrained", "v1.2_final", "A-Z.09"] {
            assert!(validate_id("id", good).is_ok(), "{good:?} must pass");
        }
    }
}
