//! CPU kernels for candle custom operations with hand-written backward
//! passes (SAC's networks here, Prompt-DT's fused layers in pd-model): the
//! same `gemm` kernels candle uses, on plain slices.

use candle_core::{CpuStorage, Layout};
use gemm::Parallelism;

/// `dst[m, n] = a · b` (or `+=` with `accumulate`), `a` being `[m, k]`, or
/// stored as `[k, m]` with `a_t`, and `b` `[k, n]`, or stored `[n, k]` with `b_t`.
#[allow(clippy::too_many_arguments)]
pub fn matmul(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, a_t: bool, b_t: bool, accumulate: bool) {
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n, "matmul operands too short");
    let (a_cs, a_rs) = if a_t { (m as isize, 1) } else { (1, k as isize) };
    let (b_cs, b_rs) = if b_t { (k as isize, 1) } else { (1, n as isize) };
    // SAFETY: the slices hold at least m·n, m·k and k·n values (checked
    // above) and the strides address exactly those.
    unsafe {
        gemm::gemm(m, n, k, dst.as_mut_ptr(), 1, n as isize, accumulate, a.as_ptr(), a_cs, a_rs, b.as_ptr(), b_cs, b_rs, 1.0, 1.0, false, false, false, Parallelism::None);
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

