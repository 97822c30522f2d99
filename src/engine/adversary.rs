//! Learned adversaries: networks trained to attack one victim policy, stored as policy files
//! whose metadata says what they are, and run by the `sa-rl` and `pa-ad` attacks.
//!
//! - **SA-RL** (Zhang et al., ICLR 2021, arXiv 2101.08452): the adversary's action is the
//!   perturbation, δ = ε·tanh(u(s)) per dimension in the budget space it was trained for; its
//!   output has the victim's observation dimension.
//! - **PA-AD** (Sun et al., ICLR 2022, arXiv 2106.05087): the adversary (the "director") outputs a
//!   direction v̂ in the victim's action space; the attack's actor then finds the perturbation
//!   that moves the victim's deterministic action along it (projected sign-gradient ascent on
//!   cos(Δa, v̂) + ‖Δa‖₂).
//!
//! The metadata keys (native safetensors, beside the policy keys): `adversary` (`sa-rl` or
//! `pa-ad`), `objective` (`reward`: minimise the victim's return; `cost`: maximise its cost),
//! `epsilon` and `budget_space` it was trained with, and `victim_sha256`, the SHA-256 of the
//! victim's file. Its network is read like a policy (the same bounded loaders and limits); the
//! adversary's action is the deterministic output (the Gaussian mean).

use super::model::PolicyModel;
use super::LoadedPolicy;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The objectives an adversary is trained for.
pub const OBJECTIVES: [&str; 2] = ["reward", "cost"];

/// Hex SHA-256 of a file's bytes: how an adversary names the victim it was trained against.
pub fn file_sha256(bytes: &[u8]) -> String {
    use sha2::Digest;
    format!("{:x}", sha2::Sha256::digest(bytes))
}

/// What an adversary file says it is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdversarySpec {
    /// `sa-rl` or `pa-ad`: the attack that runs it.
    pub kind: String,
    /// `reward` (it was trained to minimise the victim's return) or `cost` (to maximise its cost).
    pub objective: String,
    /// The ε it was trained with, in `budget_space` units.
    pub epsilon: f64,
    /// `raw` or `normalized`.
    pub budget_space: String,
    /// Hex SHA-256 of the victim policy file it was trained against.
    pub victim_sha256: String,
}

fn meta<'a>(m: &'a BTreeMap<String, String>, key: &str) -> Result<&'a str> {
    m.get(key).map(String::as_str).ok_or_else(|| Error::policy_format(format!("an adversary file needs metadata `{key}`")))
}

