//! Prompt-DT pre-training at smoke scale on the committed few-shot data: it
//! runs, lowers the loss, writes a checkpoint that loads back with the same
//! predictions, refuses a checkpoint of another suite or code version,
//! makes the same model from the same seed, goes on after a stop to
//! the weights of an unbroken run, and writes snapshots along the way.

use std::path::{Path, PathBuf};

use candle_core::Device;
use pd_data::{Dataset, SegmentSampler};
use pd_model::stopped_run::STOPPED_RUN_FILE;
use pd_model::{
    DtData, DtEvent, DtTrainConfig, DtTrainer, Mode, ModelError, Scale, load_checkpoint,
    load_expert_data, snapshot_dir, tokens_from_segments, train_dt, train_dt_with_snapshots,
};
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
    let config = DtTrainConfig {
        steps: 40,
        ..DtTrainConfig::new(suite, Scale::Smoke, true, 0)
    };
    let losses = std::sync::Mutex::new(Vec::new());
    let checkpoint = train_dt(
        &config,
        &DtData::expert(datasets.clone()),
        &fewshot(),
        &out,
        10,
        &|e| {
            if let pd_model::DtEvent::Progress { loss, .. } = e {
                losses.lock().unwrap().push(loss);
            }
        },
    )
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
    let (h, p) = (
        tokens_from_segments(&batch.history, &Device::Cpu).unwrap(),
        tokens_from_segments(&batch.prompt, &Device::Cpu).unwrap(),
    );
    let loss = model
        .action_loss(&h, Some(&p), None, &mut Mode::Eval)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        loss.is_finite() && (loss as f64) < losses[0],
        "the loaded model is the trained one: {loss}"
    );

    let err = load_checkpoint(&out, Suite::CheetahDir).err().unwrap();
    assert!(
        err.to_string()
            .contains("a cheetah-vel model, not one for cheetah-dir"),
        "{err}"
    );
    let config_path = out.join("config.json");
    let text = std::fs::read_to_string(&config_path)
        .unwrap()
        .replace("prompt-dt v1", "prompt-dt v0");
    std::fs::write(&config_path, text).unwrap();
    let err = load_checkpoint(&out, suite).err().unwrap();
    assert!(
        matches!(err, ModelError::Checkpoint { .. })
            && err
                .to_string()
                .contains("retrain with `pd train dt --suite cheetah-vel`"),
        "{err}"
    );
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn missing_training_data_names_the_file_and_the_command() {
    let err = load_expert_data(&fewshot(), Suite::CheetahVel, &[0]).unwrap_err();
    let message = err.to_string();
    assert!(
        message.contains("task000-expert.safetensors") && message.contains("pd collect"),
        "{message}"
    );
}

