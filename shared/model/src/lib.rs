//! The candle models of Prompt Diffuser (DESIGN section 6).
//!
//! - [`prompt_dt`]: the Prompt Decision Transformer, the frozen pre-trained
//!   policy whose prompts the diffuser learns to write.

pub mod prompt_dt;

pub use prompt_dt::{tokens_from_segments, Adaptor, Mode, PromptDt, PromptDtConfig, Tokens};
