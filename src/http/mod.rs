//! The HTTP/JSON service over the engine (`rlattack serve`): axum + tokio, OpenAPI from utoipa.
//!
//! Layering: this module never touches candle, and the engine never touches axum. Handlers see
//! the engine's plain request/response types and [`crate::Error`]; the numerical work runs on
//! the [`pool::WorkerPool`]'s own threads.
//!
//! - [`config`]: `ServeConfig`, the clap flags (each also an `RLATTACK_*` environment variable).
//! - [`body`]: request bodies: byte limit, deadline, the shared body budget, bounded drains.
//! - [`conn`]: the accept loop: header/idle timeouts, the connection cap, bounded shutdown.
//! - [`error`]: the one JSON error body and the status of each error class.
//! - [`pool`]: dedicated worker threads, admission limit (429), cancellation, panic capture.
//! - [`registry`]: policies by id; uploads are validated before they are swapped in.
//! - [`routes`](mod@routes): the handlers, each with its `#[utoipa::path]`.
//! - [`schema`]: the service's own answers (info, policies, health) and the document's examples.
//! - [`metrics`]: the Prometheus recorder and the per-route request metrics.

pub mod body;
pub mod config;
pub mod conn;
pub mod error;
pub mod metrics;
pub mod pool;
pub mod registry;
pub mod routes;
pub mod schema;

use crate::api::request::Limits;
use crate::error::{Error, Result};
pub use config::{LogFormat, ServeConfig};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "rlattack",
        description = "Adversarial observation attacks (DAPGD and baselines) on RL policies, over HTTP/JSON.\n\n\
Every error answers `{\"error\", \"error_type\", \"field\"?}`. Limits are listed by `GET /info`.",
        license(name = "Apache-2.0", identifier = "Apache-2.0"),
    ),
    tags(
        (name = "engine", description = "Attacks, actions, divergences"),
        (name = "policies", description = "The policies the service holds"),
        (name = "adversaries", description = "The learned adversaries (SA-RL, PA-AD) the service holds"),
        (name = "service", description = "Health, readiness, info, metrics, this document"),
    ),
    components(schemas(error::ErrorBody, crate::api::catalogue::ActivationName)),
    modifiers(&SecurityAddon),
)]
struct ApiDoc;

struct SecurityAddon;

impl utoipa::Modify for SecurityAddon {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "api_key",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("The server's --api-key, as `Authorization: Bearer KEY` (or `X-API-Key: KEY`); only PUT/DELETE need it"))
                    .build(),
            ),
        );
    }
}

/// What every handler shares.
pub struct Inner {
    pub config: ServeConfig,
    pub limits: Limits,
    pub timeout: Duration,
    /// `--body-read-timeout`.
    pub body_timeout: Duration,
    /// `--max-body-memory`.
    pub bodies: body::BodyBudget,
    /// `--max-response-memory`: the answers built and not yet sent.
    pub answers: body::BodyBudget,
    pub api_key: Option<String>,
    pub registry: registry::Registry,
    /// The learned adversaries by id (`--adversary-dir`, `PUT /v1/adversaries/{id}`).
    pub adversaries: registry::Registry,
    pub pool: Arc<pool::WorkerPool>,
    /// The small-request lane (`--small-lane-workers`), when there is one.
    pub small_lane: Option<SmallLane>,
    pub openapi_json: Arc<String>,
    /// Connections open now (held against `--max-connections`), for `/metrics`.
    pub open_connections: Arc<std::sync::atomic::AtomicUsize>,
}

/// Worker threads of their own for small requests, used when the main workers' admission is
/// full, with the limits a request must fit there.
pub struct SmallLane {
    pub pool: Arc<pool::WorkerPool>,
    pub limits: Limits,
}

#[derive(Clone)]
pub struct AppState(Arc<Inner>);

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}

fn api_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(routes::post_attack))
        .routes(routes!(routes::post_act))
        .routes(routes!(routes::post_divergence))
        .routes(routes!(routes::get_attacks))
        .routes(routes!(routes::list_policies))
        .routes(routes!(routes::get_policy, routes::put_policy, routes::delete_policy))
        .routes(routes!(routes::put_normalizer))
        .routes(routes!(routes::list_adversaries))
        .routes(routes!(routes::get_adversary, routes::put_adversary, routes::delete_adversary))
        .routes(routes!(routes::health))
        .routes(routes!(routes::ready))
        .routes(routes!(routes::info))
        .routes(routes!(routes::get_metrics))
        .routes(routes!(routes::get_openapi))
}

