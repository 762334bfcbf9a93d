//! Prometheus metrics without a process-global recorder: the state owns its counters, so
//! several servers (as in the tests) can live in one process.
//!
//! Request latency is a histogram per route template (`/v1/scenes/{id}/localize`, not the
//! concrete path, to keep cardinality bounded) and status class.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds of the latency buckets, in seconds.
const BUCKETS: [f64; 12] = [0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

#[derive(Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    fn observe(&mut self, seconds: f64) {
        for (bound, count) in BUCKETS.iter().zip(self.counts.iter_mut()) {
            if seconds <= *bound {
                *count += 1;
            }
        }
        self.count += 1;
        self.sum += seconds;
    }
}

#[derive(Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, String, u16), Histogram>>,
}

impl Metrics {
    pub fn observe_request(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        let mut requests = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        requests
            .entry((method.to_owned(), route.to_owned(), status))
            .or_default()
            .observe(elapsed.as_secs_f64());
    }

    /// Renders the request histograms, followed by `extra` gauges (name, help, value).
    pub fn render(&self, extra: &[(&str, &str, f64)]) -> String {
        let mut out = String::new();
        let name = "ofvl_http_request_duration_seconds";
        let _ = writeln!(out, "# HELP {name} HTTP request latency by route and status.");
        let _ = writeln!(out, "# TYPE {name} histogram");
        let requests = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        for ((method, route, status), h) in requests.iter() {
            let labels = format!("method=\"{method}\",route=\"{route}\",status=\"{status}\"");
            for (bound, count) in BUCKETS.iter().zip(h.counts.iter()) {
                let _ = writeln!(out, "{name}_bucket{{{labels},le=\"{bound}\"}} {count}");
            }
            let _ = writeln!(out, "{name}_bucket{{{labels},le=\"+Inf\"}} {}", h.count);
            let _ = writeln!(out, "{name}_sum{{{labels}}} {}", h.sum);
            let _ = writeln!(out, "{name}_count{{{labels}}} {}", h.count);
        }
        for (gauge, help, value) in extra {
            let _ = writeln!(out, "# HELP {gauge} {help}\n# TYPE {gauge} gauge\n{gauge} {value}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let metrics = Metrics::default();
        metrics.observe_request("GET", "/healthz", 200, Duration::from_millis(20));
        metrics.observe_request("GET", "/healthz", 200, Duration::from_millis(300));
        let text = metrics.render(&[("ofvl_jobs_running", "Jobs running.", 1.0)]);
        let route = "method=\"GET\",route=\"/healthz\",status=\"200\"";
        assert!(text.contains(&format!("_bucket{{{route},le=\"0.01\"}} 0")));
        assert!(text.contains(&format!("_bucket{{{route},le=\"0.025\"}} 1")));
        assert!(text.contains(&format!("_bucket{{{route},le=\"0.5\"}} 2")));
        assert!(text.contains(&format!("_count{{{route}}} 2")));
        assert!(text.contains("ofvl_jobs_running 1"));
    }
}
