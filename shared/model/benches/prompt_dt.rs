//! Prompt-DT's speed on this machine: inference latency per action for a
//! batch of 1 and of 32 environments, as `DtPolicy` acts (the prompts
//! encoded once per episode, `next_action` over K = 20 history steps each),
//! beside the full forward pass over history and K* = 5 prompt steps that
//! it replaces (the baseline) and, on several threads, beside the batch
//! unsplit (`next_action` splits it over the threads); training throughput
//! in segments per second at the `cpu` batch size of 128, the FLOPs of a
//! forward pass and the
//! GFLOP/s each reached, beside a plain 1024³ matrix product measured in the
//! same run (the practical ceiling of candle's matmul here) and the cores'
//! peak rate of fused multiply-adds (the hardware's ceiling, which no
//! product reaches).
//!
//! ```sh
//! cargo bench -p pd-model --bench prompt_dt                # all cores
//! RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 cargo bench -p pd-model --bench prompt_dt
//! ```
//!
//! Training draws from the committed few-shot data (data/fewshot, the
//! cheetah-vel test tasks): its speed does not depend on which data.

mod common;

use common::{median, median_seconds, sorted_seconds};

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use pd_data::{Dataset, HISTORY_LEN, PROMPT_LEN, StateStats};
use pd_model::{
    DtTrainConfig, DtTrainer, EncodedPrompt, Mode, PromptDt, PromptDtConfig, Scale, Tokens,
    load_expert_data,
};
use pd_sim::Suite;

fn random_tokens(
    batch: usize,
    steps: usize,
    config: &PromptDtConfig,
) -> candle_core::Result<Tokens> {
    let dev = Device::Cpu;
    Ok(Tokens {
        states: Tensor::randn(0f32, 1.0, (batch, steps, config.state_dim), &dev)?,
        actions: Tensor::rand(-1f32, 1.0, (batch, steps, config.act_dim), &dev)?,
        returns_to_go: Tensor::randn(0f32, 1.0, (batch, steps, 1), &dev)?,
        timesteps: Tensor::arange(0u32, steps as u32, &dev)?
            .unsqueeze(0)?
            .repeat((batch, 1))?,
        mask: Tensor::ones((batch, steps), DType::F32, &dev)?,
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    pd_numerics::threads::settle_candle_threads();
    pd_numerics::heap::keep_tensors_on_the_heap();
    let threads = candle_core::utils::get_num_threads();
    println!(
        "Prompt-DT speed, cheetah-vel shapes (state 20, action 6), candle's matmul on {threads} thread(s) (RAYON_NUM_THREADS); medians"
    );

    let n = 1024;
    let a = Tensor::randn(0f32, 1.0, (n, n), &Device::Cpu)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), &Device::Cpu)?;
    let matmul = median_seconds(9, || {
        a.matmul(&b).expect("matmul");
    });
    let ceiling = 2.0 * (n as f64).powi(3) / matmul / 1e9;
    println!(
        "  matmul {n}x{n}x{n}: {:.2} ms, {ceiling:.1} GFLOP/s (the ceiling below)",
        matmul * 1e3
    );
    let peak = fma_peak(threads);
    match peak {
        Some((peak, name)) => println!(
            "  FMA peak, {threads} thread(s) at once ({name} fused multiply-adds, no memory traffic; gemm's kernels are {name}'s here): {peak:.1} GFLOP/s; the matmul reaches {:.0} % of it",
            100.0 * ceiling / peak
        ),
        None => println!("  FMA peak: not measured (this CPU has no FMA)"),
    }
    let of_peak = |gflops: f64| {
        peak.map(|(peak, _)| format!(", {:.0} % of the FMA peak", 100.0 * gflops / peak))
            .unwrap_or_default()
    };

    let config = PromptDtConfig::new(20, 6);
    let varmap = VarMap::new();
    PromptDt::new(
        config.clone(),
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )?;
    // Inference runs on plain tensors, as `DtPolicy` loads a checkpoint (`load_frozen`).
    let weights: std::collections::HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("the var map is not poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let model = PromptDt::new(
        config.clone(),
        VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu),
    )?;
    let flops = config.forward_flops(HISTORY_LEN, PROMPT_LEN);
    let fast_flops = config.next_action_flops(HISTORY_LEN, PROMPT_LEN);
    println!(
        "  per action and environment: {:.1} MFLOP in the full forward pass, {:.1} MFLOP in next_action",
        flops as f64 / 1e6,
        fast_flops as f64 / 1e6
    );
    for batch in [1, 32] {
        let (history, prompt) = (
            random_tokens(batch, HISTORY_LEN, &config)?,
            random_tokens(batch, PROMPT_LEN, &config)?,
        );
        let full = median_seconds(31, || {
            model
                .forward(&history, Some(&prompt), None, &mut Mode::Eval)
                .expect("forward");
        });
        // Each environment's prompt is encoded when its episode starts; every
        // step stacks the batch's encodings and predicts.
        let encoded = (0..batch)
            .map(|_| model.encode_prompt(&random_tokens(1, PROMPT_LEN, &config)?, None))
            .collect::<candle_core::Result<Vec<EncodedPrompt>>>()?;
        let rows: Vec<&EncodedPrompt> = encoded.iter().collect();
        // The spread beside the median: on this shared machine the same
        // work's times move by a third within a run.
        let fast_times = sorted_seconds(61, || {
            let prompts = EncodedPrompt::stack(&rows).expect("stack");
            model
                .next_action(&history, Some(&prompts), None)
                .expect("next action");
        });
        let fast = median(&fast_times);
        // The batch unsplit (one part), as next_action runs it on one thread:
        // what splitting it over the threads gains, in the same run.
        let unsplit = median_seconds(31, || {
            let prompts = EncodedPrompt::stack(&rows).expect("stack");
            model
                .next_action_in_parts(&history, Some(&prompts), None, 1)
                .expect("next action");
        });
        let rate = |f: u64, t: f64| (f * batch as u64) as f64 / t / 1e9;
        println!(
            "  inference, {batch:>2} environment(s): next_action {:.2} ms per batch of actions (fastest {:.2}, 90th percentile {:.2}; {:.1} GFLOP/s = {:.0} % of the matmul ceiling{}), full forward pass {:.2} ms ({:.1} GFLOP/s): {:.2}x faster",
            fast * 1e3,
            fast_times[0] * 1e3,
            fast_times[fast_times.len() * 9 / 10] * 1e3,
            rate(fast_flops, fast),
            100.0 * rate(fast_flops, fast) / ceiling,
            of_peak(rate(fast_flops, fast)),
            full * 1e3,
            rate(flops, full),
            full / fast
        );
        if threads > 1 && batch > 1 {
            println!(
                "    the batch split over {threads} threads {:.2} ms, unsplit {:.2} ms: {:.2}x faster",
                fast * 1e3,
                unsplit * 1e3,
                unsplit / fast
            );
        }
    }

    let fewshot = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/fewshot");
    let suite = Suite::CheetahVel;
    let datasets = load_expert_data(&fewshot, suite, &suite.test_tasks())?;
    let refs: Vec<&Dataset> = datasets.iter().collect();
    let stats = StateStats::from_datasets(&refs)?;
    let config = DtTrainConfig {
        batch_size: 128,
        per_task: false,
        ..DtTrainConfig::new(suite, Scale::Cpu, true, 0)
    };
    let mut trainer = DtTrainer::new(&config, &refs, &refs, &stats)?;
    let mut step = 0;
    let t = median_seconds(9, || {
        trainer.step(step).expect("a training step");
        step += 1;
    });
    // Backward costs about twice the forward pass (its products are twice the forward's).
    let train_gflops = 3.0 * (flops * 128) as f64 / t / 1e9;
    println!(
        "  training, batch 128: {:.0} ms per step, {:.0} segments/s, ~{train_gflops:.1} GFLOP/s (3× forward) = {:.0} % of the matmul ceiling{}",
        t * 1e3,
        128.0 / t,
        100.0 * train_gflops / ceiling,
        of_peak(train_gflops)
    );
    Ok(())
}

