//! A progress line on stderr: redrawn in place on a terminal, a plain line every 10 % otherwise.

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Default)]
pub struct Counters {
    /// Env steps done (or skipped, when an episode ends early, so the total is reached).
    pub steps: AtomicU64,
    pub total_steps: AtomicU64,
    pub cells_done: AtomicUsize,
    pub requests: AtomicU64,
}

pub struct Progress {
    pub counters: Arc<Counters>,
    cells: usize,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Progress {
    pub fn new(total_steps: u64, cells: usize, enabled: bool) -> Progress {
        let counters = Arc::new(Counters::default());
        counters.total_steps.store(total_steps, Ordering::Relaxed);
        let stop = Arc::new(AtomicBool::new(false));
        let thread = enabled.then(|| {
            let (c, s) = (counters.clone(), stop.clone());
            std::thread::spawn(move || draw_loop(&c, cells, &s))
        });
        Progress { counters, cells, stop, thread }
    }

    pub fn finish(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    pub fn cells(&self) -> usize {
        self.cells
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.finish();
    }
}

fn line(c: &Counters, cells: usize, t0: Instant) -> (f64, String) {
    let done = c.steps.load(Ordering::Relaxed);
    let total = c.total_steps.load(Ordering::Relaxed).max(1);
    let frac = (done as f64 / total as f64).min(1.0);
    let width = 30;
    let filled = (frac * width as f64).round() as usize;
    let secs = t0.elapsed().as_secs_f64();
    let eta = if frac > 0.0 { secs / frac - secs } else { f64::NAN };
    let eta = if eta.is_finite() { format!("{:.0}s", eta) } else { "?".into() };
    let text = format!(
        "[{}{}] {:5.1}%  {done}/{total} env-steps  cells {}/{cells}  {} requests  {:.0}s elapsed, ETA {eta}",
        "#".repeat(filled),
        " ".repeat(width - filled),
        100.0 * frac,
        c.cells_done.load(Ordering::Relaxed),
        c.requests.load(Ordering::Relaxed),
        secs,
    );
    (frac, text)
}

fn draw_loop(c: &Counters, cells: usize, stop: &AtomicBool) {
    let t0 = Instant::now();
    let tty = std::io::stderr().is_terminal();
    let mut next_mark = 0.1;
    loop {
        let finished = stop.load(Ordering::Relaxed);
        let (frac, text) = line(c, cells, t0);
        let mut err = std::io::stderr().lock();
        if tty {
            let _ = write!(err, "\r{text}\x1b[K");
            if finished {
                let _ = writeln!(err);
            }
        } else if frac + 1e-9 >= next_mark || finished {
            let _ = writeln!(err, "{text}");
            while next_mark <= frac + 1e-9 {
                next_mark += 0.1;
            }
        }
        let _ = err.flush();
        drop(err);
        if finished {
            return;
        }
        std::thread::sleep(Duration::from_millis(if tty { 200 } else { 500 }));
    }
}
