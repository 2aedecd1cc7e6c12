//! The candle models of Prompt Diffuser (DESIGN section 6).
//!
//! - [`prompt_dt`]: the Prompt Decision Transformer, the frozen pre-trained
//!   policy whose prompts the diffuser learns to write.
//! - [`train_dt`]: its multi-task pre-training and checkpoints.
//! - [`dt_policy`]: a checkpoint acting for a batch of environments.

pub mod dt_policy;
mod error;
pub mod fused;
pub mod prompt_dt;
pub mod train_dt;

pub use error::ModelError;
pub use prompt_dt::{tokens_from_segments, Adaptor, Mode, PromptDt, PromptDtConfig, Tokens};
pub use dt_policy::{DtPolicy, Observed, PromptStep};
pub use train_dt::{eval_target_return, load_checkpoint, load_expert_data, train_dt, DtCheckpoint, DtEvent, DtTrainConfig, DtTrainer, Scale, CODE_VERSION};
