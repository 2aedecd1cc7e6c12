//! Numerics shared by every candle model of the workspace (SAC's networks in
//! pd-experts, Prompt-DT and the diffuser in pd-model), and the one way files
//! are written.
//!
//! * [`kernels`]: the `gemm` kernels of custom operations with hand-written
//!   backward passes.
//! * [`threads`] and [`heap`]: the thread count and the allocator setting
//!   every training or inference loop starts with.
//! * [`adamw`]: the optimiser of every training of pd-model, its state saved
//!   for resuming; [`adam`]: SAC's Adam, one loop per parameter.
//! * [`seeded_init`]: parameter initialisation drawn from seeded streams.
//! * [`atomic`]: files written to a temporary name and renamed, never partial;
//!   [`safetensors_file`]: the one safetensors writer, through it.

pub mod adam;
pub mod adamw;
pub mod atomic;
pub mod heap;
pub mod kernels;
pub mod safetensors_file;
pub mod seeded_init;
pub mod threads;
