//! Counters of the server, exposed as Prometheus text on `GET /metrics`: requests, errors,
//! refusals for load, connections, batch sizes and request latency.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

/// Upper bounds of the batch-size histogram.
const BATCH_BUCKETS: [usize; 8] = [1, 2, 4, 8, 16, 32, 64, 128];
/// Upper bounds of the latency histogram, in seconds.
const LATENCY_BUCKETS: [f64; 10] = [0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0];

/// A cumulative histogram with fixed buckets (Prometheus semantics: `le` bounds, `+Inf`).
#[derive(Debug)]
struct Histogram<const N: usize> {
    counts: [AtomicU64; N],
    over: AtomicU64,
    sum_micros: AtomicU64,
}

impl<const N: usize> Default for Histogram<N> {
    fn default() -> Self {
        Self {
            counts: std::array::from_fn(|_| AtomicU64::new(0)),
            over: AtomicU64::new(0),
            sum_micros: AtomicU64::new(0),
        }
    }
}

impl<const N: usize> Histogram<N> {
    /// Counts `value` in the first bucket whose bound is at least it; `sum` in millionths.
    fn observe(&self, bucket: Option<usize>, sum_micros: u64) {
        match bucket {
            Some(i) => self.counts[i].fetch_add(1, Ordering::Relaxed),
            None => self.over.fetch_add(1, Ordering::Relaxed),
        };
        self.sum_micros.fetch_add(sum_micros, Ordering::Relaxed);
    }

    fn render(&self, name: &str, help: &str, bounds: &[String], out: &mut String) {
        out.push_str(&format!("# HELP {name} {help}\n# TYPE {name} histogram\n"));
        let mut cumulative = 0;
        for (i, le) in bounds.iter().enumerate() {
            cumulative += self.counts[i].load(Ordering::Relaxed);
            out.push_str(&format!("{name}_bucket{{le=\"{le}\"}} {cumulative}\n"));
        }
        cumulative += self.over.load(Ordering::Relaxed);
        out.push_str(&format!("{name}_bucket{{le=\"+Inf\"}} {cumulative}\n"));
        let sum = self.sum_micros.load(Ordering::Relaxed) as f64 / 1e6;
        out.push_str(&format!("{name}_sum {sum}\n{name}_count {cumulative}\n"));
    }
}

/// Every counter of one server.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Requests answered with actions.
    pub served: AtomicUsize,
    /// Requests refused because they were malformed or inference failed.
    pub refused: AtomicUsize,
    /// Requests and connections refused because the server was at its limits.
    pub busy: AtomicUsize,
    /// WebSocket connections accepted.
    pub connections: AtomicUsize,
    /// WebSocket connections open now.
    pub active: AtomicUsize,
    /// Connections closed by the server after `idle_timeout` without a request.
    pub idle_closed: AtomicUsize,
    batch_sizes: Histogram<8>,
    latency: Histogram<10>,
}

impl Metrics {
    /// Records one forward pass of `n` requests.
    pub fn batch(&self, n: usize) {
        let bucket = BATCH_BUCKETS.iter().position(|&b| n <= b);
        self.batch_sizes.observe(bucket, n as u64 * 1_000_000);
    }

    /// Records the time from a request's arrival to its reply being sent.
    pub fn latency(&self, d: Duration) {
        let s = d.as_secs_f64();
        let bucket = LATENCY_BUCKETS.iter().position(|&b| s <= b);
        self.latency.observe(bucket, d.as_micros() as u64);
    }

    /// The Prometheus text exposition of every counter.
    pub fn render(&self) -> String {
        let mut out = String::new();
        for (name, help, v) in [
            (
                "maniflow_requests_total",
                "Requests answered with actions.",
                &self.served,
            ),
            (
                "maniflow_request_errors_total",
                "Requests refused as malformed or failed in inference.",
                &self.refused,
            ),
            (
                "maniflow_busy_total",
                "Requests and connections refused at the server's limits.",
                &self.busy,
            ),
            (
                "maniflow_connections_total",
                "WebSocket connections accepted.",
                &self.connections,
            ),
            (
                "maniflow_idle_closed_total",
                "Connections closed after the idle timeout.",
                &self.idle_closed,
            ),
        ] {
            out.push_str(&format!(
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}\n",
                v.load(Ordering::Relaxed)
            ));
        }
        out.push_str(&format!(
            "# HELP maniflow_connections_open WebSocket connections open now.\n# TYPE \
             maniflow_connections_open gauge\nmaniflow_connections_open {}\n",
            self.active.load(Ordering::Relaxed)
        ));
        let bounds: Vec<String> = BATCH_BUCKETS.iter().map(|b| b.to_string()).collect();
        self.batch_sizes.render(
            "maniflow_batch_size",
            "Requests per forward pass.",
            &bounds,
            &mut out,
        );
        let bounds: Vec<String> = LATENCY_BUCKETS.iter().map(|b| b.to_string()).collect();
        self.latency.render(
            "maniflow_request_seconds",
            "Time from a request's arrival to its reply.",
            &bounds,
            &mut out,
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_with_sums() {
        let m = Metrics::default();
        for n in [1, 3, 3, 200] {
            m.batch(n);
        }
        m.latency(Duration::from_micros(1500));
        let text = m.render();
        assert!(
            text.contains("maniflow_batch_size_bucket{le=\"1\"} 1\n"),
            "{text}"
        );
        assert!(text.contains("maniflow_batch_size_bucket{le=\"4\"} 3\n"));
        assert!(text.contains("maniflow_batch_size_bucket{le=\"128\"} 3\n"));
        assert!(text.contains("maniflow_batch_size_bucket{le=\"+Inf\"} 4\n"));
        assert!(text.contains("maniflow_batch_size_sum 207\n"));
        assert!(text.contains("maniflow_request_seconds_bucket{le=\"0.001\"} 0\n"));
        assert!(text.contains("maniflow_request_seconds_bucket{le=\"0.002\"} 1\n"));
        assert!(text.contains("maniflow_request_seconds_sum 0.0015\n"));
    }
}
