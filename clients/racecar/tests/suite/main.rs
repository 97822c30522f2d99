//! The racecar crate's integration tests, in one binary (one link instead of seven, for build
//! time): each module is one area.

mod cli;
mod controllers;
mod dynamics;
mod eval;
mod sim;
mod train;
mod vec_env;
