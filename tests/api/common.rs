//! Shared helpers: small policies built in code.

use rlattack::engine::init::{init_policy, InitSpec};
use rlattack::engine::model::{Activation, PolicyModel};

pub fn spec(obs: usize, hidden: &[usize], act: usize) -> InitSpec {
    InitSpec { seed: 1, ..InitSpec::mlp(obs, hidden, act) }
}

/// The paper's shape: 60→64→64→2 tanh, state-independent log-std −0.5.
pub fn paper_policy() -> PolicyModel {
    init_policy(&spec(60, &[64, 64], 2))
}

/// Every architecture the engine supports, small, with a name for messages.
pub fn architectures() -> Vec<(&'static str, PolicyModel)> {
    vec![
        ("tanh gaussian, state-independent std", init_policy(&spec(7, &[16, 12], 3))),
        ("relu gaussian", init_policy(&InitSpec { activation: Activation::Relu, ..spec(7, &[16, 12], 3) })),
        ("state-dependent std", init_policy(&InitSpec { state_dependent_std: true, ..spec(7, &[16, 12], 3) })),
        (
            "squashed with bounds",
            init_policy(&InitSpec {
                squash: true,
                state_dependent_std: true,
                action_bounds: Some((vec![-2.0, -1.0, 0.0], vec![2.0, 1.0, 3.0])),
                ..spec(7, &[16], 3)
            }),
        ),
        (
            "normalizer",
            init_policy(&InitSpec { normalizer: Some(((0..7).map(|i| 0.5 + 0.3 * i as f32).collect(), Some(5.0))), ..spec(7, &[16, 12], 3) }),
        ),
        ("categorical", init_policy(&InitSpec { categorical: true, ..spec(7, &[16, 12], 4) })),
        ("no hidden layer", init_policy(&spec(5, &[], 2))),
        ("wide and deep", init_policy(&spec(70, &[80, 40, 33], 2))),
        // The racecar Circle shape: its 28 inputs pad to 32, the one tile width the others miss.
        ("racecar circle shape", init_policy(&spec(28, &[64, 64], 2))),
    ]
}

/// Deterministic pseudo-random observations.
pub fn observations(rows: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = rlattack::engine::Rng::new(seed);
    (0..rows * dim).map(|_| rng.normal() as f32).collect()
}
