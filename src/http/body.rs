//! Request bodies: received under a byte limit, a deadline and the service's body budget, and
//! drained (bounded) when the answer comes before the body has been read.
//!
//! The budget ([`BodyBudget`], `--max-body-memory`) bounds the bytes of all bodies being received
//! or waiting to be parsed, together. A body reserves budget as its bytes arrive (a client that
//! declares 16 MB and sends nothing holds nothing), so a thousand slow uploads hold only what they
//! sent, for at most `--body-read-timeout`; past the budget the answer is 429. Reservations travel
//! with the bytes ([`Received`]) and are released when the worker has parsed them.

use super::error::{ApiError, ApiResult};
use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap, StatusCode};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Bytes of an over-limit body read and thrown away before the 413 is sent, and for how long: a
/// client that writes its whole body before reading (Python's urllib, requests) then reads the
/// 413 instead of a broken pipe. Past either bound the connection is closed.
pub const DRAIN_MAX_BYTES: u64 = 64 << 20;
pub const DRAIN_MAX_TIME: Duration = Duration::from_secs(5);

/// The budget's unit: reservations are rounded up to whole KiB (a semaphore counts in u32).
const UNIT: u64 = 1024;

/// Bytes of request bodies in memory at once, all requests together.
pub struct BodyBudget {
    permits: Arc<Semaphore>,
    bytes: u64,
}

impl BodyBudget {
    pub fn new(bytes: u64) -> Self {
        let units = (bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64);
        BodyBudget { permits: Arc::new(Semaphore::new(units as usize)), bytes }
    }

    /// Bytes reserved now.
    pub fn in_use(&self) -> u64 {
        let total = (self.bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64);
        (total - self.permits.available_permits() as u64) * UNIT
    }

    fn reserve(&self, bytes: u64) -> ApiResult<OwnedSemaphorePermit> {
        let units = bytes.div_ceil(UNIT).min(u32::MAX as u64) as u32;
        self.permits.clone().try_acquire_many_owned(units).map_err(|_| {
            metrics::counter!("rlattack_rejected_total", "reason" => "body_memory").increment(1);
            let mut e = ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "overloaded",
                format!(
                    "the service is receiving {} bytes of request bodies, its limit (--max-body-memory) leaves no room for {bytes} more; retry after the Retry-After seconds",
                    self.in_use()
                ),
                None,
            );
            e.retry_after_s = Some(1);
            e
        })
    }
}

/// A body in memory with its share of the budget.
pub struct Received {
    pub bytes: Bytes,
    pub reservation: OwnedSemaphorePermit,
    /// When the last byte arrived (the start of `Server-Timing`'s `queue`).
    pub at: std::time::Instant,
}

fn too_large(limit: usize) -> ApiError {
    let mut e =
        ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "body_too_large", format!("the request body exceeds the limit of {limit} bytes"), Some("body"));
    e.close = true;
    e
}

/// Reads and discards what is left of `body`, within [`DRAIN_MAX_BYTES`] and [`DRAIN_MAX_TIME`].
pub async fn drain(body: &mut Body) {
    use http_body_util::BodyExt;
    let mut seen = 0u64;
    let _ = tokio::time::timeout(DRAIN_MAX_TIME, async {
        while let Some(Ok(frame)) = body.frame().await {
            seen += frame.data_ref().map_or(0, |d| d.len() as u64);
            if seen > DRAIN_MAX_BYTES {
                break;
            }
        }
    })
    .await;
}

/// An error answered before the body was read: drain the body (bounded) so the client reads the
/// answer, and close the connection after it.
pub async fn drained(mut e: ApiError, body: &mut Body) -> ApiError {
    drain(body).await;
    e.close = true;
    e
}

/// Receives at most `limit` bytes within `timeout`: 413 past the limit (on the declared
/// Content-Length before anything is read), 429 when the budget has no room for the bytes that
/// arrive, 408 past the timeout.
pub async fn receive(budget: &BodyBudget, headers: &HeaderMap, mut body: Body, limit: usize, timeout: Duration) -> ApiResult<Received> {
    let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.trim().parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return Err(drained(too_large(limit), &mut body).await);
    }
    let mut reservation = budget.reserve(0)?;
    match tokio::time::timeout(timeout, collect(budget, &mut reservation, &mut body, limit)).await {
        Ok(Ok(bytes)) => Ok(Received { bytes, reservation, at: std::time::Instant::now() }),
        Ok(Err(Some(e))) => {
            drop(reservation);
            Err(drained(e, &mut body).await)
        }
        Ok(Err(None)) => Err(drained(too_large(limit), &mut body).await),
        Err(_) => {
            let mut e = ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "body_timeout",
                format!("the request body did not arrive within {:.1} s (--body-read-timeout)", timeout.as_secs_f64()),
                Some("body"),
            );
            e.close = true;
            Err(e)
        }
    }
}

