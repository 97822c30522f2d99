//! The racecar crate's integration tests, in one binary (one link instead of seven, for build
//! time): each module is one area.

mod cli;
mod controllers;
mod docs;
mod dynamics;
mod eval;
mod sim;
mod train;
mod vec_env;

// The manuals' command-line reader, shared with the root crate's tests.
#[path = "../../../../tests/api/doc_commands.rs"]
mod doc_commands;
