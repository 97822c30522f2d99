//! The connection layer: the accept loop, per-connection limits and a bounded graceful shutdown.
//!
//! `axum::serve` has no header or idle timeouts and no connection cap, and its graceful shutdown
//! waits for every connection however long a client takes. Here, per connection:
//! - hyper's header-read timeout runs whenever a request header is awaited, which covers a
//!   slowloris header, a connection that sends nothing, and a kept-alive connection idle between
//!   requests (`--header-read-timeout`); the body has its own deadline in the handlers;
//! - at most `--max-connections` are open; past it a new connection gets a canned 503 and is
//!   closed, so the process stays under its file-descriptor limit and `/health` keeps answering
//!   once the excess is shed;
//! - on shutdown every connection is asked to finish its request in flight and close; after
//!   `--shutdown-grace` the remaining ones are dropped, which also cancels their engine jobs.

use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;

/// What the accept loop needs from the configuration.
#[derive(Clone, Debug)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub max_connections: usize,
    pub shutdown_grace: Duration,
}

/// The answer a connection over the cap gets before it is closed.
fn over_capacity() -> Vec<u8> {
    let body = r#"{"error":"the service is at its limit of open connections (--max-connections); retry later","error_type":"overloaded"}"#;
    format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nconnection: close\r\nretry-after: 1\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Serves `router` on `listener` until `shutdown` resolves, then drains within the grace time.
pub async fn serve(
    listener: TcpListener,
    router: axum::Router,
    limits: ConnLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut conns = JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        // Reap finished connection tasks so the set does not grow.
        while conns.try_join_next().is_some() {}
        let (stream, _peer) = tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // EMFILE and friends: back off instead of spinning; the listener stays up.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let _ = stream.set_nodelay(true);
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            metrics::counter!("rlattack_rejected_total", "reason" => "connections").increment(1);
            conns.spawn(async move {
                let mut stream = stream;
                let _ = tokio::time::timeout(Duration::from_secs(1), stream.write_all(&over_capacity())).await;
                let _ = stream.shutdown().await;
            });
            continue;
        };
        let service = TowerToHyperService::new(router.clone());
        let header_timeout = limits.header_read_timeout;
        let mut stop = stop_rx.clone();
        conns.spawn(async move {
            let _slot = slot;
            let mut builder = http1::Builder::new();
            builder.timer(TokioTimer::new()).header_read_timeout(header_timeout).keep_alive(true);
            let conn = builder.serve_connection(TokioIo::new(stream), service);
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                _ = conn.as_mut() => {}
                _ = async { let _ = stop.wait_for(|s| *s).await; } => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
        });
    }
    drop(listener);
    let _ = stop_tx.send(true);
    let drained = tokio::time::timeout(limits.shutdown_grace, async { while conns.join_next().await.is_some() {} }).await;
    if drained.is_err() {
        tracing::warn!(open = conns.len(), grace_s = limits.shutdown_grace.as_secs_f64(), "shutdown grace over: closing the connections left");
        conns.abort_all();
        while conns.join_next().await.is_some() {}
    }
    Ok(())
}
