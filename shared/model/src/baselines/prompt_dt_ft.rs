//! Prompt-DT-FT: every weight of the pre-trained Prompt-DT fine-tuned on
//! the task's data, prompts from the same data, AdamW (lr and weight decay
//! 1e-4, no warm-up). The paper's budget is 20 epochs on the few-shot data;
//! Prompt-DT-FT-Full, the upper bound, is the same run for 100 epochs on
//! the task's full dataset. The tuned model is a whole checkpoint.

use std::path::Path;

use pd_data::Dataset;

use super::{TuneReport, TuneSettings, first_and_final, parameter_count};
use crate::ModelError;
use crate::train_dt::{DtEvent, DtTrainConfig, DtTrainer, read_dt_config};

pub const METHOD: &str = "prompt-dt-ft";
pub const METHOD_FULL: &str = "prompt-dt-ft-full";

/// Fine-tunes the checkpoint in `plm_dir` on `data` (one task's) and writes the result into `out`.
pub fn tune(
    plm_dir: &Path,
    data: &Dataset,
    settings: &TuneSettings,
    out: &Path,
) -> Result<TuneReport, ModelError> {
    let plm = read_dt_config(plm_dir, data.suite())?;
    let config = DtTrainConfig {
        steps: settings.steps,
        batch_size: settings.batch_size,
        lr: settings.lr,
        weight_decay: settings.weight_decay,
        warmup_steps: 1,
        clip_norm: settings.clip_norm,
        seed: settings.seed,
        episode_start_share: 0.0,
        ..plm.training.clone()
    };
    let datasets = [data];
    let mut trainer = DtTrainer::from_checkpoint(&config, &datasets, &plm.state_stats, plm_dir)?;
    let losses = std::cell::RefCell::new(Vec::new());
    trainer.run(config.steps, 1, None, &|event| {
        if let DtEvent::Progress { loss, .. } = event {
            losses.borrow_mut().push(loss);
        }
    })?;
    let (first_loss, final_loss) = first_and_final(&losses.borrow());
    trainer.save(
        &crate::DtCheckpoint {
            training: config,
            final_loss,
            ..plm.clone()
        },
        out,
    )?;
    let parameters = parameter_count(plm_dir)?;
    Ok(TuneReport {
        tuned_parameters: parameters,
        plm_parameters: parameters,
        first_loss,
        final_loss,
    })
}
