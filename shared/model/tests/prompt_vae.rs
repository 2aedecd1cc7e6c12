//! The generator ablation's VAE: no larger than the diffuser it stands in
//! for, L_DT's gradient reaching every decoder weight (and, as sampling
//! never encodes, no encoder weight), a tiny VAE learning a conditional
//! target, and a fine-tuning run that refuses a checkpoint of the other kind.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use common::{fewshot_task2, plm_dir, repo};
use pd_data::SegmentSampler;
use pd_model::prompt_vae::{PromptVae, parameters, vae_config};
use pd_model::train_diffuser::fit_scaling;
use pd_model::{
    DiffuserConfig, DiffuserData, DiffuserTrainConfig, DiffuserTrainer, FrozenPlm, GeneratorKind,
    Guidance, Mode, PromptGenerator, Scale, Stage, tokens_from_segments,
};
use pd_numerics::seeded_init::seeded_var_builder;
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const CPU: Device = Device::Cpu;

fn weights(varmap: &VarMap) -> usize {
    varmap.all_vars().iter().map(|v| v.elem_count()).sum()
}

/// On the cheetah (27 values per token, K* = 5) ε_θ has 177·256 + 256 +
/// 256·256 + 256 + 256·135 + 135 = 146 055 weights; the VAE of hidden width
/// h has 145h + h + h² + h + 32h + 32 + 26h + h + h² + h + 135h + 135, which
/// is 145 159 at h = 197 and 146 291 at h = 198.
#[test]
fn the_vae_is_the_widest_no_larger_than_the_diffuser() {
    let info = Suite::CheetahVel.info();
    let diffusion = DiffuserConfig::new(info.obs_dim, info.act_dim);
    let vae = vae_config(&diffusion);
    assert_eq!(
        (
            vae.generator,
            vae.hidden,
            parameters(&vae),
            diffusion.parameters()
        ),
        (GeneratorKind::Vae, 197, 145_159, 146_055)
    );
    assert_eq!(
        parameters(&DiffuserConfig {
            hidden: 198,
            ..vae.clone()
        }),
        146_291
    );
    for (config, expected) in [(diffusion, 146_055), (vae, 145_159)] {
        let varmap = VarMap::new();
        PromptGenerator::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &CPU)).unwrap();
        assert_eq!(weights(&varmap), expected, "the built model's weights");
    }
}

