//! One allocator setting for every candle training or inference loop.

/// A batch's activations (a few hundred KB to a few MB) lie above glibc's
/// mmap threshold: each would be mapped, zero-filled page by page and
/// unmapped again at every step, which took 15 % of a SAC training step and
/// a quarter of a Prompt-DT one in profiles. Raising the thresholds keeps
/// them on the heap, where freed blocks are reused. Process-wide; call it
/// before the loop allocates.
pub fn keep_tensors_on_the_heap() {
    // SAFETY: mallopt only changes allocator thresholds and is safe to call at any time.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
