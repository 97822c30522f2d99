//! The rlattack service started in-process on a free loopback port, for `racecar eval` without
//! `--server`: the evaluator still talks HTTP to it, exactly as to a remote server.

use rlattack::http::{ServeConfig, Server};
use std::path::Path;

pub struct LocalServer {
    pub url: String,
    server: rlattack::http::LocalServer,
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
        let server = server.spawn_local().map_err(|e| format!("in-process server: {e}"))?;
        Ok(LocalServer { url: format!("http://{}", server.addr()), server })
    }

    /// Stops accepting, lets requests in flight finish, joins the server thread.
    pub fn stop(&mut self) {
        let _ = self.server.shutdown();
    }
}