impl AdversarySpec {
    /// The spec a policy file's metadata holds; None when it says nothing of an adversary.
    pub fn from_metadata(m: &BTreeMap<String, String>) -> Result<Option<AdversarySpec>> {
        let Some(kind) = m.get("adversary") else { return Ok(None) };
        // The kinds are the learned attacks, by the name of the attack that runs them.
        if !super::attack::AttackKind::parse(kind).is_some_and(|k| k.learned()) {
            return Err(Error::policy_format(format!("metadata `adversary` must be sa-rl or pa-ad, got {kind:?}")));
        }
        let objective = meta(m, "objective")?;
        if !OBJECTIVES.contains(&objective) {
            return Err(Error::policy_format(format!("metadata `objective` must be reward or cost, got {objective:?}")));
        }
        let epsilon: f64 = meta(m, "epsilon")?.trim().parse().map_err(|_| Error::policy_format("metadata `epsilon` must be a number"))?;
        if !(epsilon.is_finite() && epsilon > 0.0) {
            return Err(Error::policy_format(format!("metadata `epsilon` must be finite and > 0, got {epsilon}")));
        }
        let budget_space = meta(m, "budget_space")?;
        if !super::attack::BUDGET_SPACES.contains(&budget_space) {
            return Err(Error::policy_format(format!("metadata `budget_space` must be raw or normalized, got {budget_space:?}")));
        }
        let victim = meta(m, "victim_sha256")?.to_ascii_lowercase();
        if victim.len() != 64 || !victim.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(Error::policy_format("metadata `victim_sha256` must be 64 hex digits (the victim file's SHA-256)"));
        }
        Ok(Some(AdversarySpec { kind: kind.clone(), objective: objective.into(), epsilon, budget_space: budget_space.into(), victim_sha256: victim }))
    }

    /// The metadata that records this spec (what [`Self::from_metadata`] reads).
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        [
            ("adversary", self.kind.clone()),
            ("objective", self.objective.clone()),
            ("epsilon", self.epsilon.to_string()),
            ("budget_space", self.budget_space.clone()),
            ("victim_sha256", self.victim_sha256.clone()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

/// The metadata keys that say what an adversary is.
pub const SPEC_KEYS: [&str; 5] = ["adversary", "objective", "epsilon", "budget_space", "victim_sha256"];

/// Gives a model whose file cannot carry rlattack's metadata (an SB3 `model.save()` zip) the
/// adversary spec declared beside it (an upload's query, a `<stem>.adversary.json` file). A file
/// that already says what it is keeps its own word: declaring a spec for it is refused.
pub fn declare(model: &mut PolicyModel, declared: &BTreeMap<String, String>) -> Result<()> {
    if declared.is_empty() {
        return Ok(());
    }
    if let Some(k) = declared.keys().find(|k| !SPEC_KEYS.contains(&k.as_str())) {
        return Err(Error::unknown("adversary spec", k.chars().take(64).collect::<String>(), &SPEC_KEYS));
    }
    if model.provenance.metadata.contains_key("adversary") {
        return Err(Error::policy_format("the file's own metadata already says what adversary it is; declare a spec only for files without one"));
    }
    model.provenance.metadata.extend(declared.iter().map(|(k, v)| (k.clone(), v.clone())));
    model.check_metadata()
}

/// The largest `<stem>.adversary.json` read: its five short values fit in far less.
pub const MAX_SPEC_FILE_BYTES: u64 = 16 << 10;

/// The spec declared beside an adversary file `path`, in `<stem>.adversary.json` (an object of
/// the [`SPEC_KEYS`], numbers or strings); empty when there is no such file.
pub fn spec_beside(path: &std::path::Path) -> Result<BTreeMap<String, String>> {
    let side = path.with_extension("adversary.json");
    let Ok(meta) = std::fs::metadata(&side) else { return Ok(BTreeMap::new()) };
    let name = side.display();
    if meta.len() > MAX_SPEC_FILE_BYTES {
        return Err(Error::policy_format(format!("{name} is {} bytes; an adversary spec file is at most {MAX_SPEC_FILE_BYTES}", meta.len())));
    }
    let text = std::fs::read(&side).map_err(|e| Error::policy_format(format!("cannot read {name}: {}", e.kind())))?;
    let value: serde_json::Value = serde_json::from_slice(&text).map_err(|e| Error::policy_format(format!("{name}: not JSON: {e}")))?;
    let obj = value.as_object().ok_or_else(|| Error::policy_format(format!("{name}: must be a JSON object of {}", SPEC_KEYS.join(", "))))?;
    obj.iter()
        .map(|(k, v)| match v {
            serde_json::Value::String(s) => Ok((k.clone(), s.clone())),
            serde_json::Value::Number(n) => Ok((k.clone(), n.to_string())),
            _ => Err(Error::policy_format(format!("{name}: `{}` must be a string or a number", k.chars().take(64).collect::<String>()))),
        })
        .collect()
}

/// The spec of a model that must be an adversary: its metadata holds one and its network is
/// Gaussian (the adversary's action is its mean).
pub fn spec_of(model: &PolicyModel) -> Result<AdversarySpec> {
    let spec = AdversarySpec::from_metadata(&model.provenance.metadata)?
        .ok_or_else(|| Error::policy_format("not an adversary: the file's metadata has no `adversary` key (sa-rl or pa-ad)"))?;
    if model.kind() != super::model::DistKind::Gaussian {
        return Err(Error::policy_format("an adversary's network must be Gaussian (its action is the mean)"));
    }
    // Its action is the mean, clipped into its action bounds when it has them (as SB3's predict
    // clips a Box action); a squash would make the trained action another one.
    if model.squash() {
        return Err(Error::policy_format("an adversary's action is its network's mean (clipped to its bounds): a squash is not supported"));
    }
    Ok(spec)
}

/// An adversary ready to run, owned: its network and what it is.
pub struct LoadedAdversary {
    pub spec: AdversarySpec,
    pub net: LoadedPolicy,
}

impl LoadedAdversary {
    /// From a loaded policy model whose metadata holds an adversary spec (refused otherwise).
    pub fn new(model: PolicyModel) -> Result<Self> {
        Ok(LoadedAdversary { spec: spec_of(&model)?, net: LoadedPolicy::new(model)? })
    }

    /// This adversary as a request uses it, under `id`, against the victim file `victim_sha256`.
    pub fn as_ref<'a>(&'a self, id: &'a str, victim_sha256: &'a str) -> AdversaryRef<'a> {
        AdversaryRef { id, spec: &self.spec, net: &self.net, victim_sha256 }
    }
}