/// A seed fixes the model: two trainings with one seed write the same
/// weights, another seed others (candle's own initialisers draw from an
/// unseedable generator; `seeded_var_builder` replaces them).
#[test]
fn one_seed_makes_one_model() {
    let suite = Suite::CheetahVel;
    let datasets = load_expert_data(&fewshot(), suite, &[2]).unwrap();
    let weights = |seed: u64, run: &str| {
        let out =
            std::env::temp_dir().join(format!("pd-dt-seed-{}-{seed}-{run}", std::process::id()));
        let config = DtTrainConfig {
            steps: 3,
            ..DtTrainConfig::new(suite, Scale::Smoke, true, seed)
        };
        train_dt(
            &config,
            &DtData::expert(datasets.clone()),
            &fewshot(),
            &out,
            10,
            &|_| {},
        )
        .unwrap();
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
        let std =
            (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        let max = v.iter().fold(0f64, |m, &x| m.max((x as f64).abs()));
        (mean, std, max)
    };
    let varmap = candle_nn::VarMap::new();
    let vb = pd_numerics::seeded_init::seeded_var_builder(&varmap, 7);
    let layer = candle_nn::linear(256, 512, vb.pp("fc")).unwrap();
    let (mean, std, _) = stats(layer.weight());
    let expected = 2f64.sqrt() / 256f64.sqrt();
    assert!(
        mean.abs() < 0.02 * expected && (std / expected - 1.0).abs() < 0.02,
        "weight mean {mean}, std {std}, expected {expected}"
    );
    let (_, std, max) = stats(layer.bias().unwrap());
    let bound = 1.0 / 256f64.sqrt();
    assert!(
        max <= bound && (std / (bound / 3f64.sqrt()) - 1.0).abs() < 0.1,
        "bias std {std}, max {max}, bound {bound}"
    );
    let gain = vb
        .get_with_hints(16, "ln.weight", candle_nn::Init::Const(1.0))
        .unwrap();
    assert_eq!(stats(&gain), (1.0, 0.0, 1.0));
    let again = pd_numerics::seeded_init::seeded_var_builder(&candle_nn::VarMap::new(), 7);
    let same = candle_nn::linear(256, 512, again.pp("fc")).unwrap();
    assert_eq!(
        same.weight().to_vec2::<f32>().unwrap(),
        layer.weight().to_vec2::<f32>().unwrap()
    );
}

/// A run stopped at step 3 of 6 and started again ends with the bytes of
/// an unbroken run: weights, moments, random stream and the loss window
/// (reports every 4 steps, so the stop falls inside one) all come back.
/// It trains as the paper scale does: per-task batches of replay history
/// with expert prompts. A stopped run of other settings is refused, by name.
#[test]
fn a_stopped_run_goes_on_to_the_weights_of_an_unbroken_one() {
    let suite = Suite::CheetahVel;
    let config = DtTrainConfig {
        steps: 6,
        per_task: true,
        history_quality: pd_data::Quality::Replay,
        ..DtTrainConfig::new(suite, Scale::Smoke, true, 5)
    };
    let data = DtData::load(&fewshot(), &config, &[2, 7]).unwrap();
    assert_eq!(data.history[0].quality(), pd_data::Quality::Replay);
    let dir =
        |run: &str| std::env::temp_dir().join(format!("pd-dt-resume-{}-{run}", std::process::id()));
    let (unbroken, resumed) = (dir("unbroken"), dir("resumed"));
    let whole = train_dt(&config, &data, &fewshot(), &unbroken, 4, &|_| {}).unwrap();

    let (history, prompts) = (data.history_refs(), data.prompt_refs());
    let stats = pd_data::StateStats::from_datasets(&history).unwrap();
    std::fs::create_dir_all(&resumed).unwrap();
    let stopped_run = resumed.join(STOPPED_RUN_FILE);
    let mut first = DtTrainer::new(&config, &history, &prompts, &stats).unwrap();
    first.run(3, 4, Some(&stopped_run), &|_| {}).unwrap();
    assert!(stopped_run.is_file(), "the stop left its state");
    drop(first);

    let events = std::sync::Mutex::new(Vec::new());
    let again = train_dt(&config, &data, &fewshot(), &resumed, 4, &|e| {
        events.lock().unwrap().push(e)
    })
    .unwrap();
    let events = events.into_inner().unwrap();
    assert!(
        matches!(events.first(), Some(DtEvent::Resumed { step: 3, .. })),
        "{events:?}"
    );
    let steps: Vec<usize> = events
        .iter()
        .filter_map(|e| {
            if let DtEvent::Progress { step, .. } = e {
                Some(*step)
            } else {
                None
            }
        })
        .collect();
    assert_eq!(
        steps,
        vec![4, 6],
        "the resumed run reports only its own steps"
    );
    let weights = |d: &Path| std::fs::read(d.join("model.safetensors")).unwrap();
    assert!(
        weights(&unbroken) == weights(&resumed),
        "resumed weights differ from the unbroken run's"
    );
    assert_eq!(
        again.final_loss.to_bits(),
        whole.final_loss.to_bits(),
        "the last report's loss window came back whole"
    );
    assert!(
        !stopped_run.exists(),
        "a finished run removes its stopped state"
    );

    let mut other = DtTrainer::new(&config, &history, &prompts, &stats).unwrap();
    other.run(2, 4, Some(&stopped_run), &|_| {}).unwrap();
    let longer = DtTrainConfig {
        steps: 8,
        ..config.clone()
    };
    let err = train_dt(&longer, &data, &fewshot(), &resumed, 4, &|_| {}).unwrap_err();
    let message = err.to_string();
    assert!(
        matches!(err, ModelError::Checkpoint { .. })
            && message.contains(STOPPED_RUN_FILE)
            && message.contains("other settings")
            && message.contains("delete it"),
        "{message}"
    );
    assert!(stopped_run.is_file(), "a refused stopped run is kept");
    for d in [unbroken, resumed] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// The optimiser is candle-nn's AdamW operation for operation (its moments
/// are private there, ours are saved for resuming): the same weights, bit
/// for bit, after steps with weight decay and a changing learning rate.
#[test]
fn adamw_updates_as_candles_does() {
    use candle_core::{Tensor, Var};
    use candle_nn::Optimizer;
    let params = candle_nn::ParamsAdamW {
        lr: 3e-3,
        beta2: 0.95,
        weight_decay: 1e-2,
        ..Default::default()
    };
    let start = Tensor::arange(0f32, 12.0, &Device::Cpu)
        .unwrap()
        .reshape((3, 4))
        .unwrap();
    let (ours, theirs) = (
        Var::from_tensor(&start).unwrap(),
        Var::from_tensor(&start).unwrap(),
    );
    let mut ours_opt = pd_numerics::adamw::AdamW::new(vec![ours.clone()], params.clone()).unwrap();
    let mut theirs_opt = candle_nn::AdamW::new(vec![theirs.clone()], params).unwrap();
    for step in 0..4 {
        let lr = 3e-3 / (step + 1) as f64;
        ours_opt.set_learning_rate(lr);
        theirs_opt.set_learning_rate(lr);
        ours_opt
            .step(
                &(ours.as_tensor().sin().unwrap().sum_all().unwrap())
                    .backward()
                    .unwrap(),
            )
            .unwrap();
        theirs_opt
            .step(
                &(theirs.as_tensor().sin().unwrap().sum_all().unwrap())
                    .backward()
                    .unwrap(),
            )
            .unwrap();
    }
    let values = |v: &Var| {
        v.as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    };
    assert_eq!(values(&ours), values(&theirs));
    assert_ne!(
        values(&ours),
        values(&Var::from_tensor(&start).unwrap()),
        "the steps moved the weights"
    );
}

#[test]
fn a_snapshot_holds_the_weights_a_run_of_that_many_steps_ends_with() {
    let suite = Suite::CheetahVel;
    let config = |steps| DtTrainConfig {
        steps,
        per_task: true,
        ..DtTrainConfig::new(suite, Scale::Smoke, true, 3)
    };
    let data = DtData::load(&fewshot(), &config(5), &[2, 7]).unwrap();
    let dir =
        |run: &str| std::env::temp_dir().join(format!("pd-dt-snap-{}-{run}", std::process::id()));
    let (long, short) = (dir("long"), dir("short"));
    let events = std::sync::Mutex::new(Vec::new());
    train_dt_with_snapshots(&config(5), &data, &fewshot(), &long, 2, 2, &|e| {
        events.lock().unwrap().push(e)
    })
    .unwrap();
    let saved: Vec<PathBuf> = events
        .into_inner()
        .unwrap()
        .into_iter()
        .filter_map(|e| match e {
            DtEvent::Saved { dir } => Some(dir),
            _ => None,
        })
        .collect();
    assert_eq!(
        saved,
        vec![snapshot_dir(&long, 2), snapshot_dir(&long, 4), long.clone()],
        "a snapshot every 2 steps, then the final checkpoint"
    );
    train_dt(&config(4), &data, &fewshot(), &short, 2, &|_| {}).unwrap();
    let weights = |d: &Path| std::fs::read(d.join("model.safetensors")).unwrap();
    assert!(
        weights(&snapshot_dir(&long, 4)) == weights(&short),
        "the step-4 snapshot differs from a 4-step run's weights"
    );
    let (snapshot, _) =
        load_checkpoint(&snapshot_dir(&long, 2), suite).expect("a snapshot loads as a checkpoint");
    assert!(
        snapshot.final_loss.is_finite() && snapshot.final_loss > 0.0,
        "a snapshot taken right after a report keeps that report's loss: {}",
        snapshot.final_loss
    );
    for d in [long, short] {
        std::fs::remove_dir_all(d).unwrap();
    }
}
