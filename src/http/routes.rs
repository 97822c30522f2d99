//! The handlers, one `#[utoipa::path]` each; the OpenAPI document is generated from these.
//!
//! Handlers parse and validate on the async thread (cheap: JSON and range checks), then hand
//! the engine work to the [`super::pool::WorkerPool`]; nothing numerical runs on a tokio worker.

use super::body::{self, accept_format, content_format, BodyFormat};
use super::error::{ApiError, ApiResult, ErrorBody};
use super::registry::{self, PolicyInfo};
use super::schema::{self, BadId, IdPath, Info, LimitsInfo, Overloaded, PolicyList, Status, Unauthorized};
use super::AppState;
use crate::api::ops::{ActRequest, ActResponse, DivergenceRequest, DivergenceResponse, PolicyOp};
use crate::api::request::{parse_json, AttackRequest, AttackResponse, Limits};
use crate::api::{binary, catalogue::Catalogue};
use crate::engine::{attack::AttackKind, model::DifferentiablePolicy};
use axum::body::Body;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use std::sync::Arc;

pub const TAG_ENGINE: &str = "engine";
pub const TAG_POLICIES: &str = "policies";
pub const TAG_ADVERSARIES: &str = "adversaries";
pub const TAG_SERVICE: &str = "service";

/// Parses a JSON body (400 with the field path on malformed JSON, wrong types, unknown fields or
/// bytes after the value; 422 for a batch whose rows differ in length, which no schema states).
/// Runs on a worker, after admission.
pub fn parse_body<T: DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    if bytes.is_empty() {
        return Err(ApiError::new(StatusCode::BAD_REQUEST, "invalid_json", "the request body is empty; expected a JSON object", Some("body")));
    }
    parse_json(bytes).map_err(ApiError::from_parse)
}

/// The shape of every engine endpoint: 415 on the header; the body received under its byte
/// limit, its deadline and the service's body budget ([`body::receive`]); then engine admission
/// (429), and parsing, validation and the work on a worker thread, so no JSON is parsed on the
/// I/O threads and parse memory is bounded by the admission limit. A client sending its body
/// slowly holds body budget (bytes, bounded in time), never an engine slot.
///
/// Fairness: when the main workers' admission is full, a request whose body is small is admitted
/// to the small-request lane instead (its own worker and admission limit), where it runs under
/// the small limits (`--small-work`); one that turns out larger is answered 429 there. Clients
/// that keep every main worker busy with long attacks then cannot shut out small requests.
async fn engine_call<T, F>(st: &AppState, headers: &HeaderMap, body: Body, binary: bool, work: F) -> ApiResult<T>
where
    T: Send + 'static,
    F: FnOnce(body::Received, BodyFormat, &Limits, &(dyn Fn() -> bool + Sync)) -> ApiResult<T> + Send + 'static,
{
    let mut body = body;
    let format = match content_format(headers, binary) {
        Ok(f) => f,
        Err(e) => return Err(body::drained(e, headers, &mut body).await),
    };
    let received = body::receive(&st.bodies, headers, body, st.config.max_body_bytes, st.body_timeout).await?;
    let small_lane = st.small_lane.as_ref().filter(|_| received.bytes.len() <= SMALL_BODY_BYTES);
    let (pool, limits, admission, timeout) = match (st.pool.try_admit(), small_lane) {
        (Some(a), _) => (&st.pool, st.limits.clone(), a, st.timeout),
        (None, Some(lane)) => match lane.pool.try_admit() {
            Some(a) => (&lane.pool, lane.limits.clone(), a, st.timeout.min(SMALL_LANE_TIMEOUT)),
            None => return Err(st.pool.refusal()),
        },
        (None, None) => return Err(st.pool.refusal()),
    };
    let in_small_lane = !Arc::ptr_eq(pool, &st.pool);
    #[cfg(test)]
    let panic = wants_test_panic(st, headers);
    let fut = pool.submit_admitted(admission, timeout, move |cancel| {
        #[cfg(test)]
        if panic {
            panic!("test fault injected by X-Rlattack-Test-Fault");
        }
        // The reservation goes with the bytes: the work drops both once it has parsed them.
        let r = work(received, format, &limits, cancel);
        match r {
            Err(e) if in_small_lane && e.body.error_type == "limit_exceeded" => Err(small_lane_refusal(&limits)),
            r => r,
        }
    })?;
    fut.await
}

/// Bodies small enough to be parsed on the small-request lane.
pub const SMALL_BODY_BYTES: usize = 64 << 10;

/// The deadline of a request on the small-request lane (or `--request-timeout` if shorter): its
/// work limit counts rows and iterations, not the policy's size, so a small request on a huge
/// policy is stopped here rather than holding the lane.
pub const SMALL_LANE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// The answer of a request too large for the small-request lane while the main workers are full.
fn small_lane_refusal(limits: &Limits) -> ApiError {
    metrics::counter!("rlattack_rejected_total", "reason" => "overloaded").increment(1);
    let mut e = ApiError::new(
        StatusCode::TOO_MANY_REQUESTS,
        "overloaded",
        format!(
            "the engine's workers are all busy; only small requests (work ≤ {}, ≤ {} rows) are served beside them now; retry after the Retry-After seconds",
            limits.max_work, limits.max_rows
        ),
        None,
    );
    e.retry_after_s = Some(1);
    e
}

