//! Freshly initialised policies (PyTorch's default Linear init), for benchmarks, tests and as a
//! starting point for training.

use super::model::{Activation, Dense, Head, LogStd, LogStdClamp, Normalizer, PolicyModel, Provenance};
use super::rng::Rng;

#[derive(Clone, Debug)]
pub struct InitSpec {
    pub obs_dim: usize,
    pub hidden: Vec<usize>,
    pub act_dim: usize,
    pub activation: Activation,
    pub categorical: bool,
    /// Initial value of a state-independent log-std (ignored when `state_dependent_std`).
    pub log_std: f32,
    pub state_dependent_std: bool,
    pub squash: bool,
    pub action_bounds: Option<(Vec<f32>, Vec<f32>)>,
    /// Add a normalizer with these per-dimension std values (mean 0) and clip.
    pub normalizer: Option<(Vec<f32>, Option<f32>)>,
    pub seed: u64,
}

impl InitSpec {
    /// A tanh MLP with a Gaussian head and a state-independent log-std of −0.5 (OmniSafe's
    /// actor), no squash, bounds or normalizer, seed 0: the usual starting point, changed by
    /// struct update (`InitSpec { seed: 3, ..InitSpec::mlp(60, &[64, 64], 2) }`).
    pub fn mlp(obs_dim: usize, hidden: &[usize], act_dim: usize) -> Self {
        InitSpec {
            obs_dim,
            hidden: hidden.to_vec(),
            act_dim,
            activation: Activation::Tanh,
            categorical: false,
            log_std: -0.5,
            state_dependent_std: false,
            squash: false,
            action_bounds: None,
            normalizer: None,
            seed: 0,
        }
    }
}

/// `U(−1/√in, 1/√in)` weights and biases, like `torch.nn.Linear`'s default.
pub fn dense(rng: &mut Rng, in_dim: usize, out_dim: usize) -> Dense {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let mut draw = || ((2.0 * rng.uniform() - 1.0) * bound) as f32;
    let weight = (0..in_dim * out_dim).map(|_| draw()).collect();
    let bias = (0..out_dim).map(|_| draw()).collect();
    Dense { in_dim, out_dim, weight, bias }
}

pub fn init_policy(spec: &InitSpec) -> PolicyModel {
    let mut rng = Rng::new(spec.seed);
    let mut dims = vec![spec.obs_dim];
    dims.extend(&spec.hidden);
    dims.push(spec.act_dim);
    let layers: Vec<Dense> = dims.windows(2).map(|w| dense(&mut rng, w[0], w[1])).collect();
    let last_hidden = dims[dims.len() - 2];
    let head = if spec.categorical {
        Head::Categorical
    } else {
        let log_std = if spec.state_dependent_std {
            // SAC-style, with SB3's clamp.
            LogStd::StateDependent { head: dense(&mut rng, last_hidden, spec.act_dim), clamp: Some(LogStdClamp::SAC) }
        } else {
            LogStd::StateIndependent(vec![spec.log_std; spec.act_dim])
        };
        Head::Gaussian { log_std, squash: spec.squash, action_bounds: spec.action_bounds.clone() }
    };
    let normalizer = spec.normalizer.as_ref().map(|(std, clip)| Normalizer { mean: vec![0.0; spec.obs_dim], std: std.clone(), clip: *clip });
    PolicyModel {
        layers,
        activation: spec.activation,
        head,
        normalizer,
        provenance: Provenance {
            source_format: "rlattack-safetensors".into(),
            activation_source: "recorded: chosen at initialisation".into(),
            metadata: Default::default(),
        },
    }
}
