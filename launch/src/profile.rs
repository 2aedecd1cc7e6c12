//! Latency statistics per hop, from the latency samples every process of a
//! run publishes when profiling is on (receive minus send time, stamped on
//! CLOCK_MONOTONIC where the message is received).

use std::collections::BTreeMap;
use std::fmt::Write;

use pd_protocol::Hop;
use serde::Serialize;

/// Count and percentiles of one hop, in microseconds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HopStats {
    pub hop: &'static str,
    pub count: usize,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

/// Every hop of one run, under one wait strategy.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyProfile {
    /// The hot path's wait strategy.
    pub wait: String,
    /// Environments in the batch.
    pub envs: usize,
    pub hops: Vec<HopStats>,
}

/// The nearest-rank percentile `p` of sorted `values`.
fn percentile(sorted: &[u64], p: f64) -> u64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

impl LatencyProfile {
    /// The statistics of `samples` (nanoseconds per hop), hops in [`Hop::ALL`]'s order.
    pub fn new(wait: String, envs: usize, samples: &BTreeMap<u8, Vec<u64>>) -> LatencyProfile {
        let hops = Hop::ALL
            .iter()
            .filter_map(|&hop| {
                let mut values = samples.get(&(hop as u8))?.clone();
                if values.is_empty() {
                    return None;
                }
                values.sort_unstable();
                let us = |ns: u64| ns as f64 / 1000.0;
                Some(HopStats {
                    hop: hop.name(),
                    count: values.len(),
                    p50_us: us(percentile(&values, 50.0)),
                    p90_us: us(percentile(&values, 90.0)),
                    p99_us: us(percentile(&values, 99.0)),
                    max_us: us(*values.last().expect("not empty")),
                })
            })
            .collect();
        LatencyProfile { wait, envs, hops }
    }

    /// A text table, one row per hop.
    pub fn table(&self) -> String {
        let mut out = format!("latency per hop, {} environments, hot-path wait {} (µs)\n", self.envs, self.wait);
        let _ = writeln!(out, "  {:<26} {:>8} {:>10} {:>10} {:>10} {:>10}", "hop", "count", "p50", "p90", "p99", "max");
        for h in &self.hops {
            let _ = writeln!(out, "  {:<26} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1}", h.hop, h.count, h.p50_us, h.p90_us, h.p99_us, h.max_us);
        }
        out
    }
}
