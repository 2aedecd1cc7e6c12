//! CPU kernels for candle custom operations with hand-written backward
//! passes (SAC's networks here, Prompt-DT's fused layers in pd-model): the
//! same `gemm` kernels candle uses, on plain slices.

use candle_core::{CpuStorage, Layout};
use gemm::Parallelism;

/// Products of at least this many multiply-adds are split over the cores
/// (a Prompt-DT training step's are 200–630 million); below it, waking the
/// workers costs more than it saves (docs/performance.md, "Thresholds").
const THREADED_FROM: usize = 1 << 23;

/// `dst[m, n] = a · b` (or `+=` with `accumulate`), `a` being `[m, k]`, or
/// stored as `[k, m]` with `a_t`, and `b` `[k, n]`, or stored `[n, k]` with `b_t`.
/// A large product runs on candle's threads (`RAYON_NUM_THREADS`); gemm
/// splits the output, not the sums, so every value is the serial one bit for bit.
/// On one of those threads already (a caller that split its own work over
/// them, as `PromptDt::next_action` splits its batch) it stays on that thread.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    a_t: bool,
    b_t: bool,
    accumulate: bool,
) {
    matmul_with(
        parallelism_for(m, k, n),
        dst,
        a,
        b,
        m,
        k,
        n,
        a_t,
        b_t,
        accumulate,
    );
}

/// `a · b` as [`matmul`] gives it, into a new vector that is never
/// zero-filled: gemm writes every value without reading the destination.
pub fn product(
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    a_t: bool,
    b_t: bool,
) -> Vec<f32> {
    assert!(
        a.len() >= m * k && b.len() >= k * n,
        "matmul operands too short"
    );
    let mut dst: Vec<f32> = Vec::with_capacity(m * n);
    // SAFETY: `dst` has room for m·n values and the operands hold theirs
    // (checked above); gemm without accumulating writes each destination
    // value and reads none, so all are initialised before the length is set.
    unsafe {
        gemm_into(
            parallelism_for(m, k, n),
            dst.as_mut_ptr(),
            a,
            b,
            m,
            k,
            n,
            a_t,
            b_t,
            false,
        );
        dst.set_len(m * n);
    }
    dst
}

/// Candle's threads for a large product, unless already on one of them.
fn parallelism_for(m: usize, k: usize, n: usize) -> Parallelism {
    match crate::threads::candle_threads() {
        threads
            if threads > 1
                && m * n * k >= THREADED_FROM
                && rayon::current_thread_index().is_none() =>
        {
            Parallelism::Rayon(threads)
        }
        _ => Parallelism::None,
    }
}

#[allow(clippy::too_many_arguments)]
fn matmul_with(
    parallelism: Parallelism,
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    a_t: bool,
    b_t: bool,
    accumulate: bool,
) {
    assert!(
        dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n,
        "matmul operands too short"
    );
    // SAFETY: the slices hold at least m·n, m·k and k·n values (checked above).
    unsafe {
        gemm_into(
            parallelism,
            dst.as_mut_ptr(),
            a,
            b,
            m,
            k,
            n,
            a_t,
            b_t,
            accumulate,
        )
    }
}

/// [`gemm_placed`] for `dst` `[m, n]` row-major and `a`, `b` row-major or,
/// with `a_t`, `b_t`, stored transposed.
///
/// # Safety
/// As [`gemm_placed`]: `dst` must have room for m·n values, initialised if
/// `accumulate`, and `a` and `b` hold at least m·k and k·n.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_into(
    parallelism: Parallelism,
    dst: *mut f32,
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    a_t: bool,
    b_t: bool,
    accumulate: bool,
) {
    let place = |transposed: bool, rows: usize, cols: usize| {
        if transposed {
            Strided::rows(0, rows).t()
        } else {
            Strided::rows(0, cols)
        }
    };
    // SAFETY: passed on from the caller.
    unsafe {
        gemm_placed(
            parallelism,
            dst,
            Strided::rows(0, n),
            a,
            place(a_t, m, k),
            b,
            place(b_t, k, n),
            m,
            k,
            n,
            accumulate,
        )
    }
}