/// The best of five runs of the widest FMA loop this CPU has (AVX-512's
/// or AVX2's: gemm picks its kernels the same way) on `threads` threads at
/// once, in GFLOP/s summed over them, and the loop's name; `None` without
/// FMA.
fn fma_peak(threads: usize) -> Option<(f64, &'static str)> {
    #[cfg(target_arch = "x86_64")]
    {
        const ROUNDS: usize = 20_000_000;
        let (chains, lanes, name): (fn(usize) -> f32, usize, &'static str) =
            if is_x86_feature_detected!("avx512f") {
                // SAFETY (both): the features each loop needs were detected.
                (|rounds| unsafe { fma_chains_512(rounds) }, 16, "AVX-512")
            } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                (|rounds| unsafe { fma_chains_256(rounds) }, 8, "AVX2")
            } else {
                return None;
            };
        let run = || {
            let start = std::sync::Barrier::new(threads);
            std::thread::scope(|scope| {
                let workers: Vec<_> = (0..threads)
                    .map(|_| {
                        scope.spawn(|| {
                            start.wait();
                            let t = std::time::Instant::now();
                            std::hint::black_box(chains(ROUNDS));
                            (FMA_CHAINS * lanes * 2 * ROUNDS) as f64
                                / t.elapsed().as_secs_f64()
                                / 1e9
                        })
                    })
                    .collect();
                workers
                    .into_iter()
                    .map(|w| w.join().expect("an FMA worker"))
                    .sum::<f64>()
            })
        };
        (0..5)
            .map(|_| run())
            .reduce(f64::max)
            .map(|peak| (peak, name))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = threads;
        None
    }
}

/// Independent accumulators: more than the FMA latency (4 cycles) times
/// the FMA units (2), so the units never wait on a result.
const FMA_CHAINS: usize = 12;

/// `$name(rounds)`: `rounds` × [`FMA_CHAINS`] fused multiply-adds of one
/// vector width, all in registers, returning one lane of their sum so the
/// work is kept.
macro_rules! fma_chains {
    ($name:ident, $feature:literal, $set1:ident, $fmadd:ident, $add:ident, $first_lane:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        fn $name(rounds: usize) -> f32 {
            use std::arch::x86_64::{$add, $first_lane, $fmadd, $set1};
            let (scale, shift) = ($set1(0.999_999), $set1(1e-7));
            let mut chains = [$set1(1.0); FMA_CHAINS];
            for _ in 0..rounds {
                for chain in chains.iter_mut() {
                    *chain = $fmadd(*chain, scale, shift);
                }
            }
            $first_lane(
                chains
                    .iter()
                    .fold($set1(0.0), |sum, &chain| $add(sum, chain)),
            )
        }
    };
}

fma_chains!(
    fma_chains_256,
    "avx2,fma",
    _mm256_set1_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps,
    _mm256_cvtss_f32
);
fma_chains!(
    fma_chains_512,
    "avx512f",
    _mm512_set1_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps,
    _mm512_cvtss_f32
);
