//! The candle models of Prompt Diffuser (DESIGN section 6).
//!
//! - [`prompt_dt`]: the Prompt Decision Transformer, the frozen pre-trained
//!   policy whose prompts the diffuser learns to write.
//! - [`train_dt`]: its multi-task pre-training and checkpoints.

mod error;
pub mod prompt_dt;
pub mod train_dt;

pub use error::ModelError;
pub use prompt_dt::{tokens_from_segments, Adaptor, Mode, PromptDt, PromptDtConfig, Tokens};
pub use train_dt::{load_checkpoint, load_expert_data, train_dt, DtCheckpoint, DtEvent, DtTrainConfig, Scale, CODE_VERSION};
