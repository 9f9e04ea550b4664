//! Prometheus metrics, rendered by hand in the text exposition format:
//! request counts, solve-time histograms, and (read from the database at
//! scrape time, so every replica reports the same) jobs by status.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use crate::job::JobStatus;

/// Upper bounds of the solve-time histogram buckets, seconds.
const BUCKETS_S: [f64; 12] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.5, 1.0, 10.0, 60.0,
];

/// A cumulative histogram of durations.
#[derive(Debug, Default)]
pub struct Histogram {
    counts: [AtomicU64; BUCKETS_S.len()],
    count: AtomicU64,
    /// Sum in nanoseconds, so it can be atomic.
    sum_ns: AtomicU64,
}

impl Histogram {
    /// Records one duration.
    pub fn observe(&self, seconds: f64) {
        for (bound, c) in BUCKETS_S.iter().zip(&self.counts) {
            if seconds <= *bound {
                c.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_ns
            .fetch_add((seconds * 1e9) as u64, Ordering::Relaxed);
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        for (bound, c) in BUCKETS_S.iter().zip(&self.counts) {
            let _ = writeln!(
                out,
                "{name}_bucket{{le=\"{bound}\"}} {}",
                c.load(Ordering::Relaxed)
            );
        }
        let count = self.count.load(Ordering::Relaxed);
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(
            out,
            "{name}_sum {}",
            self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9
        );
        let _ = writeln!(out, "{name}_count {count}");
    }
}

/// The process's metrics.
#[derive(Debug, Default)]
pub struct Telemetry {
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    /// Wall time of background job solves.
    pub job_solve_seconds: Histogram,
    /// Wall time of synchronous solves.
    pub sync_solve_seconds: Histogram,
}

impl Telemetry {
    /// Counts one request by protocol-level route, method and status.
    pub fn request(&self, route: &str, method: &str, status: u16) {
        let mut map = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        *map.entry((route.to_string(), method.to_string(), status))
            .or_default() += 1;
    }

    /// The exposition text.
    pub fn render(&self, jobs: Option<&[(JobStatus, u64)]>) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "# HELP eapshape_database_up Whether the database answered this scrape's job count.\n# TYPE eapshape_database_up gauge\neapshape_database_up {}",
            u8::from(jobs.is_some())
        );
        // Without the database there are no counts: absent, not zero, so
        // a dashboard does not read an outage as an empty queue.
        if let Some(jobs) = jobs {
            let _ = writeln!(
                out,
                "# HELP eapshape_jobs Jobs in the database by status.\n# TYPE eapshape_jobs gauge"
            );
            for (status, n) in jobs {
                let _ = writeln!(out, "eapshape_jobs{{status=\"{}\"}} {n}", status.name());
            }
            let queued = jobs
                .iter()
                .find(|(s, _)| *s == JobStatus::Queued)
                .map_or(0, |(_, n)| *n);
            let _ = writeln!(
                out,
                "# HELP eapshape_queue_depth Jobs waiting for a worker.\n# TYPE eapshape_queue_depth gauge\neapshape_queue_depth {queued}"
            );
        }
        self.job_solve_seconds.render(
            &mut out,
            "eapshape_job_solve_seconds",
            "Wall time of background job solves.",
        );
        self.sync_solve_seconds.render(
            &mut out,
            "eapshape_sync_solve_seconds",
            "Wall time of synchronous solves.",
        );
        let _ = writeln!(out, "# HELP eapshape_requests_total Requests served.\n# TYPE eapshape_requests_total counter");
        let map = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        for ((route, method, status), n) in map.iter() {
            let _ = writeln!(
                out,
                "eapshape_requests_total{{route=\"{route}\",method=\"{method}\",status=\"{status}\"}} {n}"
            );
        }
        out
    }
}
