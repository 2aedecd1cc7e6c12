//! Which threads run candle's element-wise operations.

/// candle 0.11 hands every element-wise operation of 64 Ki values or more
/// to a pool of its own (sized by `CANDLE_NUM_THREADS`, by default
/// `RAYON_NUM_THREADS`), one caller at a time, and its worker spins between
/// operations. Our passes split their work over rayon's threads themselves
/// (a Prompt-DT training batch into parts, `next_action`'s batch into runs
/// of environments); beside them that pool only makes the parts queue and
/// takes a core from them: a data-parallel training step at batch 128 on 2
/// cores ran at 112 segments/s with the pool and 245 without it (`cargo
/// bench -p pd-model --bench prompt_dt`, 2026-12-21). This turns the pool
/// off (`CANDLE_NUM_THREADS=1`) unless the user set it.
///
/// Call it first in `main`, before any thread starts: it writes the
/// process environment, and candle reads it once.
pub fn keep_elementwise_work_on_the_caller() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: called at the start of `main`, before any other thread exists to read the environment.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}