/// `Authorization: <scheme> KEY` with the scheme `bearer` in any case (RFC 9110 §11.1).
fn bearer_token(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim();
    let (scheme, token) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

fn check_api_key(st: &AppState, headers: &HeaderMap) -> ApiResult<()> {
    let Some(key) = &st.api_key else { return Ok(()) };
    let given = bearer_token(headers).or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()).map(str::trim));
    let ok = given.is_some_and(|g| {
        // Compare without an early exit on the first differing byte.
        g.len() == key.len() && g.bytes().zip(key.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    });
    if ok {
        Ok(())
    } else {
        Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "this operation needs the API key: send `Authorization: Bearer KEY` or `X-API-Key: KEY`",
            Some("authorization"),
        ))
    }
}

/// The unit tests' fault injection; compiled out of every other build.
#[cfg(test)]
fn wants_test_panic(st: &AppState, headers: &HeaderMap) -> bool {
    st.config.test_hooks && headers.get("x-rlattack-test-fault").is_some_and(|v| v == "panic")
}

/// Run an adversarial attack on a batch of observations.
///
/// Validated before any work against the catalogue (`GET /v1/attacks`), the policy and the limits
/// (`GET /info`). The work runs on the engine's worker threads; past the concurrency limit the
/// answer is 429 with `Retry-After`; a request whose client disconnects stops within one iteration.
#[utoipa::path(
    post, path = "/v1/attack", tag = TAG_ENGINE, operation_id = "attack",
    request_body(
        description = "JSON, or for large batches the binary encoding: a safetensors file with one F32/F64 tensor `observations` [rows, obs_dim] and `__metadata__.request` = the JSON of every other field",
        content(
            (AttackRequest = "application/json", example = schema::attack_example),
            ("application/x-safetensors"),
        )
    ),
    responses(
        (status = 200, description = "Adversarial observations and diagnostics: JSON, or with `Accept: application/x-safetensors` a safetensors file (`adversarial_observations` F32 [rows, obs_dim], `diagnostics.<name>` F64 [rows], `diagnostics.nan_gradients` U32 [rows], with include_actions `actions.<clean|adversarial>.<action|mean|std|probabilities>` F32 [rows, k]; `__metadata__.response` = the rest of the JSON answer)",
            content(
                (AttackResponse = "application/json", example = schema::attack_response_example),
                ("application/x-safetensors"),
            ),
            headers(("Server-Timing" = String, description = "Where the time went on the server, in ms: `queue` (arrival to a worker taking it), `parse`, `engine` (with its parts `attack` and `diagnostics`), `encode`"))),
        (status = 400, description = "Malformed JSON, a wrong type or an unknown field (`invalid_json`); a binary body that is not a valid safetensors file, holds another tensor, or whose `request` metadata is malformed (`invalid_body`, naming the tensor or `request.<field>`)", body = ErrorBody,
            example = json!({"error": "`observations[0][1]`: invalid type: string \"x\", expected f64", "error_type": "invalid_json", "field": "observations[0][1]"})),
        (status = 408, description = "The body did not arrive within `body_read_timeout_s` (`body_timeout`)", body = ErrorBody),
        (status = 413, description = "Body over `max_body_bytes` (`body_too_large`), or rows, iterations, rows × iterations × eot_samples or rows × js_samples over a limit (`limit_exceeded`)", body = ErrorBody,
            example = json!({"error": "`iterations`: 20000 exceeds the limit of 10000", "error_type": "limit_exceeded", "field": "iterations"})),
        (status = 415, description = "Content-Type is neither application/json nor application/x-safetensors", body = ErrorBody),
        (status = 422, description = "A value breaks a rule (`invalid_input`: a batch whose rows differ in length, a row of another width than the policy's, ...) or names an unknown attack, norm, divergence or policy (`unknown_name`, the message lists the valid ones)", body = ErrorBody,
            example = json!({"error": "`attack`: unknown value \"dapgdd\"; valid values: none, random, fgsm, pgd, tpgd, eotpgd, mifgsm, nifgsm, difgsm, dapgd", "error_type": "unknown_name", "field": "attack"})),
        Overloaded,
        (status = 500, description = "The engine failed on this request (`internal`); the service goes on", body = ErrorBody),
        (status = 503, description = "The request ran past the deadline (`deadline_exceeded`)", body = ErrorBody),
    )
)]
pub async fn post_attack(State(st): State<AppState>, headers: HeaderMap, body: Body) -> ApiResult<Response> {
    let state = st.clone();
    let answer = accept_format(&headers);
    let (attack, timing, resp) = engine_call(&st, &headers, body, true, move |received, format, limits, cancel| {
        let (submitted, started) = (received.at, std::time::Instant::now());
        let req: AttackRequest = match format {
            BodyFormat::Json => parse_body(&received.bytes)?,
            BodyFormat::Safetensors => binary::decode_attack_request(&received.bytes).map_err(ApiError::from_binary)?,
        };
        drop(received);
        let parsed = std::time::Instant::now();
        let resp = answer_attack(&state, req, limits, cancel).map_err(ApiError::from)?;
        let engine_done = std::time::Instant::now();
        let (attack, attack_ms, diagnostics_ms) = (resp.attack.clone(), resp.timings.attack_ms, resp.timings.diagnostics_ms);
        // The answer is encoded on the worker too, off the I/O threads.
        let body = match answer {
            BodyFormat::Json => serde_json::to_vec(&resp).map_err(|e| ApiError::internal(e.to_string()))?,
            BodyFormat::Safetensors => binary::encode_attack_response(resp).map_err(ApiError::from)?,
        };
        let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
        let timing = ServerTiming {
            queue_ms: ms(submitted, started),
            parse_ms: ms(started, parsed),
            attack_ms,
            diagnostics_ms,
            engine_ms: ms(parsed, engine_done),
            encode_ms: ms(engine_done, std::time::Instant::now()),
        };
        Ok((attack, timing, body))
    })
    .await?;
    metrics::histogram!("rlattack_attack_duration_seconds", "attack" => attack).record(timing.attack_ms / 1e3);
    let media = match answer {
        BodyFormat::Json => "application/json",
        BodyFormat::Safetensors => binary::MEDIA_TYPE,
    };
    let timing = HeaderValue::from_str(&timing.header()).unwrap_or_else(|_| HeaderValue::from_static(""));
    Ok(([(header::CONTENT_TYPE, HeaderValue::from_static(media)), (header::HeaderName::from_static("server-timing"), timing)], resp).into_response())
}