/// The OpenAPI document (what `rlattack openapi` prints and `openapi/openapi.json` holds).
pub fn openapi() -> serde_json::Value {
    let (_, api) = api_router().split_for_parts();
    document(&api)
}

/// The router's OpenAPI part as the document: its name-taking fields' enums added.
fn document(api: &utoipa::openapi::OpenApi) -> serde_json::Value {
    with_allowed_names(serde_json::to_value(api).expect("the OpenAPI document serializes"))
}

/// A document as the pretty JSON that is committed and served.
fn pretty(doc: &serde_json::Value) -> String {
    serde_json::to_string_pretty(doc).expect("the OpenAPI document serializes") + "\n"
}

/// The string fields that take one of a fixed set of names (`(schema, property, names)`), their
/// lists from the code that parses them, so the document cannot drift from what is accepted.
pub fn named_fields() -> Vec<(&'static str, &'static str, &'static [&'static str])> {
    use crate::api::catalogue as c;
    vec![
        ("AttackRequest", "attack", &crate::engine::attack::AttackKind::NAMES),
        ("AttackRequest", c::NORM.name, c::NORM.choices),
        ("AttackRequest", c::DIVERGENCE.name, c::DIVERGENCE.choices),
        ("AttackRequest", c::BUDGET_SPACE.name, c::BUDGET_SPACE.choices),
        ("AttackRequest", c::BACKEND.name, c::BACKEND.choices),
        ("ActRequest", "mode", &crate::api::ops::ACT_MODES),
    ]
}

/// The batches of rows a request carries (`(schema, property)`): at least one row, and each row
/// at least one value (the width the policy takes is the server's to check, per policy).
pub fn batch_fields() -> Vec<(&'static str, &'static str)> {
    vec![
        ("AttackRequest", "observations"),
        ("AttackRequest", "adversary_output"),
        ("ActRequest", "observations"),
        ("DivergenceRequest", "p_observations"),
        ("DivergenceRequest", "q_observations"),
    ]
}