#[test]
fn dt_loss_reaches_every_decoder_weight_and_no_encoder_weight() {
    let plm = FrozenPlm::load(&plm_dir(), Suite::CheetahVel).unwrap();
    let data = fewshot_task2();
    let datasets = [&data];
    let scaling = fit_scaling(&plm, &datasets).unwrap();
    let info = Suite::CheetahVel.info();
    let varmap = VarMap::new();
    let vae = PromptVae::new(
        vae_config(&DiffuserConfig::new(info.obs_dim, info.act_dim)),
        seeded_var_builder(&varmap, SEED),
    )
    .unwrap();
    let sampler = SegmentSampler::new(
        plm.checkpoint.segments,
        &plm.checkpoint.state_stats,
        &datasets,
        &datasets,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let batch = sampler.sample(32, &mut rng);
    let y = scaling
        .y
        .normalise(&plm.raw_prompts(&batch.prompt).unwrap().y)
        .unwrap();
    let x0 = vae.sample(&y, 0.5, &mut rng, &mut |_, _| Ok(())).unwrap();
    let prompt = plm
        .prompt_tokens(
            &scaling.x.denormalise(&x0).unwrap(),
            &tokens_from_segments(&batch.prompt, &CPU).unwrap(),
        )
        .unwrap();
    let history = tokens_from_segments(&batch.history, &CPU).unwrap();
    let grads = plm
        .model
        .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
        .unwrap()
        .backward()
        .unwrap();
    let vars = varmap.data().lock().unwrap();
    assert_eq!(vars.len(), 12, "two 3-layer MLPs, weight and bias each");
    for (name, var) in vars.iter() {
        let reached = grads.get(var.as_tensor()).is_some_and(|g| {
            g.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .any(|&v| v != 0.0)
        });
        assert_eq!(
            reached,
            name.starts_with("decoder"),
            "{name}: L_DT reaches the decoder only"
        );
    }
}

const SEED: u64 = 0;

/// candle draws a fresh model's weights from an unseeded generator, and
/// from some of its draws the tiny VAE below ended above its bound (4 of
/// 30 runs); redrawn from `rng` (uniform ±1/√fan-in weights, zero biases)
/// it ended at 0.0002–0.0035 for each of 12 seeds.
fn reinitialise(varmap: &VarMap, rng: &mut ChaCha8Rng) {
    use rand::Rng;
    for var in varmap.all_vars() {
        let values: Vec<f32> = match var.dims() {
            [_, inputs] => {
                let bound = 1.0 / (*inputs as f32).sqrt();
                (0..var.elem_count())
                    .map(|_| rng.random_range(-bound..bound))
                    .collect()
            }
            _ => vec![0.0; var.elem_count()],
        };
        var.set(&Tensor::from_vec(values, var.shape(), &CPU).unwrap())
            .unwrap();
    }
}

/// One token of (state, reward), its condition (return-to-go, timestep)
/// either (−1, −1) or (1, 1), the target (−0.5, 0.3) or (0.5, −0.3): after
/// training, the mean (z = 0) decodes each condition to its target.
#[test]
fn a_tiny_vae_learns_a_conditional_target() {
    let config = DiffuserConfig {
        prompt_len: 1,
        hidden: 32,
        generator: GeneratorKind::Vae,
        ..DiffuserConfig::new(1, 0)
    };
    let varmap = VarMap::new();
    let vae = PromptVae::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &CPU)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    reinitialise(&varmap, &mut rng);
    let mut opt = AdamW::new(
        varmap.all_vars(),
        ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let batch = |sign: &[f32]| -> (Tensor, Tensor) {
        let x: Vec<f32> = sign.iter().flat_map(|&s| [0.5 * s, -0.3 * s]).collect();
        let y: Vec<f32> = sign.iter().flat_map(|&s| [s, s]).collect();
        (
            Tensor::from_vec(x, (sign.len(), 1, 2), &CPU).unwrap(),
            Tensor::from_vec(y, (sign.len(), 1, 2), &CPU).unwrap(),
        )
    };
    let signs: Vec<f32> = (0..64)
        .map(|i| if i % 2 == 0 { 1.0 } else { -1.0 })
        .collect();
    let (x0, y) = batch(&signs);
    for step in 0..2000 {
        opt.set_learning_rate(3e-3 * (1.0 - step as f64 / 2000.0));
        opt.backward_step(&vae.loss(&x0, &y, &mut rng).unwrap())
            .unwrap();
    }
    let (targets, conditions) = batch(&[1.0, -1.0]);
    let decoded = vae
        .sample(&conditions, 0.0, &mut rng, &mut |_, _| Ok(()))
        .unwrap();
    let error = (decoded - targets)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(error < 0.05, "decoded off the targets by {error}");
}

#[test]
fn tuning_a_vae_from_a_diffusion_checkpoint_is_refused() {
    let plm = FrozenPlm::load(&plm_dir(), Suite::CheetahVel).unwrap();
    let data = fewshot_task2();
    let datasets = [&data];
    let config = DiffuserTrainConfig {
        generator: GeneratorKind::Vae,
        ..DiffuserTrainConfig::new(
            Suite::CheetahVel,
            Stage::Tune,
            Scale::Smoke,
            Guidance::Projected,
            1.0,
            0,
        )
    };
    let diffuser = repo().join("data/checkpoints/cheetah-vel/diffuser");
    let message = DiffuserTrainer::new(
        &config,
        &plm,
        DiffuserData::all(&datasets),
        Some(2),
        Some(&diffuser),
    )
    .err()
    .expect("a diffusion checkpoint cannot start a VAE run")
    .to_string();
    assert!(
        message.contains("a diffusion generator, and the run asks for vae"),
        "{message}"
    );
}
