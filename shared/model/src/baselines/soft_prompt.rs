//! Soft Prompt: the K* prompt tokens' values (state, action, return-to-go)
//! are themselves the parameters, tuned with AdamW (lr and weight decay
//! 1e-4, as the paper's appendix says) on the frozen Prompt-DT's action
//! loss over the task's few-shot segments. Timesteps and padding stay as
//! in the initial prompt, which is a few-shot episode's tail.

use std::path::Path;

use candle_core::{Device, Tensor, Var};
use candle_nn::ParamsAdamW;
use pd_data::{Dataset, SegmentSampler};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{
    TuneReport, TuneSettings, TunedPrompt, first_and_final, initial_prompt, parameter_count,
    prompt_tokens, prompt_values, real_tokens,
};
use crate::ModelError;
use crate::frozen_plm::FrozenPlm;
use crate::prompt_dt::{Mode, tokens_from_segments};
use pd_numerics::adamw::AdamW;
use pd_numerics::adamw::clip_grad_norm;

pub const METHOD: &str = "soft-prompt";

/// Tunes a prompt for `task` of the PLM in `plm_dir`: history segments from
/// `data`, the start from an episode of `init` (drawn by the seed).
pub fn tune(
    plm_dir: &Path,
    task: usize,
    data: &Dataset,
    init: &Dataset,
    settings: &TuneSettings,
) -> Result<(TunedPrompt, TuneReport), ModelError> {
    pd_numerics::heap::keep_tensors_on_the_heap();
    let plm = FrozenPlm::load(plm_dir, data.suite())?;
    let checkpoint = &plm.checkpoint;
    let sampler = SegmentSampler::new(
        checkpoint.segments,
        &checkpoint.state_stats,
        &[data],
        &[data],
    )?;
    let start = initial_prompt(init, checkpoint, settings.seed)?;
    let values = prompt_values(&start);
    let width = start.obs_dim + start.act_dim + 1;
    let prompt = Var::from_tensor(&Tensor::from_vec(
        values,
        (real_tokens(&start), width),
        &Device::Cpu,
    )?)?;
    let mut opt = AdamW::new(
        vec![prompt.clone()],
        ParamsAdamW {
            lr: settings.lr,
            weight_decay: settings.weight_decay,
            ..Default::default()
        },
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut losses = Vec::with_capacity(settings.steps);
    for _ in 0..settings.steps {
        let batch = sampler.sample_task(task, settings.batch_size, &mut rng)?;
        let history = tokens_from_segments(&batch.history, &Device::Cpu)?;
        let tokens = prompt_tokens(prompt.as_tensor(), &start, settings.batch_size)?;
        let loss = plm
            .model
            .action_loss(&history, Some(&tokens), None, &mut Mode::Eval)?;
        let mut grads = loss.backward()?;
        clip_grad_norm(
            std::slice::from_ref(&prompt),
            &mut grads,
            settings.clip_norm,
        )?;
        opt.step(&grads)?;
        losses.push(f64::from(loss.to_scalar::<f32>()?));
    }
    let tuned: Vec<f32> = prompt.as_tensor().flatten_all()?.to_vec1()?;
    let (first_loss, final_loss) = first_and_final(&losses);
    let report = TuneReport {
        tuned_parameters: tuned.len(),
        plm_parameters: parameter_count(plm_dir)?,
        first_loss,
        final_loss,
    };
    Ok((
        TunedPrompt::from_model_units(checkpoint, task, METHOD, &tuned, &start),
        report,
    ))
}
