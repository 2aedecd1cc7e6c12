//! `pd train diffuser` and `pd tune diffuser`: the prompt diffuser's
//! pre-training on the training tasks' prompts and its fine-tuning on one
//! test task's few-shot data, against a frozen Prompt-DT.

use std::path::{Path, PathBuf};

use clap::Args;
use pd_data::{Dataset, DatasetKey, Quality, dataset_path};
use pd_model::{
    DiffuserData, DiffuserEvent, DiffuserTrainConfig, DiffuserTrainer, FrozenPlm, GeneratorKind,
    Guidance, NoiseSchedule, Scale, Stage, load_data, load_expert_data, read_diffuser_config,
    run_diffuser_training,
};
use pd_sim::Suite;

use crate::data_cmd::parse_tasks;
use crate::error::CliError;
use crate::progress::progress_bar;
use crate::viewer_args::{CurveLog, ViewerOutputArgs};

/// What both commands share.
#[derive(Args)]
pub struct DiffuserRunArgs {
    /// Suite name (see `pd env list`).
    #[arg(long)]
    suite: String,
    /// The frozen Prompt-DT checkpoint the prompts are for (`pd train dt`).
    #[arg(long)]
    plm: PathBuf,
    /// smoke (seconds, for CI), cpu or paper.
    #[arg(long, default_value = "cpu")]
    scale: String,
    /// How the diffusion and the PLM gradients are merged: dm, dt, sum or
    /// projected (default: dm to pre-train, projected to tune).
    #[arg(long)]
    guidance: Option<String>,
    /// λ, the weight of the PLM's gradient.
    #[arg(long, default_value_t = 1.0)]
    lambda: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Optimisation steps instead of the scale's.
    #[arg(long)]
    steps: Option<usize>,
    /// Checkpoint folder to write (model.safetensors and config.json).
    #[arg(long)]
    out: PathBuf,
    /// Log the training curves (L_DM, L_DT, |g_DM|, |g_DT|, |∂L_DT/∂x⁰|, their cosine,
    /// the share of projected steps) to Rerun.
    #[command(flatten)]
    viewer: ViewerOutputArgs,
}

#[derive(Args)]
pub struct TrainDiffuserArgs {
    #[command(flatten)]
    run: DiffuserRunArgs,
    /// Data root holding <suite>/task<III>-expert.safetensors (see `pd collect`).
    #[arg(long, default_value = "datasets")]
    data: PathBuf,
    /// Training tasks: indices, or `train` (the suite's split), `test` or `all`.
    #[arg(long, default_value = "train")]
    tasks: String,
    /// The model that writes the prompts: diffusion (Prompt Diffuser), or
    /// vae (the generator ablation: a conditional VAE of about the same size;
    /// `--guidance dm` then trains it by its ELBO alone).
    #[arg(long, default_value = "diffusion")]
    generator: GeneratorKind,
    /// A `pd train diffuser` checkpoint to go on from (its weights and prompt
    /// scaling), e.g. to add the PLM's guidance (`--guidance projected`) to a
    /// diffuser pre-trained with the diffusion loss alone.
    #[arg(long, value_name = "DIR")]
    from: Option<PathBuf>,
    /// The noise schedule of a fresh diffuser: cosine (improved-diffusion's,
    /// β capped at 0.999) or linear (DDPM's, scaled to N steps). Default:
    /// cosine, or the --from checkpoint's.
    #[arg(long)]
    schedule: Option<NoiseSchedule>,
    /// The qualities of the training tasks' data a fresh diffuser's prompt
    /// scaler is fitted on: every quality whose episodes may later give its
    /// condition (Table 2 initialises tuning from medium and random
    /// episodes), so that no condition falls outside [−1, 1]. Each must be
    /// under --data (`pd collect --quality expert,medium,random`).
    #[arg(long, value_delimiter = ',', default_value = "expert,medium,random")]
    scaling_quality: Vec<Quality>,
}

