//! CPU kernels for candle custom operations with hand-written backward
//! passes (SAC's networks here, Prompt-DT's fused layers in pd-model): the
//! same `gemm` kernels candle uses, on plain slices.

use candle_core::{CpuStorage, Layout};
use gemm::Parallelism;

/// Products of at least this many multiply-adds are split over the cores
/// (a Prompt-DT training step's are 200–630 million). Below it, waking the
/// workers costs more than it saves: with the threshold at 2²⁰, one
/// environment's action, whose products are 1–4 million, took 1.84–2.53 ms
/// on 2 threads in eight runs against 1.45–1.75 ms on one in four (the
/// hour's first, 2.81 ms, aside; `cargo bench -p pd-model --bench
/// prompt_dt`, 2026-12-21).
const THREADED_FROM: usize = 1 << 23;

/// `dst[m, n] = a · b` (or `+=` with `accumulate`), `a` being `[m, k]`, or
/// stored as `[k, m]` with `a_t`, and `b` `[k, n]`, or stored `[n, k]` with `b_t`.
/// A large product runs on candle's threads (`RAYON_NUM_THREADS`); gemm
/// splits the output, not the sums, so every value is the serial one bit for bit.
/// On one of those threads already (a caller that split its own work over
/// them, as `PromptDt::next_action` splits its batch) it stays on that thread.
#[allow(clippy::too_many_arguments)]
pub fn matmul(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, a_t: bool, b_t: bool, accumulate: bool) {
    let parallelism = match crate::threads::candle_threads() {
        threads if threads > 1 && m * n * k >= THREADED_FROM && rayon::current_thread_index().is_none() => Parallelism::Rayon(threads),
        _ => Parallelism::None,
    };
    matmul_with(parallelism, dst, a, b, m, k, n, a_t, b_t, accumulate);
}

#[allow(clippy::too_many_arguments)]
fn matmul_with(parallelism: Parallelism, dst: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, a_t: bool, b_t: bool, accumulate: bool) {
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n, "matmul operands too short");
    let (a_cs, a_rs) = if a_t { (m as isize, 1) } else { (1, k as isize) };
    let (b_cs, b_rs) = if b_t { (k as isize, 1) } else { (1, n as isize) };
    // SAFETY: the slices hold at least m·n, m·k and k·n values (checked
    // above) and the strides address exactly those.
    unsafe {
        gemm::gemm(m, n, k, dst.as_mut_ptr(), 1, n as isize, accumulate, a.as_ptr(), a_cs, a_rs, b.as_ptr(), b_cs, b_rs, 1.0, 1.0, false, false, false, parallelism);
    }
}

/// Adds the column sums of the first `n` rows of `g` (rows of `width`) to `into`.
pub fn column_sums(g: &[f32], n: usize, width: usize, into: &mut [f32]) {
    for row in g.chunks_exact(width).take(n) {
        into.iter_mut().zip(row).for_each(|(s, v)| *s += v);
    }
}

/// Whether a custom operation's backward pass must produce a gradient for `t`.
pub fn needs_grad(t: &candle_core::Tensor) -> bool {
    t.track_op() || t.is_variable()
}

/// The f32 values of a contiguous tensor's storage.
pub fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<f32>()?[start..end]),
        None => candle_core::bail!("a fused operation needs contiguous inputs"),
    }
}


#[cfg(test)]
mod tests {
    use super::*;

    /// Prompt-DT's shapes (60 tokens of width 128, inner 512, for 1 and 32
    /// environments), forward and both backward layouts, and an odd one.
    #[test]
    fn a_threaded_product_equals_the_serial_one_bit_for_bit() {
        let shapes = [(60, 128, 384), (60, 128, 512), (60, 512, 128), (1920, 128, 512), (1920, 512, 128), (128, 1920, 512), (97, 131, 389)];
        for (m, k, n) in shapes {
            for (a_t, b_t) in [(false, true), (false, false), (true, false)] {
                let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 0.37).collect();
                let b: Vec<f32> = (0..k * n).map(|i| ((i * 104_729 % 997) as f32 / 498.5 - 1.0) * 0.21).collect();
                let start: Vec<f32> = (0..m * n).map(|i| (i % 13) as f32 * 0.01).collect();
                let (mut serial, mut threaded) = (start.clone(), start);
                matmul_with(Parallelism::None, &mut serial, &a, &b, m, k, n, a_t, b_t, true);
                matmul_with(Parallelism::Rayon(2), &mut threaded, &a, &b, m, k, n, a_t, b_t, true);
                let differing = serial.iter().zip(&threaded).filter(|(s, t)| s.to_bits() != t.to_bits()).count();
                assert_eq!(differing, 0, "{m}x{k}x{n} (a_t {a_t}, b_t {b_t}): {differing} of {} values differ", m * n);
            }
        }
    }
}
