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
    /// The mean loss with each task's own prompt (the diagonal).
    pub fn own_prompt_loss(&self) -> f64 {
        let n = self.tasks.len();
        (0..n).map(|i| self.loss[i][i]).sum::<f64>() / n as f64
    }

    /// The mean loss with other tasks' prompts (off the diagonal); NaN for
    /// one task.
    pub fn other_prompts_loss(&self) -> f64 {
        let n = self.tasks.len();
        let off: Vec<f64> = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| self.loss[i][j])
            .collect();
        off.iter().sum::<f64>() / off.len() as f64
    }

    /// How much other tasks' prompts raise the loss over the own prompt's
    /// (0.5: by 50 %): the measure of reading the prompt.
    pub fn other_prompts_increase(&self) -> f64 {
        self.other_prompts_loss() / self.own_prompt_loss() - 1.0
    }

    /// How much zeroing the returns-to-go raises the loss (own prompts).
    pub fn rtg_zeroed_increase(&self) -> f64 {
        self.rtg_zeroed.iter().sum::<f64>() / self.rtg_zeroed.len() as f64 / self.own_prompt_loss()
            - 1.0
    }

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
        let _ = writeln!(
            out,
            "own prompts {:.4}, other tasks' prompts {:.4} ({:+.1} %), returns-to-go zeroed {:+.1} %",
            self.own_prompt_loss(),
            self.other_prompts_loss(),
            100.0 * self.other_prompts_increase(),
            100.0 * self.rtg_zeroed_increase()
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::PromptProbe;

    #[test]
    fn the_summary_compares_other_tasks_prompts_with_the_own_by_hand() {
        // Own prompts 0.1 and 0.3 (mean 0.2); others 0.3 and 0.5 (mean 0.4): +100 %.
        let probe = PromptProbe {
            tasks: vec![2, 7],
            loss: vec![vec![0.1, 0.3], vec![0.5, 0.3]],
            rtg_zeroed: vec![0.2, 0.4],
        };
        assert!((probe.own_prompt_loss() - 0.2).abs() < 1e-12);
        assert!((probe.other_prompts_loss() - 0.4).abs() < 1e-12);
        assert!((probe.other_prompts_increase() - 1.0).abs() < 1e-12);
        assert!((probe.rtg_zeroed_increase() - 0.5).abs() < 1e-12);
        assert!(
            probe
                .table()
                .contains("other tasks' prompts 0.4000 (+100.0 %), returns-to-go zeroed +50.0 %"),
            "{}",
            probe.table()
        );
    }
}
