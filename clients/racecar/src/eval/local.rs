//! The rlattack service started in-process on a free loopback port, for `racecar eval` without
//! `--server`: the evaluator still talks HTTP to it, exactly as to a remote server.

use rlattack::http::{ServeConfig, Server};
use std::path::Path;
use std::time::Duration;

pub struct LocalServer {
    pub url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<std::io::Result<()>>>,
}

impl LocalServer {
    /// Serves every policy file in `policy_dir` (ids = file stems) with `workers` engine threads.
    pub fn start(policy_dir: &Path, workers: usize) -> Result<LocalServer, String> {
        if !policy_dir.is_dir() {
            return Err(format!("--policy-dir {}: no such folder", policy_dir.display()));
        }
        let args: Vec<String> = vec![
            "--policy-dir".into(),
            policy_dir.display().to_string(),
            "--host".into(),
            "127.0.0.1".into(),
            "--port".into(),
            "0".into(),
            "--workers".into(),
            workers.max(1).to_string(),
            // Full-size batches (3000 rows × 100 iterations) take well under a second; the
            // default 30 s deadline is kept generous for loaded machines.
            "--request-timeout".into(),
            "300".into(),
        ];
        let config = ServeConfig::from_args(args).map_err(|e| format!("in-process server flags: {e}"))?;
        let server = Server::build(config).map_err(|e| format!("in-process server: {e}"))?;
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("rlattack-local".into())
            .spawn(move || {
                let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
                rt.block_on(async move {
                    let listener = match tokio::net::TcpListener::bind("127.0.0.1:0").await {
                        Ok(l) => l,
                        Err(e) => {
                            let _ = addr_tx.send(Err(e.to_string()));
                            return Ok(());
                        }
                    };
                    let _ = addr_tx.send(listener.local_addr().map_err(|e| e.to_string()));
                    server
                        .run(listener, async move {
                            let _ = stop_rx.await;
                        })
                        .await
                })
            })
            .map_err(|e| format!("in-process server thread: {e}"))?;
        let addr = addr_rx
            .recv_timeout(Duration::from_secs(30))
            .map_err(|_| "in-process server did not start".to_string())?
            .map_err(|e| format!("in-process server cannot bind 127.0.0.1:0: {e}"))?;
        Ok(LocalServer { url: format!("http://{addr}"), stop: Some(stop_tx), thread: Some(thread) })
    }

    /// Stops accepting, lets requests in flight finish, joins the server thread.
    pub fn stop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        self.stop();
    }
}
