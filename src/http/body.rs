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

/// How long an over-limit body (or one answered 401/404/415 before it was read) is read and
/// thrown away before the answer is sent, so that a client that writes its whole body before
/// reading (Python's urllib, requests) reads the 413 instead of a broken pipe. Bounded by time,
/// as nginx's lingering close is, not by bytes (discarded bytes cost no memory): at most
/// [`DRAIN_MAX_TIME`] in all, and [`DRAIN_IDLE_TIME`] without a byte; then the connection is
/// closed. A client that sent `Expect: 100-continue` has sent no body yet: it gets the answer at
/// once, and no `100 Continue`.
pub const DRAIN_MAX_TIME: Duration = Duration::from_secs(30);
pub const DRAIN_IDLE_TIME: Duration = Duration::from_secs(5);

/// The budget's unit: reservations are rounded up to whole KiB (a semaphore counts in u32).
const UNIT: u64 = 1024;

/// What a [`BodyBudget`] counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BudgetKind {
    /// Request bodies being received or waiting to be parsed (`--max-body-memory`).
    Requests,
    /// Answers built and not yet sent (`--max-response-memory`).
    Answers,
}

/// Bytes of bodies in memory at once, all requests together: request bodies, or answers.
pub struct BodyBudget {
    permits: Arc<Semaphore>,
    bytes: u64,
    kind: BudgetKind,
}

impl BodyBudget {
    pub fn new(bytes: u64, kind: BudgetKind) -> Self {
        let units = (bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64);
        BodyBudget { permits: Arc::new(Semaphore::new(units as usize)), bytes, kind }
    }

    /// Bytes reserved now (rounded up to whole KiB per reservation).
    pub fn in_use(&self) -> u64 {
        let total = (self.bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS as u64);
        (total - self.permits.available_permits() as u64) * UNIT
    }

