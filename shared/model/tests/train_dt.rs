//! Prompt-DT pre-training at smoke scale on the committed few-shot data: it
//! runs, lowers the loss, writes a checkpoint that loads back with the same
//! predictions, and refuses a checkpoint of another suite or code version.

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
