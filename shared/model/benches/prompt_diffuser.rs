//! Prompt Diffuser's speed on this machine: generating prompts (N = 100
//! reverse steps, cheetah-vel shapes: K* = 5 tokens of 27 values, 256
//! hidden) for one prompt and for a batch of 32, the weights as plain
//! tensors as inference loads them; where a step's time goes (ε_θ, its Mish
//! and linear layers, the posterior step, candle's per-operation cost); and
//! one guided tuning step (L_DM + L_DT through the whole chain and the
//! frozen cheetah-vel Prompt-DT, batch 32) beside an L_DM-only step.
//!
//! ```sh
//! RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 cargo bench -p pd-model --bench prompt_diffuser
//! ```
//!
//! Tuning uses the committed checkpoint (data/checkpoints/cheetah-vel/
//! prompt-dt) and few-shot data (data/fewshot, task 2); generation uses a
//! fresh diffuser: its speed does not depend on the weights.

mod common;

use common::median_seconds;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use pd_data::Dataset;
use pd_model::prompt_diffuser::gaussian;
use pd_model::{
    DiffuserConfig, DiffuserData, DiffuserTrainConfig, DiffuserTrainer, FrozenPlm, Guidance,
    PromptDiffuser, Scale, Stage,
};
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The median time of one call of `f` in µs, timed over `inner` calls at a time.
fn micros(inner: usize, mut f: impl FnMut()) -> f64 {
    median_seconds(21, || (0..inner).for_each(|_| f())) / inner as f64 * 1e6
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    pd_numerics::threads::settle_candle_threads();
    pd_numerics::heap::keep_tensors_on_the_heap();
    let threads = candle_core::utils::get_num_threads();
    println!(
        "Prompt Diffuser speed, cheetah-vel shapes (K* = 5 tokens of 27 values, hidden 256, N = 100), candle on {threads} thread(s) (RAYON_NUM_THREADS); medians"
    );
    if threads != 1 {
        println!(
            "  (small products are faster on 1 thread: run with RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1)"
        );
    }
    let dev = Device::Cpu;
    let suite = Suite::CheetahVel;
    let info = suite.info();
    let config = DiffuserConfig::new(info.obs_dim, info.act_dim);
    let steps = config.steps;

    // (a) Generation, the weights as plain tensors (what load_diffuser gives).
    let varmap = VarMap::new();
    let tracked = PromptDiffuser::new(
        config.clone(),
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )?;
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("the var map is not poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let diffuser = PromptDiffuser::new(
        config.clone(),
        VarBuilder::from_tensors(tensors, DType::F32, &dev),
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let condition = |rng: &mut ChaCha8Rng, batch: usize| -> candle_core::Result<Tensor> {
        gaussian(
            rng,
            &[batch, config.prompt_len, DiffuserConfig::CONDITION_DIM],
            &dev,
        )?
        .clamp(-1.0, 1.0)
    };
    let temperature = 0.5;
    let mut generate =
        |model: &PromptDiffuser, batch: usize, repeats: usize| -> candle_core::Result<f64> {
            let y = condition(&mut rng, batch)?;
            Ok(median_seconds(repeats, || {
                model
                    .sample(&y, temperature, &mut rng, &mut |_, _| Ok(()))
                    .expect("sampling");
            }))
        };
    let one = generate(&diffuser, 1, 51)?;
    let batch = generate(&diffuser, 32, 11)?;
    let one_tracked = generate(&tracked, 1, 51)?;
    let batch_tracked = generate(&tracked, 32, 11)?;
    println!(
        "  generation, 1 prompt: {:.2} ms (bar: ≤ 5 ms per prompt: {}), {:.1} µs per reverse step",
        one * 1e3,
        if one <= 5e-3 { "met" } else { "MISSED" },
        one / steps as f64 * 1e6
    );
    println!(
        "  generation, 32 prompts: {:.2} ms per batch, {:.2} ms per prompt, {:.1} µs per reverse step; B=32/B=1 = {:.1}×",
        batch * 1e3,
        batch / 32.0 * 1e3,
        batch / steps as f64 * 1e6,
        batch / one
    );
    println!(
        "  generation, 1 prompt, the weights as tracked Vars (training's chain, no backward): {:.2} ms = {:.2}× plain tensors; 32 prompts {:.2} ms (L_DT's forward chain)",
        one_tracked * 1e3,
        one_tracked / one,
        batch_tracked * 1e3
    );

    // Where one reverse step goes, B = 1 and B = 32.
    for b in [1usize, 32] {
        let x = gaussian(&mut rng, &[b, config.prompt_len, config.token_dim()], &dev)?;
        let y = condition(&mut rng, b)?;
        let k = vec![50; b];
        let epsilon = diffuser.epsilon(&x, &y, &k)?;
        let t_epsilon = micros(20, || {
            diffuser.epsilon(&x, &y, &k).expect("epsilon");
        });
        let t_step = micros(20, || {
            diffuser
                .denoise_step(&x, &epsilon, 50, temperature, &mut rng)
                .expect("denoise step");
        });
        let hidden = gaussian(&mut rng, &[b, config.hidden], &dev)?;
        let t_mish = micros(20, || {
            pd_model::fused::mish(&hidden).expect("mish");
        });
        let t_noise = micros(20, || {
            gaussian(&mut rng, x.dims(), &dev).expect("noise");
        });
        let t_scale = micros(50, || {
            (&x * 0.5).expect("scale");
        });
        let t_clamp = micros(50, || {
            x.clamp(-1.0, 1.0).expect("clamp");
        });
        println!(
            "  one reverse step, B={b:>2}: ε_θ {t_epsilon:.1} µs (of it 2 × Mish of [{b}, {}] = {:.1} µs) + posterior step {t_step:.1} µs (of it the noise {t_noise:.1} µs; one `x * c` {t_scale:.1} µs, one clamp {t_clamp:.1} µs); chain ≈ {:.2} ms",
            config.hidden,
            2.0 * t_mish,
            (t_epsilon + t_step) * steps as f64 / 1e3
        );
    }

    // (b) One guided tuning step against the committed Prompt-DT.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let plm = FrozenPlm::load(&root.join("data/checkpoints/cheetah-vel/prompt-dt"), suite)?;
    let data = Dataset::load(
        &root.join("data/fewshot/cheetah-vel/task002-expert.safetensors"),
        None,
    )?;
    let datasets = [&data];
    let step_time = |guidance: Guidance| -> Result<f64, pd_model::ModelError> {
        let config = DiffuserTrainConfig::new(suite, Stage::Tune, Scale::Cpu, guidance, 1.0, 0);
        assert_eq!(config.batch_size, 32);
        let mut trainer =
            DiffuserTrainer::new(&config, &plm, DiffuserData::all(&datasets), Some(2), None)?;
        assert_eq!(trainer.diffuser().config().steps, 100);
        Ok(median_seconds(9, || {
            trainer.step().expect("a tuning step");
        }))
    };
    let projected = step_time(Guidance::Projected)?;
    let dm = step_time(Guidance::Dm)?;
    println!(
        "  tuning step, batch 32, guidance projected (L_DM + L_DT through 100 steps and the PLM): {:.0} ms (bar: ≤ 1 s per guided step: {})",
        projected * 1e3,
        if projected <= 1.0 { "met" } else { "MISSED" }
    );
    println!(
        "  tuning step, batch 32, guidance dm (L_DM only): {:.2} ms; projected/dm = {:.0}×",
        dm * 1e3,
        projected / dm
    );
    Ok(())
}
