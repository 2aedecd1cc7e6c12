//! How many threads candle's work runs on, and which threads run its
//! element-wise operations.

use std::sync::OnceLock;

/// candle's thread count (`RAYON_NUM_THREADS`, else the physical cores),
/// read once: with `RAYON_NUM_THREADS` unset, candle 0.11 counts the cores
/// from `/proc/cpuinfo` at every call, and the kernel interrupts every CPU
/// to fill that file in. A profile of a data-parallel training step on 2
/// cores found 9 % of its time there, from the call in every matrix product.
pub fn candle_threads() -> usize {
    static THREADS: OnceLock<usize> = OnceLock::new();
    *THREADS.get_or_init(candle_core::utils::get_num_threads)
}

/// Settles candle's threading for the whole process, each setting only if
/// the user did not make it:
///
/// * `RAYON_NUM_THREADS` to [`candle_threads`], so that candle's own calls
///   (every product of its `matmul`) read the variable instead of
///   `/proc/cpuinfo`; rayon's pool then has as many threads as candle's
///   products use.
/// * `CANDLE_NUM_THREADS=1`: candle 0.11 hands every element-wise operation
///   of 64 Ki values or more to a pool of its own (sized by this variable,
///   by default `RAYON_NUM_THREADS`), one caller at a time, and its worker
///   spins between operations. Our passes split their work over rayon's
///   threads themselves (a Prompt-DT training batch into parts,
///   `next_action`'s batch into runs of environments); beside them that
///   pool only makes the parts queue and takes a core from them
///   (docs/performance.md, "Thresholds").
///
/// Call it first in `main`, before any thread starts: it writes the
/// process environment, which candle and rayon read once.
pub fn settle_candle_threads() {
    let mut settled = Vec::new();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // Counted here, not cached: a command may still choose its own
        // count before the first product reads it (`pd experiment` runs a
        // cell on one thread).
        let threads = candle_core::utils::get_num_threads().to_string();
        // SAFETY: called at the start of `main`, before any other thread exists to read the environment.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads) };
        settled.push("RAYON_NUM_THREADS");
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: as above.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
        settled.push("CANDLE_NUM_THREADS");
    }
    let _ = SETTLED.set(settled);
}

static SETTLED: OnceLock<Vec<&'static str>> = OnceLock::new();

/// The variables [`settle_candle_threads`] set, the user having set none of
/// them: a launcher takes them out of its children's environment, so that
/// each child settles its own, under the CPUs it is pinned to, and a
/// command may set them otherwise.
pub fn settled_variables() -> &'static [&'static str] {
    SETTLED.get().map_or(&[], Vec::as_slice)
}
