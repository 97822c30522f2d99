//! A blocking HTTP client for a fleet of rlattack servers: requests go round-robin over the
//! servers, every answer that is not 2xx becomes a [`ClientError`] carrying the status and body.

use rlattack::api::binary;
use rlattack::api::diagnostics::MeanDiagnostics;
use rlattack::api::request::{ActionsPair, AttackRequest, AttackResponse};
use serde::Deserialize;
use serde_json::Value;
use std::fmt;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::Duration;

/// Why a request got no usable answer.
#[derive(Clone, Debug, PartialEq)]
pub enum ClientError {
    /// The server answered with a non-2xx status.
    Status { server: String, path: String, status: u16, body: String },
    /// No answer: connection refused or lost, timeout.
    Transport { server: String, path: String, message: String },
    /// A 2xx answer that is not what the API promises.
    Protocol { server: String, path: String, message: String },
}

impl ClientError {
    pub fn status(&self) -> Option<u16> {
        match self {
            ClientError::Status { status, .. } => Some(*status),
            _ => None,
        }
    }
}

impl fmt::Display for ClientError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ClientError::Status { server, path, status, body } => {
                let reason = ureq::http::StatusCode::from_u16(*status).ok().and_then(|s| s.canonical_reason()).unwrap_or("");
                write!(f, "{server} answered {status} {reason} to {path}: {}", clip(body, 2000))
            }
            ClientError::Transport { server, path, message } => write!(f, "{server}: {path} failed: {message}"),
            ClientError::Protocol { server, path, message } => write!(f, "{server}: unexpected answer to {path}: {message}"),
        }
    }
}

fn clip(s: &str, n: usize) -> String {
    let s = s.trim();
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(n).collect::<String>())
    }
}

/// The parts of `POST /v1/attack`'s answer the evaluator reads (the rest is skipped unparsed).
#[derive(Clone, Debug, Deserialize)]
pub struct AttackAnswer {
    pub actions: Option<ActionsPair>,
    pub diagnostics: DiagnosticsMean,
}

#[derive(Clone, Debug, Deserialize)]
pub struct DiagnosticsMean {
    pub mean: MeanDiagnostics,
    /// Per row, the diagnostics `--attack-when` can gate on.
    pub per_observation: Vec<RowDiagnostics>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct RowDiagnostics {
    pub kl: f64,
    pub bhattacharyya: f64,
    pub action_shift: f64,
    pub linf: f64,
}

/// The encoding of `POST /v1/attack` the fleet speaks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Wire {
    Json,
    /// `application/x-safetensors` both ways (`rlattack::api::binary`).
    Safetensors,
}

impl From<AttackResponse> for AttackAnswer {
    fn from(r: AttackResponse) -> Self {
        let per_observation = r
            .diagnostics
            .per_observation
            .iter()
            .map(|d| RowDiagnostics { kl: d.kl, bhattacharyya: d.bhattacharyya, action_shift: d.action_shift, linf: d.linf })
            .collect();
        AttackAnswer { actions: r.actions, diagnostics: DiagnosticsMean { mean: r.diagnostics.mean, per_observation } }
    }
}

pub struct Fleet {
    servers: Vec<String>,
    wire: Wire,
    agent: ureq::Agent,
    next: AtomicUsize,
    requests: Vec<AtomicU64>,
    /// Each server's fused-kernel variant (`GET /info`'s `kernels`), once read.
    kernels: Vec<OnceLock<String>>,
}

