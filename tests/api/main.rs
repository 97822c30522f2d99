//! One integration-test binary (keeps the build short on 2 cores); each module covers one area.

mod adversaries;
mod attacks;
mod binary;
mod cli;
mod common;
mod divergences;
mod doc_commands;
mod extremes;
mod fuzz;
mod gradients;
mod hardening;
mod http;
mod loaders;
mod rules;
mod sb3;
