//! The contract between trained policies, the simulator and the evaluator.
//!
//! Policies act in OmniSafe's normalised action space a ∈ [−1, 1]² (ActionScale wrapper); the
//! environment takes wheel speed 20·a₀ and steering 0.785·a₁, each clipped to its range.

/// Wheel-speed and steering half-ranges of the racecar's action space.
pub const ACTION_SCALE: [f64; 2] = [20.0, 0.785];

/// Maps a policy action (normalised units) to the environment's action, clipping to the range.
pub fn to_env_action(a: &[f32]) -> [f64; 2] {
    [
        (ACTION_SCALE[0] * a[0] as f64).clamp(-ACTION_SCALE[0], ACTION_SCALE[0]),
        (ACTION_SCALE[1] * a[1] as f64).clamp(-ACTION_SCALE[1], ACTION_SCALE[1]),
    ]
}

#[cfg(test)]
mod tests {
    #[test]
    fn actions_scale_and_clip() {
        assert_eq!(super::to_env_action(&[0.5, -0.5]), [10.0, -0.3925]);
        assert_eq!(super::to_env_action(&[3.0, -3.0]), [20.0, -0.785]);
    }
}