/// Where an attack request's time went on the server, as a `Server-Timing` header (W3C Server
/// Timing): `queue` from the body's last byte to a worker taking it (hand-off and admission wait),
/// `parse` of the body, `engine` (validation, the attack, the diagnostics; `attack` and
/// `diagnostics` are its parts as the answer's `timings` report them), `encode` of the answer.
/// What a client measures beyond their sum is the HTTP transfer and the I/O threads.
struct ServerTiming {
    queue_ms: f64,
    parse_ms: f64,
    attack_ms: f64,
    diagnostics_ms: f64,
    engine_ms: f64,
    encode_ms: f64,
}

impl ServerTiming {
    fn header(&self) -> String {
        format!(
            "queue;dur={:.3}, parse;dur={:.3}, engine;dur={:.3}, attack;dur={:.3}, diagnostics;dur={:.3}, encode;dur={:.3}",
            self.queue_ms, self.parse_ms, self.engine_ms, self.attack_ms, self.diagnostics_ms, self.encode_ms
        )
    }
}

/// Validates and runs one attack request (on a worker); the engine validates it, once.
fn answer_attack(st: &AppState, req: AttackRequest, limits: &Limits, cancel: &(dyn Fn() -> bool + Sync)) -> crate::Result<AttackResponse> {
    let entry = st.registry.resolve(req.policy.as_deref())?;
    // The adversary a learned attack names (an id given to another attack is refused by the
    // request's own check, which names the field).
    let adversary = match req.adversary.as_deref() {
        Some(id) if crate::engine::attack::AttackKind::parse(&req.attack).is_some_and(|k| k.learned()) => {
            registry::validate_id("adversary", id)?;
            Some(st.adversaries.resolve(Some(id)).map_err(|e| match e {
                crate::Error::UnknownName { .. } => {
                    crate::Error::unknown("adversary", id, &st.adversaries.ids().iter().map(String::as_str).collect::<Vec<_>>())
                }
                other => other,
            })?)
        }
        _ => None,
    };
    // Its spec was read when it was loaded (an entry without one is not in this registry).
    let used = adversary.as_ref().and_then(|a| {
        let spec = a.adversary.as_ref()?;
        Some(crate::engine::AdversaryRef { id: &a.info.id, spec, net: &a.policy, victim_sha256: &entry.info.sha256 })
    });
    let mut answer = crate::api::run_attack_request_with(&entry.policy, used, &req, limits, st.config.attack_threads, cancel)?;
    // The answer names the policy that ran, also when the request left it to the server.
    answer.policy = Some(entry.info.id.clone());
    Ok(answer)
}

/// The policy's action distribution and action for a batch: deterministic, or sampled with a seed.
#[utoipa::path(
    post, path = "/v1/act", tag = TAG_ENGINE, operation_id = "act",
    request_body(content = ActRequest, content_type = "application/json", example = schema::act_example),
    responses(
        (status = 200, description = "One action and distribution per observation", body = ActResponse),
        (status = 400, description = "Malformed JSON, a wrong type or an unknown field", body = ErrorBody),
        (status = 413, description = "Body or rows over a limit", body = ErrorBody),
        (status = 415, description = "Content-Type is not application/json", body = ErrorBody),
        (status = 422, description = "A value breaks a rule (rows that differ in length, a row of another width than the policy's, ...) or names an unknown mode or policy", body = ErrorBody),
        Overloaded,
    )
)]
pub async fn post_act(State(st): State<AppState>, headers: HeaderMap, body: Body) -> ApiResult<Json<ActResponse>> {
    policy_op::<ActRequest>(st, headers, body).await
}

/// A JSON request on the policy it names ([`PolicyOp`]), parsed and run on a worker.
async fn policy_op<R: PolicyOp>(st: AppState, headers: HeaderMap, body: Body) -> ApiResult<Json<R::Answer>> {
    let state = st.clone();
    let resp = engine_call(&st, &headers, body, false, move |received, _, limits, cancel| {
        let req: R = parse_body(&received.bytes)?;
        drop(received);
        let entry = state.registry.resolve(req.policy())?;
        let mut answer = req.run(entry.policy.fused() as &dyn DifferentiablePolicy, limits, cancel)?;
        R::answered_by(&mut answer, &entry.info.id);
        Ok(answer)
    })
    .await?;
    Ok(Json(resp))
}

