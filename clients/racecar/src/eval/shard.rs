//! Sharded evaluations: `racecar eval --shard I/N` runs its share of the (cell, episode) work
//! and writes a *part*; `racecar merge` combines the parts into the report one run would give.
//!
//! Exactness: every episode depends only on its environment seed and on the per-row randomness
//! of the service (a row gives the same bytes alone or in any batch), so an episode's return,
//! cost and per-step diagnostics are the same whichever shard runs it; the report is rebuilt from
//! the per-episode values in episode order. A merged report equals the single run's byte for byte
//! apart from the wall times, the server counts and `requests` (a part's requests are the steps of
//! its own longest episode; the merge keeps the largest, which is the single run's).

use super::report::{self, Report, ServerCount};
use super::{Cell, CellOutcome, EpisodeResult, EvalConfig, Shard};
use serde::{Deserialize, Serialize};

pub const PART_FORMAT: &str = "racecar-eval-part-v1";

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PartCell {
    pub cell: Cell,
    pub episodes: Vec<EpisodeResult>,
    pub requests: u64,
    pub wall_s: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Part {
    pub format: String,
    pub shard: Shard,
    /// What must agree between parts (`jobs` aside), and makes the report.
    pub config: EvalConfig,
    pub in_process_server: bool,
    pub cells: Vec<PartCell>,
    pub servers: Vec<ServerCount>,
    pub wall_s: f64,
}

impl Part {
    pub fn new(cfg: &EvalConfig, shard: Shard, outcomes: &[CellOutcome], servers: Vec<ServerCount>, in_process: bool, wall_s: f64) -> Part {
        Part {
            format: PART_FORMAT.into(),
            shard,
            config: cfg.clone(),
            in_process_server: in_process,
            cells: outcomes
                .iter()
                .map(|o| PartCell { cell: o.cell.clone(), episodes: o.episodes.clone(), requests: o.requests, wall_s: o.wall_s })
                .collect(),
            servers,
            wall_s,
        }
    }
}

/// A learned row's episodes must all come from one adversary file: a file replaced between the
/// shards' starts would otherwise make one row of two adversaries.
fn check_same_adversary_files(p: &Part, first: &Part) -> Result<(), String> {
    let count = first.shard.count;
    for (c, f) in p.cells.iter().zip(&first.cells) {
        let (c, f) = (&c.cell, &f.cell);
        if c.adversary.is_some() && c.adversary == f.adversary && c.adversary_sha256 != f.adversary_sha256 {
            let (Some(a), Some(b)) = (&c.adversary_sha256, &f.adversary_sha256) else {
                return Err(format!("{f}: one of the parts does not record which adversary file it served (a build before that was recorded)"));
            };
            return Err(format!(
                "{f}: shard {}/{count} served adversary file sha256 {}…, shard {}/{count} {}… (the file changed between the shards' starts; \
                 run the shards again against one file)",
                p.shard.index,
                &a[..a.len().min(16)],
                first.shard.index,
                &b[..b.len().min(16)],
            ));
        }
    }
    Ok(())
}

/// Combines the parts of one sharded evaluation (every shard exactly once, the same configuration
/// and cells) into its report.
pub fn merge(parts: &[Part]) -> Result<Report, String> {
    let first = parts.first().ok_or("no parts to merge")?;
    if let Some(p) = parts.iter().find(|p| p.format != PART_FORMAT) {
        return Err(format!("a part has format {:?}; this build merges {PART_FORMAT:?}", p.format));
    }
    let count = first.shard.count;
    if count == 0 {
        return Err("a part says it is one of 0 shards".into());
    }
    // `jobs` (cells in flight) changes no result: parts may differ in it.
    let mut seen = vec![false; count];
    for p in parts {
        if p.shard.count != count {
            return Err(format!("parts of {} and of {} shards cannot be merged", count, p.shard.count));
        }
        if p.shard.index >= count {
            return Err(format!("a part says it is shard {}/{count}", p.shard.index));
        }
        if !p.config.same_episodes(&first.config) {
            return Err(format!("shard {}/{} was run with another configuration than shard {}/{}", p.shard.index, count, first.shard.index, count));
        }
        if std::mem::replace(&mut seen[p.shard.index], true) {
            return Err(format!("shard {}/{count} is given twice", p.shard.index));
        }
        check_same_adversary_files(p, first)?;
        let cells: Vec<&Cell> = p.cells.iter().map(|c| &c.cell).collect();
        if cells != first.cells.iter().map(|c| &c.cell).collect::<Vec<_>>() {
            return Err(format!("shard {}/{count} holds other cells than shard {}/{count}", p.shard.index, first.shard.index));
        }
    }
    report::check_one_kernel_variant(parts.iter().flat_map(|p| &p.servers), "the shards")?;
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(format!("shard {missing}/{count} is missing"));
    }
    let cfg = first.config.clone();
    let n = cfg.episodes * cfg.seeds;
    let mut outcomes = Vec::with_capacity(first.cells.len());
    for (i, c) in first.cells.iter().enumerate() {
        let episodes: Vec<EpisodeResult> = parts.iter().flat_map(|p| p.cells[i].episodes.iter().cloned()).collect();
        let mut ks: Vec<usize> = episodes.iter().map(|e| e.k).collect();
        ks.sort_unstable();
        if ks != (0..n).collect::<Vec<_>>() {
            return Err(format!("cell {} does not have each of its {n} episodes exactly once across the parts", c.cell));
        }
        let requests = parts.iter().map(|p| p.cells[i].requests).max().unwrap_or(0);
        let wall = parts.iter().map(|p| p.cells[i].wall_s).sum();
        outcomes.push(CellOutcome::from_episodes(c.cell.clone(), episodes, requests, wall));
    }
    let servers = parts.iter().flat_map(|p| p.servers.iter().cloned()).collect();
    let wall = parts.iter().map(|p| p.wall_s).fold(0.0, f64::max);
    Ok(report::build(&cfg, &outcomes, servers, parts.iter().all(|p| p.in_process_server), wall))
}
