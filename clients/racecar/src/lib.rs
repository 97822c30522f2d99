//! `racecar`: Safety Gymnasium's SafetyRacecarGoal1/Circle1/Button1-v0 as fast, seeded 2-D
//! simulations in Rust, with a vectorised batch, baseline controllers and rollout tools.
//! See README.md for what is simulated and how it differs from MuJoCo.

pub mod controllers;
pub mod eval;
pub mod policy_io;
pub mod replay;
pub mod rng;
pub mod rollout;
pub mod sim;
pub mod train;
pub mod vec_env;

pub use sim::{Config, Env, Info, StepOutcome, Task, World};
pub use vec_env::{EpisodeStats, VecEnv};
