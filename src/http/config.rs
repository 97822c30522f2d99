//! `rlattack serve`'s configuration: one clap struct, every flag also an environment variable
//! (`RLATTACK_*`), the doc comment of each field being its `--help` text.

use crate::engine::request::Limits;
use crate::error::{Error, Result};
use std::path::PathBuf;
use std::time::Duration;

/// Log line format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Clone, Debug, clap::Args)]
pub struct ServeConfig {
    /// Address to bind.
    #[arg(long, env = "RLATTACK_HOST", default_value = "127.0.0.1")]
    pub host: String,
    /// Port to bind (0 picks a free one; the chosen address is printed on stdout).
    #[arg(long, env = "RLATTACK_PORT", default_value_t = 8080)]
    pub port: u16,
    /// Serve every *.safetensors, *.pt and *.pth file in this folder under its file stem
    /// [default: policies, skipped with a warning when absent].
    #[arg(long, env = "RLATTACK_POLICY_DIR")]
    pub policy_dir: Option<PathBuf>,
    /// Also serve FILE under ID (repeatable; in the environment, comma-separated).
    #[arg(long = "policy", env = "RLATTACK_POLICIES", value_name = "ID=FILE", value_delimiter = ',')]
    pub policies: Vec<String>,
    /// Largest JSON request body in bytes (413 above it).
    #[arg(long, env = "RLATTACK_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Largest policy upload (PUT /v1/policies/{id}) in bytes.
    #[arg(long, env = "RLATTACK_MAX_UPLOAD_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_upload_bytes: usize,
    /// Observation rows per request.
    #[arg(long, env = "RLATTACK_MAX_ROWS", default_value_t = 4096)]
    pub max_rows: usize,
    /// Iterations per attack request.
    #[arg(long, env = "RLATTACK_MAX_ITERATIONS", default_value_t = 10_000)]
    pub max_iterations: u64,
    /// Work per request: rows × iterations × eot_samples, and rows × js_samples (Gaussian policies),
    /// each at most this.
    #[arg(long, env = "RLATTACK_MAX_WORK", default_value_t = 20_000_000)]
    pub max_work: u64,
    /// Engine requests admitted at once (running + waiting for a worker); past it: 429 + Retry-After
    /// [default: 4 × workers].
    #[arg(long, env = "RLATTACK_MAX_CONCURRENT")]
    pub max_concurrent: Option<usize>,
    /// Engine worker threads (dedicated OS threads) [default: the number of cores].
    #[arg(long, env = "RLATTACK_WORKERS")]
    pub workers: Option<usize>,
    /// Threads one attack may split its rows over (rows are split in blocks of ≥ 32).
    #[arg(long, env = "RLATTACK_ATTACK_THREADS", default_value_t = 1)]
    pub attack_threads: usize,
    /// Per-request deadline in seconds (503 deadline_exceeded past it; the work stops).
    #[arg(long, env = "RLATTACK_REQUEST_TIMEOUT", default_value_t = 30.0)]
    pub request_timeout: f64,
    /// API key that PUT and DELETE /v1/policies/{id} require (as `Authorization: Bearer KEY` or
    /// `X-API-Key: KEY`). Unset: no key needed.
    #[arg(long, env = "RLATTACK_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Read the API key from this file (first line).
    #[arg(long, env = "RLATTACK_API_KEY_FILE", conflicts_with = "api_key")]
    pub api_key_file: Option<PathBuf>,
    /// Log format on stderr (level from RUST_LOG, default info).
    #[arg(long, env = "RLATTACK_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Test-only fault injection (`X-Rlattack-Test-Fault: panic`); never set from the command line.
    #[arg(skip)]
    pub test_hooks: bool,
}

/// The parser the library's callers (tests, `main`) share.
#[derive(clap::Parser)]
#[command(name = "rlattack-serve")]
struct Wrapper {
    #[command(flatten)]
    config: ServeConfig,
}

impl ServeConfig {
    /// Parses flags as `rlattack serve` does (environment variables included).
    pub fn from_args<I, T>(args: I) -> std::result::Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        use clap::Parser;
        let mut all: Vec<std::ffi::OsString> = vec!["rlattack-serve".into()];
        all.extend(args.into_iter().map(Into::into));
        Ok(Wrapper::try_parse_from(all)?.config)
    }

    pub fn workers(&self) -> usize {
        self.workers.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).max(1)
    }

    pub fn max_concurrent(&self) -> usize {
        self.max_concurrent.unwrap_or(4 * self.workers()).max(1)
    }

    pub fn limits(&self) -> Limits {
        Limits { max_rows: self.max_rows, max_iterations: self.max_iterations, max_work: self.max_work }
    }

    pub fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.request_timeout)
    }

    /// The API key from `--api-key` or `--api-key-file`.
    pub fn resolved_api_key(&self) -> Result<Option<String>> {
        if let Some(k) = &self.api_key {
            return Ok(Some(k.clone()).filter(|k| !k.is_empty()));
        }
        match &self.api_key_file {
            None => Ok(None),
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| Error::invalid("--api-key-file", format!("cannot read {}: {}", p.display(), e.kind())))?;
                let key = text.lines().next().unwrap_or("").trim().to_string();
                if key.is_empty() {
                    return Err(Error::invalid("--api-key-file", "the file's first line is empty"));
                }
                Ok(Some(key))
            }
        }
    }

    /// Checks the values that clap cannot.
    pub fn validate(&self) -> Result<()> {
        if !(self.request_timeout.is_finite() && self.request_timeout > 0.0) {
            return Err(Error::invalid("--request-timeout", "must be a positive number of seconds"));
        }
        for (name, v) in [("--max-rows", self.max_rows as u64), ("--max-iterations", self.max_iterations), ("--max-work", self.max_work)] {
            if v == 0 {
                return Err(Error::invalid(name, "must be ≥ 1"));
            }
        }
        if self.attack_threads == 0 {
            return Err(Error::invalid("--attack-threads", "must be ≥ 1"));
        }
        Ok(())
    }

    /// `--policy ID=FILE` pairs.
    pub fn policy_pairs(&self) -> Result<Vec<(String, PathBuf)>> {
        self.policies
            .iter()
            .map(|s| match s.split_once('=') {
                Some((id, file)) if !id.is_empty() && !file.is_empty() => Ok((id.to_string(), PathBuf::from(file))),
                _ => Err(Error::invalid("--policy", format!("expected ID=FILE, got {s:?}"))),
            })
            .collect()
    }
}