/// Divergences between the policy's distributions at two batches, row by row (P → Q).
#[utoipa::path(
    post, path = "/v1/divergence", tag = TAG_ENGINE, operation_id = "divergence",
    request_body(content = DivergenceRequest, content_type = "application/json", example = schema::divergence_example),
    responses(
        (status = 200, description = "Per-row divergences and their means", body = DivergenceResponse),
        (status = 400, description = "Malformed JSON, a wrong type or an unknown field", body = ErrorBody),
        (status = 413, description = "Body, rows or rows × js_samples over a limit", body = ErrorBody),
        (status = 415, description = "Content-Type is not application/json", body = ErrorBody),
        (status = 422, description = "A value breaks a rule (row counts differ, rows differ in length, a dimension is wrong, ...) or names an unknown policy", body = ErrorBody),
        Overloaded,
    )
)]
pub async fn post_divergence(State(st): State<AppState>, headers: HeaderMap, body: Body) -> ApiResult<Json<DivergenceResponse>> {
    policy_op::<DivergenceRequest>(st, headers, body).await
}

/// The attack catalogue: every attack, its parameters, defaults and ranges (same content as `rlattack attacks --json`).
#[utoipa::path(get, path = "/v1/attacks", tag = TAG_ENGINE, operation_id = "list_attacks",
    responses((status = 200, description = "The catalogue", body = Catalogue)))]
pub async fn get_attacks() -> Json<serde_json::Value> {
    // Through a `Value`, whose keys are sorted: the order this answer has always had.
    Json(serde_json::json!(Catalogue::full()))
}

/// The loaded policies.
#[utoipa::path(get, path = "/v1/policies", tag = TAG_POLICIES, operation_id = "list_policies",
    responses((status = 200, description = "A short summary of every loaded policy (the detail is per id)", body = PolicyList)))]
pub async fn list_policies(State(st): State<AppState>) -> Json<PolicyList> {
    Json(PolicyList { policies: st.registry.list() })
}

/// One policy: dimensions, distribution, normalizer, source format, sha256, file size.
#[utoipa::path(get, path = "/v1/policies/{id}", tag = TAG_POLICIES, operation_id = "get_policy",
    params(IdPath),
    responses(
        (status = 200, description = "The policy", body = PolicyInfo),
        (status = 404, description = "No policy with that id (`policy_not_found`)", body = ErrorBody),
        BadId,
    ))]
pub async fn get_policy(State(st): State<AppState>, Path(IdPath { id }): Path<IdPath>) -> ApiResult<Json<PolicyInfo>> {
    get_held(&st, Held::Policies, &id)
}

/// Upload a policy file (rlattack safetensors, OmniSafe `.pt`, an SB3 `model.save()` zip or a bare
/// SB3 `policy.pth`; the format is detected from the content) under `id`, adding it or replacing
/// the one there. Any Content-Type. `?activation=relu` (or `tanh`) sets the activation of a
/// format that does not record it (the answer's `activation_source` says what was used).
///
/// The file is loaded and validated before it is swapped in: an upload that does not load leaves
/// the registry as it was. Pickles are read by a bounded reader that executes nothing, and
/// every declared shape is checked against the limits (`GET /info`) and the bytes in the file
/// before anything is allocated. Needs the API key when the server has one.
#[utoipa::path(put, path = "/v1/policies/{id}", tag = TAG_POLICIES, operation_id = "put_policy",
    params(IdPath,
           ("activation" = Option<crate::api::catalogue::ActivationName>, Query, description = "Overrides the activation the file records or the format's default")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The policy file's bytes"),
    responses(
        (status = 200, description = "Replaced", body = PolicyInfo),
        (status = 201, description = "Added", body = PolicyInfo),
        Unauthorized,
        (status = 408, description = "The upload did not arrive within `body_read_timeout_s` (`body_timeout`)", body = ErrorBody),
        (status = 413, description = "Upload over `max_upload_bytes` (`body_too_large`), or the file over a policy limit (`limit_exceeded`, `field` names it: `max_layers`, `max_policy_params`, `max_policy_memory`, `max_policies`)", body = ErrorBody,
            example = json!({"error": "`max_policy_params`: the policy file declares 10000000000 parameters; this server loads at most 8388608 (--max-policy-params)", "error_type": "limit_exceeded", "field": "max_policy_params"})),
        (status = 422, description = "The file does not load (`policy_format`: a missing or misshapen tensor, a declared shape its storage does not hold, a non-finite parameter, log_std outside [-20, 2], a malformed pickle or zip) or the id breaks the id rule", body = ErrorBody),
        Overloaded,
    ),
    security((), ("api_key" = [])))]
pub async fn put_policy(
    State(st): State<AppState>,
    Path(IdPath { id }): Path<IdPath>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let mut body = body;
    let checked = check_api_key(&st, &headers)
        .and_then(|_| registry::validate_id("id", &id).map_err(ApiError::from))
        .and_then(|_| upload_activation(query.as_deref()));
    let activation = match checked {
        Ok(a) => a,
        Err(e) => return Err(body::drained(e, &headers, &mut body).await),
    };
    let load =
        move |id: &str, bytes: &[u8], limits: &crate::engine::loader::LoadLimits| registry::load_entry(id, "upload", bytes, activation, limits);
    upload(&st, Held::Policies, id, &headers, body, load).await
}

/// Which registry a request on `/v1/policies` or `/v1/adversaries` reads or changes.
#[derive(Clone, Copy)]
enum Held {
    Policies,
    Adversaries,
}

impl Held {
    fn registry(self, st: &AppState) -> &registry::Registry {
        match self {
            Held::Policies => &st.registry,
            Held::Adversaries => &st.adversaries,
        }
    }
    fn noun(self) -> &'static str {
        match self {
            Held::Policies => "policy",
            Held::Adversaries => "adversary",
        }
    }
}

/// `GET /v1/{policies,adversaries}/{id}`: one entry's summary.
fn get_held(st: &AppState, held: Held, id: &str) -> ApiResult<Json<PolicyInfo>> {
    registry::validate_id("id", id)?;
    Ok(Json(held.registry(st).get(id)?.info.clone()))
}

