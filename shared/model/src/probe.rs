//! Does a Prompt-DT use its prompt? The offline action loss of each task's
//! history segments with prompts from every task, and with the history's
//! returns-to-go zeroed. A model that reads its prompt does best with the
//! prompt of the history's own task (the diagonal); one that ignores it
//! scores alike across a row.

use candle_core::Device;
use pd_data::{Dataset, SegmentSampler};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::ModelError;
use crate::prompt_dt::{Mode, PromptDt, tokens_from_segments};
use crate::train_dt::DtCheckpoint;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PromptProbe {
    pub tasks: Vec<usize>,
    /// `loss[h][p]`: task h's history segments with task p's prompts.
    pub loss: Vec<Vec<f64>>,
    /// Task h's segments with their own prompts and every return-to-go set to 0.
    pub rtg_zeroed: Vec<f64>,
}

/// The probe on `segments` history segments per task of `datasets` (one task each).
pub fn probe_prompts(
    model: &PromptDt,
    checkpoint: &DtCheckpoint,
    datasets: &[&Dataset],
    segments: usize,
    seed: u64,
) -> Result<PromptProbe, ModelError> {
    let sampler = SegmentSampler::new(
        checkpoint.segments,
        &checkpoint.state_stats,
        datasets,
        datasets,
    )?;
    let tasks = sampler.tasks();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let batches = tasks
        .iter()
        .map(|&t| sampler.sample_task(t, segments, &mut rng))
        .collect::<Result<Vec<_>, _>>()?;
    let loss_of =
        |history: &pd_data::Segments, prompt: &pd_data::Segments| -> Result<f64, ModelError> {
            let (h, p) = (
                tokens_from_segments(history, &Device::Cpu)?,
                tokens_from_segments(prompt, &Device::Cpu)?,
            );
            Ok(f64::from(
                model
                    .action_loss(&h, Some(&p), None, &mut Mode::Eval)?
                    .to_scalar::<f32>()?,
            ))
        };
    let mut loss = Vec::new();
    let mut rtg_zeroed = Vec::new();
    for own in &batches {
        loss.push(
            batches
                .iter()
                .map(|other| loss_of(&own.history, &other.prompt))
                .collect::<Result<Vec<_>, _>>()?,
        );
        let mut zeroed = own.history.clone();
        zeroed.returns_to_go.fill(0.0);
        rtg_zeroed.push(loss_of(&zeroed, &own.prompt)?);
    }
    Ok(PromptProbe {
        tasks,
        loss,
        rtg_zeroed,
    })
}

impl PromptProbe {
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut out = String::from(
            "action MSE: history task (rows) × prompt task (columns), and with the history's returns-to-go zeroed\n",
        );
        let _ = write!(out, "{:>8}", "");
        for p in &self.tasks {
            let _ = write!(out, " {p:>8}");
        }
        let _ = writeln!(out, " {:>10}", "rtg = 0");
        for (i, h) in self.tasks.iter().enumerate() {
            let _ = write!(out, "{h:>8}");
            for l in &self.loss[i] {
                let _ = write!(out, " {l:>8.4}");
            }
            let _ = writeln!(out, " {:>10.4}", self.rtg_zeroed[i]);
        }
        out
    }
}
