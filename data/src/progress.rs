//! Progress of long reads, logged now and then: a fresh index of a large mixture reads every
//! episode once, which can take minutes before the first step.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Counts finished items of `total` from any thread and logs `done of total` at most once per
/// interval (the first report one interval after the start).
pub(crate) struct Progress {
    what: String,
    total: usize,
    every: Duration,
    done: AtomicUsize,
    last: Mutex<Instant>,
}

impl Progress {
    /// How often a long read reports.
    pub(crate) const EVERY: Duration = Duration::from_secs(10);

    /// Progress over `total` items of `what` (e.g. "synth_push train episodes").
    pub(crate) fn new(what: impl Into<String>, total: usize) -> Self {
        Self::every(what, total, Self::EVERY)
    }

    fn every(what: impl Into<String>, total: usize, every: Duration) -> Self {
        Progress { what: what.into(), total, every, done: AtomicUsize::new(0), last: Mutex::new(Instant::now()) }
    }

    /// One more item finished; the count reported, when a report was due.
    pub(crate) fn tick(&self) -> Option<usize> {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        // A thread that finds another reporting skips: a report is a sample, not a ledger.
        let mut last = self.last.try_lock().ok()?;
        if last.elapsed() < self.every {
            return None;
        }
        *last = Instant::now();
        tracing::info!("indexing {}: {done} of {} read", self.what, self.total);
        Some(done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// Ticks from many threads are all counted, and reports come only once the interval has
    /// passed.
    #[test]
    fn every_tick_counts_and_reports_wait_for_the_interval() {
        let always = Progress::every("episodes", 1000, Duration::ZERO);
        let reported: Vec<usize> = (0..1000).into_par_iter().filter_map(|_| always.tick()).collect();
        assert_eq!(always.done.load(Ordering::Relaxed), 1000);
        assert!(!reported.is_empty() && reported.iter().all(|&n| (1..=1000).contains(&n)), "{reported:?}");

        let rarely = Progress::every("episodes", 10, Duration::from_secs(3600));
        assert!((0..10).all(|_| rarely.tick().is_none()), "reported before its interval");
    }
}