/// The query parameters of `PUT /v1/adversaries/{id}` that take a name: the spec an SB3 zip
/// cannot carry in its file.
pub fn named_adversary_query() -> Vec<(&'static str, &'static [&'static str])> {
    vec![
        ("adversary", &crate::engine::attack::LEARNED_NAMES),
        ("objective", &crate::engine::adversary::OBJECTIVES),
        ("budget_space", crate::api::catalogue::BUDGET_SPACE.choices),
    ]
}

/// Puts [`named_fields`]' lists into the document as enums (with `null` where the field may be
/// null), [`batch_fields`]' least sizes, the adversary query's names likewise, and the rules of
/// its other two parameters.
fn with_allowed_names(mut doc: serde_json::Value) -> serde_json::Value {
    fn set_enum(schema: &mut serde_json::Value, names: &[&str]) {
        let nullable = schema["type"].as_array().is_some_and(|t| t.iter().any(|t| t == "null"));
        let mut values: Vec<serde_json::Value> = names.iter().map(|n| serde_json::Value::from(*n)).collect();
        if nullable {
            values.push(serde_json::Value::Null);
        }
        schema["enum"] = values.into();
    }
    for (schema, field, names) in named_fields() {
        let prop = &mut doc["components"]["schemas"][schema]["properties"][field];
        assert!(prop.is_object(), "{schema}.{field} is in the document");
        set_enum(prop, names);
    }
    for (schema, field) in batch_fields() {
        let prop = &mut doc["components"]["schemas"][schema]["properties"][field];
        assert!(prop["items"]["items"].is_object(), "{schema}.{field} is an array of rows in the document");
        prop["minItems"] = 1.into();
        prop["items"]["minItems"] = 1.into();
    }
    let params = doc["paths"]["/v1/adversaries/{id}"]["put"]["parameters"].as_array_mut().expect("PUT /v1/adversaries/{id} has parameters");
    for p in params.iter_mut() {
        let name = p["name"].as_str().unwrap_or_default().to_string();
        let schema = &mut p["schema"];
        if let Some((_, names)) = named_adversary_query().into_iter().find(|(n, _)| *n == name) {
            set_enum(schema, names);
        }
        match name.as_str() {
            "victim_sha256" => schema["pattern"] = "^[0-9A-Fa-f]{64}$".into(),
            "epsilon" => schema["exclusiveMinimum"] = 0.into(),
            _ => {}
        }
    }
    doc
}

/// `openapi()` as the pretty JSON that is committed.
pub fn openapi_json() -> String {
    pretty(&openapi())
}

/// A configured service: policies loaded, workers started, not yet listening.
pub struct Server {
    state: AppState,
    router: axum::Router,
}

impl Server {
    /// Loads the policies and starts the worker pool. Fails (naming the flag or file) on a bad
    /// configuration or a policy file that does not load.
    pub fn build(config: ServeConfig) -> Result<Server> {
        config.validate()?;
        let api_key = config.resolved_api_key()?;
        if api_key.is_none() {
            tracing::warn!("no API key (--api-key-file): anyone who reaches this port can upload and delete policies");
        }
        let registry = registry::Registry::new(config.registry_limits());
        // `--normalizer ID=PKL` names a policy's statistics before it is loaded: they take the
        // place of any found beside its file.
        let mut named: std::collections::BTreeMap<String, std::path::PathBuf> = config.normalizer_pairs()?.into_iter().collect();
        let policy_dir = match &config.policy_dir {
            Some(dir) => {
                registry.load_dir(dir, &mut named)?;
                Some(dir.clone())
            }
            None => {
                let dir = std::path::Path::new("policies");
                if dir.is_dir() {
                    registry.load_dir(dir, &mut named)?;
                    Some(dir.to_path_buf())
                } else {
                    tracing::warn!("no policies/ folder here; serving only --policy files and uploads");
                    None
                }
            }
        };
        for (id, mut file) in config.policy_pairs()? {
            file.normalizer = named.remove(&id).or(file.normalizer);
            registry.load_file(&id, &file)?;
        }
        if let Some((id, path)) = named.into_iter().next() {
            return Err(Error::invalid("--normalizer", format!("{id}={}: no policy {id:?} is loaded from a file", path.display())));
        }
        let adversaries = registry::Registry::sharing_memory(config.registry_limits(), &registry);
        // The adversaries trained against the served policies live beside them.
        let beside = policy_dir.map(|d| d.join("adversaries")).filter(|d| d.is_dir());
        if let Some(dir) = config.adversary_dir.clone().or(beside) {
            adversaries.load_adversary_dir(&dir)?;
        }
        let pool = pool::WorkerPool::new(config.workers(), config.max_concurrent());
        let small_lane = (config.small_lane_workers > 0).then(|| SmallLane {
            pool: pool::WorkerPool::new(config.small_lane_workers, config.small_lane_concurrent),
            limits: config.small_limits(),
        });
        let (router, api) = api_router().split_for_parts();
        // The document served is the committed one (`openapi_json`).
        let openapi_json = Arc::new(pretty(&document(&api)));
        let state = AppState(Arc::new(Inner {
            limits: config.limits(),
            timeout: config.timeout(),
            body_timeout: Duration::from_secs_f64(config.body_read_timeout),
            bodies: body::BodyBudget::new(config.max_body_memory, body::BudgetKind::Requests),
            answers: body::BodyBudget::new(config.max_response_memory, body::BudgetKind::Answers),
            api_key,
            registry,
            adversaries,
            pool,
            small_lane,
            openapi_json,
            config,
            open_connections: Arc::default(),
        }));
        let _ = metrics::handle();
        let swagger: axum::Router<AppState> =
            utoipa_swagger_ui::SwaggerUi::new("/docs").config(utoipa_swagger_ui::Config::from("/openapi.json")).into();
        let router = router
            .route_layer(axum::middleware::from_fn(metrics::track))
            .merge(swagger)
            .fallback(routes::not_found)
            .method_not_allowed_fallback(routes::method_not_allowed)
            .layer(axum::middleware::from_fn(routes::one_error_body))
            .layer(axum::middleware::from_fn(routes::close_after_errors))
            .layer(axum::middleware::from_fn_with_state(state.clone(), body::account_answer))
            .with_state(state.clone());
        Ok(Server { state, router })
    }

    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// The router, for in-process use.
    pub fn router(&self) -> axum::Router {
        self.router.clone()
    }

    /// Serves on `listener` until `shutdown` resolves; then stops accepting, lets the requests in
    /// flight finish within `--shutdown-grace` (cancelling the rest), and stops the workers.
    pub async fn run(self, listener: tokio::net::TcpListener, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
        let Server { state, router } = self;
        tracing::info!(
            addr = %listener.local_addr()?,
            policies = ?state.registry.ids(),
            workers = state.config.workers(),
            max_concurrent = state.pool.limit(),
            "rlattack serving"
        );
        let limits = conn::ConnLimits {
            header_read_timeout: Duration::from_secs_f64(state.config.header_read_timeout),
            max_connections: state.config.max_connections,
            shutdown_grace: Duration::from_secs_f64(state.config.shutdown_grace),
            write_timeout: Duration::from_secs_f64(state.config.write_timeout),
            send_buffer_bytes: state.config.send_buffer_bytes,
            eof_cancels: state.config.eof_cancels,
            open: state.open_connections.clone(),
        };
        let result = conn::serve(listener, router, limits, shutdown).await;
        let pools: Vec<_> = std::iter::once(state.pool.clone()).chain(state.small_lane.as_ref().map(|l| l.pool.clone())).collect();
        drop(state);
        tokio::task::spawn_blocking(move || pools.iter().for_each(|p| p.join())).await.ok();
        tracing::info!("rlattack stopped");
        result
    }

    /// Serves on a free loopback port from a thread of its own (with its own runtime): the
    /// tests' server and the racecar evaluator's in-process one. Returns once it listens.
    pub fn spawn_local(self) -> std::io::Result<LocalServer> {
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new().name("rlattack-local".into()).spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
            rt.block_on(async move {
                let listener = match tokio::net::TcpListener::bind("127.0.0.1:0").await.and_then(|l| Ok((l.local_addr()?, l))) {
                    Ok((addr, l)) => {
                        let _ = addr_tx.send(Ok(addr));
                        l
                    }
                    Err(e) => {
                        let _ = addr_tx.send(Err(e));
                        return Ok(());
                    }
                };
                self.run(listener, async move {
                    let _ = stop_rx.await;
                })
                .await
            })
        })?;
        let addr = match addr_rx.recv_timeout(Duration::from_secs(30)) {
            Ok(bound) => bound.map_err(|e| std::io::Error::new(e.kind(), format!("cannot bind 127.0.0.1:0: {e}")))?,
            Err(_) => return Err(std::io::Error::other("the in-process server did not start")),
        };
        Ok(LocalServer { addr, stop: Some(stop_tx), thread: Some(thread) })
    }
}

