//! Prompt-DT pre-training at smoke scale on the committed few-shot data: it
//! runs, lowers the loss, writes a checkpoint that loads back with the same
//! predictions, refuses a checkpoint of another suite or code version, and
//! makes the same model from the same seed.

use std::path::{Path, PathBuf};

use candle_core::Device;
use pd_data::{Dataset, SegmentSampler};
use pd_model::{load_checkpoint, load_expert_data, tokens_from_segments, train_dt, DtTrainConfig, ModelError, Mode, Scale};
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn fewshot() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/fewshot")
}

#[test]
fn smoke_training_learns_saves_and_loads() {
    let out = std::env::temp_dir().join(format!("pd-dt-smoke-{}", std::process::id()));
    let suite = Suite::CheetahVel;
    let datasets = load_expert_data(&fewshot(), suite, &suite.test_tasks()).unwrap();
    let config = DtTrainConfig { steps: 40, ..DtTrainConfig::new(suite, Scale::Smoke, true, 0) };
    let losses = std::sync::Mutex::new(Vec::new());
    let checkpoint = train_dt(&config, &datasets, &fewshot(), &out, 10, &|e| {
        if let pd_model::DtEvent::Progress { loss, .. } = e {
            losses.lock().unwrap().push(loss);
        }
    })
    .unwrap();
    let losses = losses.into_inner().unwrap();
    assert_eq!(losses.len(), 4);
    assert!(losses[3] < losses[0], "the loss falls: {losses:?}");
    assert_eq!(checkpoint.tasks, suite.test_tasks());

    let (loaded, model) = load_checkpoint(&out, suite).unwrap();
    assert_eq!(loaded, checkpoint);
    let refs: Vec<&Dataset> = datasets.iter().collect();
    let sampler = SegmentSampler::new(loaded.segments, &loaded.state_stats, &refs, &refs).unwrap();
    let batch = sampler.sample(2, &mut ChaCha8Rng::seed_from_u64(1));
    let (h, p) = (tokens_from_segments(&batch.history, &Device::Cpu).unwrap(), tokens_from_segments(&batch.prompt, &Device::Cpu).unwrap());
    let loss = model.action_loss(&h, Some(&p), None, &mut Mode::Eval).unwrap().to_scalar::<f32>().unwrap();
    assert!(loss.is_finite() && (loss as f64) < losses[0], "the loaded model is the trained one: {loss}");

    let err = load_checkpoint(&out, Suite::CheetahDir).err().unwrap();
    assert!(err.to_string().contains("a cheetah-vel model, not one for cheetah-dir"), "{err}");
    let config_path = out.join("config.json");
    let text = std::fs::read_to_string(&config_path).unwrap().replace("prompt-dt v1", "prompt-dt v0");
    std::fs::write(&config_path, text).unwrap();
    let err = load_checkpoint(&out, suite).err().unwrap();
    assert!(matches!(err, ModelError::Checkpoint { .. }) && err.to_string().contains("retrain with `pd train dt --suite cheetah-vel`"), "{err}");
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn missing_training_data_names_the_file_and_the_command() {
    let err = load_expert_data(&fewshot(), Suite::CheetahVel, &[0]).unwrap_err();
    let message = err.to_string();
    assert!(message.contains("task000-expert.safetensors") && message.contains("pd collect"), "{message}");
}

/// A seed fixes the model: two trainings with one seed write the same
/// weights, another seed others (candle's own initialisers draw from an
/// unseedable generator; `seeded_var_builder` replaces them).
#[test]
fn one_seed_makes_one_model() {
    let suite = Suite::CheetahVel;
    let datasets = load_expert_data(&fewshot(), suite, &[2]).unwrap();
    let weights = |seed: u64, run: &str| {
        let out = std::env::temp_dir().join(format!("pd-dt-seed-{}-{seed}-{run}", std::process::id()));
        let config = DtTrainConfig { steps: 3, ..DtTrainConfig::new(suite, Scale::Smoke, true, seed) };
        train_dt(&config, &datasets, &fewshot(), &out, 10, &|_| {}).unwrap();
        let bytes = std::fs::read(out.join("model.safetensors")).unwrap();
        std::fs::remove_dir_all(&out).unwrap();
        bytes
    };
    let first = weights(3, "a");
    assert!(first == weights(3, "b"), "seed 3 twice: the same weights");
    assert!(first != weights(4, "a"), "seeds 3 and 4: other weights");
}

/// The seeded initialisers draw what candle's would: a linear layer's
/// weight Kaiming-normal (std √2/√fan_in), its bias uniform within
/// ±1/√fan_in, a LayerNorm's gain 1; the same name and seed, the same values.
#[test]
fn seeded_initialisers_follow_candles_distributions() {
    let stats = |t: &candle_core::Tensor| {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let std = (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        let max = v.iter().fold(0f64, |m, &x| m.max((x as f64).abs()));
        (mean, std, max)
    };
    let varmap = candle_nn::VarMap::new();
    let vb = pd_model::seeded_init::seeded_var_builder(&varmap, 7);
    let layer = candle_nn::linear(256, 512, vb.pp("fc")).unwrap();
    let (mean, std, _) = stats(layer.weight());
    let expected = 2f64.sqrt() / 256f64.sqrt();
    assert!(mean.abs() < 0.02 * expected && (std / expected - 1.0).abs() < 0.02, "weight mean {mean}, std {std}, expected {expected}");
    let (_, std, max) = stats(layer.bias().unwrap());
    let bound = 1.0 / 256f64.sqrt();
    assert!(max <= bound && (std / (bound / 3f64.sqrt()) - 1.0).abs() < 0.1, "bias std {std}, max {max}, bound {bound}");
    let gain = vb.get_with_hints(16, "ln.weight", candle_nn::Init::Const(1.0)).unwrap();
    assert_eq!(stats(&gain), (1.0, 0.0, 1.0));
    let again = pd_model::seeded_init::seeded_var_builder(&candle_nn::VarMap::new(), 7);
    let same = candle_nn::linear(256, 512, again.pp("fc")).unwrap();
    assert_eq!(same.weight().to_vec2::<f32>().unwrap(), layer.weight().to_vec2::<f32>().unwrap());
}
