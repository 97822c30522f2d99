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
//!   `--shutdown-grace` the remaining ones are dropped, which also cancels their engine jobs;
//! - an answer the client does not read is dropped with its connection once a write has made no
//!   progress for `--write-timeout`, and the kernel holds at most `--send-buffer-bytes` (doubled
//!   by Linux for its bookkeeping) of it: unsent answers cost a bounded, documented amount;
//! - a client that half-closes its sending side after a whole request (`shutdown(SHUT_WR)`, as
//!   some HTTP/1.0 tools do) still gets its answer: a read EOF is not a disconnect. A job is
//!   cancelled when its connection fails (a reset, a failed write), not on a half-close
//!   (`--eof-cancels` chooses the other way). A client that reads slowly cannot keep its answer
//!   alive by reading a byte now and then: the kernel wakes a writer only once a third of the
//!   send buffer is free, so until then the write stays pending and the timeout runs.

use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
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
    /// `--write-timeout`: how long a write may make no progress before the connection is dropped.
    pub write_timeout: Duration,
    /// `--send-buffer-bytes`: the socket's SO_SNDBUF (the kernel doubles it).
    pub send_buffer_bytes: usize,
    /// `--eof-cancels`: a read EOF mid-request closes the connection (no half-close).
    pub eof_cancels: bool,
    /// Counts the connections open now (those holding a slot).
    pub open: Arc<AtomicUsize>,
}

/// A connection's place in the open count, given back when the connection ends.
struct Counted(Arc<AtomicUsize>);

impl Counted {
    fn new(open: &Arc<AtomicUsize>) -> Self {
        open.fetch_add(1, Ordering::SeqCst);
        Counted(open.clone())
    }
}

impl Drop for Counted {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// A connection's socket, shared with the task that watches it for a reset, with a write
/// timeout: a write that stays pending (the client reads nothing, its window is full) for longer
/// than the timeout fails with `TimedOut`, and hyper then closes the connection and drops the
/// answer it held.
struct Socket {
    stream: Arc<tokio::net::TcpStream>,
    timeout: Duration,
    stalled_since: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

type IoPoll<T> = std::task::Poll<std::io::Result<T>>;

impl Socket {
    /// Fails a write that has waited for room longer than the timeout; any progress resets it.
    fn watch<T>(&mut self, cx: &mut std::task::Context<'_>, r: IoPoll<T>) -> IoPoll<T> {
        use std::task::Poll;
        match r {
            Poll::Ready(v) => {
                self.stalled_since = None;
                Poll::Ready(v)
            }
            Poll::Pending => {
                let timeout = self.timeout;
                let timer = self.stalled_since.get_or_insert_with(|| Box::pin(tokio::time::sleep(timeout)));
                if timer.as_mut().poll(cx).is_ready() {
                    metrics::counter!("rlattack_write_timeouts_total").increment(1);
                    // An abortive close (RST, as nginx's reset_timedout_connection): a plain close
                    // would leave the unsent bytes in the kernel, retried to a client that reads
                    // nothing, for minutes after the connection is gone.
                    let _ = socket2::SockRef::from(&*self.stream).set_linger(Some(Duration::ZERO));
                    Poll::Ready(Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "the client read nothing within --write-timeout")))
                } else {
                    Poll::Pending
                }
            }
        }
    }

    /// One non-blocking write attempt after the socket says it has room.
    fn write_with(&self, cx: &mut std::task::Context<'_>, write: impl Fn(&tokio::net::TcpStream) -> std::io::Result<usize>) -> IoPoll<usize> {
        use std::task::Poll;
        loop {
            match self.stream.poll_write_ready(cx) {
                Poll::Ready(Ok(())) => {}
                other => return other.map(|r| r.map(|()| 0)),
            }
            match write(&self.stream) {
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                r => return Poll::Ready(r),
            }
        }
    }
}

impl tokio::io::AsyncRead for Socket {
    fn poll_read(self: std::pin::Pin<&mut Self>, cx: &mut std::task::Context<'_>, buf: &mut tokio::io::ReadBuf<'_>) -> IoPoll<()> {
        use std::task::Poll;
        if buf.remaining() == 0 {
            // Nothing to read into (a read of 0 bytes would look like an EOF).
            return Poll::Ready(Ok(()));
        }
        loop {
            match self.stream.poll_read_ready(cx) {
                Poll::Ready(Ok(())) => {}
                other => return other,
            }
            // Into the buffer's unfilled part as it is (no zeroing first).
            match self.stream.try_read_buf(buf) {
                Ok(_) => return Poll::Ready(Ok(())),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) => return Poll::Ready(Err(e)),
            }
        }
    }
}

impl tokio::io::AsyncWrite for Socket {
    fn poll_write(mut self: std::pin::Pin<&mut Self>, cx: &mut std::task::Context<'_>, buf: &[u8]) -> IoPoll<usize> {
        let r = self.write_with(cx, |s| s.try_write(buf));
        self.watch(cx, r)
    }
    fn poll_write_vectored(mut self: std::pin::Pin<&mut Self>, cx: &mut std::task::Context<'_>, bufs: &[std::io::IoSlice<'_>]) -> IoPoll<usize> {
        let r = self.write_with(cx, |s| s.try_write_vectored(bufs));
        self.watch(cx, r)
    }
    fn is_write_vectored(&self) -> bool {
        true
    }
    fn poll_flush(self: std::pin::Pin<&mut Self>, _cx: &mut std::task::Context<'_>) -> IoPoll<()> {
        // Writes go straight to the socket: nothing is buffered here.
        std::task::Poll::Ready(Ok(()))
    }
    fn poll_shutdown(self: std::pin::Pin<&mut Self>, _cx: &mut std::task::Context<'_>) -> IoPoll<()> {
        std::task::Poll::Ready(socket2::SockRef::from(&*self.stream).shutdown(std::net::Shutdown::Write))
    }
}

/// Resolves when the socket reports an error (a reset: the client closed with data unread, or
/// aborted). hyper reads nothing while a request is being answered (it lets a half-closed client
/// wait for its answer), so this is how a client that went away cancels its job.
async fn reset(stream: &tokio::net::TcpStream) {
    loop {
        match stream.ready(tokio::io::Interest::ERROR).await {
            Ok(r) if r.is_error() => return,
            Ok(_) => continue,
            Err(_) => return,
        }
    }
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
        // A fixed send buffer (no autotuning up to tcp_wmem's 4 MiB): what the kernel holds of
        // unsent answers is bounded per connection.
        let _ = socket2::SockRef::from(&stream).set_send_buffer_size(limits.send_buffer_bytes);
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
        let (header_timeout, eof_cancels) = (limits.header_read_timeout, limits.eof_cancels);
        let stream = Arc::new(stream);
        let io = Socket { stream: stream.clone(), timeout: limits.write_timeout, stalled_since: None };
        let mut stop = stop_rx.clone();
        let counted = Counted::new(&limits.open);
        conns.spawn(async move {
            let _slot = (slot, counted);
            let mut builder = http1::Builder::new();
            builder.timer(TokioTimer::new()).header_read_timeout(header_timeout).keep_alive(true).half_close(!eof_cancels);
            let conn = builder.serve_connection(TokioIo::new(io), service);
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                _ = conn.as_mut() => {}
                // Dropping the connection drops the handler, which cancels its job.
                _ = reset(&stream) => {}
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