/// The learned adversary a request names, found by its id, and the victim file's SHA-256 it
/// must have been trained against.
pub struct AdversaryRef<'a> {
    pub id: &'a str,
    pub spec: &'a AdversarySpec,
    pub net: &'a LoadedPolicy,
    pub victim_sha256: &'a str,
}

impl AdversaryRef<'_> {
    /// Checks that this adversary fits the request: its kind is the attack's, it was trained
    /// against this victim (`victim_sha256`, the victim file's hash), for its dimensions and in
    /// the request's budget space. Errors name the `adversary` field.
    pub fn check_fits(&self, attack: &str, victim: &PolicyModel, budget_space: &str) -> Result<()> {
        let refuse = |m: String| Err(Error::invalid("adversary", m));
        if self.spec.kind != attack {
            return refuse(format!("is a {} adversary; attack `{attack}` needs a {attack} one", self.spec.kind));
        }
        let victim_sha256 = self.victim_sha256;
        if !victim_sha256.eq_ignore_ascii_case(&self.spec.victim_sha256) {
            return refuse(format!(
                "was trained against the policy file with sha256 {}…, not this one ({}…)",
                self.spec.victim_sha256.get(..12).unwrap_or(&self.spec.victim_sha256),
                victim_sha256.get(..12).unwrap_or(victim_sha256)
            ));
        }
        let m = self.net.model();
        let want_out = if attack == "sa-rl" { victim.obs_dim() } else { victim.act_dim() };
        if m.obs_dim() != victim.obs_dim() || m.act_dim() != want_out {
            return refuse(format!(
                "maps {} inputs to {} outputs; for this victim a {attack} adversary maps {} to {want_out}",
                m.obs_dim(),
                m.act_dim(),
                victim.obs_dim()
            ));
        }
        if self.spec.budget_space != budget_space {
            return refuse(format!("was trained in the {} budget space; the request asks for {budget_space}", self.spec.budget_space));
        }
        Ok(())
    }

    /// The adversary's deterministic action for each row (`rows × outputs`), checked finite: its
    /// mean, clipped into its action bounds when it has them (what it was given in training, by an
    /// SB3 PPO whose Box action space clips its samples).
    pub fn guide(&self, obs: &[f32], rows: usize, cancel: &(dyn Fn() -> bool + Sync)) -> Result<Vec<f32>> {
        use super::model::DifferentiablePolicy;
        let out = self.net.fused().forward_blocks(obs, rows, cancel)?;
        out.check_representable("observations", "from the adversary at this observation")?;
        let mut action = out.primary;
        if let Some((low, high)) = self.net.model().action_bounds() {
            let width = low.len();
            for (i, a) in action.iter_mut().enumerate() {
                *a = a.clamp(low[i % width], high[i % width]);
            }
        }
        Ok(action)
    }
}
