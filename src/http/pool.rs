//! The engine's worker pool: a fixed set of dedicated OS threads (never tokio workers) that run
//! whole requests, fed by a channel, with a hard cap on admitted work.
//!
//! * **Admission.** [`WorkerPool::submit`] takes a permit from a semaphore sized to the
//!   concurrency limit, or fails at once with [`ApiError::overloaded`] (429 + `Retry-After`):
//!   nothing queues without bound. The permit travels with the job and is released when the job
//!   has finished running, so a job whose client left still counts until it has stopped.
//! * **Cancellation.** Each job gets a cancel check that is true once the reply receiver is gone
//!   (the handler future was dropped: the client disconnected, or the server's deadline fired)
//!   or the job's deadline has passed. The engine polls it every iteration.
//! * **Panics.** A panic inside a job is caught on the worker, becomes a 500 for that request
//!   alone, and the worker goes on with the next job.
//! * **Shutdown.** Dropping the pool closes the channel; [`WorkerPool::join`] waits for the
//!   threads to finish what they hold.

use super::error::{ApiError, ApiResult};
use axum::http::StatusCode;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, OwnedSemaphorePermit, Semaphore};

type Job = Box<dyn FnOnce() + Send + 'static>;

/// Counters shared with the metrics endpoint.
#[derive(Default, Debug)]
pub struct PoolStats {
    /// Admitted jobs waiting for a worker.
    pub queued: AtomicUsize,
    /// Jobs running on a worker.
    pub running: AtomicUsize,
}

/// A taken admission permit ([`WorkerPool::admit`]); released when the job it runs has finished,
/// or when it is dropped unused.
pub struct Admission(OwnedSemaphorePermit);

pub struct WorkerPool {
    /// `None` once the pool is closing.
    tx: Mutex<Option<mpsc::Sender<Job>>>,
    permits: Arc<Semaphore>,
    limit: usize,
    threads: Mutex<Vec<JoinHandle<()>>>,
    pub stats: Arc<PoolStats>,
}

/// Why a job stopped early, as seen by the cancel check.
fn cancelled_error(deadline: Instant, timeout: Duration) -> ApiError {
    if Instant::now() >= deadline {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "deadline_exceeded",
            format!("the request ran past the server's deadline of {:.1} s; send fewer rows or iterations", timeout.as_secs_f64()),
            None,
        )
    } else {
        ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "cancelled", "the request was cancelled", None)
    }
}

impl WorkerPool {
    /// Starts `workers` threads admitting at most `limit` jobs (running + queued) at once.
    pub fn new(workers: usize, limit: usize) -> Arc<Self> {
        let workers = workers.max(1);
        let limit = limit.max(1);
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let threads = (0..workers)
            .map(|i| {
                let rx = rx.clone();
                std::thread::Builder::new()
                    .name(format!("rlattack-worker-{i}"))
                    .stack_size(crate::engine::attack::WORKER_STACK_BYTES)
                    .spawn(move || loop {
                        // Hold the lock only to take the next job.
                        let job = match rx.lock() {
                            Ok(guard) => guard.recv(),
                            Err(_) => return,
                        };
                        match job {
                            Ok(job) => job(),
                            Err(_) => return,
                        }
                    })
                    .expect("spawning a worker thread")
            })
            .collect();
        Arc::new(WorkerPool {
            tx: Mutex::new(Some(tx)),
            permits: Arc::new(Semaphore::new(limit)),
            limit,
            threads: Mutex::new(threads),
            stats: Arc::new(PoolStats::default()),
        })
    }

    pub fn limit(&self) -> usize {
        self.limit
    }

    /// True once [`Self::join`] has closed the queue.
    pub fn is_closed(&self) -> bool {
        self.tx.lock().map(|t| t.is_none()).unwrap_or(true)
    }

    /// Takes one of the `limit` admission permits, or answers 429 at once. Handlers take it
    /// before they read the request body, so bodies in memory are bounded too.
    pub fn admit(&self) -> ApiResult<Admission> {
        self.try_admit().ok_or_else(|| self.refusal())
    }

    /// The 429 of a full pool, counted.
    pub fn refusal(&self) -> ApiError {
        metrics::counter!("rlattack_rejected_total", "reason" => "overloaded").increment(1);
        ApiError::overloaded(self.limit)
    }

