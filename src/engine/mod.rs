//! The attack engine: policies, divergences, attacks and diagnostics. It knows nothing about HTTP.

pub mod adversary;
pub mod attack;
pub(crate) mod autograd;
pub mod divergence;
pub(crate) mod fused;
pub mod init;
pub(crate) mod le_bytes;
pub mod loader;
pub(crate) mod math;
pub mod model;
// The file readers behind `loader`: a bounded pickle reader and PyTorch's checkpoint layout.
pub(crate) mod pickle;
pub(crate) mod rng;
pub(crate) mod sb3;
pub mod tensors;
pub(crate) mod torchfile;
pub(crate) mod zipread;

// The two implementations of a policy, by name; their modules are internal.
pub use autograd::CandleMlp;
pub use fused::{FusedMlp, Isa};
// The internals' few parts that callers need, by name.
pub use rng::{splitmix64, PlusPlus, Rng, Scrambler, StarStar, Xoshiro256};
pub use sb3::read_vecnormalize;
pub use zipread::Archive as ZipArchive;

pub use adversary::AdversaryRef;

use crate::error::Result;
use model::{DifferentiablePolicy, PolicyModel};

/// Which implementation of the policy an attack runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Fused,
    Candle,
}

impl Backend {
    pub const NAMES: [&'static str; 2] = ["fused", "candle"];

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "fused" => Some(Backend::Fused),
            "candle" => Some(Backend::Candle),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        Backend::NAMES[self as usize]
    }
}

/// A policy ready to attack, with both implementations built.
pub struct LoadedPolicy {
    model: PolicyModel,
    fused: FusedMlp,
    candle: CandleMlp,
}

impl LoadedPolicy {
    pub fn new(model: PolicyModel) -> Result<Self> {
        model.validate()?;
        let p = LoadedPolicy { fused: FusedMlp::new(model.clone())?, candle: CandleMlp::new(model.clone())?, model };
        p.self_check()?;
        Ok(p)
    }

    /// One forward pass of each backend at the normalizer's mean (or 0) must give finite outputs:
    /// a policy that fails here is refused when it is loaded, so it can never poison readiness.
    pub fn self_check(&self) -> Result<()> {
        let m = &self.model;
        let obs: Vec<f32> = m.normalizer.as_ref().map(|n| n.mean.clone()).unwrap_or_else(|| vec![0.0; m.obs_dim()]);
        for (name, net) in [("fused", &self.fused as &dyn DifferentiablePolicy), ("candle", &self.candle as &dyn DifferentiablePolicy)] {
            let d = net.forward(&obs, 1)?;
            if d.primary.iter().chain(&d.log_std).any(|v| !v.is_finite()) {
                return Err(crate::Error::policy_format(format!("a forward pass of the {name} backend gives a non-finite output")));
            }
        }
        Ok(())
    }

    /// Replaces the observation normalizer, keeping the networks: cheaper than building the
    /// policy again when only the normalizer moves (the racecar trainer's running statistics).
    /// Checked like a new policy; on an error the policy keeps its old normalizer.
    pub fn set_normalizer(&mut self, normalizer: Option<model::Normalizer>) -> Result<()> {
        let old = self.model.normalizer.clone();
        let checked = self.apply_normalizer(normalizer).and_then(|()| self.model.validate()).and_then(|()| self.self_check());
        if checked.is_err() {
            self.apply_normalizer(old)?;
        }
        checked
    }

    fn apply_normalizer(&mut self, normalizer: Option<model::Normalizer>) -> Result<()> {
        self.model.normalizer = normalizer.clone();
        self.fused.set_normalizer(normalizer.clone());
        self.candle.set_normalizer(normalizer)
    }

    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        Self::new(loader::load_policy_file(path)?)
    }

    pub fn model(&self) -> &PolicyModel {
        &self.model
    }

    /// The hand-written implementation (the fast path).
    pub fn fused(&self) -> &FusedMlp {
        &self.fused
    }

    /// The candle autograd implementation (the reference path).
    pub fn candle(&self) -> &CandleMlp {
        &self.candle
    }

    pub fn backend(&self, b: Backend) -> &dyn DifferentiablePolicy {
        match b {
            Backend::Fused => &self.fused,
            Backend::Candle => &self.candle,
        }
    }
}
