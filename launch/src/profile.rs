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
    /// The share of CPU time the hypervisor took from this machine during
    /// the run (`steal` of /proc/stat); `None` where there is no /proc/stat.
    pub cpu_steal_share: Option<f64>,
    pub hops: Vec<HopStats>,
}

/// The machine's cumulative CPU time counters (/proc/stat's `cpu` line, in ticks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuTimes {
    pub total: u64,
    pub steal: u64,
}

impl CpuTimes {
    /// The counters now, if this system has /proc/stat.
    pub fn now() -> Option<CpuTimes> {
        CpuTimes::parse(&std::fs::read_to_string("/proc/stat").ok()?)
    }

    /// The `cpu` line of a /proc/stat text: user nice system idle iowait irq softirq steal ...
    pub fn parse(stat: &str) -> Option<CpuTimes> {
        let line = stat.lines().find(|l| l.starts_with("cpu "))?;
        let fields: Vec<u64> = line
            .split_whitespace()
            .skip(1)
            .map(str::parse)
            .collect::<Result<_, _>>()
            .ok()?;
        // guest and guest_nice (fields 9 and 10) are already counted in user and nice.
        Some(CpuTimes {
            total: fields.iter().take(8).sum(),
            steal: *fields.get(7)?,
        })
    }

    /// The share of the time from `self` to `later` that was stolen.
    pub fn steal_share(self, later: CpuTimes) -> Option<f64> {
        let total = later.total.checked_sub(self.total).filter(|&t| t > 0)?;
        Some(later.steal.saturating_sub(self.steal) as f64 / total as f64)
    }
}

/// The nearest-rank percentile `p` of sorted `values`.
fn percentile(sorted: &[u64], p: f64) -> u64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

impl LatencyProfile {
    /// The statistics of `samples` (nanoseconds per hop), hops in [`Hop::ALL`]'s order.
    pub fn new(
        wait: String,
        envs: usize,
        cpu_steal_share: Option<f64>,
        samples: &BTreeMap<u8, Vec<u64>>,
    ) -> LatencyProfile {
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
        LatencyProfile {
            wait,
            envs,
            cpu_steal_share,
            hops,
        }
    }

    /// A text table, one row per hop.
    pub fn table(&self) -> String {
        let mut out = format!(
            "latency per hop, {} environments, hot-path wait {} (µs)\n",
            self.envs, self.wait
        );
        if let Some(share) = self.cpu_steal_share {
            // Stolen time stalls whichever process was spinning: the tail percentiles show it first.
            let _ = writeln!(
                out,
                "  CPU time stolen by the hypervisor during the run: {:.1} %",
                100.0 * share
            );
        }
        let _ = writeln!(
            out,
            "  {:<26} {:>8} {:>10} {:>10} {:>10} {:>10}",
            "hop", "count", "p50", "p90", "p99", "max"
        );
        for h in &self.hops {
            let _ = writeln!(
                out,
                "  {:<26} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
                h.hop, h.count, h.p50_us, h.p90_us, h.p99_us, h.max_us
            );
        }
        out
    }
}