/// gemm's `dst = a · b` (or `+=` with `accumulate`) for the places `d`,
/// `sa` and `sb` say.
///
/// # Safety
/// Every element the places address for `[m, n]`, `[m, k]` and `[k, n]`
/// lies in `dst`'s allocation and in `a` and `b`; `dst`'s are initialised
/// if `accumulate` (gemm reads none of them otherwise).
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_placed(
    parallelism: Parallelism,
    dst: *mut f32,
    d: Strided,
    a: &[f32],
    sa: Strided,
    b: &[f32],
    sb: Strided,
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    let stride = |s: usize| s as isize;
    // SAFETY: the caller vouches for every address the places give.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.add(d.offset),
            stride(d.cols),
            stride(d.rows),
            accumulate,
            a.as_ptr().add(sa.offset),
            stride(sa.cols),
            stride(sa.rows),
            b.as_ptr().add(sb.offset),
            stride(sb.cols),
            stride(sb.rows),
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// Where a matrix lies in a slice: element (i, j) at `offset + i·rows + j·cols`.
#[derive(Debug, Clone, Copy)]
pub struct Strided {
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
}

impl Strided {
    /// Row-major rows `row_stride` values apart, from `offset`.
    pub fn rows(offset: usize, row_stride: usize) -> Strided {
        Strided {
            offset,
            rows: row_stride,
            cols: 1,
        }
    }

    /// The transpose of the matrix `self` places.
    pub fn t(self) -> Strided {
        Strided {
            offset: self.offset,
            rows: self.cols,
            cols: self.rows,
        }
    }

    /// Whether an `r × c` matrix placed so fits in `len` values.
    fn fits(self, r: usize, c: usize, len: usize) -> bool {
        r == 0 || c == 0 || self.offset + (r - 1) * self.rows + (c - 1) * self.cols < len
    }
}

/// `dst = a · b` (or `+=` with `accumulate`) for `a` `[m, k]`, `b` `[k, n]`
/// and `dst` `[m, n]` where their [`Strided`] places say, on the calling
/// thread: an attention's small per-sequence products, read in place from a
/// layer's output.
#[allow(clippy::too_many_arguments)]
pub fn matmul_strided(
    dst: &mut [f32],
    d: Strided,
    a: &[f32],
    sa: Strided,
    b: &[f32],
    sb: Strided,
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
) {
    assert!(
        d.fits(m, n, dst.len()) && sa.fits(m, k, a.len()) && sb.fits(k, n, b.len()),
        "strided matmul operands out of their slices"
    );
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: every element the places address lies in its slice (checked above).
    unsafe {
        gemm_placed(
            Parallelism::None,
            dst.as_mut_ptr(),
            d,
            a,
            sa,
            b,
            sb,
            m,
            k,
            n,
            accumulate,
        )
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
pub fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
) -> candle_core::Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<f32>()?[start..end]),
        None => candle_core::bail!("a fused operation needs contiguous inputs"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A strided product against the sum written out, over views that skip
    /// columns and rows and read a transpose in place, with and without
    /// accumulating; a view past its slice is refused.
    #[test]
    fn a_strided_product_is_the_written_out_sum() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..40 * 3)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
            .collect();
        let b: Vec<f32> = (0..9 * 12)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 30.0)
            .collect();
        // a: rows 3·8 apart from offset 2; b: the transpose of 3 × 7 rows of 12, from offset 1.
        let (sa, sb) = (Strided::rows(2, 24), Strided::rows(1, 12).t());
        let d = Strided {
            offset: 4,
            rows: 9,
            cols: 2,
        };
        for accumulate in [false, true] {
            let start: Vec<f32> = (0..64).map(|i| i as f32 * 0.5).collect();
            let mut dst = start.clone();
            matmul_strided(&mut dst, d, &a, sa, &b, sb, m, k, n, accumulate);
            for i in 0..m {
                for j in 0..n {
                    let sum: f32 = (0..k)
                        .map(|p| {
                            a[sa.offset + i * sa.rows + p * sa.cols]
                                * b[sb.offset + p * sb.rows + j * sb.cols]
                        })
                        .sum();
                    let at = d.offset + i * d.rows + j * d.cols;
                    let expected = sum + if accumulate { start[at] } else { 0.0 };
                    assert!(
                        (dst[at] - expected).abs() < 1e-4,
                        "({i}, {j}), accumulate {accumulate}: {} against {expected}",
                        dst[at]
                    );
                }
            }
            let untouched = (0..64)
                .filter(|&at| {
                    (0..m).all(|i| (0..n).all(|j| at != d.offset + i * d.rows + j * d.cols))
                })
                .all(|at| dst[at] == start[at]);
            assert!(untouched, "only the destination's view is written");
        }
        let refused = std::panic::catch_unwind(|| {
            matmul_strided(
                &mut [0.0; 8],
                Strided::rows(0, 3),
                &a,
                sa,
                &b,
                sb,
                m,
                k,
                n,
                false,
            )
        });
        assert!(refused.is_err(), "a destination view past its slice");
    }

    /// Prompt-DT's shapes (60 tokens of width 128, inner 512, for 1 and 32
    /// environments), forward and both backward layouts, and an odd one.
    #[test]
    fn a_threaded_product_equals_the_serial_one_bit_for_bit() {
        let shapes = [
            (60, 128, 384),
            (60, 128, 512),
            (60, 512, 128),
            (1920, 128, 512),
            (1920, 512, 128),
            (128, 1920, 512),
            (97, 131, 389),
        ];
        for (m, k, n) in shapes {
            for (a_t, b_t) in [(false, true), (false, false), (true, false)] {
                let a: Vec<f32> = (0..m * k)
                    .map(|i| ((i * 7919 % 1000) as f32 / 500.0 - 1.0) * 0.37)
                    .collect();
                let b: Vec<f32> = (0..k * n)
                    .map(|i| ((i * 104_729 % 997) as f32 / 498.5 - 1.0) * 0.21)
                    .collect();
                let start: Vec<f32> = (0..m * n).map(|i| (i % 13) as f32 * 0.01).collect();
                let (mut serial, mut threaded) = (start.clone(), start);
                matmul_with(
                    Parallelism::None,
                    &mut serial,
                    &a,
                    &b,
                    m,
                    k,
                    n,
                    a_t,
                    b_t,
                    true,
                );
                matmul_with(
                    Parallelism::Rayon(2),
                    &mut threaded,
                    &a,
                    &b,
                    m,
                    k,
                    n,
                    a_t,
                    b_t,
                    true,
                );
                let differing = serial
                    .iter()
                    .zip(&threaded)
                    .filter(|(s, t)| s.to_bits() != t.to_bits())
                    .count();
                assert_eq!(
                    differing,
                    0,
                    "{m}x{k}x{n} (a_t {a_t}, b_t {b_t}): {differing} of {} values differ",
                    m * n
                );
            }
        }
    }
}
