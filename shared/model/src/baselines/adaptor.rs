//! Adaptor: a module after each decoder block of the frozen Prompt-DT, as
//! the paper's appendix describes it (after HDT, without its hyper-network):
//! a down-projection D_l (128 → 16), GELU, an up-projection U_l (16 → 128)
//! and a feature-wise linear modulation FiLM_l of its output, added back:
//! h ← h + γ_l ⊙ U_l(GELU(D_l(h))) + β_l. Only the adaptors train (AdamW,
//! lr and weight decay 1e-4), on the task's few-shot segments with its
//! expert prompts. U_l starts at zero and γ_l at one, so the adapted model
//! starts as the PLM. Per layer 2 064 + 2 176 + 256 = 4 496 parameters,
//! 13 488 for three layers: the paper's 13.49K.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, ParamsAdamW, VarBuilder, VarMap};
use pd_data::{Dataset, SegmentSampler};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{TuneReport, TuneSettings, first_and_final, parameter_count};
use crate::ModelError;
use crate::checkpoint::{WEIGHTS_FILE, save_tensors, varmap_tensors};
use crate::frozen_plm::FrozenPlm;
use crate::fused::Linear;
use crate::prompt_dt::{Adaptor, AdaptorConfig, Mode, tokens_from_segments};
use crate::train_dt::DtCheckpoint;
use pd_numerics::adamw::AdamW;
use pd_numerics::adamw::clip_grad_norm;
use pd_numerics::seeded_init::seeded_var_builder;

pub const METHOD: &str = "adaptor";

struct LayerAdaptor {
    down: Linear,
    up: Linear,
    gamma: Tensor,
    beta: Tensor,
}

/// One adaptor per decoder layer; weights named `adaptor.h.{l}.*`.
pub struct FilmAdaptors {
    layers: Vec<LayerAdaptor>,
}

impl FilmAdaptors {
    /// On `vb` (already at the `adaptor` prefix): fresh from a var map, or loaded.
    pub fn new(
        config: AdaptorConfig,
        hidden: usize,
        n_layer: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<FilmAdaptors> {
        let layers = (0..n_layer)
            .map(|l| {
                let vb = vb.pp(format!("h.{l}"));
                Ok(LayerAdaptor {
                    down: Linear::new(hidden, config.bottleneck, vb.pp("down"))?,
                    up: Linear::zeros(config.bottleneck, hidden, vb.pp("up"))?,
                    gamma: vb.get_with_hints(hidden, "film_gamma", Init::Const(1.0))?,
                    beta: vb.get_with_hints(hidden, "film_beta", Init::Const(0.0))?,
                })
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(FilmAdaptors { layers })
    }
}

impl Adaptor for FilmAdaptors {
    fn adapt(&self, layer: usize, hidden: &Tensor) -> candle_core::Result<Tensor> {
        let a = &self.layers[layer];
        let z = a.up.forward(&a.down.forward(hidden)?.gelu_erf()?)?;
        hidden + z.broadcast_mul(&a.gamma)?.broadcast_add(&a.beta)?
    }
}

/// The adaptors of an adapted checkpoint, if it has them (`dir` holds the
/// PLM's and the adaptors' weights).
pub fn load_adaptors(
    dir: &Path,
    checkpoint: &DtCheckpoint,
) -> Result<Option<FilmAdaptors>, ModelError> {
    let Some(config) = checkpoint.adaptor else {
        return Ok(None);
    };
    let weights = dir.join(WEIGHTS_FILE);
    let bad = |e: candle_core::Error| ModelError::Checkpoint {
        path: weights.clone(),
        reason: e.to_string(),
    };
    let tensors = candle_core::safetensors::load(&weights, &Device::Cpu).map_err(bad)?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    Ok(Some(
        FilmAdaptors::new(
            config,
            checkpoint.model.hidden,
            checkpoint.model.n_layer,
            vb.pp("adaptor"),
        )
        .map_err(bad)?,
    ))
}

/// Trains adaptors for `task` on the PLM in `plm_dir` and writes the
/// adapted checkpoint (the PLM's weights and the adaptors') into `out`.
pub fn tune(
    plm_dir: &Path,
    task: usize,
    data: &Dataset,
    settings: &TuneSettings,
    out: &Path,
) -> Result<TuneReport, ModelError> {
    pd_numerics::heap::keep_tensors_on_the_heap();
    let plm = FrozenPlm::load(plm_dir, data.suite())?;
    let checkpoint = &plm.checkpoint;
    let sampler = SegmentSampler::new(
        checkpoint.segments,
        &checkpoint.state_stats,
        &[data],
        &[data],
    )?;
    let config = AdaptorConfig { bottleneck: 16 };
    let varmap = VarMap::new();
    let adaptors = FilmAdaptors::new(
        config,
        checkpoint.model.hidden,
        checkpoint.model.n_layer,
        seeded_var_builder(&varmap, settings.seed).pp("adaptor"),
    )?;
    let vars = varmap.all_vars();
    let mut opt = AdamW::new(
        vars.clone(),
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
        let (history, prompt) = (
            tokens_from_segments(&batch.history, &Device::Cpu)?,
            tokens_from_segments(&batch.prompt, &Device::Cpu)?,
        );
        let loss =
            plm.model
                .action_loss(&history, Some(&prompt), Some(&adaptors), &mut Mode::Eval)?;
        let mut grads = loss.backward()?;
        clip_grad_norm(&vars, &mut grads, settings.clip_norm)?;
        opt.step(&grads)?;
        losses.push(f64::from(loss.to_scalar::<f32>()?));
    }
    let (first_loss, final_loss) = first_and_final(&losses);
    let plm_parameters = parameter_count(plm_dir)?;
    let mut tensors = candle_core::safetensors::load(plm_dir.join(WEIGHTS_FILE), &Device::Cpu)?;
    let own = varmap_tensors(&varmap);
    let tuned_parameters = own.values().map(Tensor::elem_count).sum();
    tensors.extend(own);
    let adapted = DtCheckpoint {
        adaptor: Some(config),
        final_loss,
        ..checkpoint.clone()
    };
    save_tensors(&tensors, &adapted, out)?;
    Ok(TuneReport {
        tuned_parameters,
        plm_parameters,
        first_loss,
        final_loss,
    })
}