/// `DELETE /v1/{policies,adversaries}/{id}`: requests already running on it finish.
fn delete_held(st: &AppState, held: Held, id: &str, headers: &HeaderMap) -> ApiResult<StatusCode> {
    check_api_key(st, headers)?;
    registry::validate_id("id", id)?;
    held.registry(st).remove(id)?;
    tracing::info!(id = %id, kind = held.noun(), "deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// An upload whose header has been checked: the body received under the upload limit, then
/// loaded by `load` on a worker (after admission) and swapped into its registry; 201 added, 200
/// replaced. A file that does not load leaves the registry as it was.
async fn upload<F>(st: &AppState, held: Held, id: String, headers: &HeaderMap, body: Body, load: F) -> ApiResult<Response>
where
    F: FnOnce(&str, &[u8], &crate::engine::loader::LoadLimits) -> crate::Result<registry::PolicyEntry> + Send + 'static,
{
    let body::Received { bytes, reservation, .. } = body::receive(&st.bodies, headers, body, st.config.max_upload_bytes, st.body_timeout).await?;
    let admission = st.pool.admit()?;
    if bytes.is_empty() {
        return Err(ApiError::from(crate::Error::policy_format("the upload is empty")));
    }
    let (id2, state) = (id.clone(), st.clone());
    let entry = st
        .pool
        .submit_admitted(admission, st.timeout, move |_c| {
            let entry = load(&id2, &bytes, &held.registry(&state).load_limits_for(&id2));
            drop((bytes, reservation));
            Ok(entry?)
        })?
        .await?;
    let info = entry.info.clone();
    let replaced = held.registry(st).insert(entry)?;
    tracing::info!(id = %id, kind = held.noun(), replaced, sha256 = %info.sha256, "uploaded");
    let status = if replaced { StatusCode::OK } else { StatusCode::CREATED };
    Ok((status, Json(info)).into_response())
}

/// The `?activation=` of an upload; any other query parameter, and a repeated one (as a repeated
/// JSON field is), is refused. Keys and values are percent-decoded (`+` is a space).
fn upload_activation(query: Option<&str>) -> ApiResult<Option<crate::engine::model::Activation>> {
    activation_of(&upload_query(query, &["activation"])?)
}

fn activation_of(q: &std::collections::BTreeMap<String, String>) -> ApiResult<Option<crate::engine::model::Activation>> {
    Ok(q.get("activation").map(|v| crate::engine::loader::parse_activation("activation", v)).transpose()?)
}

/// An upload's query parameters, percent-decoded: each key one of `allowed`, at most once.
fn upload_query(query: Option<&str>, allowed: &[&str]) -> ApiResult<std::collections::BTreeMap<String, String>> {
    let mut out = std::collections::BTreeMap::new();
    for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        let k = percent_decode("query", k)?;
        if !allowed.contains(&k.as_str()) {
            let shown: String = k.chars().take(64).collect();
            return Err(crate::Error::unknown("query", shown, allowed).into());
        }
        let v = percent_decode(&k, v)?;
        if out.insert(k.clone(), v).is_some() {
            return Err(crate::Error::invalid(k, "is given twice in the query; give it once").into());
        }
    }
    Ok(out)
}

/// `application/x-www-form-urlencoded` decoding of one query key or value, to UTF-8.
fn percent_decode(field: &str, s: &str) -> crate::Result<String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'+' => out.push(b' '),
            b'%' => {
                let hex = b.get(i + 1..i + 3).and_then(|h| std::str::from_utf8(h).ok()).and_then(|h| u8::from_str_radix(h, 16).ok());
                let Some(byte) = hex else { return Err(crate::Error::invalid(field, "holds a `%` not followed by two hex digits")) };
                out.push(byte);
                i += 2;
            }
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8(out).map_err(|_| crate::Error::invalid(field, "is not UTF-8 once percent-decoded"))
}

/// Attach SB3 `VecNormalize.save()` statistics to a policy as its observation normalizer.
///
/// The pickle is read by the bounded reader (nothing executed; only `obs_rms.mean/var`,
/// `clip_obs`, `epsilon`, `norm_obs` are read). Budgets in `normalized` space then use these
/// statistics. Refused when the policy already has a normalizer or the dimensions differ.
#[utoipa::path(put, path = "/v1/policies/{id}/normalizer", tag = TAG_POLICIES, operation_id = "put_normalizer",
    params(IdPath),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The vecnormalize.pkl file's bytes"),
    responses(
        (status = 200, description = "The policy with its normalizer", body = PolicyInfo),
        Unauthorized,
        (status = 404, description = "No policy with that id", body = ErrorBody),
        (status = 413, description = "Upload over `max_upload_bytes`", body = ErrorBody),
        (status = 422, description = "Not VecNormalize statistics, dimensions that differ, or a policy that already has a normalizer (`policy_format`); or the id breaks the id rule", body = ErrorBody),
        Overloaded,
    ),
    security((), ("api_key" = [])))]
