//! `rlattack serve`'s configuration: one clap struct, every flag also an environment variable
//! (`RLATTACK_*`), the doc comment of each field being its `--help` text.

use super::registry::RegistryLimits;
use crate::api::request::Limits;
use crate::engine::loader::{LoadLimits, PolicyFile, MAX_LAYERS_CEILING};
use crate::error::{Error, Result};
use std::path::PathBuf;
use std::time::Duration;

/// Rows a request may have on the small-request lane.
pub const SMALL_LANE_ROWS: usize = 256;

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
    /// Serve every *.safetensors, *.pt, *.pth and *.zip (SB3 model.save) file in this folder under
    /// its file stem, with its VecNormalize statistics attached when present (`<stem>.vecnormalize.pkl`,
    /// `<stem>/vecnormalize.pkl`, and for a policy alone in the folder `vec_normalize.pkl` or
    /// `vecnormalize.pkl`; other statistics files are reported) [default: policies, skipped with a
    /// warning when absent].
    #[arg(long, env = "RLATTACK_POLICY_DIR")]
    pub policy_dir: Option<PathBuf>,
    /// Also serve FILE under ID (repeatable; in the environment, comma-separated). `ID=FILE:relu`
    /// (or `:tanh`) sets the activation for formats that do not record it; VecNormalize statistics
    /// beside FILE (`<stem>.vecnormalize.pkl`, `vec_normalize.pkl`, `vecnormalize.pkl`) are
    /// attached as its observation normalizer.
    #[arg(long = "policy", env = "RLATTACK_POLICIES", value_name = "ID=FILE[:ACT]", value_delimiter = ',')]
    pub policies: Vec<String>,
    /// Serve every policy file in this folder as a learned adversary (SA-RL, PA-AD) under its file
    /// stem; each must carry the adversary metadata (`adversary`, `objective`, `epsilon`,
    /// `budget_space`, `victim_sha256`). Default: the `adversaries/` folder beside the policies
    /// (in --policy-dir, or in ./policies), when there is one. Uploads: PUT /v1/adversaries/{id}.
    #[arg(long, env = "RLATTACK_ADVERSARY_DIR")]
    pub adversary_dir: Option<PathBuf>,
    /// Attach the SB3 `VecNormalize.save()` statistics in PKL to the policy ID as its
    /// observation normalizer (repeatable; in the environment, comma-separated). Without it a
    /// policy takes `<stem>.vecnormalize.pkl` or `<stem>/vecnormalize.pkl` beside its file, and
    /// a policy alone in its folder (or named with --policy) also `vec_normalize.pkl` or
    /// `vecnormalize.pkl`; each policy's normalizer is logged at start.
    #[arg(long = "normalizer", env = "RLATTACK_NORMALIZERS", value_name = "ID=PKL", value_delimiter = ',')]
    pub normalizers: Vec<String>,
    /// Largest JSON request body in bytes (413 above it).
    #[arg(long, env = "RLATTACK_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Bytes of request bodies in memory at once, all requests together (a body reserves its
    /// bytes as they arrive, in steps of 256 KiB, and keeps them until a worker has parsed it);
    /// past it: 429.
    #[arg(long, env = "RLATTACK_MAX_BODY_MEMORY", default_value_t = 256 << 20)]
    pub max_body_memory: u64,
    /// Bytes of answers built and not yet handed to the connection, all connections together (an
    /// answer over 16 KiB holds its size until hyper has taken its last 16 KiB chunk, or its
    /// connection is dropped); an answer past it is dropped and the request answered 429 (413
    /// when it is larger than the whole budget).
    #[arg(long, env = "RLATTACK_MAX_RESPONSE_MEMORY", default_value_t = 256 << 20)]
    pub max_response_memory: u64,
    /// Seconds a write of an answer may make no progress (the client reads nothing) before the
    /// connection is reset and the answer dropped.
    #[arg(long, env = "RLATTACK_WRITE_TIMEOUT", default_value_t = 30.0)]
    pub write_timeout: f64,
    /// Treat a read EOF while a request is being answered as a client that left (cancel its job)
    /// instead of a half-close that waits for its answer. Off: half-closing clients (some
    /// HTTP/1.0 tools) get their answers, and a job is cancelled only when its connection fails
    /// (a reset, a failed write), so a client that closes cleanly mid-request leaves its job to
    /// run on to --request-timeout. On: such jobs stop at once; half-closing clients get nothing.
    #[arg(long, env = "RLATTACK_EOF_CANCELS")]
    pub eof_cancels: bool,
    /// SO_SNDBUF of every connection in bytes: what the kernel may hold of an unsent answer
    /// (Linux doubles it for its bookkeeping; no autotuning past it).
    #[arg(long, env = "RLATTACK_SEND_BUFFER_BYTES", default_value_t = 128 << 10)]
    pub send_buffer_bytes: usize,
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
    /// Worker threads of the small-request lane (0: none). When every main admission slot is
    /// taken, a request with a body of at most 64 KiB is admitted there instead and served if it
    /// fits --small-work, so that long attacks cannot shut small requests out.
    #[arg(long, env = "RLATTACK_SMALL_LANE_WORKERS", default_value_t = 1)]
    pub small_lane_workers: usize,
    /// Requests admitted at once to the small-request lane (running + waiting).
    #[arg(long, env = "RLATTACK_SMALL_LANE_CONCURRENT", default_value_t = 8)]
    pub small_lane_concurrent: usize,
    /// Work a request may have on the small-request lane (rows × iterations × eot_samples, rows ×
    /// js_samples; at most 256 rows); a larger one is answered 429 while the main workers are full.
    #[arg(long, env = "RLATTACK_SMALL_WORK", default_value_t = 100_000)]
    pub small_work: u64,
    /// Threads one attack may split its rows over (rows are split in blocks of ≥ 32).
    #[arg(long, env = "RLATTACK_ATTACK_THREADS", default_value_t = 1)]
    pub attack_threads: usize,
    /// Per-request deadline in seconds (503 deadline_exceeded past it; the work stops).
    #[arg(long, env = "RLATTACK_REQUEST_TIMEOUT", default_value_t = 30.0)]
    pub request_timeout: f64,
    /// API key that PUT and DELETE /v1/policies/{id} require (as `Authorization: Bearer KEY` or
    /// `X-API-Key: KEY`). Unset: no key needed (a warning is logged). An empty key is refused.
    /// Prefer --api-key-file: a key on the command line is readable in /proc/PID/cmdline.
    #[arg(long, env = "RLATTACK_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Read the API key from this file (first line, trimmed; an empty line is refused).
    #[arg(long, env = "RLATTACK_API_KEY_FILE", conflicts_with = "api_key")]
    pub api_key_file: Option<PathBuf>,
    /// Linear layers a policy may have (at most 1024). Bounds the depth of candle's recursive
    /// backward pass, which would otherwise overflow a worker's stack.
    #[arg(long, env = "RLATTACK_MAX_LAYERS", default_value_t = 64)]
    pub max_layers: usize,
    /// Parameters (tensor elements) one policy file may declare; checked on the file's header
    /// before its tensors are read.
    #[arg(long, env = "RLATTACK_MAX_POLICY_PARAMS", default_value_t = 8 << 20)]
    pub max_policy_params: usize,
    /// Estimated resident bytes of all loaded policies together (each costs 2-20× its file size:
    /// both backends, weights padded to 16 lanes). An upload that would pass it gets 413.
    #[arg(long, env = "RLATTACK_MAX_POLICY_MEMORY", default_value_t = 1 << 30)]
    pub max_policy_memory: u64,
    /// Policies the service holds at once (files and uploads); past it an upload of a new id gets 413.
    #[arg(long, env = "RLATTACK_MAX_POLICIES", default_value_t = 64)]
    pub max_policies: usize,
    /// Seconds a client has to send a request's header, and to start the next request on a
    /// kept-alive connection (the idle timeout); then the connection is closed.
    #[arg(long, env = "RLATTACK_HEADER_READ_TIMEOUT", default_value_t = 10.0)]
    pub header_read_timeout: f64,
    /// Seconds a client has to send a request's whole body once its header is in (408 past it).
    #[arg(long, env = "RLATTACK_BODY_READ_TIMEOUT", default_value_t = 30.0)]
    pub body_read_timeout: f64,
    /// Open connections at once; past it a new connection gets a 503 and is closed. Keep it
    /// below the process's file-descriptor limit (`ulimit -n`).
    #[arg(long, env = "RLATTACK_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,
    /// Seconds SIGTERM/SIGINT waits for requests in flight and open connections before it
    /// closes them and exits 0.
    #[arg(long, env = "RLATTACK_SHUTDOWN_GRACE", default_value_t = 20.0)]
    pub shutdown_grace: f64,
    /// Log format on stderr (level from RUST_LOG, default info).
    #[arg(long, env = "RLATTACK_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Fault injection (`X-Rlattack-Test-Fault: panic`) for the library's own unit tests: it
    /// exists only in `cfg(test)` builds, so no binary or dependent crate has it.
    #[cfg(test)]
    #[arg(skip)]
    pub(crate) test_hooks: bool,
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

    /// The limits of the small-request lane.
    pub fn small_limits(&self) -> Limits {
        Limits { max_rows: self.max_rows.min(SMALL_LANE_ROWS), max_iterations: self.max_iterations, max_work: self.small_work.min(self.max_work) }
    }

    pub fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.request_timeout)
    }

    /// The API key from `--api-key` or `--api-key-file`.
    pub fn resolved_api_key(&self) -> Result<Option<String>> {
        if let Some(k) = &self.api_key {
            // An empty key would silently mean "no key": refuse to start instead.
            if k.trim().is_empty() {
                return Err(Error::invalid("--api-key", "is empty (RLATTACK_API_KEY set to nothing?); give a key, or unset it to run without one"));
            }
            // Compared with the trimmed token of the request: trim it here the same way.
            return Ok(Some(k.trim().to_string()));
        }
        match &self.api_key_file {
            None => Ok(None),
            Some(p) => {
                let text =
                    std::fs::read_to_string(p).map_err(|e| Error::invalid("--api-key-file", format!("cannot read {}: {}", p.display(), e.kind())))?;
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
        if !(1..=MAX_LAYERS_CEILING).contains(&self.max_layers) {
            return Err(Error::invalid("--max-layers", format!("must be 1 to {MAX_LAYERS_CEILING}")));
        }
        for (name, v) in [
            ("--max-policy-params", self.max_policy_params as u64),
            ("--max-policy-memory", self.max_policy_memory),
            ("--max-policies", self.max_policies as u64),
            ("--max-connections", self.max_connections as u64),
            ("--max-body-memory", self.max_body_memory),
            ("--max-response-memory", self.max_response_memory),
            ("--small-lane-concurrent", self.small_lane_concurrent as u64),
            ("--small-work", self.small_work),
        ] {
            if v == 0 {
                return Err(Error::invalid(name, "must be ≥ 1"));
            }
        }
        if self.max_body_memory < self.max_body_bytes.max(self.max_upload_bytes) as u64 {
            return Err(Error::invalid(
                "--max-body-memory",
                format!(
                    "must be at least the largest single body (--max-body-bytes {}, --max-upload-bytes {}), or such a body could never be received",
                    self.max_body_bytes, self.max_upload_bytes
                ),
            ));
        }
        for (name, v) in [
            ("--header-read-timeout", self.header_read_timeout),
            ("--body-read-timeout", self.body_read_timeout),
            ("--shutdown-grace", self.shutdown_grace),
            ("--write-timeout", self.write_timeout),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
                return Err(Error::invalid(name, "must be a number of seconds in (0, 3600]"));
            }
        }
        if !(4096..=(64 << 20)).contains(&self.send_buffer_bytes) {
            return Err(Error::invalid("--send-buffer-bytes", "must be 4096 to 67108864"));
        }
        Ok(())
    }

    pub fn registry_limits(&self) -> RegistryLimits {
        RegistryLimits {
            max_policies: self.max_policies,
            load: LoadLimits { max_layers: self.max_layers, max_params: self.max_policy_params, max_memory_bytes: self.max_policy_memory },
        }
    }

    /// `--normalizer ID=PKL` pairs.
    pub fn normalizer_pairs(&self) -> Result<Vec<(String, PathBuf)>> {
        self.normalizers
            .iter()
            .map(|s| match s.split_once('=') {
                Some((id, file)) if !id.is_empty() && !file.is_empty() => Ok((id.to_string(), PathBuf::from(file))),
                _ => Err(Error::invalid("--normalizer", format!("expected ID=PKL, got {s:?}"))),
            })
            .collect()
    }

    /// `--policy ID=FILE[:tanh|relu]` pairs.
    pub fn policy_pairs(&self) -> Result<Vec<(String, PolicyFile)>> {
        self.policies
            .iter()
            .map(|s| match s.split_once('=') {
                Some((id, file)) if !id.is_empty() && !file.is_empty() => Ok((id.to_string(), PolicyFile::parse(file)?)),
                _ => Err(Error::invalid("--policy", format!("expected ID=FILE or ID=FILE:relu, got {s:?}"))),
            })
            .collect()
    }
}