#[derive(Args)]
pub struct TuneDiffuserArgs {
    #[command(flatten)]
    run: DiffuserRunArgs,
    /// The pre-trained diffuser to start from (`pd train diffuser`).
    #[arg(long)]
    diffuser: PathBuf,
    /// The test task to tune for.
    #[arg(long)]
    task: usize,
    /// Few-shot episodes to tune on (default: all of the task's file).
    #[arg(long)]
    shots: Option<usize>,
    /// Data root of the few-shot data, <suite>/task<III>-<quality>.safetensors.
    #[arg(long, default_value = "data/fewshot")]
    data: PathBuf,
    /// Quality of the few-shot data whose segments L_DT is taken on:
    /// expert, medium or random.
    #[arg(long, default_value = "expert")]
    quality: Quality,
    /// Quality of the initial prompt τ*_initial (Algorithm 1): the task's
    /// episodes whose tails give x⁰ and the condition y in tuning, and y
    /// when the tuned diffuser is sampled (`pd eval --init-quality`).
    /// Default: --quality.
    #[arg(long)]
    init_quality: Option<Quality>,
}

/// The run's settings from the shared arguments, `default_guidance` where none is given.
fn run_config(
    args: &DiffuserRunArgs,
    stage: Stage,
    default_guidance: Guidance,
) -> Result<(Suite, DiffuserTrainConfig), CliError> {
    let suite: Suite = args.suite.parse()?;
    let scale: Scale = args.scale.parse()?;
    let guidance = args
        .guidance
        .as_deref()
        .map_or(Ok(default_guidance), str::parse)?;
    if !(0.0..=5.0).contains(&args.lambda) {
        return Err(CliError::Lambda { value: args.lambda });
    }
    let mut config =
        DiffuserTrainConfig::new(suite, stage, scale, guidance, args.lambda, args.seed);
    if let Some(steps) = args.steps {
        config.steps = steps.max(1);
    }
    Ok((suite, config))
}

/// Steps the trainer with a progress bar and saves it.
fn train(
    trainer: &mut DiffuserTrainer,
    config: &DiffuserTrainConfig,
    args: &DiffuserRunArgs,
    data: &Path,
    title: String,
) -> Result<(), CliError> {
    let bar = progress_bar(config.steps as u64, "steps", title.clone());
    let mut curves = CurveLog::start(&title, &args.viewer)?;
    let mut on_event = |event: &DiffuserEvent| {
        let p = match event {
            DiffuserEvent::Progress(p) => p,
            DiffuserEvent::Resumed { step, path } => {
                bar.set_position(*step as u64);
                bar.println(format!(
                    "resumed at step {step} from the stopped run in {}",
                    path.display()
                ));
                return;
            }
        };
        bar.set_position(p.step as u64);
        let g = &p.guidance;
        let mut values = vec![
            ("g_dm_norm", g.dm_norm),
            ("g_dt_norm", g.dt_norm),
            ("prompt_grad_norm", g.prompt_norm),
            ("cosine", g.cosine),
            ("projected_share", p.projected_share),
            ("steps_per_s", p.steps_per_s),
        ];
        values.extend(p.dm_loss.map(|v| ("l_dm", v)));
        values.extend(p.dt_loss.map(|v| ("l_dt", v)));
        curves.log(p.step, &values);
        let loss =
            |name: &str, v: Option<f64>| v.map_or(String::new(), |v| format!("{name} {v:.4}, "));
        let guidance = if config.guidance.uses_dt() && config.guidance.uses_dm() {
            format!(
                "|g_DM| {:.3}, |g_DT| {:.3} (|dL_DT/dx0| {:.2e}), cos {:+.3}, projected {:.0}%, ",
                g.dm_norm,
                g.dt_norm,
                g.prompt_norm,
                g.cosine,
                100.0 * p.projected_share
            )
        } else {
            String::new()
        };
        let line = format!(
            "{}{}{guidance}{:.1} steps/s",
            loss("L_DM", p.dm_loss),
            loss("L_DT", p.dt_loss),
            p.steps_per_s
        );
        if bar.is_hidden() {
            println!("step {}/{}: {line}", p.step, p.steps);
        }
        bar.set_message(line);
    };
    let report_every = (config.steps / 100).max(1);
    let checkpoint = run_diffuser_training(
        trainer,
        &args.plm,
        data,
        &args.out,
        report_every,
        &mut on_event,
    );
    bar.finish_and_clear();
    curves.finish()?;
    let checkpoint = checkpoint?;
    let loss = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
    println!(
        "prompt {} ({}, {} guidance) on tasks {:?}: final L_DM {}, L_DT {} -> {}",
        config.generator,
        config.suite,
        config.guidance,
        checkpoint.tasks,
        loss(checkpoint.final_dm_loss),
        loss(checkpoint.final_dt_loss),
        args.out.display()
    );
    Ok(())
}