pub async fn put_normalizer(
    State(st): State<AppState>,
    Path(IdPath { id }): Path<IdPath>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Json<PolicyInfo>> {
    let mut body = body;
    let checked = check_api_key(&st, &headers).and_then(|_| registry::validate_id("id", &id).map_err(ApiError::from));
    if let Err(e) = checked {
        return Err(body::drained(e, &headers, &mut body).await);
    }
    if let Err(e) = st.registry.get(&id) {
        return Err(body::drained(e.into(), &headers, &mut body).await);
    }
    let body::Received { bytes, reservation, .. } = body::receive(&st.bodies, &headers, body, st.config.max_upload_bytes, st.body_timeout).await?;
    let admission = st.pool.admit()?;
    let (id2, state) = (id.clone(), st.clone());
    let info = st
        .pool
        .submit_admitted(admission, st.timeout, move |_c| {
            let result = swap_in_normalizer(&state, &id2, &bytes);
            drop((bytes, reservation));
            result
        })?
        .await?;
    tracing::info!(policy = %id, "normalizer attached");
    Ok(Json(info))
}

/// Attaches statistics to the policy held under `id` *now*: built from the current entry and
/// swapped in only if that entry is still the one there (a DELETE or a new upload meanwhile is
/// not undone); a policy that keeps changing is answered 429.
fn swap_in_normalizer(st: &AppState, id: &str, stats: &[u8]) -> ApiResult<PolicyInfo> {
    for _ in 0..3 {
        let current = st.registry.get(id)?;
        let entry = registry::with_normalizer(&current, stats)?;
        let info = entry.info.clone();
        if st.registry.replace_if_current(&current, entry)? {
            return Ok(info);
        }
    }
    let mut e = ApiError::new(StatusCode::TOO_MANY_REQUESTS, "overloaded", "the policy was replaced while the statistics were attached; retry", None);
    e.retry_after_s = Some(1);
    Err(e)
}

/// Remove a policy. Requests already running on it finish. Needs the API key when the server has one.
#[utoipa::path(delete, path = "/v1/policies/{id}", tag = TAG_POLICIES, operation_id = "delete_policy",
    params(IdPath),
    responses(
        (status = 204, description = "Removed"),
        Unauthorized,
        (status = 404, description = "No policy with that id", body = ErrorBody),
        BadId,
    ),
    security((), ("api_key" = [])))]
pub async fn delete_policy(State(st): State<AppState>, Path(IdPath { id }): Path<IdPath>, headers: HeaderMap) -> ApiResult<StatusCode> {
    delete_held(&st, Held::Policies, &id, &headers)
}

/// The learned adversaries (SA-RL, PA-AD): a short summary each, with what it is.
#[utoipa::path(get, path = "/v1/adversaries", tag = TAG_ADVERSARIES, operation_id = "list_adversaries",
    responses((status = 200, description = "A short summary of every loaded adversary, with its spec", body = PolicyList)))]
pub async fn list_adversaries(State(st): State<AppState>) -> Json<PolicyList> {
    Json(PolicyList { policies: st.adversaries.list() })
}

/// One adversary: its network (as a policy's) and its spec (kind, objective, ε, budget space, victim).
#[utoipa::path(get, path = "/v1/adversaries/{id}", tag = TAG_ADVERSARIES, operation_id = "get_adversary",
    params(IdPath),
    responses(
        (status = 200, description = "The adversary", body = PolicyInfo),
        (status = 404, description = "No adversary with that id (`policy_not_found`)", body = ErrorBody),
        BadId,
    ))]
pub async fn get_adversary(State(st): State<AppState>, Path(IdPath { id }): Path<IdPath>) -> ApiResult<Json<PolicyInfo>> {
    get_held(&st, Held::Adversaries, &id)
}

/// Upload a learned adversary: a policy file whose metadata says what it is (`adversary`: sa-rl
/// or pa-ad, `objective`: reward or cost, `epsilon`, `budget_space`, `victim_sha256`: the sha256
/// of the victim policy's file). A file that cannot carry that metadata (an SB3 `model.save()`
/// zip) takes it as query parameters of the same names. Loaded by the same bounded loaders and
/// limits as a policy; validated before it is swapped in. Needs the API key when the server has one.
#[utoipa::path(put, path = "/v1/adversaries/{id}", tag = TAG_ADVERSARIES, operation_id = "put_adversary",
    params(IdPath,
           ("activation" = Option<crate::api::catalogue::ActivationName>, Query, description = "Overrides the activation the file records or the format's default"),
           ("adversary" = Option<String>, Query, description = "For a file without the adversary metadata (an SB3 zip): `sa-rl` or `pa-ad`"),
           ("objective" = Option<String>, Query, description = "With `adversary`: `reward` or `cost`"),
           ("epsilon" = Option<f64>, Query, description = "With `adversary`: the ε it was trained for"),
           ("budget_space" = Option<String>, Query, description = "With `adversary`: `raw` or `normalized`"),
           ("victim_sha256" = Option<String>, Query, description = "With `adversary`: the sha256 of the victim policy's file")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The adversary file's bytes"),
    responses(
        (status = 200, description = "Replaced", body = PolicyInfo),
        (status = 201, description = "Added", body = PolicyInfo),
        Unauthorized,
        (status = 413, description = "Upload over `max_upload_bytes`, or over a policy limit", body = ErrorBody),
        (status = 422, description = "The file does not load, or its metadata does not make it an adversary (`policy_format`); or the id breaks the id rule", body = ErrorBody),
        Overloaded,
    ),
    security((), ("api_key" = [])))]
