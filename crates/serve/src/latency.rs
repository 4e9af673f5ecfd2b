//! Request latencies kept for percentiles: a bounded window of the most recent requests.

use std::collections::VecDeque;

/// How many recent requests the percentiles cover.
pub const WINDOW: usize = 10_000;

/// One request's times, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// From the frame's arrival to the reply's encoding: what openpi reports as the server's
    /// `infer_ms`.
    pub server_ms: f64,
    /// The model's share: the sampling of the batch the request ran in.
    pub model_ms: f64,
    /// Waiting for the model (other requests ahead in the queue).
    pub queue_ms: f64,
}

/// The window and totals.
#[derive(Debug)]
pub struct Latency {
    recent: VecDeque<Sample>,
    requests: u64,
    errors: u64,
}

/// Percentiles of one quantity.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// A summary of the window.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Requests answered since the start.
    pub requests: u64,
    /// Requests answered with an error since the start.
    pub errors: u64,
    /// Requests in the window.
    pub window: usize,
    /// Server time per request.
    pub server_ms: Option<Percentiles>,
    /// Model time per request.
    pub model_ms: Option<Percentiles>,
    /// Server time outside the model and the queue: decoding, image resizing, normalizing,
    /// tokenizing, encoding the reply.
    pub outside_model_ms: Option<Percentiles>,
}

impl Default for Latency {
    /// The whole window allocated up front, so the server's memory does not grow with it.
    fn default() -> Latency {
        Latency {
            recent: VecDeque::with_capacity(WINDOW),
            requests: 0,
            errors: 0,
        }
    }
}

impl Latency {
    /// Adds one answered request.
    pub fn record(&mut self, sample: Sample) {
        if self.recent.len() == WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back(sample);
        self.requests += 1;
    }

    /// Counts one request answered with an error.
    pub fn record_error(&mut self) {
        self.errors += 1;
    }

    /// Percentiles over the window.
    pub fn summary(&self) -> Summary {
        let of = |f: &dyn Fn(&Sample) -> f64| percentiles(self.recent.iter().map(f).collect());
        Summary {
            requests: self.requests,
            errors: self.errors,
            window: self.recent.len(),
            server_ms: of(&|s| s.server_ms),
            model_ms: of(&|s| s.model_ms),
            outside_model_ms: of(&|s| (s.server_ms - s.model_ms - s.queue_ms).max(0.0)),
        }
    }
}

/// Nearest-rank percentiles; `None` for no values.
pub fn percentiles(mut values: Vec<f64>) -> Option<Percentiles> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let rank =
        |p: f64| values[((p * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
    Some(Percentiles {
        p50: rank(0.50),
        p90: rank(0.90),
        p99: rank(0.99),
        max: values[values.len() - 1],
    })
}

impl std::fmt::Display for Percentiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "p50 {:.2} / p90 {:.2} / p99 {:.2} / max {:.2} ms",
            self.p50, self.p90, self.p99, self.max
        )
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_and_the_window_is_bounded() {
        let p = percentiles((1..=100).map(f64::from).collect()).unwrap();
        assert_eq!((p.p50, p.p90, p.p99, p.max), (50.0, 90.0, 99.0, 100.0));
        assert_eq!(percentiles(vec![]), None);
        let mut l = Latency::default();
        for i in 0..(WINDOW + 5) {
            l.record(Sample {
                server_ms: i as f64,
                model_ms: 0.0,
                queue_ms: 0.0,
            });
        }
        let s = l.summary();
        assert_eq!((s.requests, s.window), ((WINDOW + 5) as u64, WINDOW));
    }
}