    fn reserve(&self, bytes: u64) -> ApiResult<OwnedSemaphorePermit> {
        let units = bytes.div_ceil(UNIT).min(u32::MAX as u64) as u32;
        self.permits.clone().try_acquire_many_owned(units).map_err(|_| {
            let (reason, what) = match self.kind {
                BudgetKind::Requests => ("body_memory", "is receiving {} bytes of request bodies, its limit (--max-body-memory)"),
                BudgetKind::Answers => ("response_memory", "holds {} bytes of answers not yet sent, its limit (--max-response-memory)"),
            };
            metrics::counter!("rlattack_rejected_total", "reason" => reason).increment(1);
            let mut e = ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "overloaded",
                format!(
                    "the service {} leaves no room for {bytes} more; retry after the Retry-After seconds",
                    what.replace("{}", &self.in_use().to_string())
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

/// Reads and discards what is left of `body`, within [`DRAIN_MAX_TIME`] and [`DRAIN_IDLE_TIME`].
pub async fn drain(body: &mut Body) {
    use http_body_util::BodyExt;
    let _ = tokio::time::timeout(DRAIN_MAX_TIME, async { while let Ok(Some(Ok(_))) = tokio::time::timeout(DRAIN_IDLE_TIME, body.frame()).await {} })
        .await;
}

/// `Expect: 100-continue`: the client waits for a go-ahead before it sends the body. hyper sends
/// `100 Continue` when the body is first read, so a request answered without its body must not
/// read it.
pub fn expects_continue(headers: &HeaderMap) -> bool {
    headers.get(header::EXPECT).and_then(|v| v.to_str().ok()).is_some_and(|v| v.trim().eq_ignore_ascii_case("100-continue"))
}

/// An error answered before the body was read: drain the body (bounded) so the client reads the
/// answer, unless it waits for `100 Continue` (nothing was read, so none was sent, and the client
/// sends nothing); close the connection after it.
pub async fn drained(e: ApiError, headers: &HeaderMap, body: &mut Body) -> ApiError {
    if expects_continue(headers) {
        let mut e = e;
        e.close = true;
        return e;
    }
    drained_after_reading(e, body).await
}

/// An error found while the body was being read: the client is sending it (after a
/// `100 Continue` too), so what is left is drained (bounded) before the answer.
async fn drained_after_reading(mut e: ApiError, body: &mut Body) -> ApiError {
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
        return Err(drained(too_large(limit), headers, &mut body).await);
    }
    let mut reservation = budget.reserve(0)?;
    match tokio::time::timeout(timeout, collect(budget, &mut reservation, &mut body, limit)).await {
        Ok(Ok(bytes)) => Ok(Received { bytes, reservation, at: std::time::Instant::now() }),
        // The reservation is released before the drain: the bytes it counted are gone.
        Ok(Err(Some(e))) => {
            drop(reservation);
            Err(drained_after_reading(e, &mut body).await)
        }
        Ok(Err(None)) => {
            drop(reservation);
            Err(drained_after_reading(too_large(limit), &mut body).await)
        }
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

/// Every answer larger than [`ANSWER_CHUNK`] holds its size in `--max-response-memory` until hyper
/// has taken its last chunk or dropped it (a client that does not read it: the write timeout
/// drops the connection). It is handed to hyper in copied chunks of [`ANSWER_CHUNK`], which hyper
/// takes only as its write queue drains (at most 16 buffers), so what hyper holds outside the
/// budget is bounded per connection; a smaller answer goes to hyper whole, within that bound.
/// An answer that does not fit now is dropped and the request answered 429 (retry); one larger
/// than the whole budget 413 (it never would). Answers to PUT and DELETE, whose change is made,
/// are never refused.
pub async fn account_answer(
    axum::extract::State(st): axum::extract::State<super::AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    use http_body::Body as _;
    let changes_state = matches!(*req.method(), axum::http::Method::PUT | axum::http::Method::DELETE);
    let resp = next.run(req).await;
    let size = resp.body().size_hint().upper().unwrap_or(resp.body().size_hint().lower());
    if size <= ANSWER_CHUNK as u64 || changes_state {
        return resp;
    }
    if size > st.answers.bytes {
        let mut e = ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "limit_exceeded",
            format!("the answer is {size} bytes, more than the service holds of unsent answers (--max-response-memory {}); ask for fewer rows, or the binary encoding", st.answers.bytes),
            None,
        );
        e.close = true;
        return e.into_response();
    }
    match st.answers.reserve(size) {
        Ok(permit) => resp.map(|b| Body::new(Held { inner: b, pending: Bytes::new(), permit: Some(permit) })),
        Err(e) => e.into_response(),
    }
}

/// Bytes of an answer handed to hyper at a time.
pub const ANSWER_CHUNK: usize = 16 << 10;

/// An answer with its share of the budget, released once hyper has taken the last chunk.
struct Held {
    inner: Body,
    /// What is left of the inner body's current frame.
    pending: Bytes,
    permit: Option<OwnedSemaphorePermit>,
}

impl http_body::Body for Held {
    type Data = Bytes;
    type Error = axum::Error;
    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, axum::Error>>> {
        use std::task::Poll;
        loop {
            if !self.pending.is_empty() {
                // Copied, so that what hyper queues does not keep the whole answer alive.
                let n = self.pending.len().min(ANSWER_CHUNK);
                let chunk = Bytes::copy_from_slice(&self.pending.split_to(n));
                return Poll::Ready(Some(Ok(http_body::Frame::data(chunk))));
            }
            match std::pin::Pin::new(&mut self.inner).poll_frame(cx) {
                Poll::Ready(Some(Ok(frame))) => match frame.into_data() {
                    Ok(data) if data.len() > ANSWER_CHUNK => self.pending = data,
                    Ok(data) => return Poll::Ready(Some(Ok(http_body::Frame::data(data)))),
                    Err(frame) => return Poll::Ready(Some(Ok(frame))),
                },
                Poll::Ready(None) => {
                    self.permit = None;
                    return Poll::Ready(None);
                }
                other => return other,
            }
        }
    }
    fn is_end_stream(&self) -> bool {
        self.pending.is_empty() && self.inner.is_end_stream()
    }
    fn size_hint(&self) -> http_body::SizeHint {
        let mut h = self.inner.size_hint();
        let extra = self.pending.len() as u64;
        h.set_lower(h.lower() + extra);
        if let Some(u) = h.upper() {
            h.set_upper(u + extra);
        }
        h
    }
}

/// Budget reserved at a time while a body arrives.
const RESERVE_STEP: u64 = 256 << 10;

/// How a body (or an answer) is encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyFormat {
    Json,
    /// `application/x-safetensors` ([`crate::api::binary`]), where an endpoint offers it.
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
        m if binary && m == crate::api::binary::MEDIA_TYPE => Ok(BodyFormat::Safetensors),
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
                m if m == crate::api::binary::MEDIA_TYPE => &mut binary,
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
