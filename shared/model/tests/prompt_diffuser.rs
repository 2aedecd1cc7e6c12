//! The prompt diffuser's behaviour: the guided update's projection, L_DT's
//! gradient through the whole reverse chain into every ε_θ call and every
//! parameter, the frozen PLM left bit-identical by tuning, a tiny diffuser
//! learning a 2-D Gaussian, deterministic sampling at β = 0, the chain's
//! x̂⁰ estimates beside the chain it does not change, the forward
//! process against its closed form, the min/max scaling, and a stopped
//! tuning run going on to the bytes of an unbroken one.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use common::{fewshot_task2, plm_dir, repo};
use pd_data::SegmentSampler;
use pd_model::prompt_diffuser::gaussian;
use pd_model::stopped_run::STOPPED_RUN_FILE;
use pd_model::train_diffuser::fit_scaling;
use pd_model::{
    DiffuserConfig, DiffuserData, DiffuserEvent, DiffuserTrainConfig, DiffuserTrainer, FrozenPlm,
    Guidance, MinMax, Mode, ModelError, PromptDiffuser, Scale, Schedule, Stage, merge,
    run_diffuser_training, tokens_from_segments,
};
use pd_numerics::seeded_init::seeded_var_builder;
use pd_sim::Suite;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const CPU: Device = Device::Cpu;

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// All values of a parameter list, flattened in order.
fn flat(tensors: &[Tensor]) -> Vec<f64> {
    tensors.iter().flat_map(values).map(f64::from).collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A parameter list of two tensors, `[3]` and `[2, 2]`, from 7 values.
fn params(v: [f32; 7]) -> Vec<Tensor> {
    vec![
        Tensor::from_slice(&v[..3], 3, &CPU).unwrap(),
        Tensor::from_slice(&v[3..], (2, 2), &CPU).unwrap(),
    ]
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// `merge` on hand-made two-tensor gradients with hand-computed results:
/// projected only when g_DM·g_DT < 0, the ablations, the stats.
#[test]
fn merge_projects_only_when_the_gradients_disagree() {
    let lambda = 0.5;
    let dm = params([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]);

    // g_DM·g_DT = −3 + 1 = −2 < 0: the projection fires. ‖g_DM‖² = 2, so the
    // component along g_DM is (−2/2)·g_DM and proj(g_DT) = g_DT + g_DM =
    // (−2, 1, 0, 0, 2, 2, 0); merged = g_DM + ½·proj = (0, ½, 0, 0, 2, 1, 0).
    let dt = params([-3.0, 1.0, 0.0, 0.0, 1.0, 2.0, 0.0]);
    let (merged, stats) = merge(&dm, &dt, Guidance::Projected, lambda).unwrap();
    assert!(stats.projected);
    assert_eq!(merged.len(), 2);
    assert_eq!(merged[0].dims(), [3]);
    assert_eq!(merged[1].dims(), [2, 2]);
    assert_eq!(flat(&merged), [0.0, 0.5, 0.0, 0.0, 2.0, 1.0, 0.0]);
    let projected: Vec<f64> = flat(&merged)
        .iter()
        .zip(flat(&dm))
        .map(|(m, d)| (m - d) / lambda)
        .collect();
    assert_eq!(projected, [-2.0, 1.0, 0.0, 0.0, 2.0, 2.0, 0.0]);
    assert_eq!(dot(&projected, &flat(&dm)), 0.0);
    assert!(
        close(stats.dm_norm, 2f64.sqrt(), 1e-12) && close(stats.dt_norm, 15f64.sqrt(), 1e-12),
        "{stats:?}"
    );
    assert!(close(stats.cosine, -2.0 / 30f64.sqrt(), 1e-12), "{stats:?}");
    assert!(close(stats.norm, 5.25f64.sqrt(), 1e-12), "{stats:?}");
    // merged·g_DM = 0 + 2 = 2: its cosine with g_DM is 2/(√5.25·√2).
    assert!(
        close(stats.merged_dm_cosine, 2.0 / 10.5f64.sqrt(), 1e-12),
        "{stats:?}"
    );

    // g_DM·g_DT = 3 + 1 = 4 ≥ 0: untouched, g_DM + λ·g_DT exactly.
    let agree = params([3.0, 1.0, 0.0, 0.0, 1.0, 2.0, 0.0]);
    let (merged, stats) = merge(&dm, &agree, Guidance::Projected, lambda).unwrap();
    assert!(!stats.projected);
    assert_eq!(flat(&merged), [2.5, 0.5, 0.0, 0.0, 1.5, 1.0, 0.0]);
    assert!(
        close(stats.cosine, 4.0 / 30f64.sqrt(), 1e-12) && close(stats.norm, 9.75f64.sqrt(), 1e-12),
        "{stats:?}"
    );
    assert!(
        close(stats.merged_dm_cosine, 4.0 / 19.5f64.sqrt(), 1e-12),
        "{stats:?}"
    );
    // Orthogonal (dot exactly 0) counts as agreeing.
    let orthogonal = params([0.0, 1.0, 0.0, 0.0, 0.0, 2.0, 0.0]);
    let (merged, stats) = merge(&dm, &orthogonal, Guidance::Projected, lambda).unwrap();
    assert!(!stats.projected && stats.cosine == 0.0);
    assert_eq!(flat(&merged), [1.0, 0.5, 0.0, 0.0, 1.0, 1.0, 0.0]);

    // The ablations.
    let (merged, stats) = merge(&dm, &dt, Guidance::Dm, lambda).unwrap();
    assert_eq!(flat(&merged), flat(&dm));
    assert!(
        !stats.projected
            && close(stats.norm, stats.dm_norm, 1e-12)
            && close(stats.merged_dm_cosine, 1.0, 1e-12)
    );
    let (merged, stats) = merge(&dm, &dt, Guidance::Dt, lambda).unwrap();
    assert_eq!(flat(&merged), flat(&dt));
    assert!(!stats.projected && close(stats.norm, stats.dt_norm, 1e-12));
    let (merged, stats) = merge(&dm, &dt, Guidance::Sum, lambda).unwrap();
    assert_eq!(flat(&merged), [-0.5, 0.5, 0.0, 0.0, 1.5, 1.0, 0.0]);
    assert!(!stats.projected && close(stats.cosine, -2.0 / 30f64.sqrt(), 1e-12));
    // A variant without one loss gets an empty list for it: it counts as zero.
    let (merged, stats) = merge(&[], &dt, Guidance::Dt, lambda).unwrap();
    assert_eq!(flat(&merged), flat(&dt));
    assert!(
        stats.dm_norm == 0.0
            && stats.cosine == 0.0
            && stats.merged_dm_cosine == 0.0
            && close(stats.dt_norm, 15f64.sqrt(), 1e-12)
    );
}

/// The projection on larger, pseudo-random f32 gradients: the projected part
/// is orthogonal to g_DM over all tensors together (not per tensor) and is
/// g_DT minus its component along g_DM, computed here in f64.
#[test]
fn merge_projection_is_orthogonal_over_all_tensors() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let shapes: [&[usize]; 4] = [&[64, 32], &[32], &[16, 8, 4], &[1]];
    let dm: Vec<Tensor> = shapes
        .iter()
        .map(|s| gaussian(&mut rng, s, &CPU).unwrap())
        .collect();
    // g_DT = −0.7·g_DM + noise: they disagree.
    let dt: Vec<Tensor> = dm
        .iter()
        .map(|m| ((m * -0.7).unwrap() + gaussian(&mut rng, m.dims(), &CPU).unwrap()).unwrap())
        .collect();
    let lambda = 2.0;
    let (merged, stats) = merge(&dm, &dt, Guidance::Projected, lambda).unwrap();
    assert!(stats.projected, "{stats:?}");
    for (m, d) in merged.iter().zip(&dm) {
        assert_eq!(m.dims(), d.dims());
    }
    let (m, d, t) = (flat(&merged), flat(&dm), flat(&dt));
    let projected: Vec<f64> = m.iter().zip(&d).map(|(m, d)| (m - d) / lambda).collect();
    let norm = |v: &[f64]| dot(v, v).sqrt();
    let relative = dot(&projected, &d) / (norm(&projected) * norm(&d));
    assert!(relative.abs() < 1e-5, "projected·g_DM / norms = {relative}");
    let along = dot(&t, &d) / dot(&d, &d);
    let expected: Vec<f64> = t.iter().zip(&d).map(|(t, d)| t - along * d).collect();
    let worst = projected
        .iter()
        .zip(&expected)
        .map(|(p, e)| (p - e).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "projection off by {worst}");
    assert!(
        close(stats.dm_norm, norm(&d), 1e-3) && close(stats.dt_norm, norm(&t), 1e-3),
        "{stats:?}"
    );
    assert!(
        close(stats.cosine, dot(&t, &d) / (norm(&t) * norm(&d)), 1e-6),
        "{stats:?}"
    );
    assert!(close(stats.norm, norm(&m), 1e-3), "{stats:?}");
    assert!(stats.cosine < -0.5, "{stats:?}");
}

/// A fresh diffuser for the cheetah-vel PLM with `steps` diffusion steps.
fn cheetah_diffuser(plm: &FrozenPlm, steps: usize, varmap: &VarMap) -> PromptDiffuser {
    let info = Suite::CheetahVel.info();
    let config = DiffuserConfig {
        prompt_len: plm.checkpoint.segments.prompt_len,
        steps,
        ..DiffuserConfig::new(info.obs_dim, info.act_dim)
    };
    PromptDiffuser::new(config, seeded_var_builder(varmap, 0)).unwrap()
}

/// L_DT's gradient reaches ε at the first (k = N) and the last (k = 1) call
/// of the reverse chain, and every parameter of ε_θ: at k = N,
/// x̂⁰ = (x − √(1 − ᾱ_N)·ε)/√ᾱ_N (ᾱ_N ≈ 2·10⁻⁵ at N = 10) is clipped to
/// [−1, 1] nearly everywhere, so this holds only because the clip passes
/// its gradient straight through.
#[test]
fn dt_loss_reaches_every_epsilon_call_and_every_parameter() {
    let plm = FrozenPlm::load(&plm_dir(), Suite::CheetahVel).unwrap();
    let data = fewshot_task2();
    let datasets = [&data];
    let scaling = fit_scaling(&plm, &datasets).unwrap();
    let varmap = VarMap::new();
    let steps = 10;
    let diffuser = cheetah_diffuser(&plm, steps, &varmap);
    let sampler = SegmentSampler::new(
        plm.checkpoint.segments,
        &plm.checkpoint.state_stats,
        &datasets,
        &datasets,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let batch = sampler.sample(64, &mut rng);
    let prompts = plm.raw_prompts(&batch.prompt).unwrap();
    let y = scaling.y.normalise(&prompts.y).unwrap();
    let b = y.dim(0).unwrap();

    let mut x = gaussian(&mut rng, prompts.x0.dims(), &CPU).unwrap();
    let first = Var::zeros(x.shape(), DType::F32, &CPU).unwrap();
    let last = Var::zeros(x.shape(), DType::F32, &CPU).unwrap();
    for k in (1..=steps).rev() {
        let mut epsilon = diffuser.epsilon(&x, &y, &vec![k; b]).unwrap();
        if k == steps {
            epsilon = (epsilon + first.as_tensor()).unwrap();
        }
        if k == 1 {
            epsilon = (epsilon + last.as_tensor()).unwrap();
        }
        x = diffuser
            .denoise_step(&x, &epsilon, k, 0.5, &mut rng)
            .unwrap();
    }
    let raw = scaling.x.denormalise(&x).unwrap();
    let like = tokens_from_segments(&batch.prompt, &CPU).unwrap();
    let prompt = plm.prompt_tokens(&raw, &like).unwrap();
    let history = tokens_from_segments(&batch.history, &CPU).unwrap();
    let loss = plm
        .model
        .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
        .unwrap();
    let grads = loss.backward().unwrap();

    for (name, var) in [("first (k = N)", &first), ("last (k = 1)", &last)] {
        let g = values(
            grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient reaches the {name} ε_θ call")),
        );
        assert!(
            g.iter().all(|v| v.is_finite()),
            "the {name} ε_θ call's gradient is not finite"
        );
        let size: f32 = g.iter().map(|v| v.abs()).sum();
        assert!(size > 0.0, "the {name} ε_θ call's gradient is zero");
    }
    let vars = varmap.data().lock().unwrap();
    assert_eq!(vars.len(), 6, "3 layers, weight and bias each");
    for (name, var) in vars.iter() {
        let g = values(
            grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name} gets no gradient from L_DT")),
        );
        assert!(
            g.iter().all(|v| v.is_finite()),
            "{name}'s L_DT gradient is not finite"
        );
        assert!(
            g.iter().any(|&v| v != 0.0),
            "{name}'s L_DT gradient is zero"
        );
    }
}

/// Tuning updates the diffuser and nothing else: the PLM's predictions on a
/// fixed batch are bit-identical before and after, and so is its file.
#[test]
fn tuning_leaves_the_plm_bit_identical() {
    let weights = plm_dir().join("model.safetensors");
    let file_before = std::fs::read(&weights).unwrap();
    let plm = FrozenPlm::load(&plm_dir(), Suite::CheetahVel).unwrap();
    let data = fewshot_task2();
    let datasets = [&data];
    let sampler = SegmentSampler::new(
        plm.checkpoint.segments,
        &plm.checkpoint.state_stats,
        &datasets,
        &datasets,
    )
    .unwrap();
    let fixed = sampler.sample(16, &mut ChaCha8Rng::seed_from_u64(5));
    let (history, prompt) = (
        tokens_from_segments(&fixed.history, &CPU).unwrap(),
        tokens_from_segments(&fixed.prompt, &CPU).unwrap(),
    );
    let predict = |plm: &FrozenPlm| {
        values(
            &plm.model
                .forward(&history, Some(&prompt), None, &mut Mode::Eval)
                .unwrap(),
        )
        .iter()
        .map(|v| v.to_bits())
        .collect::<Vec<u32>>()
    };
    let before = predict(&plm);

    let scaling = fit_scaling(&plm, &datasets).unwrap();
    let prompts = plm.raw_prompts(&fixed.prompt).unwrap();
    let (x0, y) = (
        scaling.x.normalise(&prompts.x0).unwrap(),
        scaling.y.normalise(&prompts.y).unwrap(),
    );
    let config = DiffuserTrainConfig {
        steps: 3,
        batch_size: 8,
        ..DiffuserTrainConfig::new(
            Suite::CheetahVel,
            Stage::Tune,
            Scale::Smoke,
            Guidance::Projected,
            1.0,
            0,
        )
    };
    let mut trainer =
        DiffuserTrainer::new(&config, &plm, DiffuserData::all(&datasets), Some(2), None).unwrap();
    let dm_loss = |t: &DiffuserTrainer| {
        t.diffuser()
            .generative_loss(&x0, &y, &mut ChaCha8Rng::seed_from_u64(11))
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let loss_before = dm_loss(&trainer);
    for _ in 0..config.steps {
        let log = trainer.step().unwrap();
        let (dm, dt) = (
            log.dm_loss.expect("projected uses L_DM"),
            log.dt_loss.expect("projected uses L_DT"),
        );
        assert!(
            dm.is_finite()
                && dt.is_finite()
                && log.guidance.dm_norm > 0.0
                && log.guidance.dt_norm > 0.0
                && log.guidance.prompt_norm > 0.0,
            "{log:?}"
        );
    }
    let loss_after = dm_loss(&trainer);

    assert!(
        predict(&plm) == before,
        "the PLM's action predictions changed"
    );
    assert!(
        std::fs::read(&weights).unwrap() == file_before,
        "the PLM's weights file changed"
    );
    assert_ne!(
        loss_before, loss_after,
        "the diffuser's weights did not change"
    );
}

/// A tuning run (both losses, the chain with gradients) stopped at step 3
/// of 6 and run again goes on from its saved state to the bytes and the
/// final losses of an unbroken run, reporting only its own steps; a stopped
/// run of other settings is refused by name and kept.
#[test]
fn a_stopped_tuning_run_goes_on_to_the_weights_of_an_unbroken_one() {
    let plm = FrozenPlm::load(&plm_dir(), Suite::CheetahVel).unwrap();
    let data = fewshot_task2();
    let datasets = [&data];
    let config = DiffuserTrainConfig {
        steps: 6,
        batch_size: 4,
        ..DiffuserTrainConfig::new(
            Suite::CheetahVel,
            Stage::Tune,
            Scale::Smoke,
            Guidance::Projected,
            1.0,
            3,
        )
    };
    let trainer = |config: &DiffuserTrainConfig| {
        DiffuserTrainer::new(config, &plm, DiffuserData::all(&datasets), Some(2), None).unwrap()
    };
    let data_root = repo().join("data/fewshot");
    let dir = |run: &str| {
        std::env::temp_dir().join(format!("pd-diffuser-resume-{}-{run}", std::process::id()))
    };
    let (unbroken, resumed) = (dir("unbroken"), dir("resumed"));
    let whole = run_diffuser_training(
        &mut trainer(&config),
        &plm_dir(),
        &data_root,
        &unbroken,
        4,
        &mut |_| {},
    )
    .unwrap();

    let stopped_run = resumed.join(STOPPED_RUN_FILE);
    trainer(&config)
        .run(3, 4, Some(&stopped_run), &mut |_| {})
        .unwrap();
    assert!(stopped_run.is_file(), "the stop left its state");
    let mut events = Vec::new();
    let again = run_diffuser_training(
        &mut trainer(&config),
        &plm_dir(),
        &data_root,
        &resumed,
        4,
        &mut |e| events.push(e.clone()),
    )
    .unwrap();
    assert!(
        matches!(events.first(), Some(DiffuserEvent::Resumed { step: 3, .. })),
        "{events:?}"
    );
    let steps: Vec<usize> = events
        .iter()
        .filter_map(|e| {
            if let DiffuserEvent::Progress(p) = e {
                Some(p.step)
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
    let weights = |d: &std::path::Path| std::fs::read(d.join("model.safetensors")).unwrap();
    assert!(
        weights(&unbroken) == weights(&resumed),
        "resumed weights differ from the unbroken run's"
    );
    let bits = |l: Option<f64>| l.expect("projected reports both losses").to_bits();
    assert_eq!(
        (bits(again.final_dm_loss), bits(again.final_dt_loss)),
        (bits(whole.final_dm_loss), bits(whole.final_dt_loss)),
        "the last report's window came back whole"
    );
    assert!(
        !stopped_run.exists(),
        "a finished run removes its stopped state"
    );

    trainer(&config)
        .run(2, 4, Some(&stopped_run), &mut |_| {})
        .unwrap();
    let longer = DiffuserTrainConfig {
        steps: 8,
        ..config.clone()
    };
    let err = run_diffuser_training(
        &mut trainer(&longer),
        &plm_dir(),
        &data_root,
        &resumed,
        4,
        &mut |_| {},
    )
    .unwrap_err();
    let message = err.to_string();
    assert!(
        matches!(err, ModelError::Checkpoint { .. })
            && message.contains(STOPPED_RUN_FILE)
            && message.contains("other settings (steps: 6 there, 8 here)")
            && message.contains("delete it"),
        "{message}"
    );
    assert!(stopped_run.is_file(), "a refused stopped run is kept");
    for d in [unbroken, resumed] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

/// A diffuser over x = (state, reward) ∈ R², one token, no condition.
fn tiny_diffuser(varmap: &VarMap, steps: usize) -> PromptDiffuser {
    let config = DiffuserConfig {
        prompt_len: 1,
        hidden: 64,
        steps,
        step_embedding: 16,
        ..DiffuserConfig::new(1, 0)
    };
    assert_eq!(config.token_dim(), 2);
    // Seeded, as every model here: a test of a random init passes or fails every time.
    PromptDiffuser::new(config, seeded_var_builder(varmap, 0)).unwrap()
}

const MEAN: [f64; 2] = [0.3, -0.2];
const COV: [[f64; 2]; 2] = [[0.04, 0.02], [0.02, 0.09]];

/// `n` draws of N(MEAN, COV) as `[n, 1, 2]`, by the Cholesky factor.
fn correlated(rng: &mut ChaCha8Rng, n: usize) -> Tensor {
    let l11 = COV[0][0].sqrt();
    let l21 = COV[1][0] / l11;
    let l22 = (COV[1][1] - l21 * l21).sqrt();
    let v: Vec<f32> = (0..n)
        .flat_map(|_| {
            let (z1, z2): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
            [
                (MEAN[0] + l11 * z1) as f32,
                (MEAN[1] + l21 * z1 + l22 * z2) as f32,
            ]
        })
        .collect();
    Tensor::from_vec(v, (n, 1, 2), &CPU).unwrap()
}

/// The sample mean and covariance of `[n, 1, 2]` points.
fn moments(x: &Tensor) -> ([f64; 2], [[f64; 2]; 2]) {
    let v: Vec<f64> = values(x).into_iter().map(f64::from).collect();
    let n = (v.len() / 2) as f64;
    let mean = [
        v.iter().step_by(2).sum::<f64>() / n,
        v.iter().skip(1).step_by(2).sum::<f64>() / n,
    ];
    let mut cov = [[0.0; 2]; 2];
    for p in v.chunks_exact(2) {
        for i in 0..2 {
            for j in 0..2 {
                cov[i][j] += (p[i] - mean[i]) * (p[j] - mean[j]) / (n - 1.0);
            }
        }
    }
    (mean, cov)
}

type Matrix = [[f64; 2]; 2];

fn mat_mul(a: &Matrix, b: &Matrix) -> Matrix {
    let mut c = [[0.0; 2]; 2];
    for i in 0..2 {
        for j in 0..2 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j];
        }
    }
    c
}

fn mat_vec(a: &Matrix, v: [f64; 2]) -> [f64; 2] {
    [
        a[0][0] * v[0] + a[0][1] * v[1],
        a[1][0] * v[0] + a[1][1] * v[1],
    ]
}

fn transpose(a: &Matrix) -> Matrix {
    [[a[0][0], a[1][0]], [a[0][1], a[1][1]]]
}

fn inverse(a: &Matrix) -> Matrix {
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    [
        [a[1][1] / det, -a[0][1] / det],
        [-a[1][0] / det, a[0][0] / det],
    ]
}

/// The mean and covariance of x⁰ from the reverse chain (β = 1, the
/// posterior variance) with the *ideal* ε for data N(MEAN, COV): for
/// Gaussian data E[x⁰ | x^k] is linear, so each step is x^{k−1} = A_k·x^k +
/// b_k + σ_k·z and the moments follow exactly. The small-σ chain drops the
/// c₀²·Var[x⁰ | x^k] part of the true reverse kernel's variance, so even an
/// ideal ε_θ under-disperses with few steps (to ~0.6 of COV at N = 20, ~0.9
/// at N = 100 for these variances): a trained model should match this, not COV.
fn ideal_chain_moments(schedule: &Schedule) -> ([f64; 2], Matrix) {
    let identity = [[1.0, 0.0], [0.0, 1.0]];
    let (mut mean, mut cov) = ([0.0; 2], identity);
    for k in (1..=schedule.steps()).rev() {
        let bar = schedule.alpha_bar(k);
        let (c0, ck, variance) = schedule.posterior(k);
        // E[x⁰ | x^k] = MEAN + G·(x^k − √ᾱ·MEAN), G = √ᾱ·COV·(ᾱ·COV + (1 − ᾱ)·I)⁻¹.
        let m = [
            [bar * COV[0][0] + 1.0 - bar, bar * COV[0][1]],
            [bar * COV[1][0], bar * COV[1][1] + 1.0 - bar],
        ];
        let g = mat_mul(&COV, &inverse(&m)).map(|row| row.map(|v| v * bar.sqrt()));
        let a = [
            [c0 * g[0][0] + ck, c0 * g[0][1]],
            [c0 * g[1][0], c0 * g[1][1] + ck],
        ];
        let gm = mat_vec(&g, MEAN);
        let b = [
            c0 * (MEAN[0] - bar.sqrt() * gm[0]),
            c0 * (MEAN[1] - bar.sqrt() * gm[1]),
        ];
        let am = mat_vec(&a, mean);
        mean = [am[0] + b[0], am[1] + b[1]];
        cov = mat_mul(&mat_mul(&a, &cov), &transpose(&a));
        if k > 1 {
            cov[0][0] += variance;
            cov[1][1] += variance;
        }
    }
    (mean, cov)
}

/// The largest errors of the sample moments: means against `mean` in
/// absolute terms, covariance entries against `cov` relative to its largest
/// variance.
fn moment_errors(x: &Tensor, mean: [f64; 2], cov: &Matrix) -> (f64, f64, String) {
    let (got_mean, got_cov) = moments(x);
    let mean_error = (0..2)
        .map(|i| (got_mean[i] - mean[i]).abs())
        .fold(0.0, f64::max);
    let cov_error = (0..4)
        .map(|i| (got_cov[i / 2][i % 2] - cov[i / 2][i % 2]).abs())
        .fold(0.0, f64::max)
        / cov[0][0].max(cov[1][1]);
    (
        mean_error,
        cov_error,
        format!(
            "mean {got_mean:.4?} (expected {mean:.4?}), cov {got_cov:.4?} (expected {cov:.4?})"
        ),
    )
}

/// The sample mean within 0.06 of the truth (a fifth of the larger standard
/// deviation; 8 trained models here were off by at most 0.038), each
/// covariance entry within 20 % of the ideal chain's larger variance (at
/// most 8 % seen). 2000 samples leave sampling errors of ~0.005 on the means
/// and ~3 % on the covariance entries; an untrained model is off by 0.2–1
/// on the means and 600–1000 % on the covariance.
const MEAN_TOLERANCE: f64 = 0.06;
const COV_TOLERANCE: f64 = 0.2;

/// L_DM trained with AdamW on draws of N(MEAN, COV) (N = 20 steps, 2000
/// steps of batch 64), then 2000 samples at β = 1: their mean matches the
/// truth, their covariance the ideal chain's (see [`ideal_chain_moments`])
/// and their correlation the truth's.
#[test]
fn a_tiny_diffuser_learns_a_correlated_gaussian() {
    let varmap = VarMap::new();
    let diffuser = tiny_diffuser(&varmap, 20);
    let (ideal_mean, ideal_cov) = ideal_chain_moments(diffuser.schedule());
    assert!(
        (0..2).all(|i| (ideal_mean[i] - MEAN[i]).abs() < 1e-6),
        "the ideal chain keeps the mean: {ideal_mean:?}"
    );
    assert!(
        (0..4).all(|i| (0.5..0.8).contains(&(ideal_cov[i / 2][i % 2] / COV[i / 2][i % 2]))),
        "the ideal chain shrinks COV by 0.59–0.73: {ideal_cov:?}"
    );

    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let sample = |rng: &mut ChaCha8Rng| {
        diffuser
            .sample(
                &Tensor::zeros((2000, 1, 2), DType::F32, &CPU).unwrap(),
                1.0,
                rng,
                &mut |_, _| Ok(()),
            )
            .unwrap()
    };
    let (mean_error, cov_error, untrained) = moment_errors(&sample(&mut rng), MEAN, &ideal_cov);
    assert!(
        mean_error > 3.0 * MEAN_TOLERANCE || cov_error > 3.0 * COV_TOLERANCE,
        "an untrained model is already close: {untrained}"
    );

    let (batch, iters) = (64, 2000);
    let y = Tensor::zeros((batch, 1, 2), DType::F32, &CPU).unwrap();
    let mut opt = AdamW::new(
        varmap.all_vars(),
        ParamsAdamW {
            lr: 1e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let mut losses = Vec::new();
    for i in 0..iters {
        // A lower rate at the end settles the weights' SGD noise, which moves the sample mean.
        if i == 2 * iters / 3 {
            opt.set_learning_rate(1e-4);
        }
        let loss = diffuser
            .dm_loss(&correlated(&mut rng, batch), &y, &mut rng)
            .unwrap();
        opt.backward_step(&loss).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
    }
    let mean_loss = |l: &[f32]| l.iter().sum::<f32>() / l.len() as f32;
    let (early, late) = (mean_loss(&losses[..100]), mean_loss(&losses[iters - 100..]));
    assert!(late < 0.75 * early, "L_DM falls: {early} → {late}");

    let x = sample(&mut rng);
    let (mean_error, _, _) = moment_errors(&x, MEAN, &ideal_cov);
    let (_, cov_error, trained) = moment_errors(&x, ideal_mean, &ideal_cov);
    assert!(
        mean_error < MEAN_TOLERANCE && cov_error < COV_TOLERANCE,
        "the trained model's samples: {trained}: errors {mean_error:.3}, {cov_error:.3}"
    );
    let (_, cov) = moments(&x);
    let correlation = cov[0][1] / (cov[0][0] * cov[1][1]).sqrt();
    let truth = COV[0][1] / (COV[0][0] * COV[1][1]).sqrt();
    assert!(
        (correlation - truth).abs() < 0.15,
        "correlation {correlation:.3}, truth {truth:.3}"
    );
}

/// β = 0: two chains from the same x^N with different rngs agree bit for
/// bit (β = 0.5: they differ), compared at x¹: the last step's x⁰ is the
/// clipped prediction alone, which an untrained ε_θ can saturate at ±1
/// whatever the noise was; `sample` repeats itself for the same seed,
/// shows every x^k, and refuses β outside [0, 1].
#[test]
fn zero_temperature_is_deterministic_given_the_noise() {
    let varmap = VarMap::new();
    let diffuser = tiny_diffuser(&varmap, 20);
    let y = gaussian(&mut ChaCha8Rng::seed_from_u64(1), &[16, 1, 2], &CPU).unwrap();
    let start = gaussian(&mut ChaCha8Rng::seed_from_u64(2), &[16, 1, 2], &CPU).unwrap();
    let chain = |temperature: f64, seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut x = start.clone();
        for k in (2..=20).rev() {
            let epsilon = diffuser.epsilon(&x, &y, &[k; 16]).unwrap();
            x = diffuser
                .denoise_step(&x, &epsilon, k, temperature, &mut rng)
                .unwrap();
        }
        values(&x).iter().map(|v| v.to_bits()).collect::<Vec<u32>>()
    };
    assert_eq!(chain(0.0, 10), chain(0.0, 20), "β = 0 depends on the rng");
    assert_ne!(chain(0.5, 10), chain(0.5, 20), "β = 0.5 ignores the rng");
    assert_eq!(chain(0.5, 10), chain(0.5, 10));

    let sample = |temperature: f64, seed: u64| {
        diffuser.sample(
            &y,
            temperature,
            &mut ChaCha8Rng::seed_from_u64(seed),
            &mut |_, _| Ok(()),
        )
    };
    let (a, b) = (sample(0.5, 3).unwrap(), sample(0.5, 3).unwrap());
    assert_eq!(
        values(&a).iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        values(&b).iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    assert_ne!(values(&a), values(&sample(0.5, 4).unwrap()));
    let mut seen = Vec::new();
    diffuser
        .sample(&y, 0.0, &mut ChaCha8Rng::seed_from_u64(3), &mut |k, x| {
            seen.push((k, x.dims().to_vec()));
            Ok(())
        })
        .unwrap();
    assert_eq!(
        seen.iter().map(|s| s.0).collect::<Vec<_>>(),
        (0..=20).rev().collect::<Vec<_>>(),
        "on_step sees x^N first and x⁰ last"
    );
    assert!(seen.iter().all(|s| s.1 == [16, 1, 2]));
    for bad in [-0.1, 1.5, f64::NAN] {
        let err = sample(bad, 3)
            .err()
            .unwrap_or_else(|| panic!("temperature {bad} accepted"));
        assert!(err.to_string().contains("temperature"), "{err}");
    }
    assert!(sample(1.0, 3).is_ok() && sample(0.0, 3).is_ok());
}

/// `sample_with_estimates` is `sample`'s chain, with each step's x̂⁰: every
/// x^k bit for bit at β = 0 and β = 0.5 (the same draws), an estimate with
/// every x^k but x⁰, each estimate within the clip, and x⁰ the last
/// estimate (at k = 1 the posterior mean is x̂⁰ alone).
#[test]
fn the_chain_with_its_estimates_is_the_chain() {
    let varmap = VarMap::new();
    let diffuser = tiny_diffuser(&varmap, 20);
    let y = gaussian(&mut ChaCha8Rng::seed_from_u64(1), &[4, 1, 2], &CPU).unwrap();
    let bits = |x: &Tensor| values(x).iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    for temperature in [0.0, 0.5] {
        let mut plain = Vec::new();
        diffuser
            .sample(
                &y,
                temperature,
                &mut ChaCha8Rng::seed_from_u64(7),
                &mut |k, x| {
                    plain.push((k, bits(x)));
                    Ok(())
                },
            )
            .unwrap();
        let mut with = Vec::new();
        let mut estimates = Vec::new();
        diffuser
            .sample_with_estimates(
                &y,
                temperature,
                &mut ChaCha8Rng::seed_from_u64(7),
                &mut |k, x, x0| {
                    with.push((k, bits(x)));
                    estimates.push((k, x0.map(values)));
                    Ok(())
                },
            )
            .unwrap();
        assert_eq!(plain, with, "β = {temperature}: the same chain");
        assert!(estimates.iter().all(|(k, e)| e.is_some() == (*k > 0)));
        assert!(
            estimates
                .iter()
                .filter_map(|(_, e)| e.as_ref())
                .flatten()
                .all(|v| v.abs() <= 1.0 + 1e-6)
        );
        let last_estimate = estimates[estimates.len() - 2].1.as_ref().unwrap();
        let x0 = values(
            &diffuser
                .sample(
                    &y,
                    temperature,
                    &mut ChaCha8Rng::seed_from_u64(7),
                    &mut |_, _| Ok(()),
                )
                .unwrap(),
        );
        for (a, b) in last_estimate.iter().zip(&x0) {
            assert!((a - b).abs() < 1e-6, "x⁰ {b} is not x̂⁰ at k = 1, {a}");
        }
    }
}

/// improved-diffusion's ᾱ_k = f(k)/f(0), f(t) = cos²((t/N + s)/(1 + s)·π/2).
fn closed_form_alpha_bar(k: usize, steps: usize) -> f64 {
    let s = 0.008;
    let f = |t: f64| {
        ((t / steps as f64 + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2)
            .cos()
            .powi(2)
    };
    f(k as f64) / f(0.0)
}

/// ᾱ_k of `Schedule::cosine` against improved-diffusion's closed form
/// wherever β_k is below its 0.999 cap (all k < N).
#[test]
fn the_cosine_schedule_matches_its_closed_form() {
    for steps in [10, 100, 1000] {
        let schedule = Schedule::cosine(steps);
        assert_eq!((schedule.steps(), schedule.alpha_bar(0)), (steps, 1.0));
        let capped = schedule
            .betas
            .iter()
            .position(|&b| b >= 0.999)
            .map_or(steps + 1, |i| i + 1);
        assert_eq!(capped, steps, "only β_N reaches the cap (N = {steps})");
        for k in 1..capped {
            let (got, want) = (schedule.alpha_bar(k), closed_form_alpha_bar(k, steps));
            assert!(
                (got - want).abs() <= 1e-12 * want.max(1e-300) + 1e-15,
                "ᾱ_{k} = {got}, closed form {want} (N = {steps})"
            );
            assert!(schedule.betas[k - 1] > 0.0 && schedule.betas[k - 1] < 0.999);
        }
        assert!(
            schedule.alpha_bars.windows(2).all(|w| w[1] < w[0]),
            "ᾱ falls"
        );
    }
}

/// `Schedule::linear` at N = 100 by hand: β from 0.001 to 0.2 in equal
/// steps (improved-diffusion's linear schedule scaled from 1 000 steps),
/// ᾱ their running product; at N = 1 000, DDPM's own 1e-4 to 0.02.
#[test]
fn the_linear_schedule_matches_its_hand_computed_values() {
    let schedule = Schedule::linear(100);
    assert_eq!(schedule.steps(), 100);
    let step = (0.2 - 0.001) / 99.0;
    for (i, &beta) in schedule.betas.iter().enumerate() {
        let want = 0.001 + step * i as f64;
        assert!(
            (beta - want).abs() < 1e-15,
            "β_{} = {beta}, want {want}",
            i + 1
        );
    }
    let bar_3 = (1.0 - 0.001) * (1.0 - 0.001 - step) * (1.0 - 0.001 - 2.0 * step);
    assert!((schedule.alpha_bar(3) - bar_3).abs() < 1e-15);
    let bar_n: f64 = (0..100).map(|i| 1.0 - 0.001 - step * i as f64).product();
    assert!((schedule.alpha_bar(100) - bar_n).abs() <= 1e-12 * bar_n);
    let ddpm = Schedule::linear(1000);
    assert!((ddpm.betas[0] - 1e-4).abs() < 1e-15 && (ddpm.betas[999] - 0.02).abs() < 1e-15);
    assert_eq!(
        Schedule::new(pd_model::NoiseSchedule::Linear, 100).betas,
        schedule.betas
    );
}

/// Mean and variance of `v`.
fn mean_var(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    (
        mean,
        v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0),
    )
}

/// From a fixed x⁰, both the one-step kernel iterated k times and
/// `PromptDiffuser::noised` give mean √ᾱ_k·x⁰ and variance 1 − ᾱ_k (20 000
/// samples, within 5 standard errors); `noised` uses each row's own step.
#[test]
fn forward_noising_matches_q_of_xk_given_x0() {
    let steps = 50;
    let varmap = VarMap::new();
    let diffuser = tiny_diffuser(&varmap, steps);
    let schedule = diffuser.schedule();
    let (x0, n) = ([0.7f64, -0.4], 20_000usize);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    // Within 5 standard errors of the mean and of the variance.
    let check = |what: &str, k: usize, feature: usize, samples: &[f64]| {
        let bar = schedule.alpha_bar(k);
        let (mean, var) = mean_var(samples);
        let (want_mean, want_var) = (bar.sqrt() * x0[feature], 1.0 - bar);
        let n = samples.len() as f64;
        assert!(
            (mean - want_mean).abs() < 5.0 * (want_var / n).sqrt(),
            "{what}, k = {k}: mean {mean}, expected {want_mean}"
        );
        assert!(
            (var - want_var).abs() < 5.0 * want_var * (2.0 / n).sqrt(),
            "{what}, k = {k}: variance {var}, expected {want_var}"
        );
    };
    for k in [1, 5, 25, 49, 50] {
        // x^j = √(1 − β_j)·x^{j−1} + √β_j·z, j = 1..k.
        for (feature, &start) in x0.iter().enumerate() {
            let iterated: Vec<f64> = (0..n)
                .map(|_| {
                    schedule.betas[..k].iter().fold(start, |x, beta| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        (1.0 - beta).sqrt() * x + beta.sqrt() * z
                    })
                })
                .collect();
            check("the one-step kernel iterated", k, feature, &iterated);
        }
        let start = Tensor::from_vec(vec![x0[0] as f32, x0[1] as f32], (1, 1, 2), &CPU)
            .unwrap()
            .repeat((n, 1, 1))
            .unwrap();
        let noise = gaussian(&mut rng, &[n, 1, 2], &CPU).unwrap();
        let noised: Vec<f64> = values(&diffuser.noised(&start, &vec![k; n], &noise).unwrap())
            .into_iter()
            .map(f64::from)
            .collect();
        for feature in 0..2 {
            check(
                "PromptDiffuser::noised",
                k,
                feature,
                &noised
                    .iter()
                    .skip(feature)
                    .step_by(2)
                    .copied()
                    .collect::<Vec<_>>(),
            );
        }
    }
    // Each row gets its own step's coefficients.
    let start = Tensor::from_vec(vec![1f32, 0.0, 1.0, 0.0], (2, 1, 2), &CPU).unwrap();
    let noise = Tensor::from_vec(vec![0f32, 1.0, 0.0, 1.0], (2, 1, 2), &CPU).unwrap();
    let got = values(&diffuser.noised(&start, &[3, 40], &noise).unwrap());
    let want = [
        schedule.alpha_bar(3).sqrt(),
        (1.0 - schedule.alpha_bar(3)).sqrt(),
        schedule.alpha_bar(40).sqrt(),
        (1.0 - schedule.alpha_bar(40)).sqrt(),
    ];
    for (g, w) in got.iter().zip(want) {
        assert!(
            (f64::from(*g) - w).abs() < 1e-6,
            "noised per row: {got:?}, expected {want:?}"
        );
    }
}

/// `Schedule::posterior(k)` against DDPM's eq. 7 and against conditioning
/// the Gaussian pair (x^{k−1}, x^k) on x⁰, for every k of N = 100.
#[test]
fn posterior_coefficients_match_the_textbook() {
    let schedule = Schedule::cosine(100);
    for k in 1..=100 {
        let (c0, ck, variance) = schedule.posterior(k);
        let (beta, bar, bar_prev) = (
            schedule.betas[k - 1],
            schedule.alpha_bar(k),
            schedule.alpha_bar(k - 1),
        );
        let alpha = 1.0 - beta;
        // DDPM eq. 7: μ̃ = √ᾱ_{k−1}β_k/(1 − ᾱ_k)·x⁰ + √α_k(1 − ᾱ_{k−1})/(1 − ᾱ_k)·x^k, β̃ = (1 − ᾱ_{k−1})/(1 − ᾱ_k)·β_k.
        let textbook = (
            bar_prev.sqrt() * beta / (1.0 - bar),
            alpha.sqrt() * (1.0 - bar_prev) / (1.0 - bar),
            (1.0 - bar_prev) / (1.0 - bar) * beta,
        );
        // The same from conditioning the Gaussian (x^{k−1}, x^k) given x⁰:
        // Cov = √α_k(1 − ᾱ_{k−1}), Var(x^k) = 1 − ᾱ_k.
        let gain = alpha.sqrt() * (1.0 - bar_prev) / (1.0 - bar);
        let conditioned = (
            bar_prev.sqrt() - gain * bar.sqrt(),
            gain,
            (1.0 - bar_prev) - gain * gain * (1.0 - bar),
        );
        for (got, want) in [
            (c0, textbook.0),
            (ck, textbook.1),
            (variance, textbook.2),
            (c0, conditioned.0),
            (ck, conditioned.1),
            (variance, conditioned.2),
        ] {
            assert!(
                (got - want).abs() <= 1e-12,
                "k = {k}: posterior {:?}, textbook {textbook:?}, conditioned {conditioned:?}",
                (c0, ck, variance)
            );
        }
    }
    // k = 1 has no noise left to add and its mean is x⁰ itself.
    let (c0, ck, variance) = schedule.posterior(1);
    assert!(
        (c0 - 1.0).abs() < 1e-12 && ck.abs() < 1e-12 && variance == 0.0,
        "{:?}",
        (c0, ck, variance)
    );
}

/// `MinMax`: min → −1, max → +1, a constant feature → 0 and back to its
/// value, denormalise inverts normalise.
#[test]
fn min_max_maps_the_range_to_plus_minus_one_and_back() {
    // Three features over three rows: [1, 3], constant 5, [−1, 3].
    let rows = [1.0, 5.0, 3.0, 3.0, 5.0, -1.0, 2.0, 5.0, 0.0];
    let scaler = MinMax::fit(&rows, 3);
    assert_eq!(
        scaler,
        MinMax {
            min: vec![1.0, 5.0, -1.0],
            max: vec![3.0, 5.0, 3.0]
        }
    );
    let raw = Tensor::from_slice(&rows, (1, 3, 3), &CPU).unwrap();
    let scaled = scaler.normalise(&raw).unwrap();
    assert_eq!(
        values(&scaled),
        [-1.0, 0.0, 1.0, 1.0, 0.0, -1.0, 0.0, 0.0, -0.5]
    );
    let back = values(&scaler.denormalise(&scaled).unwrap());
    for (b, r) in back.iter().zip(rows) {
        assert!(
            (b - r).abs() < 1e-6,
            "denormalise(normalise(x)) = {back:?}, expected {rows:?}"
        );
    }
    // Any scaled value of the constant feature denormalises to its value;
    // batches broadcast.
    let scaled = Tensor::from_slice(&[0.3f32, -0.7, 0.9, 1.0, 1.0, 1.0], (2, 1, 3), &CPU).unwrap();
    let raw = values(&scaler.denormalise(&scaled).unwrap());
    for (got, want) in raw.iter().zip([2.3f32, 5.0, 2.8, 3.0, 5.0, 3.0]) {
        assert!((got - want).abs() < 1e-6, "{raw:?}");
    }
}