impl Fleet {
    /// `servers` are base URLs (`http://host:port`); a trailing `/` is dropped.
    pub fn new(servers: Vec<String>, timeout: Duration, wire: Wire) -> Fleet {
        assert!(!servers.is_empty(), "a fleet needs a server");
        let servers: Vec<String> = servers.into_iter().map(|s| s.trim_end_matches('/').to_string()).collect();
        let config = ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(timeout)).build();
        let requests = servers.iter().map(|_| AtomicU64::new(0)).collect();
        let kernels = servers.iter().map(|_| OnceLock::new()).collect();
        Fleet { servers, wire, agent: ureq::Agent::new_with_config(config), next: AtomicUsize::new(0), requests, kernels }
    }

    pub fn servers(&self) -> &[String] {
        &self.servers
    }

    /// Records server `i`'s kernel variant (the first value read stays).
    pub fn note_kernels(&self, i: usize, kernels: &str) {
        let _ = self.kernels[i].set(kernels.to_string());
    }

    /// Each server's kernel variant, where it was read.
    pub fn kernels(&self) -> Vec<Option<String>> {
        self.kernels.iter().map(|k| k.get().cloned()).collect()
    }

    /// `POST /v1/attack` requests sent to each server so far.
    pub fn attack_requests(&self) -> Vec<u64> {
        self.requests.iter().map(|c| c.load(Ordering::Relaxed)).collect()
    }

    /// One request; `body` is `(media type, bytes)`, sent with `Accept` the same type. Non-2xx
    /// answers are errors carrying their (JSON) body.
    fn call(&self, i: usize, method: &str, path: &str, body: Option<(&str, Vec<u8>)>) -> Result<Vec<u8>, ClientError> {
        let server = &self.servers[i];
        let url = format!("{server}{path}");
        let what = format!("{method} {path}");
        let result = match body {
            Some((media, b)) => self.agent.post(&url).header("content-type", media).header("accept", media).send(&b[..]),
            None => self.agent.get(&url).call(),
        };
        let mut resp = result.map_err(|e| ClientError::Transport { server: server.clone(), path: what.clone(), message: e.to_string() })?;
        let status = resp.status().as_u16();
        let bytes = resp.body_mut().with_config().limit(1 << 30).read_to_vec().map_err(|e| ClientError::Transport {
            server: server.clone(),
            path: what.clone(),
            message: format!("reading the answer: {e}"),
        })?;
        if !(200..300).contains(&status) {
            return Err(ClientError::Status { server: server.clone(), path: what, status, body: String::from_utf8_lossy(&bytes).into_owned() });
        }
        Ok(bytes)
    }

    pub fn get_json(&self, i: usize, path: &str) -> Result<Value, ClientError> {
        let bytes = self.call(i, "GET", path, None)?;
        serde_json::from_slice(&bytes).map_err(|e| ClientError::Protocol {
            server: self.servers[i].clone(),
            path: format!("GET {path}"),
            message: format!("not JSON: {e}"),
        })
    }

    /// Sends one attack request to the next server in turn; returns that server's index too.
    pub fn attack(&self, req: &AttackRequest) -> Result<(usize, AttackAnswer), ClientError> {
        let i = self.next.fetch_add(1, Ordering::Relaxed) % self.servers.len();
        self.requests[i].fetch_add(1, Ordering::Relaxed);
        let protocol = |message: String| ClientError::Protocol { server: self.servers[i].clone(), path: "POST /v1/attack".into(), message };
        let ans = match self.wire {
            Wire::Json => {
                let body = serde_json::to_vec(req).expect("attack request serialises");
                let bytes = self.call(i, "POST", "/v1/attack", Some(("application/json", body)))?;
                serde_json::from_slice(&bytes).map_err(|e| protocol(format!("{e}: {}", clip(&String::from_utf8_lossy(&bytes), 300))))?
            }
            Wire::Safetensors => {
                let body = binary::encode_attack_request(req).map_err(|e| protocol(e.to_string()))?;
                let bytes = self.call(i, "POST", "/v1/attack", Some((binary::MEDIA_TYPE, body)))?;
                let resp = binary::decode_attack_response(&bytes).map_err(|e| protocol(format!("the binary answer: {e}")))?;
                AttackAnswer::from(resp)
            }
        };
        Ok((i, ans))
    }
}