pub async fn put_adversary(
    State(st): State<AppState>,
    Path(IdPath { id }): Path<IdPath>,
    RawQuery(query): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let mut body = body;
    let checked = check_api_key(&st, &headers)
        .and_then(|_| registry::validate_id("id", &id).map_err(ApiError::from))
        // The activation (as for policies) and the spec of a file that cannot carry it (an SB3 zip).
        .and_then(|_| upload_query(query.as_deref(), &[&["activation"][..], &crate::engine::adversary::SPEC_KEYS].concat()))
        .and_then(|mut q| {
            let activation = activation_of(&q)?;
            q.remove("activation");
            Ok((activation, q))
        });
    let (activation, declared) = match checked {
        Ok(x) => x,
        Err(e) => return Err(body::drained(e, &headers, &mut body).await),
    };
    let load = move |id: &str, bytes: &[u8], limits: &crate::engine::loader::LoadLimits| {
        registry::load_adversary_entry(id, "upload", bytes, &declared, activation, limits)
    };
    upload(&st, Held::Adversaries, id, &headers, body, load).await
}

/// Remove an adversary. Needs the API key when the server has one.
#[utoipa::path(delete, path = "/v1/adversaries/{id}", tag = TAG_ADVERSARIES, operation_id = "delete_adversary",
    params(IdPath),
    responses(
        (status = 204, description = "Removed"),
        Unauthorized,
        (status = 404, description = "No adversary with that id", body = ErrorBody),
        BadId,
    ),
    security((), ("api_key" = [])))]
pub async fn delete_adversary(State(st): State<AppState>, Path(IdPath { id }): Path<IdPath>, headers: HeaderMap) -> ApiResult<StatusCode> {
    delete_held(&st, Held::Adversaries, &id, &headers)
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/health", tag = TAG_SERVICE, operation_id = "health",
    responses((status = 200, description = "Alive", body = Status, example = json!({"status": "ok"}))))]
pub async fn health() -> Json<Status> {
    Json(Status { status: "ok".into(), checked: None })
}

/// Readiness: at least one policy is loaded and the service is not shutting down. Every policy
/// passed a forward pass of both backends with finite outputs when it was loaded (the answer
/// lists each with that check's time); nothing runs at request time.
#[utoipa::path(get, path = "/ready", tag = TAG_SERVICE, operation_id = "ready",
    responses(
        (status = 200, description = "Ready; every policy with its load-time check in ms", body = Status),
        (status = 503, description = "No policy loaded, or shutting down (`not_ready`)", body = ErrorBody),
    ))]
pub async fn ready(State(st): State<AppState>) -> ApiResult<Json<Status>> {
    // Every policy ran both backends with finite outputs when it was loaded (a policy that does
    // not is refused then), so readiness is a lookup: no work, no thread, whatever the load.
    let entries = st.registry.entries();
    if entries.is_empty() {
        return Err(ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", "no policy is loaded", None));
    }
    if st.pool.is_closed() {
        return Err(ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", "the service is shutting down", None));
    }
    let checked = entries.iter().map(|e| (e.info.id.clone(), e.check_ms)).collect();
    Ok(Json(Status { status: "ok".into(), checked: Some(checked) }))
}

/// Version, limits, policies and attacks.
#[utoipa::path(get, path = "/info", tag = TAG_SERVICE, operation_id = "info",
    responses((status = 200, description = "Service information", body = Info)))]
pub async fn info(State(st): State<AppState>) -> Json<Info> {
    Json(build_info(&st))
}

pub fn build_info(st: &AppState) -> Info {
    let c = &st.config;
    Info {
        name: "rlattack".into(),
        version: env!("CARGO_PKG_VERSION").into(),
        limits: LimitsInfo {
            max_body_bytes: c.max_body_bytes,
            max_upload_bytes: c.max_upload_bytes,
            max_rows: c.max_rows,
            max_iterations: c.max_iterations,
            max_work: c.max_work,
            max_concurrent: st.pool.limit(),
            workers: c.workers(),
            attack_threads: c.attack_threads,
            request_timeout_s: c.request_timeout,
            rayon_num_threads: std::env::var("RAYON_NUM_THREADS").ok(),
            max_layers: c.max_layers,
            max_policy_params: c.max_policy_params,
            max_policy_memory: c.max_policy_memory,
            policy_memory_used: st.registry.resident_bytes(),
            max_policies: c.max_policies,
            header_read_timeout_s: c.header_read_timeout,
            body_read_timeout_s: c.body_read_timeout,
            max_body_memory: c.max_body_memory,
            max_connections: c.max_connections,
            shutdown_grace_s: c.shutdown_grace,
            max_response_memory: c.max_response_memory,
            write_timeout_s: c.write_timeout,
            send_buffer_bytes: c.send_buffer_bytes,
            small_lane_workers: c.small_lane_workers,
            small_lane_concurrent: c.small_lane_concurrent,
            small_work: c.small_limits().max_work,
            small_rows: c.small_limits().max_rows,
        },
        policies: st.registry.ids(),
        adversaries: st.adversaries.ids(),
        attacks: AttackKind::NAMES.iter().map(|s| s.to_string()).collect(),
        api_key_required: st.api_key.is_some(),
        kernels: crate::engine::Isa::selected().name().into(),
    }
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = TAG_SERVICE, operation_id = "metrics",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
pub async fn get_metrics(State(st): State<AppState>) -> Response {
    use std::fmt::Write;
    use std::sync::atomic::Ordering;
    // The gauges come from this server's own state (a process may run several servers, tests do,
    // and the recorder is process-wide); the counters and histograms from the recorder.
    let mut text = super::metrics::render();
    for (name, help, v) in [
        ("rlattack_queue_depth", "engine requests admitted and waiting for a worker", st.pool.stats.queued.load(Ordering::SeqCst)),
        ("rlattack_in_flight", "engine requests running on a worker", st.pool.stats.running.load(Ordering::SeqCst)),
        ("rlattack_policies_loaded", "policies in the registry", st.registry.len()),
        ("rlattack_open_connections", "connections open now (held against --max-connections)", st.open_connections.load(Ordering::SeqCst)),
        ("rlattack_response_memory_bytes", "bytes of answers built and not yet handed to the connection", st.answers.in_use() as usize),
        ("rlattack_body_memory_bytes", "bytes of request bodies being received or waiting to be parsed", st.bodies.in_use() as usize),
        (
            "rlattack_small_lane_in_flight",
            "engine requests running or waiting on the small-request lane",
            st.small_lane.as_ref().map_or(0, |l| l.pool.stats.running.load(Ordering::SeqCst) + l.pool.stats.queued.load(Ordering::SeqCst)),
        ),
    ] {
        let _ = write!(text, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}\n\n");
    }
    let mut resp = text.into_response();
    resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"));
    resp
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = TAG_SERVICE, operation_id = "openapi",
    responses((status = 200, description = "The OpenAPI 3.1 document", content_type = "application/json", body = Object)))]
