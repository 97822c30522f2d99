//! Prometheus metrics through the `metrics` facade (0.24, the version the exporter reads).
//!
//! The global recorder can be installed once per process, so it lives in a `OnceLock` and every
//! server in the process (tests start several) shares it.
//!
//! Names: `rlattack_http_requests_total{route,method,status}`,
//! `rlattack_http_request_duration_seconds{route,method}`, `rlattack_attack_duration_seconds{attack}`,
//! `rlattack_queue_depth`, `rlattack_in_flight`, `rlattack_rejected_total{reason}`,
//! `rlattack_cancelled_total{reason}`, `rlattack_worker_panics_total`, `rlattack_policies_loaded`, `rlattack_open_connections`.

use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use std::sync::OnceLock;
use std::time::Instant;

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// Latency buckets in seconds: 100 µs to ~100 s, ×~2.5 per step.
const BUCKETS: [f64; 16] = [0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0, 100.0];

/// Installs the recorder on first use; None when another recorder was installed first.
pub fn handle() -> Option<&'static PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new().set_buckets_for_metric(Matcher::Suffix("seconds".into()), &BUCKETS).ok()?;
            match builder.install_recorder() {
                Ok(h) => Some(h),
                Err(e) => {
                    tracing::warn!(error = %e, "metrics recorder not installed");
                    None
                }
            }
        })
        .as_ref()
}

pub fn render() -> String {
    match handle() {
        Some(h) => {
            h.run_upkeep();
            h.render()
        }
        None => String::new(),
    }
}

/// Counts each answer by route template (not the raw path, which would explode the label set),
/// method and status, and times it.
pub async fn track(req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let method = req.method().as_str().to_string();
    let start = Instant::now();
    let resp = next.run(req).await;
    let status = resp.status().as_u16().to_string();
    metrics::counter!("rlattack_http_requests_total", "route" => route.clone(), "method" => method.clone(), "status" => status).increment(1);
    metrics::histogram!("rlattack_http_request_duration_seconds", "route" => route, "method" => method).record(start.elapsed().as_secs_f64());
    resp
}