/// The body's bytes, reserving budget for them as they arrive (in steps of [`RESERVE_STEP`], so
/// the semaphore is not touched per frame); `Err(None)` past `limit`, `Err(Some(429))` past the
/// budget.
async fn collect(budget: &BodyBudget, reservation: &mut OwnedSemaphorePermit, body: &mut Body, limit: usize) -> Result<Bytes, Option<ApiError>> {
    use http_body_util::BodyExt;
    let mut buf = bytes::BytesMut::new();
    let mut reserved = 0u64;
    while let Some(frame) = body.frame().await {
        let frame =
            frame.map_err(|_| Some(ApiError::new(StatusCode::BAD_REQUEST, "invalid_json", "the request body could not be read", Some("body"))))?;
        if let Some(d) = frame.data_ref() {
            if buf.len() + d.len() > limit {
                return Err(None);
            }
            let need = (buf.len() + d.len()) as u64;
            if need > reserved {
                let room = (limit as u64).saturating_sub(reserved);
                let more = (need - reserved).max(RESERVE_STEP.min(room));
                reservation.merge(budget.reserve(more).map_err(Some)?);
                reserved += more.div_ceil(UNIT) * UNIT;
            }
            buf.extend_from_slice(d);
        }
    }
    Ok(buf.freeze())
}

/// Budget reserved at a time while a body arrives.
const RESERVE_STEP: u64 = 256 << 10;

/// How a body (or an answer) is encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyFormat {
    Json,
    /// `application/x-safetensors` ([`crate::engine::binary`]), where an endpoint offers it.
    Safetensors,
}

fn mime(v: &str) -> String {
    v.split(';').next().unwrap_or("").trim().to_ascii_lowercase()
}

/// The body's format from `Content-Type` alone: `application/json`, or also the binary encoding
/// where `binary` (415 otherwise, naming what is accepted).
pub fn content_format(headers: &HeaderMap, binary: bool) -> ApiResult<BodyFormat> {
    let ct = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    match mime(ct).as_str() {
        "application/json" => Ok(BodyFormat::Json),
        m if binary && m == crate::engine::binary::MEDIA_TYPE => Ok(BodyFormat::Safetensors),
        _ => {
            let shown: String = ct.chars().take(100).collect();
            let expected = if binary { "application/json or application/x-safetensors" } else { "application/json" };
            Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!("expected Content-Type: {expected}, got {:?}", if ct.is_empty() { "nothing" } else { &shown }),
                Some("content-type"),
            ))
        }
    }
}

/// The answer's format from `Accept` (every such header, RFC 9110 §12.5.1 q-values): the binary
/// encoding when it is named with q > 0 and at least JSON's q (JSON's own, or that of `*/*` or
/// `application/*`); JSON otherwise, and without an `Accept` header.
pub fn accept_format(headers: &HeaderMap) -> BodyFormat {
    let (mut binary, mut json, mut wildcard) = (None::<f32>, None::<f32>, None::<f32>);
    for value in headers.get_all(header::ACCEPT) {
        for part in value.to_str().unwrap_or("").split(',') {
            let mut fields = part.split(';');
            let media = mime(fields.next().unwrap_or(""));
            let q = fields
                .filter_map(|p| p.trim().strip_prefix("q=").or_else(|| p.trim().strip_prefix("Q=")))
                .map(|q| q.trim().parse::<f32>().ok().filter(|q| (0.0..=1.0).contains(q)).unwrap_or(0.0))
                .next()
                .unwrap_or(1.0);
            let slot = match media.as_str() {
                m if m == crate::engine::binary::MEDIA_TYPE => &mut binary,
                "application/json" => &mut json,
                "*/*" | "application/*" => &mut wildcard,
                _ => continue,
            };
            *slot = Some(slot.map_or(q, |s| s.max(q)));
        }
    }
    match binary {
        Some(b) if b > 0.0 && b >= json.or(wildcard).unwrap_or(0.0) => BodyFormat::Safetensors,
        _ => BodyFormat::Json,
    }
}