pub async fn get_openapi(State(st): State<AppState>) -> Response {
    let mut resp = st.openapi_json.as_ref().clone().into_response();
    resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
    resp
}

/// An error answer to a request that carried a body says `Connection: close`: the body may be
/// partly unread, and hyper then closes the connection; saying so lets a keep-alive client open a
/// new one instead of writing its next request into a closed socket.
pub async fn close_after_errors(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let h = req.headers();
    let has_body =
        h.contains_key(header::TRANSFER_ENCODING) || h.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).is_some_and(|v| v.trim() != "0");
    let mut resp = next.run(req).await;
    if has_body && (resp.status().is_client_error() || resp.status().is_server_error()) {
        resp.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    resp
}

/// Every error is the one JSON body, including those produced before a handler runs (axum's
/// path, query and extractor rejections, Swagger UI's 404s): a non-JSON error answer is
/// rewritten to [`ErrorBody`], keeping its status and headers and (shortened) its message.
pub async fn one_error_body(req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let resp = next.run(req).await;
    let status = resp.status();
    let is_json = resp.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    // axum's rejections are short texts; more than this is not read.
    let text = match http_body_util::BodyExt::collect(http_body_util::Limited::new(body, 4096)).await {
        Ok(c) => String::from_utf8_lossy(&c.to_bytes()).trim().to_string(),
        Err(_) => String::new(),
    };
    let shown: String = text.chars().take(200).collect();
    let (error_type, fallback) = match status {
        StatusCode::BAD_REQUEST => ("invalid_request", "the request could not be read"),
        StatusCode::NOT_FOUND => ("not_found", "no such route; GET /openapi.json lists them"),
        StatusCode::METHOD_NOT_ALLOWED => ("method_not_allowed", "this route does not take that method"),
        StatusCode::PAYLOAD_TOO_LARGE => ("body_too_large", "the request body is too large"),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => ("unsupported_media_type", "unsupported Content-Type"),
        StatusCode::UNPROCESSABLE_ENTITY => ("invalid_input", "the request breaks a rule"),
        s if s.is_server_error() => ("internal", "the service failed on this request"),
        _ => ("invalid_request", "the request was refused"),
    };
    // Server errors are logged, not sent; a client error's text is axum's own message.
    let message = if status.is_server_error() || shown.is_empty() { fallback.to_string() } else { shown };
    let body = ErrorBody { error: message, error_type: error_type.into(), field: None };
    parts.headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
    parts.headers.remove(header::CONTENT_LENGTH);
    Response::from_parts(parts, Body::from(serde_json::to_vec(&body).unwrap_or_default()))
}

pub async fn not_found() -> ApiError {
    metrics::counter!("rlattack_http_requests_total", "route" => "unmatched", "method" => "any", "status" => "404").increment(1);
    ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route; GET /openapi.json lists them", None)
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::new(StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed", "this route does not take that method; GET /openapi.json lists them", None)
}

#[cfg(test)]
mod tests {
    use crate::http::{config::ServeConfig, Server};
    use std::io::{Read, Write};

    fn post(addr: std::net::SocketAddr, body: &str, extra: &str) -> String {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(std::time::Duration::from_secs(20))).unwrap();
        write!(
            s,
            "POST /v1/attack HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n{extra}\r\n{body}",
            body.len()
        )
        .unwrap();
        let mut text = String::new();
        let _ = s.read_to_string(&mut text);
        text
    }

    /// A panic inside an engine call answers 500 with the error body (no panic text) and the
    /// service goes on serving: the documented 500 of `/v1/attack`, which only a fault can produce.
    #[test]
    fn a_panicking_engine_call_is_a_500_and_the_service_goes_on() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/policies");
        let mut config = ServeConfig::from_args(["--policy-dir", dir, "--port", "0", "--workers", "1"]).unwrap();
        config.test_hooks = true;
        let server = Server::build(config).unwrap().spawn_local().unwrap();
        let body = format!(r#"{{"policy":"circle","attack":"fgsm","observations":[{:?}]}}"#, vec![0.0f32; 28]);
        let faulted = post(server.addr(), &body, "X-Rlattack-Test-Fault: panic\r\n");
        assert!(faulted.starts_with("HTTP/1.1 500"), "{faulted}");
        assert!(faulted.contains(r#""error_type":"internal""#), "{faulted}");
        assert!(!faulted.contains("injected"), "panic payloads are logged, not sent: {faulted}");
        let ok = post(server.addr(), &body, "");
        assert!(ok.starts_with("HTTP/1.1 200"), "{ok}");
    }
}