    /// [`Self::admit`] without an answer or a count, for a caller that has somewhere else to go.
    pub fn try_admit(&self) -> Option<Admission> {
        self.permits.clone().try_acquire_owned().ok().map(Admission)
    }

    /// Admits `work` or answers 429 at once; see [`Self::submit_admitted`].
    pub fn submit<T, F>(&self, timeout: Duration, work: F) -> ApiResult<impl std::future::Future<Output = ApiResult<T>> + Send>
    where
        T: Send + 'static,
        F: FnOnce(&(dyn Fn() -> bool + Sync)) -> ApiResult<T> + Send + 'static,
    {
        let admission = self.admit()?;
        self.submit_admitted(admission, timeout, work)
    }

    /// Queues `work` under an admission already taken. The returned future waits for the answer
    /// until the deadline; dropping it cancels the job.
    ///
    /// `work` gets the cancel check and returns the answer or the error to send.
    pub fn submit_admitted<T, F>(
        &self,
        admission: Admission,
        timeout: Duration,
        work: F,
    ) -> ApiResult<impl std::future::Future<Output = ApiResult<T>> + Send>
    where
        T: Send + 'static,
        F: FnOnce(&(dyn Fn() -> bool + Sync)) -> ApiResult<T> + Send + 'static,
    {
        let permit = admission.0;
        let deadline = Instant::now() + timeout;
        let (reply_tx, reply_rx) = oneshot::channel::<ApiResult<T>>();
        let stats = self.stats.clone();
        stats.queued.fetch_add(1, Ordering::SeqCst);
        let job: Job = Box::new(move || {
            stats.queued.fetch_sub(1, Ordering::SeqCst);
            stats.running.fetch_add(1, Ordering::SeqCst);
            let result = {
                let cancel = || reply_tx.is_closed() || Instant::now() >= deadline;
                if cancel() {
                    Err(cancelled_error(deadline, timeout))
                } else {
                    match catch_unwind(AssertUnwindSafe(|| work(&cancel))) {
                        Ok(Ok(v)) => Ok(v),
                        Ok(Err(e)) if e.body.error_type == "cancelled" => Err(cancelled_error(deadline, timeout)),
                        Ok(Err(e)) => Err(e),
                        Err(payload) => {
                            let what = payload
                                .downcast_ref::<&str>()
                                .map(|s| s.to_string())
                                .or_else(|| payload.downcast_ref::<String>().cloned())
                                .unwrap_or_default();
                            tracing::error!(panic = %what, "a worker job panicked");
                            metrics::counter!("rlattack_worker_panics_total").increment(1);
                            Err(ApiError::internal("the engine failed on this request (a worker panicked); the service goes on"))
                        }
                    }
                }
            };
            if let Err(e) = &result {
                if e.status == StatusCode::SERVICE_UNAVAILABLE {
                    // Past the deadline the waiting side has given up too (its receiver is
                    // gone): that is the deadline's doing, not the client's.
                    let reason = match e.body.error_type.as_str() {
                        "deadline_exceeded" => "deadline_exceeded",
                        _ if reply_tx.is_closed() => "client_gone",
                        other => other,
                    };
                    metrics::counter!("rlattack_cancelled_total", "reason" => reason.to_string()).increment(1);
                }
            }
            stats.running.fetch_sub(1, Ordering::SeqCst);
            drop(permit);
            let _ = reply_tx.send(result);
        });
        let sent = match self.tx.lock() {
            Ok(guard) => guard.as_ref().map(|tx| tx.send(job).is_ok()).unwrap_or(false),
            Err(_) => false,
        };
        if !sent {
            self.stats.queued.fetch_sub(1, Ordering::SeqCst);
            return Err(ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", "the service is shutting down", None));
        }
        Ok(async move {
            let tokio_deadline = tokio::time::Instant::from_std(deadline);
            match tokio::time::timeout_at(tokio_deadline, reply_rx).await {
                Ok(Ok(result)) => result,
                Ok(Err(_)) => Err(ApiError::internal("the worker dropped the request without an answer")),
                // The worker counts the work it stops (`rlattack_cancelled_total`); this answer
                // is counted with the other 503s.
                Err(_) => Err(cancelled_error(deadline, timeout)),
            }
        })
    }

    /// Closes the queue and waits for the workers to finish the jobs they hold.
    pub fn join(&self) {
        if let Ok(mut tx) = self.tx.lock() {
            tx.take();
        }
        let threads = match self.threads.lock() {
            Ok(mut t) => std::mem::take(&mut *t),
            Err(_) => return,
        };
        for t in threads {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap()
    }

    /// A panicking job answers 500 for itself; the same single worker then serves the next job.
    #[test]
    fn panic_becomes_500_and_the_worker_survives() {
        let pool = WorkerPool::new(1, 4);
        let rt = rt();
        let fut = pool.submit(Duration::from_secs(5), |_c| -> ApiResult<u32> { panic!("boom") }).unwrap();
        let err = rt.block_on(fut).unwrap_err();
        assert_eq!(err.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(err.body.error_type, "internal");
        assert!(!err.body.error.contains("boom"), "panic payloads are logged, not sent");
        let ok = rt.block_on(pool.submit(Duration::from_secs(5), |_c| Ok(7u32)).unwrap()).unwrap();
        assert_eq!(ok, 7);
        pool.join();
    }

    /// Past the limit, submit fails at once with 429 and Retry-After; the permit returns after the job.
    #[test]
    fn admission_limit_answers_429_at_once() {
        let pool = std::sync::Arc::new(WorkerPool::new(1, 1));
        let rt = rt();
        let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
        let first = pool
            .submit(Duration::from_secs(5), move |_c| {
                go_rx.recv().unwrap();
                Ok(1u32)
            })
            .unwrap();
        // The first job holds the only permit until `go` is sent, which happens only after the
        // second submit has answered: a submit that waited for a permit would never answer.
        let (answer_tx, answer_rx) = std::sync::mpsc::channel();
        let p = pool.clone();
        std::thread::spawn(move || answer_tx.send(p.submit(Duration::from_secs(5), |_c| Ok(2u32)).err()).unwrap());
        let err = answer_rx.recv_timeout(Duration::from_secs(30)).expect("submit answers without waiting").expect("second job must be refused");
        assert_eq!(err.status, StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(err.retry_after_s, Some(1));
        go_tx.send(()).unwrap();
        assert_eq!(rt.block_on(first).unwrap(), 1);
        assert_eq!(rt.block_on(pool.submit(Duration::from_secs(5), |_c| Ok(3u32)).unwrap()).unwrap(), 3);
        pool.join();
    }

    /// Dropping the answer future turns the job's cancel check true.
    #[test]
    fn dropping_the_future_cancels_the_job() {
        let pool = WorkerPool::new(1, 2);
        let (started_tx, started_rx) = std::sync::mpsc::channel::<()>();
        let (seen_tx, seen_rx) = std::sync::mpsc::channel::<bool>();
        let fut = pool
            .submit(Duration::from_secs(30), move |cancel| {
                started_tx.send(()).unwrap();
                let t = Instant::now();
                while !cancel() && t.elapsed() < Duration::from_secs(30) {
                    std::thread::sleep(Duration::from_millis(1));
                }
                seen_tx.send(cancel()).unwrap();
                Ok(())
            })
            .unwrap();
        started_rx.recv_timeout(Duration::from_secs(30)).expect("the job starts");
        drop(fut);
        let seen = seen_rx.recv_timeout(Duration::from_secs(60)).expect("the job must stop");
        assert!(seen, "the job stopped because it was cancelled, not at its own time limit");
        pool.join();
    }

    /// A job past its deadline stops with 503 deadline_exceeded.
    #[test]
    fn deadline_stops_the_job() {
        let pool = WorkerPool::new(1, 2);
        let rt = rt();
        let fut = pool
            .submit(Duration::from_millis(100), |cancel| -> ApiResult<()> {
                let t = Instant::now();
                while t.elapsed() < Duration::from_secs(10) {
                    if cancel() {
                        return Err(crate::Error::Cancelled { message: "stopped".into() }.into());
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                Ok(())
            })
            .unwrap();
        // The job returns an error only when its cancel check turns true (else Ok after 10 s).
        let err = rt.block_on(fut).unwrap_err();
        assert_eq!(err.status, StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(err.body.error_type, "deadline_exceeded");
        pool.join();
    }
}