pub fn train_diffuser(args: &TrainDiffuserArgs) -> Result<(), CliError> {
    let (suite, mut config) = run_config(&args.run, Stage::Pretrain, Guidance::Dm)?;
    config.generator = args.generator;
    config.schedule = match (args.schedule, &args.from) {
        (Some(schedule), _) => schedule,
        (None, Some(from)) => read_diffuser_config(from, suite)?.model.schedule,
        (None, None) => NoiseSchedule::Cosine,
    };
    let plm = FrozenPlm::load(&args.run.plm, suite)?;
    let tasks = parse_tasks(suite, &args.tasks)?;
    let datasets = load_expert_data(&args.data, suite, &tasks)?;
    let refs: Vec<&Dataset> = datasets.iter().collect();
    // The scaler is fitted only for a fresh model; one --from keeps its own.
    // The expert files are loaded above already.
    let qualities: &[Quality] = if args.from.is_none() {
        &args.scaling_quality
    } else {
        &[]
    };
    let mut other_qualities = Vec::new();
    for &quality in qualities.iter().filter(|&&q| q != Quality::Expert) {
        other_qualities.extend(load_data(&args.data, suite, &tasks, quality)?);
    }
    let scaling: Vec<&Dataset> = refs
        .iter()
        .copied()
        .filter(|_| qualities.contains(&Quality::Expert))
        .chain(&other_qualities)
        .collect();
    let data = DiffuserData {
        scaling: &scaling,
        ..DiffuserData::all(&refs)
    };
    let mut trainer = DiffuserTrainer::new(&config, &plm, data, None, args.from.as_deref())?;
    train(
        &mut trainer,
        &config,
        &args.run,
        &args.data,
        format!("diffuser {suite} ({})", args.run.scale),
    )
}

pub fn tune_diffuser(args: &TuneDiffuserArgs) -> Result<(), CliError> {
    let (suite, mut config) = run_config(&args.run, Stage::Tune, Guidance::Projected)?;
    let start = read_diffuser_config(&args.diffuser, suite)?.model;
    (config.generator, config.schedule) = (start.generator, start.schedule);
    let plm = FrozenPlm::load(&args.run.plm, suite)?;
    suite.task(args.task)?;
    let few_shot = |quality: Quality| -> Result<Dataset, CliError> {
        let key = DatasetKey::new(suite, args.task, quality);
        let full = Dataset::load(&dataset_path(&args.data, key), Some(key))?;
        Ok(match args.shots {
            Some(0) => return Err(CliError::Zero { what: "--shots" }),
            Some(n) => full.first_episodes(n)?,
            None => full,
        })
    };
    let history = few_shot(args.quality)?;
    let init = match args.init_quality {
        Some(quality) if quality != args.quality => Some(few_shot(quality)?),
        _ => None,
    };
    let (history, prompts) = ([&history], [init.as_ref().unwrap_or(&history)]);
    let data = DiffuserData {
        history: &history,
        prompts: &prompts,
        scaling: &[],
    };
    let mut trainer =
        DiffuserTrainer::new(&config, &plm, data, Some(args.task), Some(&args.diffuser))?;
    train(
        &mut trainer,
        &config,
        &args.run,
        &args.data,
        format!(
            "tune {suite} task {} ({}, {})",
            args.task, config.guidance, args.run.scale
        ),
    )
}
