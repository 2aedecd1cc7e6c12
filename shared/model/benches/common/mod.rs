//! What the model benchmarks share.

use std::time::Instant;

/// The median of `repeats` timings of `f`, in seconds, after one warm-up call.
pub fn median_seconds(repeats: usize, f: impl FnMut()) -> f64 {
    median(&sorted_seconds(repeats, f))
}

/// The middle value of `sorted` (fastest first).
pub fn median(sorted: &[f64]) -> f64 {
    sorted[sorted.len() / 2]
}

/// `repeats` timings of `f`, in seconds, fastest first, after one warm-up call.
pub fn sorted_seconds(repeats: usize, mut f: impl FnMut()) -> Vec<f64> {
    f();
    let mut times: Vec<f64> = (0..repeats)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times
}
