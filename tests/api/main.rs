//! One integration-test binary (keeps the build short on 2 cores); each module covers one area.

mod common;
mod divergences;
mod gradients;
mod attacks;
mod loaders;
mod cli;
mod http;
mod hardening;
mod fuzz;
mod sb3;
