//! The candle models of Prompt Diffuser (docs/design.md).
//!
//! - [`prompt_dt`]: the Prompt Decision Transformer, the frozen pre-trained
//!   policy whose prompts the diffuser learns to write.
//! - [`train_dt`]: its multi-task pre-training and checkpoints.
//! - [`dt_policy`]: a checkpoint acting for a batch of environments.
//! - [`probe`]: whether a checkpoint reads its prompt and return-to-go.
//! - [`prompt_diffuser`]: the conditional diffusion model that writes prompts.
//! - [`prompt_vae`] and [`generator`]: the VAE of the generator ablation, and
//!   the one type the trainer and the prompt service use for either model.
//! - [`guided_update`]: its update from the diffusion and the PLM's gradients.
//! - [`train_diffuser`]: its pre-training and fine-tuning against a frozen PLM.
//! - [`checkpoint`]: the weights-and-config folder every model is saved as.
//! - [`frozen_plm`]: the frozen Prompt-DT every tuning method adapts to.
//! - [`stopped_run`]: a training run's state on disk, to go on after a stop.
//! - [`baselines`]: the paper's other tuning methods on the same frozen PLM.

pub mod baselines;
pub mod checkpoint;
pub mod dt_policy;
mod error;
pub mod frozen_plm;
pub mod fused;
mod fused_block;
pub mod generator;
pub mod guided_update;
pub mod probe;
pub mod prompt_diffuser;
pub mod prompt_dt;
pub mod prompt_vae;
pub mod stopped_run;
pub mod train_diffuser;
pub mod train_dt;

pub use dt_policy::{DtPolicy, Observed, PromptStep};
pub use error::ModelError;
pub use frozen_plm::FrozenPlm;
pub use generator::PromptGenerator;
pub use guided_update::{Guidance, GuidanceStats, GuidedUpdate, merge};
pub use probe::{PromptProbe, probe_prompts};
pub use prompt_diffuser::{
    DiffuserConfig, GeneratorKind, MinMax, NoiseSchedule, PromptBatch, PromptDiffuser,
    PromptScaling, Schedule,
};
pub use prompt_dt::{
    Adaptor, EncodedPrompt, Mode, PromptDt, PromptDtConfig, Tokens, tokens_from_segments,
};
pub use train_diffuser::{
    DIFFUSER_VERSION, DiffuserCheckpoint, DiffuserData, DiffuserEvent, DiffuserProgress,
    DiffuserTrainConfig, DiffuserTrainer, Stage, StepLog, load_diffuser, read_diffuser_config,
    run_diffuser_training,
};
pub use train_dt::{
    CODE_VERSION, DtCheckpoint, DtData, DtEvent, DtTrainConfig, DtTrainer, Scale,
    eval_target_return, load_checkpoint, load_data, load_expert_data, load_frozen, read_dt_config,
    snapshot_dir, train_dt, train_dt_with_snapshots, with_prompt_len,
};