/// A server from [`Server::spawn_local`]; dropping it shuts the server down.
pub struct LocalServer {
    addr: std::net::SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<std::io::Result<()>>>,
}

impl LocalServer {
    pub fn addr(&self) -> std::net::SocketAddr {
        self.addr
    }

    /// Stops accepting, lets the requests in flight finish, joins the server's thread and gives
    /// what [`Server::run`] returned (Ok after the first call).
    pub fn shutdown(&mut self) -> std::io::Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take().map(|t| t.join()) {
            None => Ok(()),
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(std::io::Error::other("the in-process server's thread panicked")),
        }
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

/// SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutdown signal: finishing the requests in flight");
}

/// Sets up logging on stderr (`RUST_LOG`, default `info`) in the chosen format.
pub fn init_logging(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

/// `rlattack serve`: binds, prints `listening on http://ADDR` on stdout, serves until SIGINT or
/// SIGTERM.
pub fn serve_blocking(config: ServeConfig) -> Result<()> {
    let addr = format!("{}:{}", config.host, config.port);
    let server = Server::build(config)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("rlattack-io")
        .enable_all()
        .build()
        .map_err(|e| Error::internal(format!("tokio runtime: {e}")))?;
    rt.block_on(async move {
        let listener =
            tokio::net::TcpListener::bind(&addr).await.map_err(|e| Error::invalid("--host/--port", format!("cannot bind {addr}: {}", e.kind())))?;
        let local = listener.local_addr().map_err(|e| Error::internal(e.to_string()))?;
        {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "rlattack: listening on http://{local}");
            let _ = out.flush();
        }
        server.run(listener, shutdown_signal()).await.map_err(|e| Error::internal(format!("server: {e}")))
    })
}
